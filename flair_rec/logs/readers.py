"""Reading decision logs: :func:`open_decisions` (checked against ``_log.json``), batches, row
groups, and OBP's long table."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from flair_rec.errors import LogError
from flair_rec.logs.rows import _log_kind, conform
from flair_rec.logs.schemas import (
    DECISION_SCHEMA,
    LOG_STATE_FILE,
    OBP_SCHEMA,
    OPTIONAL_COLUMNS,
    _check_state,
    list_parts,
)


def read_row_groups(path: str | os.PathLike, row_groups: Sequence[int],
                    columns: Sequence[str]) -> pa.Table:
    """Row groups of one part, the given columns (optional ones a part lacks read as null)."""
    handle = pq.ParquetFile(path)
    present = set(handle.schema_arrow.names)
    table = handle.read_row_groups(list(row_groups),
                                   columns=[name for name in columns if name in present])
    return conform(table, columns)


def open_decisions(directory: str | os.PathLike, schema: pa.Schema | None = None, *,
                   allow_incomplete: bool = False) -> ds.Dataset:
    """A pyarrow dataset over the visible parts; LogError if missing, empty, mismatched, not
    finished by its writer (``_log.json`` says ``writing``; ``allow_incomplete`` reads the
    parts visible now) or not the parts its writer finished with.

    ``schema``: :data:`FEEDBACK_SCHEMA` opens a feedback log the same way."""
    schema = DECISION_SCHEMA if schema is None else schema
    kind = _log_kind(schema)
    directory = Path(directory)
    if not directory.exists():
        raise LogError(f"{directory}: {kind} log directory does not exist")
    if not directory.is_dir():
        raise LogError(f"{directory}: {kind} log is not a directory")
    parts = list_parts(directory)
    if not parts:
        raise LogError(f"{directory}: {kind} log has no part files (part-*.parquet)")
    state = _check_state(directory, kind, parts, allow_incomplete)
    listed = (state or {}).get("parts") if (state or {}).get("state") == "complete" else None
    for name in parts:
        path = directory / name
        try:
            mode = os.stat(path).st_mode
        except OSError as exc:
            raise LogError(f"{path}: cannot be read ({exc.strerror})") from None
        if not stat.S_ISREG(mode):  # a FIFO would block the reader forever
            raise LogError(f"{path}: not a regular file (a log part is a Parquet file)")
        try:
            metadata = pq.read_metadata(path)
            found = metadata.schema.to_arrow_schema()
        except (pa.ArrowInvalid, OSError) as exc:
            raise LogError(f"{path}: not a readable Parquet file: {exc}".splitlines()[0]) from None
        if listed is not None and listed.get(name) != metadata.num_rows:
            raise LogError(f"{path}: holds {metadata.num_rows} rows, its log's "
                           f"{LOG_STATE_FILE} says {listed.get(name)}")
        for field in schema:
            index = found.get_field_index(field.name)
            if index < 0 and field.name in OPTIONAL_COLUMNS and schema is DECISION_SCHEMA:
                continue
            if index < 0:
                raise LogError(f"{path}: {kind} log column {field.name!r} is missing")
            if found.field(index).type != field.type:
                raise LogError(
                    f"{path}: {kind} log column {field.name!r} has type "
                    f"{found.field(index).type}, expected {field.type}"
                )
    return ds.dataset(
        [str(directory / name) for name in parts], schema=schema, format="parquet"
    )


def iter_decision_batches(
    directory: str | os.PathLike, columns: Sequence[str] | None = None, batch_size: int = 65_536
) -> Iterator[pa.RecordBatch]:
    """Stream the decision log as record batches (memory stays flat for large logs)."""
    dataset = open_decisions(directory)
    if columns is not None:
        unknown = [name for name in columns if DECISION_SCHEMA.get_field_index(name) < 0]
        if unknown:
            raise LogError(f"{directory}: decision log has no column {unknown[0]!r}")
        columns = list(columns)
    yield from dataset.to_batches(columns=columns, batch_size=batch_size)


def _aligned(table: pa.Table, name: str, offsets: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """A list column flattened and aligned with ``slate_ids`` positions; NaN where null. (n,)"""
    total = int(offsets[-1])
    out = np.full(total, np.nan)
    column = table.column(name).combine_chunks()
    if column.null_count == len(column):
        return out
    column_lengths = pc.fill_null(pc.list_value_length(column), -1).to_numpy(zero_copy_only=False)
    present = column_lengths >= 0
    mismatch = np.flatnonzero(present & (column_lengths != lengths))
    if mismatch.size:
        row = int(mismatch[0])
        raise LogError(
            f"decision row {row}: {name!r} has {int(column_lengths[row])} values but the slate has "
            f"{int(lengths[row])}"
        )
    values = pc.list_flatten(column)  # values of non-null lists, in row order
    parents = pc.list_parent_indices(column).to_numpy()
    present_lengths = np.where(present, column_lengths, 0)
    value_starts = np.cumsum(present_lengths) - present_lengths  # row -> first index in values
    local = np.arange(len(values)) - value_starts[parents]  # position inside the row's list
    flat = pc.fill_null(values.cast(pa.float64()), np.nan).to_numpy(zero_copy_only=False)
    out[offsets[parents] + local] = flat
    return out


def slot_offsets(column: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """The ``position`` column as int64 slot offsets, null read as 0. (n,)"""
    return pc.fill_null(column.cast(pa.int64()), 0).to_numpy(zero_copy_only=False).astype(
        np.int64)


def to_obp_long(table: pa.Table) -> pa.Table:
    """Decision rows -> Open Bandit Pipeline long format, one row per (decision, position).

    Columns: ``slate_id`` (the decision's row number in ``table``), ``position``
    (the page slot, 0-based: the decision's ``position`` plus the place in its slate),
    ``action`` (item id), ``reward`` (the click at that position; for
    m = 1 decisions without clicks, the decision reward; else null), ``pscore``
    (``slate_pscore``, repeated), ``pscore_item_position`` and ``pscore_cascade``
    (the logged prefix probability P(slate[:j+1]); null where the log has none, as in logs
    written before the column existed -- never approximated). Null propensities stay null.
    """
    for name in ("slate_ids", "slate_pscore", "pscore_item_position", "clicks", "reward"):
        if table.schema.get_field_index(name) < 0:
            raise LogError(f"to_obp_long: decision table has no column {name!r}")
    slates = table.column("slate_ids").combine_chunks()
    lengths = pc.fill_null(pc.list_value_length(slates), 0).to_numpy(zero_copy_only=False)
    lengths = lengths.astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    total = int(offsets[-1])
    slate_id = np.repeat(np.arange(len(lengths), dtype=np.int64), lengths)  # (n,)
    position = np.arange(total, dtype=np.int64) - offsets[slate_id]
    if table.schema.get_field_index("position") >= 0:
        position += slot_offsets(table.column("position"))[slate_id]
    action = pc.list_flatten(slates).cast(pa.int64()).to_numpy(zero_copy_only=False)

    clicks = _aligned(table, "clicks", offsets, lengths)
    decision_reward = pc.fill_null(table.column("reward").cast(pa.float64()), np.nan)
    decision_reward = decision_reward.to_numpy()
    single = (lengths == 1)[slate_id]
    reward = np.where(np.isnan(clicks) & single, decision_reward[slate_id], clicks)

    slate_pscore = pc.fill_null(table.column("slate_pscore").cast(pa.float64()), np.nan)
    pscore = slate_pscore.to_numpy()[slate_id]
    marginal = _aligned(table, "pscore_item_position", offsets, lengths)
    if table.schema.get_field_index("pscore_cascade") >= 0:
        cascade = _aligned(table, "pscore_cascade", offsets, lengths)
    else:
        cascade = np.full(total, np.nan)

    def column(values: np.ndarray, dtype: pa.DataType) -> pa.Array:
        return pa.array(values, type=dtype, mask=np.isnan(values))

    return pa.Table.from_arrays(
        [
            pa.array(slate_id),
            pa.array(position),
            pa.array(action),
            column(reward, pa.float64()),
            column(pscore, pa.float64()),
            column(marginal, pa.float64()),
            column(cascade, pa.float64()),
        ],
        schema=OBP_SCHEMA,
    )
