""":class:`DecisionLogWriter`: parts written as hidden temp files and renamed when closed, and the
log's state file ``_log.json`` (``writing`` / ``complete`` / ``open``)."""

from __future__ import annotations

import datetime as _dt
import os
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from flair_rec.errors import LogError
from flair_rec.logs.rows import _log_kind, conform, decision_batch
from flair_rec.logs.schemas import (
    DECISION_SCHEMA,
    LOG_STATE_FILE,
    PART_PATTERN,
    TEMP_PATTERN,
    _part_index,
    _temp_name,
    list_parts,
    part_name,
    read_log_state,
)
from flair_rec.utils import (
    atomic_write_json,
    replace_synced,
    write_error,
)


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


def prune_parts(directory: str | os.PathLike, keep: Iterable[str]) -> None:
    """Delete visible parts not in ``keep`` and every stray temp part (resume after a crash)."""
    directory = Path(directory)
    if not directory.is_dir():
        return
    keep = set(keep)
    for name in os.listdir(directory):
        if (PART_PATTERN.match(name) and name not in keep) or TEMP_PATTERN.match(name):
            (directory / name).unlink()
