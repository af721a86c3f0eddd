"""Off-policy estimators of a target policy's value on a logged decision log (numpy only).

One small class per estimator behind one interface (:class:`Estimator`), registered by
name (:data:`ESTIMATOR_CLASSES`). Every estimator is a smooth function ``g`` of the *means*
of a few per-decision terms ``x_i`` (k of them)::

    value = g(mean_i x_i1, ..., mean_i x_ik)

``k = 1`` and ``g(x) = x`` for the plain means (IPS, DM, DR, Switch-DR, DRos, IIPS, RIPS,
Cascade-DR); SNIPS is ``x_1 / x_2`` with ``x = (w r, w)``; SNDR is ``x_1 + x_2 / x_3`` with
``x = (q_t, w (r - rhat), w)``. That one form gives all of them the same streaming
sufficient statistics (``n``, the sums of ``x`` and of ``x x^T``), a delta-method standard
error, and a Poisson bootstrap whose replicate sums are accumulated batch by batch -- so a
log of any size is evaluated in flat memory, and shards merge.

Per-decision inputs (``w_i = pi_t(slate_i | s_i) / pi_0(slate_i | s_i)``, whole-slate
propensities; ``w_ij`` the same ratio of position marginals; ``W_ij = pi_t(slate_i[:j+1]) /
pi_0(slate_i[:j+1])`` the ratio of *prefix* probabilities, ``W_i,-1 = 1``; ``q_t(s_i) =
E_{a ~ pi_t} rhat(s_i, a)`` and ``rhat_i = rhat(s_i, slate_i)`` the reward model):

==========  ====================================================  ===============
name        value (mean over decisions of, unless said)            ESS weights
==========  ====================================================  ===============
ips         w_i r_i (m > 1: standard slate IPS)                    w_i
snips       sum w_i r_i / sum w_i                                  w_i
dm          q_t(s_i)                                               (none: ESS = n)
dr          q_t(s_i) + w_i (r_i - rhat_i)                          w_i
sndr        mean q_t + sum w_i (r_i - rhat_i) / sum w_i            w_i
switch-dr   q_t(s_i) + 1[w_i <= lambda] w_i (r_i - rhat_i)         1[w_i <= lambda] w_i
dros        q_t(s_i) + lambda w_i / (w_i^2 + lambda) (r_i - rhat_i)  the shrunk weights
iips        sum_j w_ij y_ij    (independent IPS)                   mean_j w_ij
rips        sum_j W_ij y_ij    (reward-interaction IPS)            mean_j W_ij
cascade-dr  sum_j W_ij (y_ij - qhat_j(s_i, slate_i[:j+1]))         mean_j W_ij
            + W_i,j-1 E_{a ~ pi_t(. | s_i, slate_i[:j])} qhat_j
==========  ====================================================  ===============

SNDR, Switch-DR and DRos are Open Bandit Pipeline's ``SelfNormalizedDoublyRobust``,
``SwitchDoublyRobust`` (Wang, Agarwal, Dudik, *Optimal and Adaptive Off-policy Evaluation in
Contextual Bandits*, ICML 2017) and ``DoublyRobustWithShrinkage`` (Su, Dimakopoulou,
Krishnamurthy, Dudik, *Doubly Robust Off-policy Evaluation with Shrinkage*, ICML 2020), term
for term (``tests/test_open_bandit.py`` checks them against OBP 0.5.7 to 1e-6).

``y_ij`` is the reward credited to position ``j`` (the click at ``j`` times the decision's
reward per click, :func:`position_rewards`). IIPS is unbiased when each position's reward
depends only on the item at that position; RIPS when it depends on the items at positions
``<= j`` (cascade). RIPS uses the logged prefix propensity ``pscore_cascade`` and the
target's exact prefix probability -- never a product of marginals. Cascade-DR (Kiyohara et
al., WSDM 2022) adds a per-position reward model ``qhat_j`` as a control variate: under the
cascade assumption it is unbiased whatever ``qhat`` is. For m = 1 it is DR.

**Honest intervals** (:meth:`EstimatorSuite.results`): every estimate reports its ESS; an
estimate whose ESS is below :data:`MIN_RELIABLE_ESS` (or below 1% of its decisions) is marked
``reliable=False``, and its interval -- and any interval of zero width -- is widened to at
least :func:`range_half_width` (Agresti-Coull's interval for a share of the logged reward
range from ESS observations), so few effective rows never give a zero-width interval. The
self-normalised estimators (SNIPS, SNDR) take their interval from the Poisson bootstrap
(:data:`SELF_NORMALISED_REPLICATES` replicates when no ``--bootstrap`` is asked for, on logs
of up to :data:`SELF_NORMALISED_MAX_ROWS` decisions; the draws cost ~40x the estimators
themselves), whose spread shows what the delta method hides.

These are contextual-bandit estimators: they estimate the target's expected *immediate*
reward over the logged states (docs/evaluation.md).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import numpy as np

from flair_rec.errors import UsageError

BOOTSTRAP_BLOCK = 1024  # decisions per seeded block of Poisson bootstrap weights
LOGGED = "logged"  # the logging policy's own value: the mean logged reward
MIN_RELIABLE_ESS = 30.0  # below this effective sample size an interval is not trusted
FEW_DECISIONS_SHARE = 0.01  # ... nor below this share of the decisions
SELF_NORMALISED_REPLICATES = 200  # bootstrap replicates of SNIPS / SNDR without --bootstrap
SELF_NORMALISED_MAX_ROWS = 200_000  # ... on logs up to this many decisions (Poisson draws cost)

Z_95 = 1.959963984540054

Inputs = Mapping[str, Any]


# --------------------------------------------------------------------------- the interface


class Estimator:
    """One off-policy estimator: its per-decision terms and how their means combine.

    Subclasses set ``name``, ``label`` and ``needs`` (the inputs of :func:`estimator_terms`
    they read besides ``reward``), implement :meth:`terms`, and -- when the estimate is not
    the mean of one term -- ``width``, :meth:`combine` and :meth:`gradient`. Tuning
    parameters are ``params`` (name -> default), given as keyword arguments.
    """

    name: ClassVar[str]
    label: ClassVar[str]
    needs: ClassVar[frozenset[str]] = frozenset()
    width: ClassVar[int] = 1
    self_normalised: ClassVar[bool] = False
    params: ClassVar[dict[str, float]] = {}

    def __init__(self, **params: float):
        unknown = sorted(set(params) - set(self.params))
        if unknown:
            valid = ", ".join(self.params) or "none"
            raise UsageError(f"estimator {self.name}: unknown parameter {unknown[0]!r} "
                             f"(its parameters: {valid})")
        self.values = {**self.params, **{key: float(v) for key, v in params.items()}}

    def terms(self, inputs: Inputs) -> tuple[np.ndarray, np.ndarray | None]:
        """``(x, ess_weight)``: x (n, width) per-decision terms; ess_weight (n,) or None."""
        raise NotImplementedError

    def combine(self, means: np.ndarray) -> np.ndarray:
        """``g`` of the term means ``(..., width)`` -> ``(...)`` (also for bootstrap rows)."""
        return means[..., 0]

    def gradient(self, means: np.ndarray) -> np.ndarray:
        """``dg / d means`` at ``means`` (width,): the delta method's direction."""
        return np.ones(1)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, **self.values}


ESTIMATOR_CLASSES: dict[str, type[Estimator]] = {}
ALIASES: dict[str, str] = {"sips": "ips", "slate-ips": "ips", "cdr": "cascade-dr",
                           "cascade_dr": "cascade-dr", "switch": "switch-dr",
                           "switch_dr": "switch-dr", "drs": "dros", "snipw": "snips",
                           "ipw": "ips", "sn-dr": "sndr"}


def register(cls: type[Estimator]) -> type[Estimator]:
    """Class decorator: add an estimator to the registry (report order = this file's)."""
    ESTIMATOR_CLASSES[cls.name] = cls
    return cls


def _need(inputs: Inputs, name: str, estimator: str) -> np.ndarray:
    value = inputs.get(name)
    if value is None:
        raise ValueError(f"{estimator} needs {name}")
    return np.asarray(value, dtype=np.float64)


def _column(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).reshape(-1, 1)


@register
class IPS(Estimator):
    """Inverse propensity scoring (for slates: standard slate IPS)."""

    name, label = "ips", "IPS (slate)"
    needs = frozenset({"weight"})

    def terms(self, inputs):
        w = _need(inputs, "weight", self.name)
        return _column(w * inputs["reward"]), w


@register
class SNIPS(Estimator):
    """Self-normalised IPS: ``sum w r / sum w``."""

    name, label = "snips", "SNIPS"
    needs = frozenset({"weight"})
    width, self_normalised = 2, True

    def terms(self, inputs):
        w = _need(inputs, "weight", self.name)
        return np.stack([w * inputs["reward"], w], axis=1), w

    def combine(self, means):
        with np.errstate(invalid="ignore", divide="ignore"):
            return means[..., 0] / means[..., 1]

    def gradient(self, means):
        return np.array([1.0 / means[1], -means[0] / means[1] ** 2])


@register
class DM(Estimator):
    """Direct method: the reward model's expectation under the target."""

    name, label = "dm", "DM (ridge)"
    needs = frozenset({"model"})

    def terms(self, inputs):
        return _column(_need(inputs, "reward_hat_target", self.name)), None


def _dr_parts(inputs: Inputs, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q_t, w, r - rhat at the logged slate), each (n,)."""
    q_target = _need(inputs, "reward_hat_target", name)
    q_logged = _need(inputs, "reward_hat_logged", name)
    w = _need(inputs, "weight", name)
    return q_target, w, np.asarray(inputs["reward"], dtype=np.float64) - q_logged


@register
class DR(Estimator):
    """Doubly robust: DM plus the importance-weighted residual at the logged slate."""

    name, label = "dr", "DR"
    needs = frozenset({"weight", "model"})

    def terms(self, inputs):
        q_target, w, residual = _dr_parts(inputs, self.name)
        return _column(q_target + w * residual), w


@register
class SNDR(Estimator):
    """Self-normalised DR: ``mean q_t + sum w (r - rhat) / sum w`` (OBP's
    ``SelfNormalizedDoublyRobust``)."""

    name, label = "sndr", "SNDR"
    needs = frozenset({"weight", "model"})
    width, self_normalised = 3, True

    def terms(self, inputs):
        q_target, w, residual = _dr_parts(inputs, self.name)
        return np.stack([q_target, w * residual, w], axis=1), w

    def combine(self, means):
        with np.errstate(invalid="ignore", divide="ignore"):
            return means[..., 0] + means[..., 1] / means[..., 2]

    def gradient(self, means):
        return np.array([1.0, 1.0 / means[2], -means[1] / means[2] ** 2])


@register
class SwitchDR(Estimator):
    """Switch-DR: DR's correction only where ``w <= lambda``, DM elsewhere (OBP's
    ``SwitchDoublyRobust``; ``lambda = inf`` is DR, ``0`` keeps only rows of weight 0)."""

    name, label = "switch-dr", "Switch-DR"
    needs = frozenset({"weight", "model"})
    params = {"lambda": math.inf}  # noqa: RUF012 - class-level defaults

    def terms(self, inputs):
        q_target, w, residual = _dr_parts(inputs, self.name)
        used = np.where(w <= self.values["lambda"], w, 0.0)
        return _column(q_target + used * residual), used


@register
class DRos(Estimator):
    """DR with optimistic shrinkage: weights ``lambda w / (w^2 + lambda)`` (OBP's
    ``DoublyRobustWithShrinkage``; ``lambda = inf`` is DR, ``0`` is DM)."""

    name, label = "dros", "DRos"
    needs = frozenset({"weight", "model"})
    params = {"lambda": math.inf}  # noqa: RUF012 - class-level defaults

    def terms(self, inputs):
        q_target, w, residual = _dr_parts(inputs, self.name)
        lam = self.values["lambda"]
        if lam == math.inf:
            shrunk = w
        elif lam == 0.0:
            shrunk = np.zeros_like(w)
        else:
            shrunk = lam * w / (w * w + lam)
        return _column(q_target + shrunk * residual), shrunk


@register
class IIPS(Estimator):
    """Independent IPS: per position, its reward times the position's weight."""

    name, label = "iips", "IIPS (independent)"
    needs = frozenset({"position_weight", "position_reward"})

    weight_input = "position_weight"  # the per-position weight RIPS replaces

    def terms(self, inputs):
        weight = _need(inputs, self.weight_input, self.name)
        reward = _need(inputs, "position_reward", self.name)
        return _column((weight * reward).sum(axis=1)), weight.mean(axis=1)


@register
class RIPS(IIPS):
    """Reward-interaction IPS: per position, its reward times the prefix weight."""

    name, label = "rips", "RIPS (cascade)"
    needs = frozenset({"cascade_weight", "position_reward"})
    weight_input = "cascade_weight"


@register
class CascadeDR(Estimator):
    """Cascade-DR: RIPS with a per-position reward model as control variate."""

    name, label = "cascade-dr", "Cascade-DR"
    needs = frozenset({"cascade_weight", "position_reward", "position_model"})

    def terms(self, inputs):
        weight = _need(inputs, "cascade_weight", self.name)
        reward = _need(inputs, "position_reward", self.name)
        q_logged = _need(inputs, "position_reward_hat_logged", self.name)
        q_target = _need(inputs, "position_reward_hat_target", self.name)
        before = np.ones_like(weight)  # W_i,j-1, with W_i,-1 = 1
        before[:, 1:] = weight[:, :-1]
        num = (weight * (reward - q_logged) + before * q_target).sum(axis=1)
        return _column(num), weight.mean(axis=1)


class LoggedValue(Estimator):
    """The logging policy's own value: the mean logged reward (not registered)."""

    name, label = LOGGED, "logging policy (mean reward)"

    def terms(self, inputs):
        return _column(inputs["reward"]), None


# Public estimator names, in report order. "sips" is accepted as an alias of "ips".
ESTIMATORS: tuple[str, ...] = tuple(ESTIMATOR_CLASSES)


def _with(need: str) -> frozenset[str]:
    return frozenset(name for name, cls in ESTIMATOR_CLASSES.items() if need in cls.needs)


SLATE_ESTIMATORS: frozenset[str] = _with("position_reward")  # need clicks
CASCADE_ESTIMATORS: frozenset[str] = _with("cascade_weight")  # need pscore_cascade
MODEL_ESTIMATORS: frozenset[str] = _with("model") | _with("position_model")


@dataclass(frozen=True)
class Estimate:
    """One estimator's result."""

    name: str
    """Estimator name (``ips``, ``snips``, ``dm``, ... or ``logged``)."""
    value: float
    """Estimated value of the policy (mean immediate reward per decision)."""
    stderr: float
    """Standard error (delta method; bootstrap standard deviation where the interval is
    bootstrapped; at least the bound below for an unreliable estimate)."""
    ci_low: float
    """Lower end of the 95% confidence interval (bootstrap percentile, else normal)."""
    ci_high: float
    """Upper end of the 95% confidence interval."""
    ess: float
    """Effective sample size ``(sum w)^2 / sum w^2`` of the importance weights (n without)."""
    n: int = 0
    """Number of decisions the estimate used."""
    zero_weight_share: float | None = None
    """Share of the decisions whose (ESS) importance weight is 0 (None without weights)."""
    max_weight: float | None = None
    """Largest (ESS) importance weight of a decision (None without weights)."""
    reliable: bool = True
    """False when the ESS is below :data:`MIN_RELIABLE_ESS` or 1% of ``n``: the interval is
    then at least the reward range's bound and is not to be trusted."""
    interval: str = "normal"
    """How the interval was made: ``normal``, ``bootstrap``, or ``range bound`` (widened,
    unreliable)."""
    max_weight_share: float | None = None
    """Share of the sum of weights that the largest weight carries (None without weights)."""
    note: str | None = None
    """What the interval does not cover (DM: the model's own error)."""

    def to_dict(self) -> dict[str, Any]:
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
        if name not in ESTIMATOR_CLASSES:
            raise UsageError(
                f"--estimators: unknown estimator '{raw.strip()}' "
                f"(choose from {', '.join(ESTIMATORS)}; 'sips' = ips, 'cdr' = cascade-dr)"
            )
        chosen.add(name)
    if not chosen:
        raise UsageError("--estimators: no estimator given")
    return [name for name in ESTIMATORS if name in chosen]


def parse_estimator_params(items: Iterable[str] | Mapping[str, float] | None
                           ) -> dict[str, dict[str, float]]:
    """``["switch-dr.lambda=10", "dros.lambda=inf"]`` -> ``{"switch-dr": {"lambda": 10.0}}``;
    UsageError naming the item when it is malformed or names no parameter."""
    out: dict[str, dict[str, float]] = {}
    if not items:
        return out
    pairs = items.items() if isinstance(items, Mapping) else [
        tuple(item.split("=", 1)) if "=" in item else (item, "") for item in items]
    for key, raw in pairs:
        estimator, _, param = str(key).strip().lower().partition(".")
        estimator = ALIASES.get(estimator, estimator)
        cls = ESTIMATOR_CLASSES.get(estimator)
        try:
            value = float(raw)
        except (TypeError, ValueError):
            value = math.nan
        if cls is None or param not in cls.params or math.isnan(value) or value < 0:
            tunable = ", ".join(f"{n}.{p}" for n, c in ESTIMATOR_CLASSES.items()
                                for p in c.params)
            raise UsageError(f"--estimator-param {key}={raw}: expected NAME.PARAM=VALUE with a "
                             f"value >= 0 (tunable: {tunable})")
        out.setdefault(estimator, {})[param] = value
    return out


def make_estimators(names: Sequence[str], params: Mapping[str, Mapping[str, float]] | None = None
                    ) -> list[Estimator]:
    """The registered estimators ``names`` with their tuning parameters."""
    params = params or {}
    return [ESTIMATOR_CLASSES[name](**dict(params.get(name, {}))) for name in names]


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


def estimator_terms(name: str, **inputs: np.ndarray | None
                    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Per-decision ``(num, den, ess_weight)`` of a ratio estimator (``den=None`` means 1),
    with the default parameters: the plain means' one term, SNIPS's ``(w r, w)``.

    Inputs: reward (n,); weight (n,) whole-slate ratio; position_weight (n, m) ratio of
    position marginals; cascade_weight (n, m) ratio of prefix probabilities ``W_ij``;
    position_reward (n, m); reward_hat_logged (n,) the reward model at the logged slate;
    reward_hat_target (n,) its expectation under the target; position_reward_hat_logged (n, m)
    the per-position model ``qhat_j`` at the logged prefix; position_reward_hat_target (n, m)
    its expectation over the target's item at ``j`` given the logged prefix ``slate[:j]``.
    """
    estimator = make_estimators([ALIASES.get(name, name)])[0]
    inputs["reward"] = np.asarray(inputs["reward"], dtype=np.float64)
    x, weight = estimator.terms(inputs)
    if estimator.width == 1:
        return x[:, 0], None, weight
    if isinstance(estimator, SNIPS):
        return x[:, 0], x[:, 1], weight
    raise ValueError(f"{name} is not a ratio of sums; use its Estimator.terms")
