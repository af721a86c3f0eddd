"""Off-policy estimators of a target policy's value on a logged decision log (numpy only).

Every estimator here is a *ratio of sums* over logged decisions ``i``::

    value = sum_i num_i / sum_i den_i

with ``den_i = 1`` for the plain means (IPS, DM, DR, IIPS, RIPS) and ``den_i = w_i``
for the self-normalised SNIPS. That one form gives all of them the same streaming
sufficient statistics (``n, S_num, S_den, S_num^2, S_den^2, S_num*den``), a
delta-method standard error, and a Poisson bootstrap whose replicate sums are
accumulated batch by batch -- so a log of any size is evaluated in flat memory.

Per-decision terms (``w_i = pi_t(slate_i | s_i) / pi_0(slate_i | s_i)``, whole-slate
propensities; ``w_ij`` the same ratio of position marginals; ``W_ij = prod_{l<=j} w_il``):

=========  ==========================================  =========  ===================
name       num_i                                       den_i      ESS weights
=========  ==========================================  =========  ===================
ips        w_i r_i (m > 1: standard slate IPS)         1          w_i
snips      w_i r_i                                     w_i        w_i
dm         q_t(s_i) = E_{a ~ pi_t} rhat(s_i, a)        1          (none: ESS = n)
dr         q_t(s_i) + w_i (r_i - rhat(s_i, slate_i))   1          w_i
iips       sum_j w_ij y_ij    (independent IPS)        1          mean_j w_ij
rips       sum_j W_ij y_ij    (reward-interaction)     1          mean_j W_ij
=========  ==========================================  =========  ===================

``y_ij`` is the reward credited to position ``j`` (the click at ``j`` times the decision's
reward per click, :func:`position_rewards`). IIPS is unbiased when each position's reward
depends only on the item at that position; RIPS when it depends on the items at positions
``<= j`` (cascade) and the prefix propensity factorises into the per-position marginals
(exactly so for independent positions; an approximation for epsilon-mixing slates, whose
prefix probability the log does not store). Standard slate IPS needs neither assumption.

These are contextual-bandit estimators: they estimate the target's expected *immediate*
reward over the logged states (docs/evaluation.md).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from flair_rec.errors import UsageError

# Public estimator names, in report order. "sips" is accepted as an alias of "ips".
ESTIMATORS: tuple[str, ...] = ("ips", "snips", "dm", "dr", "iips", "rips")
SLATE_ESTIMATORS: frozenset[str] = frozenset({"iips", "rips"})
MODEL_ESTIMATORS: frozenset[str] = frozenset({"dm", "dr"})
ALIASES: dict[str, str] = {"sips": "ips", "slate-ips": "ips"}
LOGGED = "logged"  # the logging policy's own value: the mean logged reward

_Z_95 = 1.959963984540054


@dataclass(frozen=True)
class Estimate:
    """One estimator's result."""

    name: str
    """Estimator name (``ips``, ``snips``, ``dm``, ``dr``, ``iips``, ``rips`` or ``logged``)."""
    value: float
    """Estimated value of the policy (mean immediate reward per decision)."""
    stderr: float
    """Standard error (delta method for SNIPS; sample standard deviation / sqrt(n) otherwise)."""
    ci_low: float
    """Lower end of the 95% confidence interval (bootstrap percentile, else normal)."""
    ci_high: float
    """Upper end of the 95% confidence interval."""
    ess: float
    """Effective sample size ``(sum w)^2 / sum w^2`` of the importance weights (n without)."""
    n: int = 0
    """Number of decisions the estimate used."""

    def to_dict(self) -> dict[str, float | int | str]:
        return asdict(self)


def parse_estimators(names: str | Iterable[str]) -> list[str]:
    """``"ips,snips,dr"`` -> canonical names in report order; UsageError on an unknown name."""
    if isinstance(names, str):
        names = [part for part in names.split(",")]
    chosen: set[str] = set()
    for raw in names:
        name = raw.strip().lower()
        if not name:
            continue
        name = ALIASES.get(name, name)
        if name not in ESTIMATORS:
            raise UsageError(
                f"--estimators: unknown estimator '{raw.strip()}' "
                f"(choose from {', '.join(ESTIMATORS)}; 'sips' = ips)"
            )
        chosen.add(name)
    if not chosen:
        raise UsageError("--estimators: no estimator given")
    return [name for name in ESTIMATORS if name in chosen]


def importance_weights(target_prob: np.ndarray, logging_prob: np.ndarray) -> np.ndarray:
    """``pi_t / pi_0`` elementwise; logging probabilities must be positive (checked upstream)."""
    return np.asarray(target_prob, dtype=np.float64) / np.asarray(logging_prob, dtype=np.float64)


def position_rewards(reward: np.ndarray, clicks: np.ndarray) -> np.ndarray:
    """Reward credited to each slate position: ``clicks_ij * r_i / sum_j clicks_ij``.

    With click rewards (``r_i = sum_j clicks_ij``) this is the click itself; with watch
    time it spreads the decision's reward over its clicked positions. A decision with
    a reward but no click credits nothing (the position estimators need per-position
    responses). Shapes: reward (n,), clicks (n, m) -> (n, m) float64.
    """
    clicks = np.asarray(clicks, dtype=np.float64)
    total = clicks.sum(axis=1)
    per_click = np.divide(np.asarray(reward, dtype=np.float64), total,
                          out=np.zeros_like(total), where=total > 0)
    return clicks * per_click[:, None]


def estimator_terms(
    name: str,
    *,
    reward: np.ndarray,
    weight: np.ndarray | None = None,
    position_weight: np.ndarray | None = None,
    position_reward: np.ndarray | None = None,
    reward_hat_logged: np.ndarray | None = None,
    reward_hat_target: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Per-decision ``(num, den, ess_weight)`` of one estimator (``den=None`` means 1).

    reward (n,); weight (n,) whole-slate ratio; position_weight / position_reward (n, m);
    reward_hat_logged (n,) the reward model at the logged slate; reward_hat_target (n,) the
    reward model's expectation under the target policy.
    """
    reward = np.asarray(reward, dtype=np.float64)
    if name in ("ips", "snips", "dr") and weight is None:
        raise ValueError(f"{name} needs importance weights")
    if name == "ips":
        return weight * reward, None, weight
    if name == "snips":
        return weight * reward, weight, weight
    if name in MODEL_ESTIMATORS and reward_hat_target is None:
        raise ValueError(f"{name} needs a reward model")
    if name == "dm":
        return np.asarray(reward_hat_target, dtype=np.float64), None, None
    if name == "dr":
        if reward_hat_logged is None:
            raise ValueError("dr needs the reward model at the logged slates")
        return reward_hat_target + weight * (reward - reward_hat_logged), None, weight
    if name in SLATE_ESTIMATORS:
        if position_weight is None or position_reward is None:
            raise ValueError(f"{name} needs per-position weights and rewards")
        w = position_weight if name == "iips" else np.cumprod(position_weight, axis=1)
        return (w * position_reward).sum(axis=1), None, w.mean(axis=1)
    raise ValueError(f"unknown estimator {name}")


class RatioAccumulator:
    """Streaming sufficient statistics of ``sum num / sum den`` plus bootstrap replicates."""

    def __init__(self, name: str, *, num_bootstrap: int = 0, self_normalised: bool = False):
        self.name = name
        self.self_normalised = self_normalised
        self.n = 0
        self.s_num = 0.0
        self.s_den = 0.0
        self.s_num2 = 0.0
        self.s_den2 = 0.0
        self.s_numden = 0.0
        self.s_w = 0.0
        self.s_w2 = 0.0
        self.has_weights = False
        self.boot_num = np.zeros(num_bootstrap)  # (B,)
        self.boot_den = np.zeros(num_bootstrap)  # (B,)

    def update(self, num: np.ndarray, den: np.ndarray | None, weight: np.ndarray | None,
               boot_sums: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Add a batch. ``boot_sums`` = (sum_i p_bi num_i, sum_i p_bi den_i), each (B,)."""
        num = np.asarray(num, dtype=np.float64)
        size = num.shape[0]
        self.n += size
        self.s_num += float(num.sum())
        self.s_num2 += float(np.einsum("i,i->", num, num))
        if den is None:
            self.s_den += size
            self.s_den2 += size
            self.s_numden += float(num.sum())
        else:
            den = np.asarray(den, dtype=np.float64)
            self.s_den += float(den.sum())
            self.s_den2 += float(np.einsum("i,i->", den, den))
            self.s_numden += float(np.einsum("i,i->", num, den))
        if weight is not None:
            weight = np.asarray(weight, dtype=np.float64)
            self.has_weights = True
            self.s_w += float(weight.sum())
            self.s_w2 += float(np.einsum("i,i->", weight, weight))
        if boot_sums is not None and self.boot_num.size:
            self.boot_num += boot_sums[0]
            self.boot_den += boot_sums[1]

    def merge(self, other: RatioAccumulator) -> None:
        """Fold another accumulator of the same estimator into this one (parallel shards)."""
        for field in ("n", "s_num", "s_den", "s_num2", "s_den2", "s_numden", "s_w", "s_w2"):
            setattr(self, field, getattr(self, field) + getattr(other, field))
        self.has_weights = self.has_weights or other.has_weights
        self.boot_num = self.boot_num + other.boot_num
        self.boot_den = self.boot_den + other.boot_den

    def result(self) -> Estimate:
        n = self.n
        if n == 0 or self.s_den == 0.0:
            nan = float("nan")
            return Estimate(self.name, nan, nan, nan, nan, 0.0, n)
        value = self.s_num / self.s_den
        # Residuals e_i = num_i - value * den_i; Var(value) ~ sum e^2 / (n (n-1)) / mean(den)^2.
        sum_e2 = self.s_num2 - 2.0 * value * self.s_numden + value * value * self.s_den2
        sum_e2 = max(sum_e2, 0.0)
        mean_den = self.s_den / n
        stderr = float(np.sqrt(sum_e2 / (n * max(n - 1, 1))) / abs(mean_den)) if n > 1 else 0.0
        if self.boot_num.size:
            with np.errstate(invalid="ignore", divide="ignore"):
                replicates = self.boot_num / self.boot_den
            replicates = replicates[np.isfinite(replicates)]
            if replicates.size:
                ci_low, ci_high = (float(x) for x in np.quantile(replicates, [0.025, 0.975]))
            else:
                ci_low = ci_high = value
        else:
            ci_low, ci_high = value - _Z_95 * stderr, value + _Z_95 * stderr
        if self.has_weights:
            ess = self.s_w**2 / self.s_w2 if self.s_w2 > 0 else 0.0
        else:
            ess = float(n)
        return Estimate(self.name, float(value), stderr, ci_low, ci_high, float(ess), n)


class EstimatorSuite:
    """Accumulates several estimators (and the logged value) over batches of decisions.

    One Poisson(1) bootstrap matrix is drawn per batch and shared by all estimators,
    row-major over decisions, so splitting a log into batches differently draws the
    same replicate weights (the estimates do not depend on the batch size).
    """

    def __init__(self, names: Sequence[str], *, num_bootstrap: int = 0, seed: int = 0):
        self.names = list(names)
        self.num_bootstrap = int(num_bootstrap)
        self._rng = np.random.default_rng(seed)
        self.accumulators = {
            name: RatioAccumulator(name, num_bootstrap=self.num_bootstrap,
                                   self_normalised=(name == "snips"))
            for name in [*self.names, LOGGED]
        }

    def update(self, **inputs: np.ndarray | None) -> None:
        """Add one batch; keyword arguments as :func:`estimator_terms`."""
        reward = np.asarray(inputs["reward"], dtype=np.float64)
        size = reward.shape[0]
        if size == 0:
            return
        terms = {name: estimator_terms(name, **inputs) for name in self.names}
        terms[LOGGED] = (reward, None, None)
        boot: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        if self.num_bootstrap:
            # (n, B) Poisson(1) weights: row i multiplies decision i in every replicate.
            poisson = self._rng.poisson(1.0, size=(size, self.num_bootstrap)).astype(np.float64)
            stacked = np.empty((size, 2 * len(terms)))
            for column, (num, den, _) in enumerate(terms.values()):
                stacked[:, 2 * column] = num
                stacked[:, 2 * column + 1] = 1.0 if den is None else den
            sums = poisson.T @ stacked  # (B, 2E)
            for column, name in enumerate(terms):
                boot[name] = (sums[:, 2 * column], sums[:, 2 * column + 1])
        for name, (num, den, weight) in terms.items():
            self.accumulators[name].update(num, den, weight, boot.get(name))

    def results(self) -> dict[str, Estimate]:
        """Estimates by name, the logging policy's value last under ``"logged"``."""
        return {name: acc.result() for name, acc in self.accumulators.items()}


def evaluate_arrays(names: Sequence[str], *, num_bootstrap: int = 0, seed: int = 0,
                    **inputs: np.ndarray | None) -> dict[str, Estimate]:
    """In-memory convenience: all estimators on one set of arrays."""
    suite = EstimatorSuite(names, num_bootstrap=num_bootstrap, seed=seed)
    suite.update(**inputs)
    return suite.results()
