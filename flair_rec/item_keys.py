"""String item ids ("keys") of a catalog whose ``item_id`` column holds strings.

A string-id catalog maps its ids to dense int64 ids ``0..N-1`` in row order (the faiss
ids and the ``slate_ids`` / ``candidate_ids`` of decision logs); the strings themselves
are the catalog's own ids, the ones users see. They travel as ``item_keys.parquet``
(one string column ``item_key``; row ``p`` is the key of ``item_ids[p]``) in run folders
and bundles, and as the ``slate_keys`` / ``candidate_keys`` columns of decision logs
(docs/logs.md "Item ids").

numpy and pyarrow only (serving reads it).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pyarrow as pa

from flair_rec.errors import FlairError, UsageError

ITEM_KEYS_FILE = "item_keys.parquet"
KEY_COLUMN = "item_key"


def write_item_keys(path: str | os.PathLike, keys: Iterable[str]) -> None:
    """Write ``keys`` (row ``p`` = key of item position ``p``) atomically as Parquet."""
    import pyarrow.parquet as pq

    from flair_rec.utils import atomic_path

    table = pa.table({KEY_COLUMN: pa.array(list(keys), type=pa.string())})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def read_item_keys(path: str | os.PathLike, num_items: int,
                   error: type[FlairError] = FlairError) -> np.ndarray:
    """``(N,)`` object array of the keys in ``path``; ``error`` naming the file when it is not
    a key table of ``num_items`` unique, non-null strings."""
    import pyarrow.parquet as pq

    path = Path(path)
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise error(f"{path}: not a readable Parquet file ({str(exc).splitlines()[0]})"
                    ) from None
    if KEY_COLUMN not in table.column_names:
        raise error(f"{path}: missing column {KEY_COLUMN!r}")
    column = table.column(KEY_COLUMN).combine_chunks()
    if not pa.types.is_string(column.type) or table.num_rows != num_items:
        raise error(f"{path}: expected {num_items} string keys, got {table.num_rows} of "
                    f"type {column.type}")
    if column.null_count:
        raise error(f"{path}: column {KEY_COLUMN!r} has {column.null_count} null keys")
    keys = np.asarray(column.to_pylist(), dtype=object)
    if len(set(keys.tolist())) != len(keys):
        raise error(f"{path}: the keys are not unique")
    return keys


class KeyMap:
    """Both directions between item positions and string keys."""

    def __init__(self, keys: np.ndarray) -> None:
        self.keys = np.asarray(keys, dtype=object)  # (N,)
        self.arrow = pa.array(self.keys.tolist(), type=pa.string())
        self._position = {key: p for p, key in enumerate(self.keys.tolist())}

    def __len__(self) -> int:
        return len(self.keys)

    def __contains__(self, key: object) -> bool:
        return isinstance(key, str) and key in self._position

    def positions(self, keys: Iterable[object], what: str = "item") -> np.ndarray:
        """Keys -> positions (int64); UsageError naming the first key not in the catalog."""
        out = []
        for key in keys:
            position = self._position.get(key) if isinstance(key, str) else None
            if position is None:
                raise UsageError(f"{what} {key!r} is not an item id of this catalog (its ids "
                                 f"are strings such as {self.keys[0]!r})"[:300])
            out.append(position)
        return np.asarray(out, dtype=np.int64)

    def lists(self, positions: np.ndarray) -> pa.ListArray:
        """``(B, L)`` positions (``-1`` = none) -> a list<string> array of their keys, the
        ``-1`` entries null (a decision log's ``slate_keys`` / ``candidate_keys``)."""
        positions = np.asarray(positions, dtype=np.int64)
        rows, width = positions.shape
        flat = positions.reshape(-1)
        indices = pa.array(np.maximum(flat, 0), mask=flat < 0)
        values = self.arrow.take(indices)
        offsets = pa.array(np.arange(0, rows * width + 1, width, dtype=np.int32))
        return pa.ListArray.from_arrays(offsets, values, type=pa.list_(pa.string()))

    def ragged_lists(self, rows: Iterable[np.ndarray]) -> pa.ListArray:
        """Rows of positions of different lengths -> list<string> of their keys."""
        rows = [np.asarray(row, dtype=np.int64) for row in rows]
        lengths = np.asarray([len(row) for row in rows], dtype=np.int32)
        offsets = pa.array(np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32))
        flat = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        values = self.arrow.take(pa.array(np.maximum(flat, 0), mask=flat < 0))
        return pa.ListArray.from_arrays(offsets, values, type=pa.list_(pa.string()))
