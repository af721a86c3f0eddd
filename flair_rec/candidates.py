"""The candidate rule: how the index's answers to an actor's queries become a candidate list.

One rule, numpy in and numpy out, used wherever candidates are made: training and the
run-folder OPE target (``flair_rec.agents.retriever.CandidateRetriever``) and serving and
the bundle OPE target (``flair_rec.serving.recommender.Recommender``). So a decision logged
in training and the same decision served from the exported bundle list the same candidates.

The rule (docs/propensities.md "Candidates"):

* An actor emits ``q`` queries; each contributes ``per_query`` candidates (1 for FLAIR,
  k for the k-NN baselines), query ``j`` filling columns ``j * per_query ...
  (j + 1) * per_query - 1``, so a column stays tied to the query (and the actor) that
  produced it.
* A query's candidates are its nearest *usable* neighbours in index order: never an
  excluded id, and -- when ``distinct`` -- never an id an earlier query already took.
* ``distinct`` is what a slate of ``m > 1`` items needs (``m`` different items); for
  ``m = 1`` two queries may retrieve the same item and both columns keep it (the selection
  picks one item either way, and the cascade's critics see each actor's own item).
* A column its query cannot fill (the fetched neighbours ran out) is ``-1``.

:func:`fetch_size` is how many neighbours to ask the index for so that, whatever the
exclusions and earlier queries take, every query can fill its columns.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def fetch_size(per_query: int, num_queries: int, *, distinct: bool, num_excluded: int = 0,
               num_items: int) -> int:
    """Neighbours to fetch per query: enough for every query to fill ``per_query`` columns
    after ``num_excluded`` exclusions and (``distinct``) the earlier queries' candidates."""
    taken_by_others = per_query * (num_queries - 1) if distinct else 0
    return max(1, min(per_query + taken_by_others + num_excluded, num_items))


def candidates(neighbours: np.ndarray, *, per_query: int, distinct: bool,
               exclude: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """``(B, q, fetch)`` neighbour ids, nearest first, ``-1`` = none -> ``(B, q * per_query)``
    int64 candidate ids by the rule above; ``exclude``: per-row arrays of ids never to use."""
    neighbours = np.asarray(neighbours, dtype=np.int64)
    batch, q, fetch = neighbours.shape
    if not distinct and exclude is None and fetch == per_query:
        return neighbours.reshape(batch, q * per_query)  # every neighbour is a candidate
    usable = neighbours >= 0  # (B, q, fetch)
    if exclude is not None:
        for b, row in enumerate(exclude):
            if len(row):
                usable[b] &= ~_isin(neighbours[b], row)
    out = np.full((batch, q * per_query), -1, dtype=np.int64)
    if not distinct:  # the queries do not interact: all of them at once
        rank = np.cumsum(usable, axis=2) - 1  # rank among the query's free neighbours
        take = usable & (rank < per_query)
        rows, queries, _ = np.nonzero(take)
        out[rows, queries * per_query + rank[take]] = neighbours[take]
        return out
    for j in range(q):  # distinct: in query order; q is small, vectorised over the batch
        free = usable[:, j, :]  # (B, fetch)
        if j:
            taken = out[:, : j * per_query]  # (B, j * per_query) earlier queries' candidates
            free = free & ~(neighbours[:, j, :, None] == taken[:, None, :]).any(axis=2)
        rank = np.cumsum(free, axis=1) - 1  # rank among the query's free neighbours
        take = free & (rank < per_query)
        rows, _ = np.nonzero(take)
        out[rows, j * per_query + rank[take]] = neighbours[:, j, :][take]
    return out


_BROADCAST_LIMIT = 4096
"""Up to this many ``(neighbour, excluded id)`` pairs a row's exclusions are one broadcast
comparison: a request's few ``exclude`` ids cost ~15 us so, against ~100 us in ``np.isin``."""


def _isin(values: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """``np.isin(values, ids)``."""
    if values.size * len(ids) <= _BROADCAST_LIMIT:
        return (values[..., None] == ids).any(axis=-1)
    return np.isin(values, ids)
