"""Parquet decision logs (one row per decision) and the episode log.

A decision log is a directory of part files ``part-00000.parquet``,
``part-00001.parquet``, ... with :data:`DECISION_SCHEMA` (docs/logs.md). A part is
written as ``.part-NNNNN.parquet.tmp`` and renamed when it is closed, so a
crashed writer leaves only complete, readable visible parts (plus a hidden
temp file that readers ignore and :func:`prune_parts` removes).

Whether the folder is whole is recorded in ``_log.json`` (:data:`LOG_STATE_FILE`): a
writer marks it ``writing`` before its first part and ``complete`` (with every part and its
row count) when it closes after success; the shared writers of a server mark it ``open``
(an append-only log: each visible part is whole, more may come). Readers
(:func:`open_decisions`) refuse a log marked ``writing`` (its writer was killed or is still
at work) and a ``complete`` log whose parts are not the listed ones.

The episode log ``episodes.parquet`` holds one row per finished episode
(:data:`EPISODE_SCHEMA`) and is rewritten atomically on every flush.

Importing this module does not import torch (serving writes decision logs).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import re
import stat
import sys
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from flair_rec.errors import LogError
from flair_rec.utils import (
    atomic_path,
    atomic_write_json,
    process_alive,
    replace_synced,
    write_error,
)

DECISION_SCHEMA = pa.schema(
    [
        pa.field("run_id", pa.string()),
        pa.field("policy_version", pa.string()),
        pa.field("index_version", pa.string()),
        pa.field("episode_id", pa.int64()),
        pa.field("step", pa.int32()),
        pa.field("env_index", pa.int32()),
        pa.field("timestamp", pa.timestamp("us")),
        pa.field("state", pa.list_(pa.float32())),
        pa.field("candidate_ids", pa.list_(pa.int64())),
        pa.field("candidate_scores", pa.list_(pa.float32())),
        pa.field("slate_ids", pa.list_(pa.int64())),
        pa.field("slate_pscore", pa.float64()),
        pa.field("pscore_item_position", pa.list_(pa.float64())),
        pa.field("pscore_cascade", pa.list_(pa.float64())),
        pa.field("clicks", pa.list_(pa.int8())),
        pa.field("reward", pa.float64()),
        pa.field("terminated", pa.bool_()),
        pa.field("truncated", pa.bool_()),
        pa.field("epsilon", pa.float32()),
        pa.field("query_noise", pa.float32()),
        # string-id catalogs: the catalog's own ids of slate_ids / candidate_ids (null else)
        pa.field("slate_keys", pa.list_(pa.string())),
        pa.field("candidate_keys", pa.list_(pa.string())),
        # served decisions: the response's request_id and the client's optional ids
        pa.field("request_id", pa.string()),
        pa.field("user_id", pa.string()),
        pa.field("session_id", pa.string()),
        # the page slot of the slate's first item (item j is at slot position + j); null = 0
        pa.field("position", pa.int32()),
    ]
)

# Columns added after the first logs were written: a part without one reads it as null
# (e.g. ``pscore_cascade``, so an older log still evaluates with every estimator but RIPS).
OPTIONAL_COLUMNS: frozenset[str] = frozenset({"pscore_cascade", "slate_keys", "candidate_keys",
                                              "request_id", "user_id", "session_id",
                                              "position"})

# The feedback log (``flair-rec serve --feedback-dir``): one row per feedback event on a
# served slate, joined to the decision log by request_id (``flair_rec.feedback``).
FEEDBACK_SCHEMA = pa.schema(
    [
        pa.field("request_id", pa.string()),
        pa.field("timestamp", pa.timestamp("us")),
        pa.field("reward", pa.float64()),
        pa.field("clicks", pa.list_(pa.int8())),
    ]
)

EPISODE_SCHEMA = pa.schema(
    [
        pa.field("run_id", pa.string()),
        pa.field("agent", pa.string()),
        pa.field("env", pa.string()),
        pa.field("seed", pa.int64()),
        pa.field("global_step", pa.int64()),
        pa.field("episode", pa.int64()),
        pa.field("return", pa.float64()),
        pa.field("length", pa.int64()),
        pa.field("eval", pa.bool_()),
        pa.field("wall_time", pa.float64()),
    ]
)

PART_PATTERN = re.compile(r"^part-(\d{5,})\.parquet$")
TEMP_PATTERN = re.compile(r"^\.part-(\d{5,})\.parquet\.tmp$")

LOG_STATE_FILE = "_log.json"
"""The state of a log folder (module docstring): ``{"state": "writing" | "complete" | "open",
"command", "pid", "host", "started_at", "finished_at", "parts": {name: rows}}``."""
LOG_STATES = ("writing", "complete", "open")

OBP_SCHEMA = pa.schema(
    [
        pa.field("slate_id", pa.int64()),
        pa.field("position", pa.int64()),
        pa.field("action", pa.int64()),
        pa.field("reward", pa.float64()),
        pa.field("pscore", pa.float64()),
        pa.field("pscore_item_position", pa.float64()),
        pa.field("pscore_cascade", pa.float64()),
    ]
)


def part_name(index: int) -> str:
    """File name of part ``index``: ``part-00000.parquet``."""
    return f"part-{index:05d}.parquet"


def _part_index(name: str) -> int:
    return int(PART_PATTERN.match(name).group(1))


def _temp_name(index: int) -> str:
    return f".{part_name(index)}.tmp"


def list_parts(directory: str | os.PathLike) -> list[str]:
    """Visible part file names in ``directory``, in part order (empty if none / missing)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = [
        (int(match.group(1)), name)
        for name in os.listdir(directory)
        if (match := PART_PATTERN.match(name))
    ]
    return [name for _, name in sorted(found)]


# ---------------------------------------------------------------------------- columns -> arrow


def _is_scalar(value: Any) -> bool:
    return value is None or isinstance(
        value, str | bytes | int | float | bool | np.generic | _dt.datetime | np.datetime64
    )


def _list_array(name: str, value: Any, field: pa.Field, rows: int) -> pa.Array:
    value_type = field.type.value_type
    if isinstance(value, np.ndarray) and value.ndim == 2 and value.dtype != object:
        # (rows, L): one flat buffer + regular offsets, no per-row python work
        width = value.shape[1]
        flat = pa.array(np.ascontiguousarray(value).reshape(-1), type=value_type)
        offsets = pa.array(np.arange(0, rows * width + 1, width, dtype=np.int32))
        return pa.ListArray.from_arrays(offsets, flat, type=field.type)
    if isinstance(value, np.ndarray) and value.ndim == 1 and value.dtype != object:
        raise LogError(
            f"decision log column {name!r} is a list column: pass a 2-D array (rows, length) "
            f"or a sequence of per-row arrays, got a 1-D array of shape {value.shape}"
        )
    # ragged fallback: a sequence of per-row arrays / lists / None
    items = [None if row is None else np.asarray(row).ravel().tolist() for row in value]
    return pa.array(items, type=field.type)


def _scalar_array(name: str, value: Any, field: pa.Field) -> pa.Array:
    if field.type == pa.timestamp("us"):
        array = np.asarray(value)
        if np.issubdtype(array.dtype, np.number):
            # float / int seconds since the Unix epoch
            micro = np.round(array.astype(np.float64) * 1e6).astype(np.int64)
            return pa.array(micro.astype("datetime64[us]"), type=field.type)
        if np.issubdtype(array.dtype, np.datetime64):
            return pa.array(array.astype("datetime64[us]"), type=field.type)
    if isinstance(value, np.ndarray) and value.ndim != 1:
        raise LogError(
            f"decision log column {name!r} holds one value per row: expected a 1-D array, "
            f"got shape {value.shape}"
        )
    return pa.array(value, type=field.type)


def _to_array(name: str, value: Any, field: pa.Field, rows: int) -> pa.Array:
    try:
        if isinstance(value, pa.ChunkedArray):
            value = value.combine_chunks()
        if isinstance(value, pa.Array):
            array = value if value.type == field.type else value.cast(field.type)
        elif _is_scalar(value):
            array = _broadcast(name, value, field, rows)
        elif pa.types.is_list(field.type):
            array = _list_array(name, value, field, rows)
        else:
            array = _scalar_array(name, value, field)
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError, OverflowError) as exc:
        raise LogError(
            f"decision log column {name!r}: cannot convert to {field.type}: {exc}".splitlines()[0]
        ) from None
    if len(array) != rows:
        raise LogError(f"decision log column {name!r} has {len(array)} rows, expected {rows}")
    return array


def _broadcast(name: str, value: Any, field: pa.Field, rows: int) -> pa.Array:
    if value is None:
        return pa.nulls(rows, type=field.type)
    if pa.types.is_list(field.type):
        raise LogError(f"decision log column {name!r} is a list column; a scalar cannot fill it")
    one = _scalar_array(
        name, np.asarray([value]) if field.type == pa.timestamp("us") else [value], field
    )
    return pa.repeat(one[0], rows) if rows else pa.array([], type=field.type)


def _batch_rows(columns: Mapping[str, Any]) -> int:
    for value in columns.values():
        if not _is_scalar(value):
            return len(value)
    raise LogError("decision log batch has no per-row column (only scalars); cannot tell its size")


def decision_batch(columns: Mapping[str, Any], schema: pa.Schema | None = None
                   ) -> pa.RecordBatch:
    """Convert a columnar batch (column -> array / list / scalar) to a DECISION_SCHEMA batch
    (or one of ``schema``, e.g. :data:`FEEDBACK_SCHEMA`).

    2-D numpy arrays become list columns through one flat buffer; scalars are broadcast;
    columns not given are null; ``timestamp`` accepts datetimes or seconds since the epoch.
    """
    schema = DECISION_SCHEMA if schema is None else schema
    unknown = [name for name in columns if schema.get_field_index(name) < 0]
    if unknown:
        raise LogError(
            f"{_log_kind(schema)} log has no column {unknown[0]!r} "
            f"(columns: {', '.join(schema.names)})"
        )
    rows = _batch_rows(columns)
    arrays = []
    for field in schema:
        if field.name in columns:
            arrays.append(_to_array(field.name, columns[field.name], field, rows))
        else:
            arrays.append(pa.nulls(rows, type=field.type))
    return pa.RecordBatch.from_arrays(arrays, schema=schema)


def _log_kind(schema: pa.Schema) -> str:
    return "feedback" if schema.equals(FEEDBACK_SCHEMA) else "decision"


# ---------------------------------------------------------------------------- decisions -> rows


def decision_rows(
    *,
    state: Any,
    run_id: Any,
    policy_version: Any,
    index_version: Any,
    episode_id: Any,
    step: Any,
    env_index: Any,
    timestamp: Any,
    epsilon: Any,
    query_noise: Any = 0.0,
    slate: Any = None,
    candidates: Any = None,
    candidate_scores: Any = None,
    slate_pscore: Any = None,
    pscore_item_position: Any = None,
    pscore_cascade: Any = None,
    clicks: Any = None,
    reward: Any = None,
    terminated: Any = None,
    truncated: Any = None,
    item_ids: np.ndarray | None = None,
    item_keys: Any = None,
    slate_keys: Any = None,
    candidate_keys: Any = None,
    request_id: Any = None,
    user_id: Any = None,
    session_id: Any = None,
    position: Any = None,
    rows: np.ndarray | None = None,
) -> dict[str, Any]:
    """The decision-log columns of a batch of B decisions (for :meth:`DecisionLogWriter.write`).

    The one place where a decision becomes a row: training, ``flair-rec collect`` and the
    server all build their rows here (docs/logs.md "Who writes what" says what each fills).

    Per-decision values are arrays over the B decisions (2-D ``(B, L)`` for list columns;
    ``state`` is flattened to ``(B, S)``) or sequences of B per-row values (ragged lists,
    the server's); a scalar (``run_id``, ``step``, ``epsilon``, ``timestamp``, ...) holds
    for every row; None leaves the column null. ``rows`` (indices into the B decisions)
    keeps only those. ``timestamp``: seconds since the epoch or ``datetime64``.

    ``item_ids`` given: ``slate`` and ``candidates`` are catalog positions, logged as
    ``item_ids[p]`` (``-1`` padding stays ``-1``), and ``item_keys`` (a
    :class:`flair_rec.item_keys.KeyMap` of a string-id catalog) gives ``slate_keys`` /
    ``candidate_keys`` from the same positions. Without ``item_ids`` they are item ids
    already and the keys are passed as ``slate_keys`` / ``candidate_keys``.
    """
    state = np.asarray(state, dtype=np.float32)
    state = state.reshape(len(state), -1)  # (B, S), e.g. MineWorld's grid flattened
    count = len(state) if rows is None else len(rows)

    def take(value: Any, dtype: Any = None) -> Any:
        """One column's value at ``rows``: arrays as ``dtype``, numeric scalars broadcast."""
        if value is None:
            return None
        if _is_scalar(value):
            return value if dtype is None else np.full(count, value, dtype=dtype)
        if isinstance(value, np.ndarray):
            value = value if dtype is None else value.astype(dtype, copy=False)
            return value if rows is None else value[rows]
        if rows is None:
            return value
        if isinstance(value, pa.Array):
            return value.take(pa.array(rows))
        return [value[i] for i in rows]

    if item_ids is None:  # item ids already (the server's), keys as given
        slate, candidates = take(slate), take(candidates)
        slate_keys, candidate_keys = take(slate_keys), take(candidate_keys)
    else:  # catalog positions -> their item ids (and keys, for a string-id catalog)
        if slate_keys is not None or candidate_keys is not None:
            raise ValueError("decision_rows: with item_ids the keys come from item_keys")
        slate, candidates = (None if x is None else take(_positions(x))
                             for x in (slate, candidates))
        if item_keys is not None:
            slate_keys = None if slate is None else item_keys.lists(slate)
            candidate_keys = None if candidates is None else item_keys.lists(candidates)
        ids = np.asarray(item_ids, dtype=np.int64)
        slate, candidates = (None if x is None else np.where(x >= 0, ids[np.maximum(x, 0)], -1)
                             for x in (slate, candidates))
    columns = {
        "run_id": take(run_id),
        "policy_version": take(policy_version),
        "index_version": take(index_version),
        "episode_id": take(episode_id, np.int64),
        "step": take(step, np.int32),
        "env_index": take(env_index, np.int32),
        "timestamp": take(timestamp),
        "state": take(state),
        "candidate_ids": candidates,
        "candidate_scores": take(candidate_scores, np.float32),
        "slate_ids": slate,
        "slate_pscore": take(slate_pscore, np.float64),
        "pscore_item_position": take(pscore_item_position, np.float64),
        "pscore_cascade": take(pscore_cascade, np.float64),
        "clicks": take(clicks, np.int8),
        "reward": take(reward, np.float64),
        "terminated": take(terminated, np.bool_),
        "truncated": take(truncated, np.bool_),
        "epsilon": take(epsilon, np.float32),
        "query_noise": take(query_noise, np.float32),
        "slate_keys": slate_keys,
        "candidate_keys": candidate_keys,
        "request_id": take(request_id),
        "user_id": take(user_id),
        "session_id": take(session_id),
        "position": take(position, np.int32),
    }
    return {name: value for name, value in columns.items() if value is not None}


def _positions(value: Any) -> np.ndarray:
    """Catalog positions as a ``(B, L)`` int64 array."""
    value = np.asarray(value, dtype=np.int64)
    return value.reshape(len(value), -1)


# ---------------------------------------------------------------------------- writer


class DecisionLogWriter:
    """Appends decision rows to a directory of Parquet parts.

    Rows are buffered and written as row groups of ``row_group_size`` rows; a part
    holds at most ``rows_per_part`` rows and becomes visible (renamed from its temp
    name) only when closed -- by rollover, :meth:`close_part` (checkpoints) or
    :meth:`close`. ``start_part=None`` continues after the highest existing part
    (resume); an explicit ``start_part`` refuses to overwrite an existing part.

    ``shared=True``: several writers (e.g. the worker processes of one server) append to
    the same directory. Each new part claims the lowest free index from its start by
    creating its temp file exclusively (``O_EXCL``), and skips indices whose temp or
    final file another writer holds, so parts never collide or overwrite each other.
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        rows_per_part: int = 100_000,
        row_group_size: int = 10_000,
        start_part: int | None = None,
        shared: bool = False,
        schema: pa.Schema | None = None,
    ) -> None:
        self.schema = DECISION_SCHEMA if schema is None else schema
        if rows_per_part < 1 or row_group_size < 1:
            raise LogError(
                f"rows_per_part and row_group_size must be >= 1, got {rows_per_part} and "
                f"{row_group_size}"
            )
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise LogError(f"{self.directory}: cannot create the decision log: {exc}") from None
        self.rows_per_part = int(rows_per_part)
        self.row_group_size = int(row_group_size)
        self.shared = bool(shared)
        existing = list_parts(self.directory)
        if start_part is None:
            start_part = _part_index(existing[-1]) + 1 if existing else 0
        self._next_index = int(start_part)
        # parts of the same log already on disk (a resumed run, a restarted server)
        self._earlier = [name for name in existing if _part_index(name) < self._next_index]
        self._parts: list[str] = []
        self._buffer: list[pa.RecordBatch] = []
        self._buffered = 0
        self._written = 0  # rows already in the open part's file
        self._writer: pq.ParquetWriter | None = None
        self._closed = False
        self._marked = False  # this writer has written its _log.json state
        self._started_at: str | None = None
        self._rows: dict[str, int] = {}  # rows of each part this writer closed

    # -- public -----------------------------------------------------------------------------
    @property
    def parts(self) -> list[str]:
        """Every closed part of the log, in order: the parts below ``start_part`` already in
        the directory when the writer opened, then those this writer closed. This is the list
        a checkpoint stores and :func:`prune_parts` keeps on resume."""
        return self._earlier + self._parts

    @property
    def written_parts(self) -> list[str]:
        """The parts closed by this writer only, in order."""
        return list(self._parts)

    @property
    def rows_pending(self) -> int:
        """Rows written to the open part (file or buffer) that are not visible yet."""
        return self._written + self._buffered

    def write(self, columns: Mapping[str, Any] | pa.RecordBatch | pa.Table) -> None:
        """Append a columnar batch (see :func:`decision_batch`)."""
        if self._closed:
            raise LogError(f"{self.directory}: decision log writer is closed")
        if isinstance(columns, pa.Table | pa.RecordBatch):
            unknown = [n for n in columns.schema.names if self.schema.get_field_index(n) < 0]
            if unknown:
                raise LogError(f"{_log_kind(self.schema)} log has no column {unknown[0]!r}")
        if isinstance(columns, pa.Table):
            batch = conform(columns, schema=self.schema).combine_chunks().to_batches()
            batch = batch[0] if batch else None
        elif isinstance(columns, pa.RecordBatch):
            batch = conform(pa.Table.from_batches([columns]),
                            schema=self.schema).combine_chunks().to_batches()
            batch = batch[0] if batch else None
        else:
            batch = decision_batch(columns, self.schema)
        if batch is None or batch.num_rows == 0:
            return
        offset = 0
        while offset < batch.num_rows:
            space = self.rows_per_part - self.rows_pending
            take = min(space, batch.num_rows - offset)
            self._buffer.append(batch.slice(offset, take))
            self._buffered += take
            offset += take
            while self._buffered >= self.row_group_size:
                self._flush(self.row_group_size)
            if self.rows_pending >= self.rows_per_part:
                self.close_part()

    def close_part(self) -> str | None:
        """Flush and make the open part visible; returns its name (None if it had no rows)."""
        if self._buffered:
            self._flush(self._buffered)
        if self._writer is None:
            return None
        index = self._next_index
        temp = self.directory / _temp_name(index)
        try:
            self._writer.close()
            self._writer = None
            replace_synced(temp, self.directory / part_name(index))
        except OSError as exc:
            raise (write_error(exc, self.directory / part_name(index), temp) or exc) from None
        self._rows[part_name(index)] = self._written
        self._parts.append(part_name(index))
        self._next_index += 1
        self._written = 0
        return part_name(index)

    def abort_part(self) -> int:
        """Discard the open part after a failed write (e.g. a full disk): close its file,
        delete it and forget its rows. Returns how many rows were dropped."""
        dropped = self.rows_pending
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception:  # noqa: BLE001 - the part is dropped either way
                pass
            self._writer = None
        try:
            (self.directory / _temp_name(self._next_index)).unlink(missing_ok=True)
        except OSError:
            self._next_index += 1  # could not free it: never reuse that index
        self._buffer, self._buffered, self._written = [], 0, 0
        return dropped

    def close(self, *, complete: bool = True) -> None:
        """Close the open part (if any); further writes are refused. ``complete``: the log
        is whole, mark it ``complete`` in ``_log.json`` (a writer that wrote nothing into a
        folder not marked ``writing`` leaves the folder's state as it is; a shared writer
        never marks a log complete: other writers may still append)."""
        if self._closed:
            return
        self.close_part()
        self._closed = True
        if complete and not self.shared and (
                self._marked or (read_log_state(self.directory) or {}).get("state")
                == "writing"):
            self._mark("complete")

    def __enter__(self) -> DecisionLogWriter:
        return self

    def __exit__(self, exc_type: type | None, *exc_info: object) -> None:
        # an exception: the rows so far become visible, but the log is not complete
        self.close(complete=exc_type is None)

    # -- internal ---------------------------------------------------------------------------
    def _flush(self, rows: int) -> None:
        table = pa.Table.from_batches(self._buffer, schema=self.schema)
        if not self._marked:  # before any part of this writer can become visible
            self._mark("open" if self.shared else "writing")
        if self._writer is None:
            if self.shared:
                self._claim_index()
            else:
                final = self.directory / part_name(self._next_index)
                if final.exists():
                    raise LogError(f"{final}: part already exists; refusing to overwrite it")
        try:
            if self._writer is None:
                self._writer = pq.ParquetWriter(
                    self.directory / _temp_name(self._next_index), self.schema
                )
            self._writer.write_table(table.slice(0, rows), row_group_size=rows)
        except OSError as exc:
            final = self.directory / part_name(self._next_index)
            raise (write_error(exc, final, self.directory / _temp_name(self._next_index))
                   or exc) from None
        rest = table.slice(rows)
        self._buffer = rest.to_batches() if rest.num_rows else []
        self._buffered = rest.num_rows
        self._written += rows


    def _mark(self, state: str) -> None:
        """Write the folder's ``_log.json`` (atomically) in ``state``."""
        now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        record: dict[str, Any] = {"state": state, "command": _command_line(),
                                  "pid": os.getpid(), "host": os.uname().nodename,
                                  "started_at": self._started_at or now,
                                  "finished_at": now if state == "complete" else None}
        self._started_at = record["started_at"]
        if state == "complete":
            parts = {}
            for name in self.parts:
                parts[name] = self._rows.get(name)
                if parts[name] is None:  # a part of an earlier writer (a resumed run)
                    parts[name] = pq.read_metadata(self.directory / name).num_rows
            record["parts"] = parts
        atomic_write_json(self.directory / LOG_STATE_FILE, record)
        self._marked = True

    def _claim_index(self) -> None:
        """Shared mode: make ``_next_index`` an index no other writer holds or has closed."""
        while True:
            temp = self.directory / _temp_name(self._next_index)
            try:
                os.close(os.open(temp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
            except FileExistsError:  # another writer's open part
                self._next_index += 1
                continue
            # Checked after the claim: a writer that closed this index renamed its temp away.
            if (self.directory / part_name(self._next_index)).exists():
                temp.unlink()
                self._next_index += 1
                continue
            return


def _command_line() -> str:
    """The command that writes the log, as a user typed it (``flair-rec logs join ...``)."""
    program = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python"
    if program in ("flair-rec", "main.py", "__main__.py"):
        program = "flair-rec"
    return " ".join([program, *sys.argv[1:]])[:300]


def read_log_state(directory: str | os.PathLike) -> dict[str, Any] | None:
    """The folder's ``_log.json`` (None when it has none: a log written before the file
    existed, or by another tool); LogError when it cannot be read."""
    path = Path(directory) / LOG_STATE_FILE
    if not path.exists():
        return None
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise LogError(f"{path}: cannot be read as the log's state "
                       f"({type(exc).__name__})") from None
    if not isinstance(state, dict) or state.get("state") not in LOG_STATES or (
            state["state"] == "complete" and not isinstance(state.get("parts"), dict)):
        raise LogError(f"{path}: not a log state record (field 'state' must be one of "
                       f"{', '.join(LOG_STATES)}; a complete log lists its 'parts')")
    return state


def _check_state(directory: Path, kind: str, parts: list[str],
                 allow_incomplete: bool) -> dict[str, Any] | None:
    """Refuse a log its writer did not finish, or a finished one whose parts changed."""
    state = read_log_state(directory)
    if state is None or state["state"] == "open" or allow_incomplete:
        return state
    if state["state"] == "writing":
        pid = state.get("pid")
        alive = (state.get("host") == os.uname().nodename and isinstance(pid, int)
                 and process_alive(pid))
        what = "is still writing it" if alive else "did not finish it (killed?)"
        raise LogError(f"{directory}: incomplete {kind} log: its writer "
                       f"({str(state.get('command') or '?')[:120]}, process {pid}, started "
                       f"{state.get('started_at')}) {what}; {LOG_STATE_FILE} says 'writing'. "
                       f"Re-run the command into a new folder (a training run's log: "
                       f"flair-rec train --resume finishes it)")
    listed = state["parts"]
    missing = [name for name in listed if name not in parts]
    extra = [name for name in parts if name not in listed]
    if missing or extra:
        name, why = ((missing[0], "is listed in it but missing") if missing
                     else (extra[0], "is not listed in it (added after the log was finished?)"))
        raise LogError(f"{directory}: {kind} log does not match its {LOG_STATE_FILE}: part "
                       f"{name} {why}")
    return state


def prune_parts(directory: str | os.PathLike, keep: Iterable[str]) -> None:
    """Delete visible parts not in ``keep`` and every stray temp part (resume after a crash)."""
    directory = Path(directory)
    if not directory.is_dir():
        return
    keep = set(keep)
    for name in os.listdir(directory):
        if (PART_PATTERN.match(name) and name not in keep) or TEMP_PATTERN.match(name):
            (directory / name).unlink()


# ---------------------------------------------------------------------------- readers


def conform(table: pa.Table, names: Sequence[str] | None = None,
            schema: pa.Schema | None = None) -> pa.Table:
    """``table`` with the columns ``names`` (default: all of DECISION_SCHEMA) in schema order and
    types; an :data:`OPTIONAL_COLUMNS` column it lacks is added as nulls (older parts)."""
    schema = DECISION_SCHEMA if schema is None else schema
    names = list(schema.names if names is None else names)
    arrays, fields = [], []
    for name in names:
        field = schema.field(name)
        if table.schema.get_field_index(name) >= 0:
            column = table.column(name)
            arrays.append(column if column.type == field.type else column.cast(field.type))
        elif name in OPTIONAL_COLUMNS and schema is DECISION_SCHEMA:
            arrays.append(pa.nulls(table.num_rows, type=field.type))
        else:
            raise LogError(f"decision log column {name!r} is missing")
        fields.append(field)
    return pa.Table.from_arrays(arrays, schema=pa.schema(fields))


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


# ---------------------------------------------------------------------------- episode log


class EpisodeLog:
    """``episodes.parquet``: one row per finished episode, rewritten atomically on flush.

    An existing file is loaded on construction (so a resumed run appends to it);
    :meth:`truncate` drops rows after a global step (rows logged after the
    checkpoint a run resumes from).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._table = EPISODE_SCHEMA.empty_table()
        if self.path.exists():
            try:
                table = pq.read_table(self.path)
            except (pa.ArrowInvalid, OSError) as exc:
                raise LogError(
                    f"{self.path}: not a readable episode log: {exc}".splitlines()[0]
                ) from None
            missing = [name for name in EPISODE_SCHEMA.names if name not in table.column_names]
            if missing:
                raise LogError(f"{self.path}: episode log column {missing[0]!r} is missing")
            try:
                self._table = table.select(EPISODE_SCHEMA.names).cast(EPISODE_SCHEMA)
            except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
                raise LogError(f"{self.path}: episode log has wrong column types: {exc}") from None

    def append(self, rows: Sequence[Mapping[str, Any]]) -> None:
        """Add episode rows (dicts keyed by EPISODE_SCHEMA names; missing keys are null)."""
        if not rows:
            return
        for row in rows:
            unknown = [key for key in row if EPISODE_SCHEMA.get_field_index(key) < 0]
            if unknown:
                raise LogError(f"{self.path}: episode log has no column {unknown[0]!r}")
        try:
            table = pa.Table.from_pylist([dict(row) for row in rows], schema=EPISODE_SCHEMA)
        except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
            raise LogError(f"{self.path}: bad episode row: {exc}".splitlines()[0]) from None
        self._table = pa.concat_tables([self._table, table])

    def truncate(self, global_step: int) -> None:
        """Drop rows with ``global_step`` greater than the given step."""
        steps = pc.fill_null(self._table.column("global_step"), 0)
        self._table = self._table.filter(pc.less_equal(steps, int(global_step)))

    def flush(self) -> None:
        """Rewrite the file atomically with every row held."""
        with atomic_path(self.path) as temp:
            pq.write_table(self._table, temp)

    def read(self) -> pa.Table:
        """All rows held (flushed or not)."""
        return self._table

    def __len__(self) -> int:
        return self._table.num_rows
