"""Decoding the columns of a batch of the decision log, and the problems found in them
(:class:`RowProblem`: a message with the row's place in the log filled in by the driver)."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from flair_rec.evaluation.estimators import (
    position_rewards,
)


class RowProblem(Exception):
    """An impossible or malformed value at a row of the log (``{row}`` in the message is
    filled in by the driver with the row's place in the log)."""

    def __init__(self, row: int, template: str):
        super().__init__(template)
        self.row, self.template = int(row), template


def first_problem(*candidates: tuple[np.ndarray, Callable[[int], str]],
                   first_row: int) -> None:
    """Raise the problem at the smallest row: each candidate is (bad rows mask, message)."""
    best: tuple[int, str] | None = None
    for mask, message in candidates:
        bad = np.flatnonzero(mask)
        if bad.size and (best is None or bad[0] < best[0]):
            best = (int(bad[0]), message(int(bad[0])))
    if best is not None:
        raise RowProblem(first_row + best[0], best[1])


def list_matrix(batch: pa.RecordBatch, name: str, dtype, rows: np.ndarray,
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


def nullable_floats(batch: pa.RecordBatch, name: str) -> np.ndarray:
    """A float column as float64 with NaN for nulls. (B,)"""
    column = batch.column(name)
    return pc.fill_null(column.cast(pa.float64()), math.nan).to_numpy(zero_copy_only=False)


def optional_clicks(batch: pa.RecordBatch, m: int) -> np.ndarray | None:
    column = batch.column("clicks")
    if column.null_count == len(column):
        return None
    lengths = pc.fill_null(pc.list_value_length(column), -1).to_numpy(zero_copy_only=False)
    if (lengths != m).any():
        return None  # partial clicks: the position estimators refuse, the rest ignore them
    return pc.list_flatten(column).to_numpy(zero_copy_only=False).reshape(len(column), m)


def position_targets(reward: np.ndarray, clicks: np.ndarray | None, m: int) -> np.ndarray:
    """What the reward models regress at each position. (B, m)"""
    if m == 1:
        return reward[:, None]
    if clicks is not None:
        return position_rewards(reward, clicks)
    return np.repeat(reward[:, None] / m, m, axis=1)


def earlier_problem(a: tuple[int, str] | None, b: tuple[int, str] | None) -> tuple[int, str] | None:
    if a is None:
        return b
    if b is None:
        return a
    return a if a[0] <= b[0] else b


def by_slate_size(batch: pa.RecordBatch, lengths: np.ndarray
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
