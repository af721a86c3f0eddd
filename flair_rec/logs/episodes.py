"""The episode log ``episodes.parquet``: one row per finished episode, rewritten atomically."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from flair_rec.errors import LogError
from flair_rec.logs.schemas import EPISODE_SCHEMA
from flair_rec.utils import (
    atomic_path,
)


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
