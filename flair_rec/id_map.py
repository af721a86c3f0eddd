"""Item ids <-> catalog positions: the one lookup used where ids meet positions.

Inside the package an item is a catalog *position* ``p`` (row ``p`` of the
representations, the action index of envs and agents); its id ``item_ids[p]`` (int64,
the faiss id) is what files, bundles, decision logs and users speak. Ids are turned into
positions at those edges only -- reading a catalog, answering a request, evaluating a
logged slate, exporting a log -- and every one of them asks an :class:`IdMap`. (String
ids map to positions through :class:`flair_rec.item_keys.KeyMap`.)

numpy only.
"""

from __future__ import annotations

import numpy as np


class IdMap:
    """Both directions between the ``(N,)`` unique int64 ``item_ids`` and positions.

    Ids ``0..N-1`` in order are their own positions (no lookup at all); other ids are
    found by binary search in a sorted copy, made on first use.
    """

    def __init__(self, item_ids: np.ndarray) -> None:
        self.item_ids = np.ascontiguousarray(item_ids, dtype=np.int64)  # (N,)
        self.identity = bool(np.array_equal(self.item_ids, np.arange(len(self.item_ids))))
        self._order: np.ndarray | None = None  # (N,) positions in id order
        self._sorted: np.ndarray | None = None  # (N,) the ids, sorted

    def __len__(self) -> int:
        return len(self.item_ids)

    def _sorted_ids(self) -> np.ndarray:
        if self._sorted is None:
            self._order = np.argsort(self.item_ids, kind="stable")
            self._sorted = self.item_ids[self._order]
        return self._sorted

    def _search(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(where, known)``: each id's place in the sorted ids (clipped) and whether it is
        there. Same shape as ``ids``."""
        sorted_ids = self._sorted_ids()
        where = np.minimum(np.searchsorted(sorted_ids, ids), len(self.item_ids) - 1)
        return where, sorted_ids[where] == ids

    def find(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ids (any shape) -> ``(positions, known)``: ``-1`` where an id is not an item."""
        ids = np.asarray(ids, dtype=np.int64)
        if self.identity:
            known = (ids >= 0) & (ids < len(self.item_ids))
            return np.where(known, ids, -1), known
        where, known = self._search(ids)
        return np.where(known, self._order[where], -1), known

    def contains(self, ids: np.ndarray) -> np.ndarray:
        """Whether each id (any shape) is an item. Same shape, bool."""
        if self.identity:
            return (ids >= 0) & (ids < len(self.item_ids))
        return self._search(ids)[1]

    def known_positions(self, ids: np.ndarray) -> np.ndarray:
        """Positions of ids that are all items (unchecked: the serving hot path); the
        ids themselves when they are ``0..N-1``."""
        if self.identity:
            return ids
        where = np.searchsorted(self._sorted_ids(), ids)
        return self._order[where]

    def ids(self, positions: np.ndarray) -> np.ndarray:
        """Positions (any shape, ``-1`` = none) -> their int64 ids, ``-1`` kept."""
        positions = np.asarray(positions, dtype=np.int64)
        if self.identity:
            return positions
        none = positions < 0
        if not none.any():
            return self.item_ids[positions]
        return np.where(none, -1, self.item_ids[np.where(none, 0, positions)])
