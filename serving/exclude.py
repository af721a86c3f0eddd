"""A request's ``exclude`` lists -> the bundle ids to exclude, per row (numpy only).

``exclude`` speaks the catalog's own ids: exact int64 integers (never read through
float64, which cannot tell ids apart above 2^53), or the strings of a string-id catalog.
One flat list applies to every row; a list of lists gives one per row. Ids the catalog
does not hold (an item retired by ``bundle update``) are ignored and counted, or refused
with ``strict``. Errors are ``UsageError`` naming the row.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from flair_rec.errors import UsageError
from flair_rec.id_map import IdMap
from flair_rec.item_keys import KeyMap

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


def exclusions(exclude, batch: int, *, id_map: IdMap, item_keys: KeyMap | None,
               strict: bool) -> tuple[list[np.ndarray] | None, np.ndarray]:
    """``exclude`` of a request of ``batch`` rows -> (per row the distinct bundle ids the
    catalog holds, or None for no exclusions; per row the count of ids it does not hold)."""
    unknown = np.zeros(batch, dtype=np.int64)
    if exclude is None:
        return None, unknown
    rows = list(exclude) if not isinstance(exclude, np.ndarray) else exclude
    if len(rows) == 0:
        return None, unknown
    nested = isinstance(rows[0], (Sequence, np.ndarray)) and not isinstance(rows[0], str)
    if not nested:
        rows = [rows] * batch
    if len(rows) != batch:
        raise UsageError(f"exclude has {len(rows)} rows, states have {batch}")
    known = []
    for i, row in enumerate(rows):
        ids, missing = _row_ids(row, i, id_map=id_map, item_keys=item_keys, strict=strict)
        known.append(ids)
        unknown[i] = missing
    return known, unknown


def _row_ids(row, i: int, *, id_map: IdMap, item_keys: KeyMap | None,
             strict: bool) -> tuple[np.ndarray, int]:
    """One ``exclude`` row -> (the distinct bundle ids of it the catalog holds, how many
    distinct ids it names that the catalog does not hold)."""
    items = row.tolist() if isinstance(row, np.ndarray) else list(row)
    strings = [item for item in items if isinstance(item, str)]
    if strings and item_keys is None:
        raise UsageError(f"exclude row {i}: {strings[0]!r} is not an item id (this "
                         f"catalog's ids are integers)"[:300])
    if item_keys is not None and items:
        if len(strings) != len(items):
            bad = next(item for item in items if not isinstance(item, str))
            raise UsageError(f"exclude row {i}: {bad!r} is not an item id of this catalog "
                             f"(its ids are strings)"[:300])
        names = set(strings)
        held = [key for key in names if key in item_keys]
        if strict and len(held) != len(names):
            item_keys.positions(sorted(names - set(held)), what=f"exclude row {i}: item")
        return np.unique(id_map.item_ids[item_keys.positions(held)]), len(names) - len(held)
    ids = np.unique(int64_ids(row, i))
    inside = id_map.contains(ids)
    if inside.all():
        return ids, 0
    if strict:
        raise UsageError(f"exclude row {i}: {int(ids[~inside][0])} is not an item id of "
                         f"this catalog")
    return ids[inside], int((~inside).sum())


def int64_ids(row, i: int) -> np.ndarray:
    """One row of ``exclude`` as exact int64 ids (UsageError naming the row otherwise).

    Python ints and integer arrays are taken as they are; floats only when they are
    integers that float64 holds exactly (|x| <= 2^53): above that, a float cannot say
    which id it means.
    """
    if isinstance(row, np.ndarray) and row.dtype.kind in "iu":
        values = row
    elif isinstance(row, list) and all(type(item) is int for item in row):  # JSON's ints
        try:
            values = np.array(row, dtype=np.int64)
        except OverflowError:  # outside int64: the item-by-item path names the id
            values = np.asarray([_int64_id(item, i) for item in row], dtype=np.int64)
    else:
        items = list(row) if not isinstance(row, np.ndarray) else row.tolist()
        values = np.asarray([_int64_id(item, i) for item in items], dtype=np.int64)
    if values.ndim != 1:
        raise UsageError(f"exclude row {i} must be a flat list of integer item ids")
    if values.dtype == np.uint64 and len(values) and values.max() > INT64_MAX:
        raise UsageError(f"exclude row {i}: {int(values.max())} is outside int64")
    return values.astype(np.int64, copy=False)


def _int64_id(item, i: int) -> int:
    if isinstance(item, bool) or not isinstance(item, int | float | np.integer | np.floating):
        raise UsageError(f"exclude row {i} must be a flat list of integer item ids, "
                         f"got {item!r}"[:200])
    if isinstance(item, float | np.floating):
        if not (np.isfinite(item) and float(item).is_integer() and abs(item) <= 2**53):
            raise UsageError(f"exclude row {i}: {item!r} is not an integer item id "
                             "(give ids as integers; floats are exact only to 2^53)")
        item = int(item)
    if not INT64_MIN <= int(item) <= INT64_MAX:
        raise UsageError(f"exclude row {i}: {int(item)} is outside int64")
    return int(item)
