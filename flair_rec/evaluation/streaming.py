"""Streaming off-policy evaluation of a decision log (docs/evaluation.md).

The log is read in record batches (:func:`flair_rec.logs.iter_decision_batches`) and
everything is accumulated as sufficient statistics, so memory stays flat whatever the
log's size:

1. **Scan pass** (cheap columns): counts rows whose propensities are missing, zero or
   not finite -- refused with their count unless ``skip_missing_pscore`` -- and, when DM
   or DR is asked for, fills a bounded uniform *reservoir sample* of decisions (Algorithm
   R) on which the ridge reward model (:mod:`flair_rec.evaluation.reward_model`) is fitted.
2. **Estimation pass**: per batch, the target policy runs once on all states (a large
   batch: actor, index look-ups, selection), its probabilities of the logged slates are
   computed exactly (:mod:`flair_rec.evaluation.targets`), and the estimator suite and
   ranking metrics are updated.

Time spent in each stage is reported (``timings``: read, inference, probabilities,
reward model, estimators, metrics) so that the cost of a large evaluation is visible.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from flair_rec.errors import LogError, UsageError
from flair_rec.evaluation.estimators import (
    LOGGED,
    MODEL_ESTIMATORS,
    SLATE_ESTIMATORS,
    Estimate,
    EstimatorSuite,
    importance_weights,
    parse_estimators,
    position_rewards,
)
from flair_rec.evaluation.metrics import RankingMetrics
from flair_rec.evaluation.reward_model import RidgeRewardModel
from flair_rec.evaluation.targets import TargetPolicy

BatchSource = Callable[[Sequence[str]], Iterator[pa.RecordBatch]]
READ_AHEAD_BATCHES = 2  # record batches decoded ahead of the evaluator (one reader thread)


@dataclass(frozen=True)
class EvaluationConfig:
    """Settings of one offline evaluation."""

    estimators: tuple[str, ...] = ("ips", "snips", "dm", "dr")
    """Estimators to compute (``ips, snips, dm, dr, iips, rips``; ``sips`` = ``ips``)."""
    bootstrap: int = 0
    """Poisson bootstrap replicates for the confidence intervals (0: normal intervals)."""
    skip_missing_pscore: bool = False
    """Skip rows with missing / zero propensities instead of refusing the log."""
    batch_size: int = 65_536
    """Decisions per record batch (the target policy runs on a whole batch at once)."""
    reservoir_size: int = 50_000
    """Decisions in the uniform sample the DM reward model is fitted on."""
    ridge_l2: float = 1e-3
    """Ridge penalty of the reward model, relative to the mean diagonal of X^T X."""
    seed: int = 0
    """Seed of the bootstrap and reservoir draws."""


@dataclass
class EvaluationReport:
    """What ``flair-rec evaluate`` prints and writes as JSON."""

    estimates: dict[str, Estimate]
    metrics: dict[str, Any]
    num_decisions: int
    num_skipped: int
    slate_size: int
    policy: dict[str, Any]
    logs: str
    config: dict[str, Any]
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def logged_value(self) -> float:
        return self.estimates[LOGGED].value

    def to_dict(self) -> dict[str, Any]:
        return {
            "logs": self.logs,
            "policy": self.policy,
            "num_decisions": self.num_decisions,
            "num_skipped": self.num_skipped,
            "slate_size": self.slate_size,
            "logged_value": self.estimates[LOGGED].to_dict(),
            "estimates": {name: est.to_dict() for name, est in self.estimates.items()
                          if name != LOGGED},
            "metrics": self.metrics,
            "config": self.config,
            "timings": self.timings,
        }


# ------------------------------------------------------------------------- decoding


def _list_matrix(batch: pa.RecordBatch, name: str, dtype, where: str,
                 width: int | None = None) -> np.ndarray:
    """A list column of constant length -> (B, w) array; LogError on nulls / ragged rows."""
    column = batch.column(name)
    if column.null_count:
        first = int(np.flatnonzero(column.is_null().to_numpy(zero_copy_only=False))[0])
        raise LogError(f"{where}: column '{name}' has {column.null_count} null rows in a batch "
                       f"(first at batch row {first})")
    lengths = pc.list_value_length(column).to_numpy(zero_copy_only=False)
    expected = int(lengths[0]) if width is None else width
    bad = np.flatnonzero(lengths != expected)
    if bad.size:
        row = int(bad[0])
        raise LogError(f"{where}: column '{name}' has {int(lengths[row])} values at batch row "
                       f"{row}, expected {expected}")
    values = pc.list_flatten(column)
    if values.null_count:
        raise LogError(f"{where}: column '{name}' has null values inside its lists")
    return values.to_numpy(zero_copy_only=False).astype(dtype, copy=False).reshape(
        len(column), expected)


def _scalar(batch: pa.RecordBatch, name: str, where: str) -> np.ndarray:
    column = batch.column(name)
    if column.null_count:
        raise LogError(f"{where}: column '{name}' has {column.null_count} null rows")
    return column.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)


def _pscore_ok(batch: pa.RecordBatch, need_positions: bool) -> np.ndarray:
    """Rows whose propensities are present, finite and > 0. (B,) bool"""
    pscore = pc.fill_null(batch.column("slate_pscore"), 0.0).to_numpy(zero_copy_only=False)
    ok = np.isfinite(pscore) & (pscore > 0)
    if need_positions:
        column = batch.column("pscore_item_position")
        present = ~column.is_null().to_numpy(zero_copy_only=False)
        ok &= present
        if present.any():
            values = pc.fill_null(pc.list_flatten(column), 0.0).to_numpy(zero_copy_only=False)
            parents = pc.list_parent_indices(column).to_numpy(zero_copy_only=False)
            bad = ~(np.isfinite(values) & (values > 0))
            ok[np.unique(parents[bad])] = False
    return ok


# --------------------------------------------------------------------------- passes


def _position_targets(reward: np.ndarray, clicks: np.ndarray | None, m: int) -> np.ndarray:
    """What the reward model regresses at each position. (B, m)"""
    if m == 1:
        return reward[:, None]
    if clicks is not None:
        return position_rewards(reward, clicks)
    return np.repeat(reward[:, None] / m, m, axis=1)


class _Reservoir:
    """Uniform sample of at most ``size`` decisions (Algorithm R, vectorised per batch)."""

    def __init__(self, size: int, rng: np.random.Generator):
        self.size, self.rng, self.seen = size, rng, 0
        self.states: np.ndarray | None = None
        self.slates: np.ndarray | None = None
        self.targets: np.ndarray | None = None

    def add(self, states: np.ndarray, slates: np.ndarray, targets: np.ndarray) -> None:
        if self.states is None:
            self.states = np.empty((self.size, states.shape[1]), dtype=np.float32)
            self.slates = np.empty((self.size, slates.shape[1]), dtype=np.int64)
            self.targets = np.empty((self.size, targets.shape[1]), dtype=np.float64)
        count = len(states)
        index = self.seen + np.arange(count)  # global row numbers
        slot = np.where(index < self.size, index, self.rng.integers(0, index + 1))
        take = slot < self.size
        self.states[slot[take]] = states[take]
        self.slates[slot[take]] = slates[take]
        self.targets[slot[take]] = targets[take]
        self.seen += count

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        used = min(self.seen, self.size)
        return self.states[:used], self.slates[:used], self.targets[:used]


def _logged_positions(target: TargetPolicy, slate_ids: np.ndarray, where: str) -> np.ndarray:
    positions, known = target.positions(slate_ids)
    if not known.all():
        missing = slate_ids[~known]
        raise LogError(f"{where}: {missing.size} logged slate items are not in the policy's "
                       f"catalog (first: item id {int(missing[0])})")
    return positions


def evaluate_batches(source: BatchSource, target: TargetPolicy, config: EvaluationConfig,
                     *, where: str = "decision log") -> EvaluationReport:
    """Evaluate ``target`` on the decisions that ``source(columns)`` streams (see module doc)."""
    names = parse_estimators(config.estimators)
    need_positions = any(name in SLATE_ESTIMATORS for name in names)
    need_model = any(name in MODEL_ESTIMATORS for name in names)
    rng = np.random.default_rng(config.seed)
    timings = dict.fromkeys(("scan", "read", "inference", "probabilities", "reward_model",
                             "estimators", "metrics"), 0.0)

    # ---- pass 1: propensity check (+ reservoir for the reward model)
    start = time.perf_counter()
    scan_columns = ["slate_pscore"] + (["pscore_item_position"] if need_positions else [])
    if need_model:
        scan_columns += ["state", "slate_ids", "reward", "clicks"]
    total = missing = 0
    reservoir = _Reservoir(config.reservoir_size, rng) if need_model else None
    slate_size = state_dim = None
    for batch in source(scan_columns):
        if batch.num_rows == 0:
            continue
        total += batch.num_rows
        ok = _pscore_ok(batch, need_positions)
        missing += int((~ok).sum())
        if reservoir is not None:
            states = _list_matrix(batch, "state", np.float32, where, state_dim)
            slates = _list_matrix(batch, "slate_ids", np.int64, where, slate_size)
            state_dim, slate_size = states.shape[1], slates.shape[1]
            _check_state_dim(target, state_dim, where)
            reward = _scalar(batch, "reward", where)
            clicks = _optional_clicks(batch, slate_size)
            reservoir.add(states, _logged_positions(target, slates, where),
                          _position_targets(reward, clicks, slate_size))
    timings["scan"] = time.perf_counter() - start
    if total == 0:
        raise LogError(f"{where}: the decision log is empty (0 decisions)")
    if missing and not config.skip_missing_pscore:
        what = "slate_pscore / pscore_item_position" if need_positions else "slate_pscore"
        raise LogError(f"{where}: {missing} of {total} decisions have missing or zero "
                       f"propensities ({what}); pass --skip-missing-pscore to skip them")
    if missing == total:
        raise LogError(f"{where}: all {total} decisions lack propensities; nothing to evaluate")

    model = None
    if reservoir is not None:
        start = time.perf_counter()
        states, slates, targets = reservoir.arrays()
        keep = targets.shape[0]
        model = RidgeRewardModel(state_dim=states.shape[1],
                                 item_dim=target.representations.shape[1],
                                 slate_size=slate_size, l2=config.ridge_l2, seed=config.seed)
        model.fit(states[:keep], target.representations[slates[:keep]], targets[:keep])
        table = model.item_table(target.representations)  # catalog items: gathers only
        timings["reward_model"] += time.perf_counter() - start

    # ---- pass 2: estimation
    suite = EstimatorSuite(names, num_bootstrap=config.bootstrap, seed=config.seed + 1)
    metrics = RankingMetrics(target.num_items, target.representations)
    columns = ["state", "slate_ids", "slate_pscore", "reward", "clicks"]
    if need_positions:
        columns.append("pscore_item_position")
    used = 0
    start = time.perf_counter()
    for batch in source(columns):
        if batch.num_rows == 0:
            continue
        ok = _pscore_ok(batch, need_positions)
        if not ok.all():
            batch = batch.filter(pa.array(ok))
            if batch.num_rows == 0:
                continue
        states = _list_matrix(batch, "state", np.float32, where, state_dim)
        state_dim = states.shape[1]
        _check_state_dim(target, state_dim, where)
        slate_ids = _list_matrix(batch, "slate_ids", np.int64, where, slate_size)
        slate_size = m = slate_ids.shape[1]
        reward = _scalar(batch, "reward", where)
        logging_pscore = _scalar(batch, "slate_pscore", where)
        clicks = _optional_clicks(batch, m)
        logged = _logged_positions(target, slate_ids, where)
        position_pscore = (_list_matrix(batch, "pscore_item_position", np.float64, where, m)
                           if need_positions else None)
        if need_positions and clicks is None:
            raise LogError(f"{where}: {', '.join(n for n in names if n in SLATE_ESTIMATORS)} "
                           "need the per-position 'clicks' column, which is null")
        now = time.perf_counter()
        timings["read"] += now - start

        cands = target.candidates(states, m)
        after_inference = time.perf_counter()
        timings["inference"] += after_inference - now
        target_slate_prob, target_position_prob = target.probabilities(cands, logged)
        inputs: dict[str, np.ndarray | None] = {
            "reward": reward,
            "weight": importance_weights(target_slate_prob, logging_pscore),
        }
        if need_positions:
            inputs["position_weight"] = importance_weights(target_position_prob, position_pscore)
            inputs["position_reward"] = position_rewards(reward, clicks)
        after_probabilities = time.perf_counter()
        timings["probabilities"] += after_probabilities - after_inference
        if model is not None:
            inputs["reward_hat_logged"] = model.predict_positions(states, logged, table)
            if target.epsilon == 0.0:  # the target's slate is catalog items: E[c] = c
                inputs["reward_hat_target"] = model.predict_positions(states, cands.greedy,
                                                                      table)
            else:
                inputs["reward_hat_target"] = model.predict_slate(
                    states, target.expected_representations(cands, m))
        after_model = time.perf_counter()
        timings["reward_model"] += after_model - after_probabilities
        suite.update(**inputs)
        after_estimators = time.perf_counter()
        timings["estimators"] += after_estimators - after_model
        metrics.update(target_slate=cands.greedy, target_ranking=cands.candidate_pos,
                       logged_slate=logged, clicks=clicks)
        used += len(reward)
        start = time.perf_counter()
        timings["metrics"] += start - after_estimators
    timings["read"] += time.perf_counter() - start
    timings["total"] = sum(timings.values())

    return EvaluationReport(
        estimates=suite.results(),
        metrics=metrics.result(),
        num_decisions=used,
        num_skipped=missing,
        slate_size=int(slate_size or 0),
        policy={"name": target.name, "epsilon": target.epsilon, "pool": target.pool,
                **getattr(target, "manifest", {})},
        logs=where,
        config={**asdict(config), "estimators": names},
        timings=timings,
    )


def _optional_clicks(batch: pa.RecordBatch, m: int) -> np.ndarray | None:
    column = batch.column("clicks")
    if column.null_count == len(column):
        return None
    lengths = pc.fill_null(pc.list_value_length(column), -1).to_numpy(zero_copy_only=False)
    if (lengths != m).any():
        return None  # partial clicks: the position estimators refuse, the rest ignore them
    return pc.list_flatten(column).to_numpy(zero_copy_only=False).reshape(len(column), m)


def _check_state_dim(target: TargetPolicy, state_dim: int, where: str) -> None:
    if target.state_dim and state_dim != target.state_dim:
        raise LogError(f"{where}: column 'state' has {state_dim} values per decision but the "
                       f"policy ({target.name}) expects {target.state_dim}")


def _read_ahead(items: Iterator[Any], depth: int) -> Iterator[Any]:
    """Iterate ``items`` in a background thread, at most ``depth`` ahead of the consumer.

    Parquet decoding releases the GIL, so reading overlaps the evaluation. Exceptions are
    re-raised in the consumer; closing the generator early stops the reader.
    """
    done = object()
    buffer: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                buffer.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        try:
            for item in items:
                if not put(item):
                    return
            put(done)
        except BaseException as exc:  # handed to the consumer
            put(exc)

    thread = threading.Thread(target=run, name="decision-log-reader", daemon=True)
    thread.start()
    try:
        while True:
            item = buffer.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join()


def evaluate_log(log_dir: str | Path, target: TargetPolicy,
                 config: EvaluationConfig | None = None) -> EvaluationReport:
    """Evaluate ``target`` on the decision log directory ``log_dir`` (streamed)."""
    from flair_rec.logs import open_decisions

    config = config or EvaluationConfig()
    if config.bootstrap < 0:
        raise UsageError(f"--bootstrap must be >= 0, got {config.bootstrap}")
    # LogError: missing directory, no parts, a part missing a column or with another type.
    files = open_decisions(log_dir).files

    def source(columns: Sequence[str]) -> Iterator[pa.RecordBatch]:
        # Part by part, row group by row group, READ_AHEAD_BATCHES decoded ahead in a thread:
        # memory is bounded by a few row groups whatever the log's size (the dataset scanner
        # decoded whole part files ahead: 1.7 GB peak on a 10-part, 10M-decision log).
        def batches() -> Iterator[pa.RecordBatch]:
            for path in files:
                yield from pq.ParquetFile(path).iter_batches(batch_size=config.batch_size,
                                                             columns=list(columns))

        return _read_ahead(batches(), READ_AHEAD_BATCHES)

    return evaluate_batches(source, target, config, where=str(log_dir))


def evaluate_table(table: pa.Table, target: TargetPolicy,
                   config: EvaluationConfig | None = None) -> EvaluationReport:
    """In-memory evaluation of a decision table (one batch per ``config.batch_size`` rows)."""
    config = config or EvaluationConfig()

    def source(columns: Sequence[str]) -> Iterator[pa.RecordBatch]:
        return iter(table.select(list(columns)).to_batches(max_chunksize=config.batch_size))

    return evaluate_batches(source, target, config, where="decision table")
