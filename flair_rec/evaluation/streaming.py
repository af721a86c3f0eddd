"""Streaming off-policy evaluation of a decision log (docs/evaluation.md).

The log is cut into *slices* -- consecutive row groups of one part file, at most
``batch_size`` rows (:func:`plan_slices`) -- and read slice by slice. Everything is
accumulated as sufficient statistics, so memory stays flat whatever the log's size:

1. **Scan pass** (cheap columns): checks every propensity and reward -- a probability above
   1 or below 0, a prefix probability that grows along the slate or does not end in
   ``slate_pscore``, a non-finite reward are refused with one line naming column and row --
   counts rows whose propensities are missing or zero (refused with their count unless
   ``skip_missing_pscore``), and, when a model-based estimator is asked for, keeps a bounded
   uniform sample of decisions (the ``reservoir_size`` with the smallest seeded keys) on which
   the reward models (:mod:`flair_rec.evaluation.reward_model`) are fitted.
2. **Estimation pass**: per batch, the target policy runs once on all states (a large batch:
   actor, index look-ups, selection), its probabilities of the logged slates and prefixes are
   computed exactly (:mod:`flair_rec.evaluation.targets`), and the estimator suite and ranking
   metrics are updated.

Both passes are functions of a stream of ``(first_row, batch)`` pairs (:func:`scan_shard`,
:func:`estimate_shard`) whose results merge, and whose random draws (reservoir keys,
bootstrap weights) depend only on each decision's row number in the log. So a log split
into shards -- evaluated here one after the other, or on Ray workers
(:mod:`flair_rec.evaluation.distributed`) -- gives the numbers of the whole log, up to the
order of floating-point sums.

Rows in messages are numbered from 0 over the whole log (parts in order), with the part file
and the row inside it. Time spent in each stage is reported (``timings``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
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

from flair_rec.errors import LogError, UsageError
from flair_rec.evaluation.estimators import (
    CASCADE_ESTIMATORS,
    ESTIMATOR_CLASSES,
    FEW_DECISIONS_SHARE,
    LOGGED,
    MIN_RELIABLE_ESS,
    SELF_NORMALISED_MAX_ROWS,
    SELF_NORMALISED_REPLICATES,
    SLATE_ESTIMATORS,
    Estimate,
    EstimatorSuite,
    importance_weights,
    make_estimators,
    parse_estimators,
    position_rewards,
)
from flair_rec.evaluation.metrics import RankingMetrics
from flair_rec.evaluation.reward_model import CascadeRewardModel, RidgeRewardModel
from flair_rec.evaluation.targets import TargetPolicy
from flair_rec.logs import conform, open_decisions, read_row_groups, slot_offsets

BatchSource = Callable[[Sequence[str]], Iterator[pa.RecordBatch]]
Stream = Callable[[Sequence[str]], Iterator[tuple[int, pa.RecordBatch]]]
READ_AHEAD_BATCHES = 2  # record batches decoded ahead of the evaluator (one reader thread)
PROBABILITY_SLACK = 1e-9  # relative rounding allowed on "a probability is at most 1"
KEY_BLOCK = 1024  # decisions per seeded block of reservoir keys
RESERVOIR_STREAM = 7  # reservoir keys come from generators seeded [seed, 7, block]
EXECUTORS = ("local", "ray")


@dataclass(frozen=True)
class EvaluationConfig:
    """Settings of one offline evaluation."""

    estimators: tuple[str, ...] = ("ips", "snips", "dm", "dr")
    """Estimators to compute (``ips, snips, dm, dr, sndr, switch-dr, dros, iips, rips,
    cascade-dr``; ``sips`` = ips)."""
    estimator_params: dict[str, dict[str, float]] = field(default_factory=dict)
    """Tuning parameters by estimator, e.g. ``{"switch-dr": {"lambda": 10.0}}``."""
    bootstrap: int = 0
    """Poisson bootstrap replicates for the confidence intervals (0: normal intervals)."""
    skip_missing_pscore: bool = False
    """Skip rows with missing / zero propensities instead of refusing the log."""
    batch_size: int = 65_536
    """Decisions per record batch (the target policy runs on a whole batch at once)."""
    reservoir_size: int = 50_000
    """Decisions in the uniform sample the reward models are fitted on."""
    ridge_l2: float = 1e-3
    """Ridge penalty of the reward models, relative to the mean diagonal of X^T X."""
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
    """The largest slate size of the log (``slate_sizes``: every size in it)."""
    policy: dict[str, Any]
    logs: str
    config: dict[str, Any]
    timings: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    """One line each: e.g. an estimate that rests on few decisions (ESS < 1% of n)."""
    executor: dict[str, Any] = field(default_factory=lambda: {"kind": "local"})
    slate_sizes: list[int] = field(default_factory=list)
    reward_model: dict[str, Any] = field(default_factory=dict)
    """How DM / DR predictions were made: ``clip`` (the range they were clipped to, or None)
    and ``clipped_share`` (the share of predictions that were outside it)."""
    models: dict[str, Any] = field(default_factory=dict, repr=False)
    """The fitted reward models (``reward``: the ridge model of DM / DR, ``cascade``); not in
    the JSON report."""

    @property
    def logged_value(self) -> float:
        return self.estimates[LOGGED].value

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: non-finite numbers become null, so the report is always valid JSON."""
        return _json_safe({
            "logs": self.logs,
            "policy": self.policy,
            "num_decisions": self.num_decisions,
            "num_skipped": self.num_skipped,
            "slate_size": self.slate_size,
            "slate_sizes": list(self.slate_sizes),
            "reward_model": self.reward_model,
            "logged_value": self.estimates[LOGGED].to_dict(),
            "estimates": {name: est.to_dict() for name, est in self.estimates.items()
                          if name != LOGGED},
            "warnings": list(self.warnings),
            "metrics": self.metrics,
            "config": self.config,
            "executor": self.executor,
            "timings": self.timings,
        })


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {key: _json_safe(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(item) for item in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# ------------------------------------------------------------------------- slices


@dataclass(frozen=True)
class LogSlice:
    """Consecutive row groups of one part file: the unit a shard of the log is made of."""

    path: str
    row_groups: tuple[int, ...]
    first_row: int  # row number of its first decision in the whole log
    num_rows: int


def plan_slices(files: Sequence[str | Path], batch_size: int) -> list[LogSlice]:
    """Cut the parts into slices of whole row groups, at most ``batch_size`` rows each (a row
    group larger than that is a slice of its own, read in ``batch_size`` batches)."""
    import pyarrow.parquet as pq

    slices: list[LogSlice] = []
    row = 0
    for path in files:
        metadata = pq.ParquetFile(path).metadata
        groups: list[int] = []
        count = 0
        for index in range(metadata.num_row_groups):
            rows = metadata.row_group(index).num_rows
            if groups and count + rows > batch_size:
                slices.append(LogSlice(str(path), tuple(groups), row, count))
                row, groups, count = row + count, [], 0
            groups.append(index)
            count += rows
        if groups:
            slices.append(LogSlice(str(path), tuple(groups), row, count))
            row += count
    return slices


def slice_batches(slices: Sequence[LogSlice], columns: Sequence[str],
                  batch_size: int) -> Iterator[tuple[int, pa.RecordBatch]]:
    """``(first_row, batch)`` for every slice, one batch per slice (``batch_size`` at most)."""

    for part in slices:
        table = read_row_groups(part.path, part.row_groups, columns).combine_chunks()
        offset = 0
        for batch in table.to_batches(max_chunksize=batch_size):
            if batch.num_rows:
                yield part.first_row + offset, batch
            offset += batch.num_rows


def slice_stream(slices: Sequence[LogSlice], batch_size: int) -> Stream:
    """A :data:`Stream` over ``slices``, decoded ahead in a reader thread."""
    def stream(columns: Sequence[str]) -> Iterator[tuple[int, pa.RecordBatch]]:
        return _read_ahead(slice_batches(slices, columns, batch_size), READ_AHEAD_BATCHES)

    return stream


def _numbered(source: BatchSource) -> Stream:
    """Number the batches of a plain batch source consecutively from row 0."""
    def stream(columns: Sequence[str]) -> Iterator[tuple[int, pa.RecordBatch]]:
        row = 0
        for batch in source(columns):
            yield row, batch
            row += batch.num_rows

    return stream


# ------------------------------------------------------------------------- problems


class RowProblem(Exception):
    """An impossible or malformed value at a row of the log (``{row}`` in the message is
    filled in by the driver with the row's place in the log)."""

    def __init__(self, row: int, template: str):
        super().__init__(template)
        self.row, self.template = int(row), template


def _first_problem(*candidates: tuple[np.ndarray, Callable[[int], str]],
                   first_row: int) -> None:
    """Raise the problem at the smallest row: each candidate is (bad rows mask, message)."""
    best: tuple[int, str] | None = None
    for mask, message in candidates:
        bad = np.flatnonzero(mask)
        if bad.size and (best is None or bad[0] < best[0]):
            best = (int(bad[0]), message(int(bad[0])))
    if best is not None:
        raise RowProblem(first_row + best[0], best[1])


# ------------------------------------------------------------------------- decoding


def _list_matrix(batch: pa.RecordBatch, name: str, dtype, rows: np.ndarray,
                 width: int | None = None) -> np.ndarray:
    """A list column of constant length -> (B, w) array; RowProblem on nulls / ragged rows.

    ``rows`` (B,): the log row number of each batch row (for the messages)."""
    column = batch.column(name)
    if column.null_count:
        row = int(np.flatnonzero(column.is_null().to_numpy(zero_copy_only=False))[0])
        raise RowProblem(rows[row], f"column '{name}' row {{row}} is null")
    lengths = pc.list_value_length(column).to_numpy(zero_copy_only=False)
    expected = int(lengths[0]) if width is None else width
    bad = np.flatnonzero(lengths != expected)
    if bad.size:
        row = int(bad[0])
        raise RowProblem(rows[row], f"column '{name}' has {int(lengths[row])} values at "
                                    f"row {{row}}, expected {expected}")
    values = pc.list_flatten(column)
    if values.null_count:
        parents = pc.list_parent_indices(column).to_numpy(zero_copy_only=False)
        row = int(parents[np.flatnonzero(values.is_null().to_numpy(zero_copy_only=False))[0]])
        raise RowProblem(rows[row], f"column '{name}' row {{row}} has a null value")
    return values.to_numpy(zero_copy_only=False).astype(dtype, copy=False).reshape(
        len(column), expected)


def _nullable(batch: pa.RecordBatch, name: str) -> np.ndarray:
    """A float column as float64 with NaN for nulls. (B,)"""
    column = batch.column(name)
    return pc.fill_null(column.cast(pa.float64()), math.nan).to_numpy(zero_copy_only=False)


def _optional_clicks(batch: pa.RecordBatch, m: int) -> np.ndarray | None:
    column = batch.column("clicks")
    if column.null_count == len(column):
        return None
    lengths = pc.fill_null(pc.list_value_length(column), -1).to_numpy(zero_copy_only=False)
    if (lengths != m).any():
        return None  # partial clicks: the position estimators refuse, the rest ignore them
    return pc.list_flatten(column).to_numpy(zero_copy_only=False).reshape(len(column), m)


def _position_targets(reward: np.ndarray, clicks: np.ndarray | None, m: int) -> np.ndarray:
    """What the reward models regress at each position. (B, m)"""
    if m == 1:
        return reward[:, None]
    if clicks is not None:
        return position_rewards(reward, clicks)
    return np.repeat(reward[:, None] / m, m, axis=1)


def _block_uniforms(key: Sequence[int], first_row: int, size: int) -> np.ndarray:
    """Uniforms (size,) of rows ``first_row ..``: row r's value depends on (key, r) only."""
    out = np.empty(size)
    last = first_row + size
    for block in range(first_row // KEY_BLOCK, (last - 1) // KEY_BLOCK + 1 if size else 0):
        start = block * KEY_BLOCK
        draws = np.random.default_rng([*key, block]).random(KEY_BLOCK)
        lo, hi = max(first_row, start), min(last, start + KEY_BLOCK)
        out[lo - first_row:hi - first_row] = draws[lo - start:hi - start]
    return out


# ------------------------------------------------------------------------- what is needed


@dataclass(frozen=True)
class Needs:
    """Which columns and models the chosen estimators need (their classes' ``needs``)."""

    names: tuple[str, ...]

    def _any(self, need: str) -> bool:
        return any(need in ESTIMATOR_CLASSES[name].needs for name in self.names)

    def using(self, need: str) -> list[str]:
        return [name for name in self.names if need in ESTIMATOR_CLASSES[name].needs]

    @property
    def marginals(self) -> bool:  # pscore_item_position
        return self._any("position_weight")

    @property
    def cascade(self) -> bool:  # pscore_cascade
        return self._any("cascade_weight")

    @property
    def clicks(self) -> bool:
        return self._any("position_reward")

    @property
    def model(self) -> bool:  # the shared whole-slate ridge model
        return self._any("model")

    @property
    def cascade_model(self) -> bool:
        return self._any("position_model")

    @property
    def reservoir(self) -> bool:
        return self.model or self.cascade_model

    def propensity_columns(self) -> list[str]:
        return (["slate_pscore"] + (["pscore_item_position"] if self.marginals else [])
                + (["pscore_cascade"] if self.cascade else []))


# ------------------------------------------------------------------------- pass 1: scan


class Reservoir:
    """A uniform sample of at most ``size`` decisions: those with the smallest keys, a key
    being a seeded uniform of the row number -- the same sample however the log is split.

    Slates of different sizes are held padded to the widest (item -1, target NaN) with each
    decision's own size in ``lengths``."""

    FIELDS = ("keys", "rows", "states", "slates", "targets", "slots", "lengths")

    def __init__(self, size: int, seed: int):
        self.size, self.seed = int(size), int(seed)
        self.keys = np.empty(0)
        self.rows = np.empty(0, dtype=np.int64)
        self.states: np.ndarray | None = None  # (n, S) float32
        self.slates: np.ndarray | None = None  # (n, M) int64 item ids, -1 padded
        self.targets: np.ndarray | None = None  # (n, M) float64, NaN padded
        self.slots: np.ndarray | None = None  # (n, M) int64 page slots
        self.lengths: np.ndarray | None = None  # (n,) int64 slate sizes

    def add(self, first_row: int, states: np.ndarray, slates: np.ndarray,
            targets: np.ndarray, slots: np.ndarray, rows: np.ndarray | None = None) -> None:
        """Add decisions (slates (B, m) of one size m); ``rows`` their row numbers (default
        ``first_row ..``, consecutive)."""
        if rows is None:
            rows = first_row + np.arange(len(states), dtype=np.int64)
        keys = _block_uniforms([self.seed, RESERVOIR_STREAM], first_row,
                               int(rows[-1]) - first_row + 1)[rows - first_row]
        lengths = np.full(len(states), slates.shape[1], dtype=np.int64)
        values = [keys, rows, states, slates, targets, slots, lengths]
        if len(self.keys) >= self.size:
            take = keys < self.keys.max()
            values = [x[take] for x in values]
        self._extend(*values)

    def merge(self, other: Reservoir) -> None:
        if other.states is not None:
            self._extend(*(getattr(other, name) for name in self.FIELDS))

    @staticmethod
    def _pad(x: np.ndarray, width: int, fill: float) -> np.ndarray:
        if x.shape[1] >= width:
            return x
        return np.concatenate([x, np.full((len(x), width - x.shape[1]), fill, dtype=x.dtype)],
                              axis=1)

    def _extend(self, keys, rows, states, slates, targets, slots, lengths) -> None:
        if len(keys) == 0:
            return
        if self.states is None:
            for name, value in zip(self.FIELDS, (keys, rows, states, slates, targets, slots,
                                                  lengths), strict=True):
                setattr(self, name, value)
        else:
            if states.shape[1] != self.states.shape[1]:
                raise RowProblem(int(rows[0]), f"row {{row}} has {states.shape[1]} state values; "
                                 f"earlier rows {self.states.shape[1]}")
            width = max(slates.shape[1], self.slates.shape[1])
            self.keys = np.concatenate([self.keys, keys])
            self.rows = np.concatenate([self.rows, rows])
            self.states = np.concatenate([self.states, states])
            for name, value, fill in (("slates", slates, -1), ("targets", targets, np.nan),
                                      ("slots", slots, 0)):
                setattr(self, name, np.concatenate([self._pad(getattr(self, name), width, fill),
                                                    self._pad(value, width, fill)]))
            self.lengths = np.concatenate([self.lengths, lengths])
        if len(self.keys) > self.size:
            keep = np.argpartition(self.keys, self.size - 1)[:self.size]
            for name in self.FIELDS:
                setattr(self, name, getattr(self, name)[keep])

    def arrays(self) -> tuple[np.ndarray, ...]:
        """(states, slate item ids, position targets, slots, lengths) in log order."""
        order = np.argsort(self.rows, kind="stable")
        return (self.states[order], self.slates[order], self.targets[order], self.slots[order],
                self.lengths[order])


@dataclass
class ScanState:
    """What the scan pass of one shard found; shards :meth:`merge` into the whole log's."""

    total: int = 0
    missing: int = 0
    cascade_rows: int = 0  # rows with a logged pscore_cascade
    slate_sizes: set[int] = field(default_factory=set)  # every slate size of the log
    slots: int = 0  # page slots used: max over decisions of position + m
    reward_min: float = math.inf
    reward_max: float = -math.inf
    first_row: int | None = None  # first row of the shard (for cross-shard messages)
    problem: tuple[int, str] | None = None
    reservoir: Reservoir | None = None
    seconds: float = 0.0

    @property
    def slate_size(self) -> int | None:
        """The largest slate size (None before any decision)."""
        return max(self.slate_sizes) if self.slate_sizes else None

    def merge(self, other: ScanState) -> None:
        self.total += other.total
        self.missing += other.missing
        self.cascade_rows += other.cascade_rows
        self.seconds += other.seconds
        self.problem = _earlier(self.problem, other.problem)
        self.slate_sizes |= other.slate_sizes
        self.slots = max(self.slots, other.slots)
        self.reward_min = min(self.reward_min, other.reward_min)
        self.reward_max = max(self.reward_max, other.reward_max)
        if other.first_row is not None:
            self.first_row = (other.first_row if self.first_row is None
                              else min(self.first_row, other.first_row))
        if self.reservoir is not None and other.reservoir is not None:
            try:
                self.reservoir.merge(other.reservoir)
            except RowProblem as exc:
                self.problem = _earlier(self.problem, (exc.row, exc.template))


def _earlier(a: tuple[int, str] | None, b: tuple[int, str] | None) -> tuple[int, str] | None:
    if a is None:
        return b
    if b is None:
        return a
    return a if a[0] <= b[0] else b


@dataclass(frozen=True)
class ScanPlan:
    """Everything a scan shard needs (small and picklable)."""

    needs: Needs
    config: EvaluationConfig

    def columns(self) -> list[str]:
        columns = ["slate_ids", "reward", "position", *self.needs.propensity_columns()]
        if self.needs.reservoir:
            columns += ["state", "clicks"]
        return columns


def scan_shard(stream: Stream, plan: ScanPlan) -> ScanState:
    """The scan pass over one stream of batches (see the module docstring)."""
    start = time.perf_counter()
    state = ScanState()
    if plan.needs.reservoir:
        state.reservoir = Reservoir(plan.config.reservoir_size, plan.config.seed)
    batches = stream(plan.columns())
    with contextlib.closing(batches):
        for first_row, batch in batches:
            if batch.num_rows == 0:
                continue
            if state.first_row is None:
                state.first_row = first_row
            try:
                _scan_batch(state, first_row, batch, plan)
            except RowProblem as exc:
                state.problem = (exc.row, exc.template)
                break
    state.seconds = time.perf_counter() - start
    return state


def _scan_batch(state: ScanState, first_row: int, batch: pa.RecordBatch, plan: ScanPlan) -> None:
    needs = plan.needs
    slates = batch.column("slate_ids")
    lengths = pc.fill_null(pc.list_value_length(slates), -1).to_numpy(zero_copy_only=False)
    offsets = slot_offsets(batch.column("position"))
    reward = _nullable(batch, "reward")
    reward_valid = batch.column("reward").is_valid().to_numpy(zero_copy_only=False)
    pscore = _nullable(batch, "slate_pscore")
    present = batch.column("slate_pscore").is_valid().to_numpy(zero_copy_only=False)
    checks: list[tuple[np.ndarray, Callable[[int], str]]] = [
        (lengths < 0, lambda r: "column 'slate_ids' row {row} is null"),
        (lengths == 0, lambda r: "column 'slate_ids' row {row} is empty"),
        (offsets < 0, lambda r: f"column 'position' row {{row}} is {int(offsets[r])}; page "
                                "slots count from 0"),
        (~reward_valid, lambda r: "column 'reward' row {row} is null"),
        (reward_valid & ~np.isfinite(reward),
         lambda r: f"column 'reward' row {{row}} is {float(reward[r])}; rewards must be finite"),
        (present & ~((pscore >= 0) & (pscore <= 1.0 + PROBABILITY_SLACK)),
         lambda r: f"column 'slate_pscore' row {{row}} is {float(pscore[r])!r}; a probability is "
                   "between 0 and 1"),
    ]
    ok = present & (pscore > 0)
    for name in needs.propensity_columns()[1:]:
        column = batch.column(name)
        has = column.is_valid().to_numpy(zero_copy_only=False)
        ok &= has
        if name == "pscore_cascade":
            state.cascade_rows += int(has.sum())
        if not has.any():
            continue
        list_lengths = pc.fill_null(pc.list_value_length(column), -1).to_numpy(
            zero_copy_only=False)
        checks.append((has & (list_lengths != lengths), lambda r, name=name, ll=list_lengths: (
            f"column '{name}' has {int(ll[r])} values at row {{row}} but the slate has "
            f"{int(lengths[r])}")))
        values = pc.fill_null(pc.list_flatten(column).cast(pa.float64()), math.nan).to_numpy(
            zero_copy_only=False)
        parents = pc.list_parent_indices(column).to_numpy(zero_copy_only=False)
        impossible = ~((values >= 0) & (values <= 1.0 + PROBABILITY_SLACK))  # NaN too
        row_bad = np.zeros(batch.num_rows, dtype=bool)
        row_bad[parents[impossible]] = True
        first_value = np.full(batch.num_rows, math.nan)
        first_value[parents[impossible][::-1]] = values[impossible][::-1]
        checks.append((row_bad, lambda r, name=name, v=first_value: (
            f"column '{name}' row {{row}} holds {float(v[r])!r}; a probability is between 0 "
            "and 1")))
        ok[np.unique(parents[values == 0])] = False
        if name == "pscore_cascade":
            checks.extend(_cascade_checks(values, parents, has, list_lengths, pscore, present,
                                          batch.num_rows))
    _first_problem(*checks, first_row=first_row)
    state.slate_sizes |= {int(x) for x in np.unique(lengths)}
    state.slots = max(state.slots, int((offsets + lengths).max()))
    state.reward_min = min(state.reward_min, float(reward.min()))
    state.reward_max = max(state.reward_max, float(reward.max()))
    state.total += batch.num_rows
    state.missing += int((~ok).sum())
    if state.reservoir is not None:
        all_rows = first_row + np.arange(batch.num_rows, dtype=np.int64)
        all_states = _list_matrix(batch, "state", np.float32, all_rows)
        for m, index, part in _by_slate_size(batch, lengths):
            rows = all_rows[index]
            slate_ids = _list_matrix(part, "slate_ids", np.int64, rows, m)
            clicks = _optional_clicks(part, m)
            state.reservoir.add(first_row, all_states[index], slate_ids,
                                _position_targets(reward[index], clicks, m),
                                offsets[index][:, None] + np.arange(m), rows)


def _by_slate_size(batch: pa.RecordBatch, lengths: np.ndarray
                   ) -> Iterator[tuple[int, np.ndarray, pa.RecordBatch]]:
    """``(m, row indices, sub-batch)`` for each slate size of ``batch`` (a log may mix them:
    a server answers each request with its own m); the whole batch when there is one."""
    sizes = np.unique(lengths)
    if len(sizes) == 1:
        yield int(sizes[0]), np.arange(batch.num_rows), batch
        return
    for m in sizes:
        index = np.flatnonzero(lengths == m)
        yield int(m), index, batch.take(pa.array(index))


def _cascade_checks(values, parents, has, list_lengths, pscore, present, rows):
    """pscore_cascade must not grow along the slate and must end in slate_pscore."""
    same_row = np.zeros(len(values), dtype=bool)
    same_row[1:] = parents[1:] == parents[:-1]
    grows = same_row.copy()
    grows[1:] &= values[1:] > values[:-1] * (1.0 + PROBABILITY_SLACK)
    grows[0] = False
    grows_row = np.zeros(rows, dtype=bool)
    grows_row[parents[grows]] = True
    ends = np.cumsum(np.where(has, np.maximum(list_lengths, 0), 0)) - 1  # last value index
    last = np.full(rows, math.nan)
    full = has & (list_lengths > 0)
    last[full] = values[ends[full]]
    differs = full & present & ~(np.abs(last - pscore)
                                 <= PROBABILITY_SLACK * np.maximum(np.abs(pscore), 1e-300))
    return [
        (grows_row, lambda r: "column 'pscore_cascade' row {row} grows along the slate; "
                              "prefix probabilities cannot"),
        (differs, lambda r: f"column 'pscore_cascade' row {{row}} ends in {float(last[r])!r} but "
                            f"slate_pscore is {float(pscore[r])!r}; they are the same probability"),
    ]


# ------------------------------------------------------------------------- pass 2: estimate


@dataclass
class EstimateState:
    """The estimation pass of one shard; shards :meth:`merge` into the whole log's."""

    suite: EstimatorSuite
    metrics: RankingMetrics
    used: int = 0
    problem: tuple[int, str] | None = None
    timings: dict[str, float] = field(default_factory=dict)
    predictions: int = 0  # reward model predictions at logged slates checked against the clip
    clipped: int = 0  # ... and those outside it
    unclipped: int = 0  # decisions whose predictions are not clipped (expectation not exact)

    def merge(self, other: EstimateState) -> None:
        self.suite.merge(other.suite)
        self.metrics.merge(other.metrics)
        self.used += other.used
        self.predictions += other.predictions
        self.clipped += other.clipped
        self.unclipped += other.unclipped
        self.problem = _earlier(self.problem, other.problem)
        for key, value in other.timings.items():
            self.timings[key] = self.timings.get(key, 0.0) + value


@dataclass(frozen=True)
class EstimatePlan:
    """Everything an estimation shard needs besides its target (small and picklable)."""

    needs: Needs
    config: EvaluationConfig
    slate_size: int
    skip_missing: bool
    model: RidgeRewardModel | None = None
    cascade_model: CascadeRewardModel | None = None
    clip: tuple[float, float] | None = None
    """The range DM / DR predictions are clipped to (rewards in [0, 1]), or None."""
    self_normalised_replicates: int = SELF_NORMALISED_REPLICATES
    """Bootstrap replicates of SNIPS / SNDR when ``config.bootstrap`` is 0."""

    def columns(self) -> list[str]:
        return ["state", "slate_ids", "slate_keys", "reward", "clicks", "index_version",
                "position", *self.needs.propensity_columns()]


def estimate_shard(stream: Stream, target: TargetPolicy, plan: EstimatePlan) -> EstimateState:
    """The estimation pass over one stream of batches (see the module docstring)."""
    config, needs = plan.config, plan.needs
    state = EstimateState(
        suite=EstimatorSuite(needs.names, num_bootstrap=config.bootstrap, seed=config.seed + 1,
                             params=config.estimator_params,
                             self_normalised_replicates=plan.self_normalised_replicates),
        metrics=RankingMetrics(target.num_items, target.representations),
        timings=dict.fromkeys(("read", "inference", "probabilities", "reward_model",
                               "estimators", "metrics"), 0.0))
    table = plan.model.item_table(target.representations) if plan.model is not None else None
    timings = state.timings
    batches = stream(plan.columns())
    start = time.perf_counter()
    with contextlib.closing(batches):
        for first_row, batch in batches:
            try:
                start = _estimate_batch(state, first_row, batch, target, plan, table, start)
            except RowProblem as exc:
                state.problem = (exc.row, exc.template)
                break
    timings["read"] += time.perf_counter() - start
    return state


def _estimate_batch(state: EstimateState, first_row: int, batch: pa.RecordBatch,
                    target: TargetPolicy, plan: EstimatePlan, table, start: float) -> float:
    """One batch of the estimation pass; returns the time it ended (the next read starts).
    A batch mixing slate sizes is estimated one size at a time (each decision its own m)."""
    rows = first_row + np.arange(batch.num_rows, dtype=np.int64)
    if plan.skip_missing:
        ok = _pscore_ok(batch, plan.needs)
        if not ok.all():
            batch, rows = batch.filter(pa.array(ok)), rows[ok]
    if batch.num_rows == 0:
        return start
    lengths = pc.list_value_length(batch.column("slate_ids")).to_numpy(zero_copy_only=False)
    for m, index, part in _by_slate_size(batch, lengths):
        start = _estimate_group(state, rows[index], part, m, target, plan, table, start)
    return start


def _clipped(state: EstimateState, values: np.ndarray, clip: tuple[float, float] | None
             ) -> np.ndarray:
    """Predictions clipped to the reward range (counted for the report)."""
    if clip is None:
        return values
    state.predictions += values.size
    state.clipped += int(np.count_nonzero((values < clip[0]) | (values > clip[1])))
    return np.clip(values, *clip)


def _clip_range(state: EstimateState, plan: EstimatePlan, target: TargetPolicy, cands,
                m: int, size: int) -> tuple[float, float] | None:
    """The clip range for these decisions, where the target's expectation of the clipped
    predictions is exact (DR stays unbiased only then): a deterministic target, or one given
    by probabilities over single items. Other decisions are counted as left unclipped."""
    if plan.clip is None:
        return None
    exact = (m == 1) if cands.distribution is not None else target.epsilon == 0.0
    if not exact:
        state.unclipped += size
        return None
    return plan.clip


def _target_reward_hat(plan: EstimatePlan, target: TargetPolicy, states: np.ndarray, cands,
                       slots: np.ndarray, table, clip) -> np.ndarray:
    """The reward model's expected decision reward under the target. (B,)

    A target given by probabilities averages every item's prediction over its distribution
    (each clipped first); a deterministic one predicts its slate; an epsilon-mixing one its
    expected representations (the model is linear in them)."""
    model, m = plan.model, slots.shape[1]
    if cands.distribution is not None:
        total = np.zeros(len(states))
        for j in range(m):
            items = model.predict_items(states, table, slots[:, j])  # (B, N)
            if clip is not None:
                items = np.clip(items, *clip)
            total += np.einsum("bn,bn->b", cands.distribution[:, j, :], items)
        return total
    if target.epsilon == 0.0:  # the target's slate is catalog items: E[c] = c
        value = model.predict_positions(states, cands.greedy, table, slots)
    else:
        value = model.predict_slate(states, target.expected_representations(cands, m), slots)
    return value if clip is None else np.clip(value, *clip)


def _estimate_group(state: EstimateState, rows: np.ndarray, batch: pa.RecordBatch, m: int,
                    target: TargetPolicy, plan: EstimatePlan, table, start: float) -> float:
    """The decisions of one slate size ``m`` of a batch."""
    needs, timings = plan.needs, state.timings
    states = _list_matrix(batch, "state", np.float32, rows)
    row0 = int(rows[0])
    if target.state_dim and states.shape[1] != target.state_dim:
        raise RowProblem(row0, f"column 'state' has {states.shape[1]} values per decision "
                               f"but the policy ({target.name}) expects {target.state_dim} "
                               "(from row {row})")
    bad_state = ~np.isfinite(states).all(axis=1)
    if bad_state.any():
        raise RowProblem(int(rows[np.argmax(bad_state)]),
                         "column 'state' row {row} has NaN or infinite values")
    slate_ids = _list_matrix(batch, "slate_ids", np.int64, rows, m)
    slots = slot_offsets(batch.column("position"))[:, None] + np.arange(m)  # (B, m)
    reward = _nullable(batch, "reward")
    logging_pscore = _nullable(batch, "slate_pscore")
    clicks = _optional_clicks(batch, m)
    logged, known = target.positions(slate_ids)
    if not known.all():
        unknown = slate_ids[~known]
        raise RowProblem(int(rows[np.argmax(~known.all(axis=1))]),
                         f"{unknown.size} logged slate items are not in the policy's catalog "
                         f"(first: item id {int(unknown[0])} in column 'slate_ids' at row "
                         "{row})")
    if target.item_keys is not None:
        _check_keys(batch, rows, logged, target)
    if needs.clicks and clicks is None:
        slate_names = ", ".join(n for n in needs.names if n in SLATE_ESTIMATORS)
        raise RowProblem(row0, f"{slate_names} need the per-position 'clicks' column, which is "
                               "null (from row {row})")
    now = time.perf_counter()
    timings["read"] += now - start

    # each decision against the catalog version it was served with (VersionedBundleTarget)
    cands = target.candidates_for_log(states, m, batch, rows=rows, slots=slots)
    after_inference = time.perf_counter()
    timings["inference"] += after_inference - now
    probabilities = target.probabilities(cands, logged, positions=needs.marginals)
    _check_known(needs, probabilities, rows, m)
    inputs: dict[str, np.ndarray | None] = {
        "reward": reward,
        "weight": importance_weights(probabilities.slate, logging_pscore),
    }
    if needs.marginals:
        inputs["position_weight"] = importance_weights(
            probabilities.position,
            _list_matrix(batch, "pscore_item_position", np.float64, rows, m))
    if needs.cascade:
        inputs["cascade_weight"] = importance_weights(
            probabilities.prefix, _list_matrix(batch, "pscore_cascade", np.float64, rows, m))
    if needs.clicks:
        inputs["position_reward"] = position_rewards(reward, clicks)
    after_probabilities = time.perf_counter()
    timings["probabilities"] += after_probabilities - after_inference
    clip = _clip_range(state, plan, target, cands, m, len(reward))
    if plan.model is not None:
        inputs["reward_hat_logged"] = _clipped(
            state, plan.model.predict_positions(states, logged, table, slots), clip)
        inputs["reward_hat_target"] = _target_reward_hat(plan, target, states, cands, slots,
                                                         table, clip)
    if plan.cascade_model is not None:
        logged_items = target.representations[logged]  # (B, m, D)
        inputs["position_reward_hat_logged"] = _clipped(state, plan.cascade_model.predict(
            states, logged_items, logged_items), clip)
        expected = plan.cascade_model.predict(
            states, logged_items, target.conditional_representations(cands, logged))
        inputs["position_reward_hat_target"] = (expected if clip is None
                                                else np.clip(expected, *clip))
    after_model = time.perf_counter()
    timings["reward_model"] += after_model - after_probabilities
    state.suite.update(rows=rows, **inputs)
    after_estimators = time.perf_counter()
    timings["estimators"] += after_estimators - after_model
    state.metrics.update(target_slate=cands.greedy, target_ranking=cands.candidate_pos,
                         logged_slate=logged, clicks=clicks)
    state.used += len(reward)
    end = time.perf_counter()
    timings["metrics"] += end - after_estimators
    return end


def _check_known(needs: Needs, probabilities, rows: np.ndarray, m: int) -> None:
    """A target given by position marginals alone does not know the probability of a whole
    slate (m > 1): the estimators that need it refuse, naming the first such decision."""
    for need, values, what in (("weight", probabilities.slate, "'slate_prob'"),
                               ("cascade_weight", probabilities.prefix, "'prefix_probs'")):
        names = needs.using(need)
        if names and np.isnan(values).any():
            row = int(rows[np.argmax(np.isnan(values).reshape(len(rows), -1).any(axis=1))])
            raise RowProblem(row, f"{', '.join(names)} need the target's probability of the "
                                  f"logged slate{'s prefixes' if need != 'weight' else ''} "
                                  f"(decision {{row}} has m = {m}): give the target "
                                  f"probabilities a {what} column, or use iips and dm")


def _check_keys(batch: pa.RecordBatch, rows: np.ndarray, logged: np.ndarray,
                target: TargetPolicy) -> None:
    """A string-id catalog's log: each ``slate_keys`` entry must be the policy's string id of
    the logged ``slate_ids`` entry (else log and policy come from different catalogs)."""
    if batch.schema.get_field_index("slate_keys") < 0:
        return
    column = batch.column("slate_keys")
    if column.null_count == len(column):
        return  # written without keys (an older log): the int64 ids are all there is
    present = ~np.asarray(column.is_null().to_numpy(zero_copy_only=False), dtype=bool)
    logged_keys = column.filter(pa.array(present))
    lengths = pc.list_value_length(logged_keys).to_numpy(zero_copy_only=False)
    width = logged.shape[1]
    if (lengths != width).any():
        row = int(rows[present][np.argmax(lengths != width)])
        raise RowProblem(row, f"column 'slate_keys' row {{row}} does not have the slate's "
                              f"{width} values")
    got = np.asarray(pc.list_flatten(logged_keys).to_pylist(), dtype=object).reshape(-1, width)
    want = target.item_keys.keys[logged[present]]  # (rows, m)
    wrong = got != want
    if wrong.any():
        r, j = np.argwhere(wrong)[0]
        raise RowProblem(int(rows[present][r]),
                         f"column 'slate_keys' row {{row}} holds {got[r, j]!r} for item id "
                         f"{int(target.item_ids[logged[present][r, j]])}, which is "
                         f"{want[r, j]!r} in the "
                         f"policy's catalog (log and policy come from different catalogs)")


def _pscore_ok(batch: pa.RecordBatch, needs: Needs) -> np.ndarray:
    """Rows whose propensities are present and > 0 (the scan refused impossible ones). (B,)"""
    pscore = pc.fill_null(batch.column("slate_pscore"), 0.0).to_numpy(zero_copy_only=False)
    ok = pscore > 0
    for name in needs.propensity_columns()[1:]:
        column = batch.column(name)
        present = column.is_valid().to_numpy(zero_copy_only=False)
        ok &= present
        if present.any():
            values = pc.fill_null(pc.list_flatten(column), 0.0).to_numpy(zero_copy_only=False)
            parents = pc.list_parent_indices(column).to_numpy(zero_copy_only=False)
            ok[np.unique(parents[~(values > 0)])] = False
    return ok


# ------------------------------------------------------------------------- the driver


class LocalExecutor:
    """Runs both passes in this process, over one stream of the whole log."""

    kind = "local"

    def __init__(self, stream: Stream):
        self.stream = stream

    def scan(self, plan: ScanPlan) -> ScanState:
        return scan_shard(self.stream, plan)

    def estimate(self, plan: EstimatePlan, target: TargetPolicy) -> EstimateState:
        return estimate_shard(self.stream, target, plan)

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind}

    def close(self) -> None:
        pass


def _raise_problem(problem: tuple[int, str] | None, where: str,
                   locate: Callable[[int], str]) -> None:
    if problem is not None:
        row, template = problem
        raise LogError(f"{where}: {template.replace('{row}', locate(row))}")


def run_evaluation(executor, target: TargetPolicy, config: EvaluationConfig, *,
                   where: str, locate: Callable[[int], str] = str) -> EvaluationReport:
    """Both passes through ``executor`` (local or Ray), the models fitted here in between."""
    if config.bootstrap < 0:
        raise UsageError(f"--bootstrap must be >= 0, got {config.bootstrap}")
    names = tuple(parse_estimators(config.estimators))
    make_estimators(names, config.estimator_params)  # a bad parameter fails before the scan
    unused = sorted(set(config.estimator_params) - set(names))
    if unused:
        raise UsageError(f"--estimator-param: {unused[0]} is not among the chosen estimators "
                         f"({', '.join(names)})")
    needs = Needs(names)
    start = time.perf_counter()

    # ---- pass 1: checks, counts, reservoir
    scan = executor.scan(ScanPlan(needs, config))
    _raise_problem(scan.problem, where, locate)
    total, missing = scan.total, scan.missing
    if total == 0:
        raise LogError(f"{where}: the decision log is empty (0 decisions)")
    if needs.cascade and scan.cascade_rows == 0:
        cascade_names = [n for n in names if n in CASCADE_ESTIMATORS]
        verb = "needs" if len(cascade_names) == 1 else "need"
        raise LogError(f"{where}: {' and '.join(cascade_names)} {verb} the logged prefix "
                       "propensities "
                       "'pscore_cascade', which this log does not have (it predates them); "
                       "use ips or iips, or re-collect the log")
    if missing and not config.skip_missing_pscore:
        what = " / ".join(needs.propensity_columns())
        raise LogError(f"{where}: {missing} of {total} decisions have missing or zero "
                       f"propensities ({what}); pass --skip-missing-pscore to skip them")
    if missing == total:
        raise LogError(f"{where}: all {total} decisions lack propensities; nothing to evaluate")
    slate_size = int(scan.slate_size)
    # DM on rewards in [0, 1]: a prediction outside can only be further from any truth
    clip = (0.0, 1.0) if 0.0 <= scan.reward_min and scan.reward_max <= 1.0 else None

    model = cascade_model = None
    fit_seconds = 0.0
    if scan.reservoir is not None and scan.reservoir.states is not None:
        fit_start = time.perf_counter()
        model, cascade_model = _fit_models(scan, target, needs, config, where)
        fit_seconds = time.perf_counter() - fit_start

    # ---- pass 2: estimation
    used = total - missing
    plan = EstimatePlan(needs, config, slate_size, skip_missing=bool(missing), model=model,
                        cascade_model=cascade_model, self_normalised_replicates=(
                            SELF_NORMALISED_REPLICATES if used <= SELF_NORMALISED_MAX_ROWS
                            else 0),
                        clip=clip if model is not None or cascade_model is not None else None)
    estimated = executor.estimate(plan, target)
    _raise_problem(estimated.problem, where, locate)
    timings = {"scan": scan.seconds, **estimated.timings}
    timings["reward_model"] = timings.get("reward_model", 0.0) + fit_seconds
    timings["total"] = sum(timings.values())
    timings["wall"] = time.perf_counter() - start
    estimates = estimated.suite.results()
    reward_model = {}
    if model is not None or cascade_model is not None:
        share = estimated.clipped / estimated.predictions if estimated.predictions else 0.0
        clipped_all = clip is not None and estimated.unclipped < estimated.used
        reward_model = {"clip": list(clip) if clipped_all else None, "clipped_share": share,
                        "unclipped_decisions": estimated.unclipped if clip else 0}
        note = "the spread of the model's predictions over the logged states, not its error"
        if clipped_all:
            note += f"; predictions clipped to [{clip[0]:g}, {clip[1]:g}]"
            if estimated.unclipped:
                note += (f" except for {estimated.unclipped:,} decisions of an epsilon-mixing "
                         "target")
        if "dm" in estimates:
            dm = estimates["dm"]
            if clipped_all:  # a value known to lie in the range: so does its interval
                dm = dataclasses.replace(dm, ci_low=max(dm.ci_low, clip[0]),
                                         ci_high=min(dm.ci_high, clip[1]))
            estimates["dm"] = dataclasses.replace(dm, note=note)
    return EvaluationReport(
        estimates=estimates,
        metrics=estimated.metrics.result(),
        num_decisions=estimated.used,
        num_skipped=missing,
        slate_size=slate_size,
        policy={"name": target.name, "epsilon": target.epsilon, "pool": target.pool,
                **getattr(target, "manifest", {})},
        logs=where,
        config={**asdict(config), "estimators": list(names)},
        timings=timings,
        warnings=_warnings(estimates, estimated.used),
        executor=executor.describe(),
        slate_sizes=sorted(scan.slate_sizes),
        reward_model=reward_model,
        models={"reward": model, "cascade": cascade_model},
    )


def _fit_models(scan: ScanState, target: TargetPolicy, needs: Needs, config: EvaluationConfig,
                where: str) -> tuple[RidgeRewardModel | None, CascadeRewardModel | None]:
    """The reward models, fitted on the scan's reservoir (one group per slate size)."""
    states, slate_ids, targets, slots, lengths = scan.reservoir.arrays()
    if target.state_dim and states.shape[1] != target.state_dim:
        raise LogError(f"{where}: column 'state' has {states.shape[1]} values per decision "
                       f"but the policy ({target.name}) expects {target.state_dim}")
    padded = slate_ids < 0
    positions, known = target.positions(np.where(padded, target.item_ids[0], slate_ids))
    if not (known | padded).all():
        unknown = slate_ids[~(known | padded)]
        raise LogError(f"{where}: {unknown.size} logged slate items are not in the "
                       f"policy's catalog (first: item id {int(unknown[0])})")
    items = target.representations[positions]  # (n, M, D), padding rows unused
    model = cascade_model = None
    dims = dict(state_dim=states.shape[1], item_dim=items.shape[2], l2=config.ridge_l2,
                seed=config.seed)
    if needs.model:
        model = RidgeRewardModel(slate_size=max(scan.slots, 1), **dims)
        for m in np.unique(lengths):
            rows = np.flatnonzero(lengths == m)
            model.partial_fit(states[rows], items[rows, :m], targets[rows, :m],
                              slots[rows, :m])
        model.solve()
    if needs.cascade_model:
        cascade_model = CascadeRewardModel(slate_size=int(lengths.max()), **dims).fit(
            states, items, targets, lengths if lengths.min() != lengths.max() else None)
    return model, cascade_model


def _warnings(estimates: dict[str, Estimate], used: int) -> list[str]:
    """One line when estimates are unreliable: ESS below MIN_RELIABLE_ESS or 1% of n."""
    few = [(name, est) for name, est in estimates.items()
           if name != LOGGED and not est.reliable and math.isfinite(est.ess)]
    if not few:
        return []
    worst = min(est.ess for _, est in few)
    share = max((est.max_weight_share or 0.0) for _, est in few)
    carried = f"; the largest weight carries {share:.0%} of the total" if share >= 0.1 else ""
    return [f"{', '.join(name for name, _ in few)} rest on few decisions: effective sample "
            f"size {worst:,.1f} of {used:,} decisions (reliable needs >= "
            f"{MIN_RELIABLE_ESS:g} and >= {FEW_DECISIONS_SHARE:.0%}){carried}; their "
            "intervals are unreliable, widened to the reward range's bound"]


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


def log_slices(log_dir: str | Path, batch_size: int) -> tuple[list[LogSlice], Callable[[int], str]]:
    """The slices of a decision log directory and a function naming a row's place in it."""

    # LogError: missing directory, no parts, a part missing a column or with another type.
    files = open_decisions(log_dir).files
    slices = plan_slices(files, batch_size)
    starts = [(part.first_row, Path(part.path).name) for part in slices
              if part.row_groups[0] == 0]

    def locate(row: int) -> str:
        index = max(i for i, (first, _) in enumerate(starts) if first <= row) if starts else -1
        if index < 0:
            return str(row)
        first, name = starts[index]
        return f"{row} ({name})" if first == 0 else f"{row} (row {row - first} of {name})"

    return slices, locate


def _with_progress(stream: Stream, total: int, progress: Callable[[str, int, int], None]
                   ) -> Stream:
    """``stream`` that reports ``progress(pass, rows done, total)`` as batches go by (the
    scan pass first, then the estimation pass)."""
    passes = iter(("scan", "estimate"))

    def reporting(columns: Sequence[str]) -> Iterator[tuple[int, pa.RecordBatch]]:
        name, done = next(passes, "estimate"), 0
        for first_row, batch in stream(columns):
            yield first_row, batch
            done += batch.num_rows
            progress(name, done, total)

    return reporting


def evaluate_log(log_dir: str | Path, target: TargetPolicy,
                 config: EvaluationConfig | None = None, *, executor: str = "local",
                 ray_address: str | None = None, ray_tasks: int = 0,
                 progress: Callable[[str, int, int], None] | None = None) -> EvaluationReport:
    """Evaluate ``target`` on the decision log directory ``log_dir`` (streamed).

    ``executor="ray"`` splits the log's slices over Ray tasks (``ray_tasks``, default: one
    per CPU of the cluster), on the cluster at ``ray_address`` or a local one
    (:mod:`flair_rec.evaluation.distributed`); the numbers are those of the local run.
    ``progress(pass, rows, total)`` (local executor) is called as the passes read the log.
    """
    config = config or EvaluationConfig()
    if executor not in EXECUTORS:
        raise UsageError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if config.batch_size < 1:
        raise UsageError(f"--batch-size must be >= 1, got {config.batch_size}")
    slices, locate = log_slices(log_dir, config.batch_size)
    if executor == "ray":
        from flair_rec.evaluation.distributed import RayExecutor

        runner = RayExecutor(slices, config.batch_size, target, address=ray_address,
                             tasks=ray_tasks)
    else:
        stream = slice_stream(slices, config.batch_size)
        if progress is not None:
            stream = _with_progress(stream, sum(part.num_rows for part in slices), progress)
        runner = LocalExecutor(stream)
    try:
        return run_evaluation(runner, target, config, where=str(log_dir), locate=locate)
    finally:
        runner.close()


def evaluate_batches(source: BatchSource, target: TargetPolicy, config: EvaluationConfig,
                     *, where: str = "decision log") -> EvaluationReport:
    """Evaluate ``target`` on the decisions that ``source(columns)`` streams (rows numbered
    from 0 in the order they come)."""
    return run_evaluation(LocalExecutor(_numbered(source)), target, config, where=where)


def evaluate_table(table: pa.Table, target: TargetPolicy,
                   config: EvaluationConfig | None = None) -> EvaluationReport:
    """In-memory evaluation of a decision table (one batch per ``config.batch_size`` rows)."""

    config = config or EvaluationConfig()

    def source(columns: Sequence[str]) -> Iterator[pa.RecordBatch]:
        return iter(conform(table, columns).to_batches(max_chunksize=config.batch_size))

    return evaluate_batches(source, target, config, where="decision table")
