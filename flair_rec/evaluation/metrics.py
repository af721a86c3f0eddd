"""Ranking metrics of a target policy against the logged clicks, accumulated per batch.

* ``hit_rate``: over logged decisions with a click, the fraction whose clicked item is in
  the target's slate (the target's top m; hit rate@m).
* ``ndcg``: over the same decisions, ``1 / log2(2 + rank)`` of the clicked item in the
  target's ranked candidate list (rank 0 = best), 0 when the target does not retrieve it
  (NDCG@k with one relevant item, so the ideal DCG is 1).
* ``coverage``: distinct items in the target's slates / catalog size.
* ``intra_list_diversity``: mean pairwise Euclidean distance between the representations
  of the items in the target's list -- its slate when m > 1, its candidate list when
  m = 1 (a single item has no pairs); estimated on the first ``DIVERSITY_ROWS`` decisions
  of every batch (an unbiased subsample when the log is in random order; it bounds the cost).
"""

from __future__ import annotations

import numpy as np

DIVERSITY_ROWS = 4096  # decisions per batch the intra-list diversity is computed on


class RankingMetrics:
    """Streaming accumulator; all inputs are catalog positions."""

    def __init__(self, num_items: int, representations: np.ndarray):
        self.num_items = num_items
        self.representations = representations  # (N, D)
        self.shown = np.zeros(num_items, dtype=bool)
        self.clicked_decisions = 0
        self.hits = 0
        self.dcg = 0.0
        self.diversity_sum = 0.0
        self.diversity_count = 0

    def update(self, *, target_slate: np.ndarray, target_ranking: np.ndarray,
               logged_slate: np.ndarray, clicks: np.ndarray | None) -> None:
        """target_slate (B, m); target_ranking (B, K) best first, -1 padded;
        logged_slate (B, m); clicks (B, m) or None (no click metrics)."""
        self.shown[target_slate[target_slate >= 0]] = True
        if clicks is not None:
            clicked = clicks > 0  # (B, m)
            rows = clicked.any(axis=1)
            first = np.argmax(clicked, axis=1)  # first clicked position
            item = logged_slate[np.arange(len(first)), first][rows]  # (b,)
            self.clicked_decisions += int(rows.sum())
            self.hits += int((target_slate[rows] == item[:, None]).any(axis=1).sum())
            match = target_ranking[rows] == item[:, None]  # (b, K)
            found = match.any(axis=1)
            rank = np.argmax(match, axis=1)
            self.dcg += float((found / np.log2(2.0 + rank)).sum())
        items = target_slate if target_slate.shape[1] > 1 else target_ranking
        self._diversity(items)

    def _diversity(self, items: np.ndarray) -> None:
        if items.shape[1] < 2:
            return
        items = items[:DIVERSITY_ROWS]
        valid = items >= 0
        reps = self.representations[np.where(valid, items, 0)].astype(np.float64)  # (B, L, D)
        sq = (reps * reps).sum(axis=2)
        dist2 = sq[:, :, None] + sq[:, None, :] - 2.0 * np.einsum("bld,bmd->blm", reps, reps)
        dist = np.sqrt(np.maximum(dist2, 0.0))
        pair = valid[:, :, None] & valid[:, None, :]
        pair &= ~np.eye(items.shape[1], dtype=bool)[None]
        pairs = pair.sum(axis=(1, 2))
        ok = pairs > 0
        per_row = np.where(pair, dist, 0.0).sum(axis=(1, 2))[ok] / pairs[ok]
        self.diversity_sum += float(per_row.sum())
        self.diversity_count += int(ok.sum())

    def merge(self, other: RankingMetrics) -> None:
        """Fold the metrics of another shard of the same log into these."""
        self.shown = self.shown | other.shown  # not in place: merged states may be read-only
        self.clicked_decisions += other.clicked_decisions
        self.hits += other.hits
        self.dcg += other.dcg
        self.diversity_sum += other.diversity_sum
        self.diversity_count += other.diversity_count

    def result(self) -> dict[str, float | int | None]:
        clicked = self.clicked_decisions
        return {
            "hit_rate": self.hits / clicked if clicked else None,
            "ndcg": self.dcg / clicked if clicked else None,
            "coverage": float(self.shown.sum()) / self.num_items,
            "intra_list_diversity": (self.diversity_sum / self.diversity_count
                                     if self.diversity_count else None),
            "clicked_decisions": clicked,
        }
