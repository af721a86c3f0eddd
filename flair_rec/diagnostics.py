"""Retrieval diagnostics: where a retrieval agent loses value, measured at evaluation.

In a simulator that knows every item's expected reward (RecSim's ``item_values``), an
evaluation decision can be taken apart:

* **retrieval** -- is a good item among the candidates? The true value of the best
  candidate relative to the best item of the catalog (``best_candidate_ratio``), that
  candidate's rank in the catalog (``best_candidate_rank``, 1 = the best item) and the
  share of decisions whose candidates hold one of the catalog's top 10 items
  (``top10_share``);
* **selection** -- does the selection Q pick the best of its candidates
  (``selection_hit_rate``)?
* **the teacher** -- the true value of the selection Q's arg-max over the *whole* catalog
  relative to the best item (``teacher_ratio``): what a perfect retriever serving this
  selection Q would get. Retrieval cannot beat its teacher;
* **collapse** -- distinct candidate items per 1 000 decisions (``distinct_per_1000``) and
  the spread of the queries across states (``query_spread``: the mean over query slots and
  dimensions of the std across decisions, in units of the query range). Queries that do
  not depend on the state show as a spread near 0 and few distinct items.

``RetrievalDiagnostics`` accumulates numpy arrays only; the per-decision cost is one
``(B, N)`` value scan of the simulator (and one catalog scoring for the teacher, cheap for
a two-tower selection Q), paid at evaluation time only. Over large catalogs only the first
``max(1, VALUES_PER_CALL // N)`` rows of each call are taken apart (all 16 rows of an
evaluation step up to 25 000 items, 4 at 100 000, 1 at 1 000 000): a fixed subsample of the
evaluation's decisions (the first sub-envs'), so the cost of an evaluation stays bounded --
at 100 000 items the whole scan was 9 CPU-s an evaluation, 13% of the training between two.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

VALUES_PER_CALL = 400_000
"""Item values one ``observe`` call computes at most (rows x catalog size)."""

DIAGNOSTIC_KEYS = ("best_candidate_ratio", "best_candidate_rank", "top10_share",
                   "selection_hit_rate", "teacher_ratio", "distinct_per_1000", "query_spread")


def item_value_function(env: Any) -> Callable[[np.ndarray], np.ndarray] | None:
    """``states (B, S) -> (B, N)`` expected reward of every item, when the env declares it
    (``flair_rec.envs.capabilities``: RecSim's item values)."""
    from flair_rec.envs.capabilities import capabilities

    return capabilities(env).item_values()


class RetrievalDiagnostics:
    """Accumulates evaluation decisions; ``summary()`` gives the figures of the module doc."""

    def __init__(self, item_values: Callable[[np.ndarray], np.ndarray],
                 query_low: np.ndarray | None = None, query_high: np.ndarray | None = None,
                 teacher: Callable[[np.ndarray], np.ndarray] | None = None,
                 num_items: int | None = None) -> None:
        self.item_values = item_values
        self.num_items = num_items  # bounds the rows per call (VALUES_PER_CALL); None: all
        self.teacher = teacher
        self.range = None if query_low is None or query_high is None else (
            np.maximum(np.asarray(query_high) - np.asarray(query_low), 1e-12))
        self.ratios: list[np.ndarray] = []
        self.ranks: list[np.ndarray] = []
        self.top10: list[np.ndarray] = []
        self.hits: list[np.ndarray] = []
        self.teacher_ratios: list[np.ndarray] = []
        self.candidates: list[np.ndarray] = []
        self.queries: list[np.ndarray] = []

    def observe(self, states: np.ndarray, candidate_ids: np.ndarray | None,
                candidate_scores: np.ndarray | None, queries: np.ndarray | None,
                active: np.ndarray | None = None) -> None:
        """One batch of greedy decisions: states ``(B, S)``, candidates ``(B, k)`` positions
        (-1 = padding), their selection scores ``(B, k)``, queries ``(B, q, D)``; ``active``
        ``(B,)`` masks the rows that count."""
        if candidate_ids is None:
            return
        keep = np.ones(len(states), dtype=bool) if active is None else np.asarray(active, bool)
        if not keep.any():
            return
        if self.num_items is not None:  # the first rows that fit the value budget
            budget = max(1, VALUES_PER_CALL // max(self.num_items, 1))
            keep = keep & (np.cumsum(keep) <= budget)
        states = np.asarray(states)[keep].reshape(int(keep.sum()), -1)
        ids = np.asarray(candidate_ids, dtype=np.int64)[keep]  # (b, k)
        values = np.asarray(self.item_values(states), dtype=np.float64)  # (b, N)
        rows = np.arange(len(ids))[:, None]
        valid = ids >= 0
        cand_values = np.where(valid, values[rows, np.maximum(ids, 0)], -np.inf)  # (b, k)
        best_value = values.max(axis=1)  # (b,)
        best_candidate = cand_values.max(axis=1)
        self.ratios.append(best_candidate / np.maximum(best_value, 1e-12))
        # rank 1 = the catalog's best item; ties count in the candidate's favour
        self.ranks.append(1 + (values > best_candidate[:, None]).sum(axis=1))
        top10 = np.argpartition(-values, min(10, values.shape[1] - 1), axis=1)[:, :10]
        self.top10.append((ids[:, :, None] == top10[:, None, :]).any(axis=(1, 2)))
        if candidate_scores is not None:
            scores = np.where(valid, np.asarray(candidate_scores, dtype=np.float64)[keep],
                              -np.inf)
            picked = cand_values[np.arange(len(ids)), scores.argmax(axis=1)]
            self.hits.append(picked >= best_candidate)
        if self.teacher is not None:
            choice = np.asarray(self.teacher(states), dtype=np.int64)  # (b,)
            self.teacher_ratios.append(values[np.arange(len(ids)), choice]
                                       / np.maximum(best_value, 1e-12))
        self.candidates.append(ids)
        if queries is not None:
            self.queries.append(np.asarray(queries, dtype=np.float64)[keep])

    def summary(self) -> dict[str, float | None]:
        """The figures (None where nothing was observed)."""
        def mean(parts: list[np.ndarray]) -> float | None:
            return float(np.mean(np.concatenate(parts))) if parts else None

        out: dict[str, float | None] = {
            "best_candidate_ratio": mean(self.ratios),
            "best_candidate_rank": (float(np.median(np.concatenate(self.ranks)))
                                    if self.ranks else None),
            "top10_share": mean(self.top10),
            "selection_hit_rate": mean(self.hits),
            "teacher_ratio": mean(self.teacher_ratios),
            "distinct_per_1000": None,
            "query_spread": None,
        }
        if self.candidates:
            ids = np.concatenate(self.candidates)  # (n, k)
            # distinct items per block of 1 000 decisions (a shorter run: scaled to 1 000)
            blocks = [ids[i:i + 1000] for i in range(0, len(ids), 1000)]
            counts = [len(np.unique(b[b >= 0])) * 1000.0 / len(b) for b in blocks
                      if len(b) >= min(1000, len(ids))]
            out["distinct_per_1000"] = float(np.mean(counts)) if counts else None
        if self.queries and self.range is not None:
            q = np.concatenate(self.queries)  # (n, q, D)
            out["query_spread"] = float((q.std(axis=0) / self.range).mean())
        return out
