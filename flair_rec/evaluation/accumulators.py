"""The estimators' running sums over a streamed log (:class:`EstimatorSuite`, one
:class:`MeanAccumulator` per estimator), their seeded Poisson bootstrap and intervals, and
:func:`evaluate_arrays` for in-memory arrays."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from flair_rec.evaluation.estimators import (
    BOOTSTRAP_BLOCK,
    FEW_DECISIONS_SHARE,
    MIN_RELIABLE_ESS,
    SELF_NORMALISED_REPLICATES,
    Z_95,
    Estimate,
    Estimator,
    LoggedValue,
    make_estimators,
)


def bootstrap_weights(seed: int, rows: np.ndarray, replicates: int) -> np.ndarray:
    """Poisson(1) bootstrap weights (len(rows), replicates) of the decisions ``rows`` of a log.

    ``rows``: increasing row numbers. Row ``r``'s weights depend only on ``(seed, r)``: they
    are drawn in blocks of :data:`BOOTSTRAP_BLOCK` rows, block ``b`` from a generator seeded
    ``[seed, b]``. So any split of a log -- into batches, files, or shards evaluated on other
    machines -- gives every decision the same weights, and merged shards the same replicates.
    """
    rows = np.asarray(rows, dtype=np.int64)
    if rows.size == 0 or replicates == 0:
        return np.empty((rows.size, replicates), dtype=np.float64)
    first, last = int(rows[0]), int(rows[-1]) + 1
    span = np.empty((last - first, replicates), dtype=np.float64)
    for block in range(first // BOOTSTRAP_BLOCK, (last - 1) // BOOTSTRAP_BLOCK + 1):
        start = block * BOOTSTRAP_BLOCK
        draws = np.random.default_rng([seed, block]).poisson(1.0, (BOOTSTRAP_BLOCK, replicates))
        lo, hi = max(first, start), min(last, start + BOOTSTRAP_BLOCK)
        span[lo - first:hi - first] = draws[lo - start:hi - start]
    return span if span.shape[0] == rows.size else span[rows - first]


def range_half_width(value: float, ess: float, reward_range: tuple[float, float]) -> float:
    """The smallest half-width an interval from ``ess`` effective decisions of rewards in
    ``reward_range`` may have: Agresti & Coull's (``(n p + z^2/2) / (n + z^2)`` for the share
    ``p`` of the range, ``n`` = ESS), scaled to the range. Never 0 for a finite ESS: 5 rows of
    reward 1 give [0.73, 1.27] (value 1), 62 rows of reward 0 give +-0.041."""
    lo, hi = reward_range
    span = hi - lo
    if span <= 0:
        span = max(abs(hi), 1.0)  # one reward value logged: its scale
    n = max(float(ess), 0.0)
    share = min(max((value - lo) / span, 0.0), 1.0) if hi > lo else 0.5
    adjusted = (n * share + Z_95**2 / 2) / (n + Z_95**2)
    return Z_95 * span * math.sqrt(adjusted * (1 - adjusted) / (n + Z_95**2))


class MeanAccumulator:
    """Streaming sufficient statistics of one estimator's terms plus bootstrap replicates:
    ``n``, the sums of ``x`` (k,) and ``x x^T`` (k, k), weight diagnostics, and per
    replicate the Poisson-weighted sums of ``x`` and the replicate's size."""

    def __init__(self, estimator: Estimator, *, num_bootstrap: int = 0):
        self.estimator = estimator
        k = estimator.width
        self.n = 0
        self.sums = np.zeros(k)
        self.cross = np.zeros((k, k))
        self.s_w = 0.0
        self.s_w2 = 0.0
        self.n_zero_weight = 0
        self.max_weight = 0.0
        self.has_weights = False
        self.boot_sums = np.zeros((num_bootstrap, k))  # (B, k)
        self.boot_n = np.zeros(num_bootstrap)  # (B,)

    def update(self, x: np.ndarray, weight: np.ndarray | None,
               boot: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Add a batch: x (n, k); ``boot`` = (sum_i p_bi x_i (B, k), sum_i p_bi (B,))."""
        x = np.asarray(x, dtype=np.float64)
        size = x.shape[0]
        self.n += size
        self.sums += x.sum(axis=0)
        self.cross += x.T @ x
        if weight is not None:
            weight = np.asarray(weight, dtype=np.float64)
            self.has_weights = True
            self.s_w += float(weight.sum())
            self.s_w2 += float(np.einsum("i,i->", weight, weight))
            self.n_zero_weight += int(np.count_nonzero(weight == 0.0))
            if size:
                self.max_weight = max(self.max_weight, float(weight.max()))
        if boot is not None and self.boot_n.size:
            self.boot_sums += boot[0]
            self.boot_n += boot[1]

    def merge(self, other: MeanAccumulator) -> None:
        """Fold another accumulator of the same estimator into this one (parallel shards)."""
        for field in ("n", "sums", "cross", "s_w", "s_w2", "n_zero_weight", "boot_sums",
                      "boot_n"):
            setattr(self, field, getattr(self, field) + getattr(other, field))
        self.max_weight = max(self.max_weight, other.max_weight)
        self.has_weights = self.has_weights or other.has_weights

    def result(self, reward_range: tuple[float, float] | None = None) -> Estimate:
        """The estimate; ``reward_range`` (the logged rewards' min and max) bounds the
        interval of an unreliable estimate from below (see the module docstring)."""
        n, name = self.n, self.estimator.name
        zero_share = self.n_zero_weight / n if self.has_weights and n else None
        max_weight = self.max_weight if self.has_weights and n else None
        max_share = (self.max_weight / self.s_w if self.has_weights and self.s_w > 0 else None)
        nan = float("nan")
        means = self.sums / n if n else self.sums
        value = float(self.estimator.combine(means)) if n else nan
        if not math.isfinite(value):
            return Estimate(name, nan, nan, nan, nan, 0.0, n, zero_share, max_weight,
                            reliable=False, max_weight_share=max_share)
        if n > 1:
            cov = (self.cross - n * np.outer(means, means)) / (n - 1)  # (k, k)
            grad = self.estimator.gradient(means)
            stderr = float(np.sqrt(max(float(grad @ cov @ grad), 0.0) / n))
        else:
            stderr = 0.0
        interval = "normal"
        ci_low, ci_high = value - Z_95 * stderr, value + Z_95 * stderr
        if self.boot_n.size:
            with np.errstate(invalid="ignore", divide="ignore"):
                replicates = self.estimator.combine(self.boot_sums / self.boot_n[:, None])
            replicates = replicates[np.isfinite(replicates)]
            if replicates.size > 1:
                ci_low, ci_high = (float(x) for x in np.quantile(replicates, [0.025, 0.975]))
                stderr = float(np.std(replicates, ddof=1))
                interval = "bootstrap"
        if self.has_weights:
            ess = self.s_w**2 / self.s_w2 if self.s_w2 > 0 else 0.0
        else:
            ess = float(n)
        reliable = ess >= MIN_RELIABLE_ESS and ess >= FEW_DECISIONS_SHARE * n
        flat = ci_high - ci_low <= 1e-12 * max(1.0, abs(value))
        if (not reliable or flat) and reward_range is not None:
            half = range_half_width(value, ess, reward_range)
            stderr = max(stderr, half / Z_95)
            ci_low, ci_high = min(ci_low, value - half), max(ci_high, value + half)
            interval = "range bound"
        return Estimate(name, value, stderr, ci_low, ci_high, float(ess), n, zero_share,
                        max_weight, reliable=reliable, interval=interval,
                        max_weight_share=max_share)


class EstimatorSuite:
    """Accumulates several estimators (and the logged value) over batches of decisions.

    Bootstrap replicates use :func:`bootstrap_weights` -- decision ``r`` of the log gets the
    same Poisson weights in every estimator and however the log is split -- so estimates do
    not depend on the batch size, and suites of disjoint shards :meth:`merge` into the suite
    of the whole log. With ``num_bootstrap=0`` only the self-normalised estimators are
    bootstrapped, with ``self_normalised_replicates`` replicates.
    """

    def __init__(self, names: Sequence[str], *, num_bootstrap: int = 0, seed: int = 0,
                 params: Mapping[str, Mapping[str, float]] | None = None,
                 self_normalised_replicates: int = SELF_NORMALISED_REPLICATES):
        self.names = list(names)
        self.estimators = make_estimators(self.names, params)
        self.seed = int(seed)
        self.next_row = 0  # first row of the next batch when update() is not told
        self.reward_min, self.reward_max = math.inf, -math.inf
        self.num_bootstrap = int(num_bootstrap)
        if self.num_bootstrap == 0 and any(e.self_normalised for e in self.estimators):
            self.replicates = int(self_normalised_replicates)
        else:
            self.replicates = self.num_bootstrap
        self.accumulators = {
            est.name: MeanAccumulator(est, num_bootstrap=(
                self.replicates if self.num_bootstrap or est.self_normalised else 0))
            for est in [*self.estimators, LoggedValue()]
        }

    def update(self, *, rows: np.ndarray | None = None, **inputs: np.ndarray | None) -> None:
        """Add one batch; ``rows``: the decisions' increasing row numbers in the log (default:
        the rows after the last batch); other keyword arguments as :func:`estimator_terms`."""
        reward = np.asarray(inputs["reward"], dtype=np.float64)
        inputs["reward"] = reward
        size = reward.shape[0]
        if rows is None:
            rows = self.next_row + np.arange(size, dtype=np.int64)
        if size == 0:
            return
        self.next_row = int(rows[-1]) + 1
        self.reward_min = min(self.reward_min, float(reward.min()))
        self.reward_max = max(self.reward_max, float(reward.max()))
        terms = {name: acc.estimator.terms(inputs) for name, acc in self.accumulators.items()}
        boot: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        booted = [name for name, acc in self.accumulators.items() if acc.boot_n.size]
        if booted:
            # (n, B) Poisson(1) weights: row i multiplies decision i in every replicate.
            poisson = bootstrap_weights(self.seed, rows, self.replicates)
            stacked = np.concatenate([np.ones((size, 1))] + [terms[name][0] for name in booted],
                                     axis=1)
            sums = poisson.T @ stacked  # (B, 1 + sum of widths)
            column = 1
            for name in booted:
                width = terms[name][0].shape[1]
                boot[name] = (sums[:, column:column + width], sums[:, 0])
                column += width
        for name, (x, weight) in terms.items():
            self.accumulators[name].update(x, weight, boot.get(name))

    def merge(self, other: EstimatorSuite) -> None:
        """Fold the suite of another shard of the same log into this one."""
        self.reward_min = min(self.reward_min, other.reward_min)
        self.reward_max = max(self.reward_max, other.reward_max)
        for name, accumulator in self.accumulators.items():
            accumulator.merge(other.accumulators[name])

    @property
    def reward_range(self) -> tuple[float, float] | None:
        return ((self.reward_min, self.reward_max) if self.reward_min <= self.reward_max
                else None)

    def results(self) -> dict[str, Estimate]:
        """Estimates by name, the logging policy's value last under ``"logged"``."""
        return {name: acc.result(self.reward_range) for name, acc in self.accumulators.items()}


def evaluate_arrays(names: Sequence[str], *, num_bootstrap: int = 0, seed: int = 0,
                    params: Mapping[str, Mapping[str, float]] | None = None,
                    **inputs: np.ndarray | None) -> dict[str, Estimate]:
    """In-memory convenience: all estimators on one set of arrays."""
    suite = EstimatorSuite(names, num_bootstrap=num_bootstrap, seed=seed, params=params)
    suite.update(**inputs)
    return suite.results()
