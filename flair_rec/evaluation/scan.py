"""The scan pass of an evaluation (docs/evaluation.md): every propensity and reward checked,
rows without propensities counted, and a bounded seeded sample of decisions (the
:class:`Reservoir`) kept for the reward models; :class:`Needs` says what the estimators use."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from flair_rec.evaluation.config import EvaluationConfig
from flair_rec.evaluation.estimators import (
    ESTIMATOR_CLASSES,
)
from flair_rec.evaluation.log_columns import (
    RowProblem,
    by_slate_size,
    earlier_problem,
    first_problem,
    list_matrix,
    nullable_floats,
    optional_clicks,
    position_targets,
)
from flair_rec.evaluation.slices import Stream
from flair_rec.logs import slot_offsets

PROBABILITY_SLACK = 1e-9  # relative rounding allowed on "a probability is at most 1"


KEY_BLOCK = 1024  # decisions per seeded block of reservoir keys


RESERVOIR_STREAM = 7  # reservoir keys come from generators seeded [seed, 7, block]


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
        self.problem = earlier_problem(self.problem, other.problem)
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
                self.problem = earlier_problem(self.problem, (exc.row, exc.template))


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
    reward = nullable_floats(batch, "reward")
    reward_valid = batch.column("reward").is_valid().to_numpy(zero_copy_only=False)
    pscore = nullable_floats(batch, "slate_pscore")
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
    first_problem(*checks, first_row=first_row)
    state.slate_sizes |= {int(x) for x in np.unique(lengths)}
    state.slots = max(state.slots, int((offsets + lengths).max()))
    state.reward_min = min(state.reward_min, float(reward.min()))
    state.reward_max = max(state.reward_max, float(reward.max()))
    state.total += batch.num_rows
    state.missing += int((~ok).sum())
    if state.reservoir is not None:
        all_rows = first_row + np.arange(batch.num_rows, dtype=np.int64)
        all_states = list_matrix(batch, "state", np.float32, all_rows)
        for m, index, part in by_slate_size(batch, lengths):
            rows = all_rows[index]
            slate_ids = list_matrix(part, "slate_ids", np.int64, rows, m)
            clicks = optional_clicks(part, m)
            state.reservoir.add(first_row, all_states[index], slate_ids,
                                position_targets(reward[index], clicks, m),
                                offsets[index][:, None] + np.arange(m), rows)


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
