"""The training index: queries -> catalog positions (``CandidateRetriever``).

Every search of training (acting, TD targets, the selection anchor, CEM's projection) goes
through one ``CandidateRetriever`` over the env's representations: a faiss ``ItemIndex``
of ``agent.index_kind``, or, when that index is exact, the same nearest neighbours as a
chunked torch matmul and a blocked arg-min (~4x faster than ``IndexFlatL2`` on 2 cores).
"""

from __future__ import annotations

import threading

import numpy as np
import torch

from flair_rec import candidates as candidate_rule
from flair_rec.catalog import ItemCatalog
from flair_rec.spec import AgentConfig, EnvSpec

_BLOCK = 128  # items per block of the exact arg-min


def _first_argmin(scores: torch.Tensor) -> torch.Tensor:
    """Row-wise arg-min ``(c, N')`` -> ``(c,)``, N' a multiple of ``_BLOCK``; the first index
    of the minimum, like ``argmin``, in about a third of its time on CPU: a vectorised
    ``amin`` per block, then ``argmin`` over the block minima and inside the winning block."""
    rows = scores.shape[0]
    blocks = scores.view(rows, -1, _BLOCK)  # (c, N'/b, b)
    best = blocks.amin(dim=2).argmin(dim=1)  # (c,) first block holding the row minimum
    inside = blocks[torch.arange(rows), best].argmin(dim=1)  # (c,)
    return best * _BLOCK + inside


def _smallest(scores: torch.Tensor, n: int) -> torch.Tensor:
    """Row-wise indices of the ``n`` smallest of ``(c, N')`` (N' a multiple of ``_BLOCK``), in
    ascending order: the same items as ``topk(n, largest=False)``, up to exact ties, in a
    fraction of its time. The n smallest lie in at most n blocks, and those blocks have the
    n smallest block minima; ``topk`` runs over their ``n * _BLOCK`` items only."""
    rows, width = scores.shape
    blocks = scores.view(rows, -1, _BLOCK)  # (c, N'/b, b)
    if n * _BLOCK >= width:
        return torch.topk(scores, n, dim=1, largest=False).indices
    best_blocks = torch.topk(blocks.amin(dim=2), n, dim=1, largest=False).indices  # (c, n)
    pooled = blocks[torch.arange(rows)[:, None], best_blocks].reshape(rows, -1)  # (c, n*b)
    inside = torch.topk(pooled, n, dim=1, largest=False).indices  # (c, n) into pooled
    block_of = best_blocks.gather(1, inside // _BLOCK)
    return block_of * _BLOCK + inside % _BLOCK


def index_params(config: AgentConfig, num_items: int) -> dict[str, int]:
    """The faiss parameters of ``config``'s training index (its non-zero ``index_*``
    settings that apply to the kind ``index_kind`` resolves to at ``num_items``)."""
    from flair_rec.catalog.index import resolve_index_kind

    kind = resolve_index_kind(config.index_kind, num_items)
    wanted = {"ivf": {"nlist": config.index_nlist, "nprobe": config.index_nprobe},
              "hnsw": {"efSearch": config.index_ef_search}}.get(kind, {})
    return {key: value for key, value in wanted.items() if value > 0}


class CandidateRetriever:
    """Queries -> catalog positions over ``spec.representations``.

    A faiss ``ItemIndex`` (``config.index_kind``) answers the searches. When that index is
    exact (``flat``), the same exact nearest neighbours are computed as one chunked torch
    matmul + arg-min instead: on a few cores ``IndexFlatL2`` spends most of a FLAIR update
    on the (B*k, N) search, the matmul is ~4x faster and gives the same neighbours (up to
    exact distance ties).
    """

    def __init__(self, spec: EnvSpec, config: AgentConfig, *, chunk: int = 64) -> None:

        assert spec.representations is not None
        self.num_items = spec.num_items
        self.slate_size = spec.slate_size
        self.chunk = chunk
        self.representations = torch.from_numpy(spec.representations)  # (N, D)
        self.index = ItemCatalog.from_arrays(spec.representations).build_index(
            config.index_kind, **index_params(config, spec.num_items))
        self.exact = self.index.kind == "flat"
        # [q, 1] @ [-2c; |c|^2] = |c|^2 - 2 q.c ranks items like |q - c|^2 (|q|^2 is constant
        # per query): one plain matmul, no broadcast add. The columns are padded to whole
        # blocks of ``_BLOCK`` items with score +inf (never the nearest).
        reps = self.representations
        blocks = -(-self.num_items // _BLOCK)
        augmented = torch.zeros(reps.shape[1] + 1, blocks * _BLOCK)  # (D + 1, N')
        augmented[:-1, : self.num_items] = -2.0 * reps.T
        augmented[-1, : self.num_items] = (reps**2).sum(dim=1)
        augmented[-1, self.num_items :] = float("inf")
        self._augmented = augmented
        # one score buffer reused by every search: a fresh (chunk, N) tensor per call costs
        # more in page faults than the matmul itself
        self._scores = torch.empty(0)
        self._lock = threading.Lock()

    def _search(self, queries: np.ndarray, n: int) -> np.ndarray:
        """``(B, q, D)`` -> ``(B, q, n)`` positions of the n nearest items (L2)."""
        if not self.exact:
            return self.index.search_positions(queries, n)[1].astype(np.int64)
        return self._exact_search(queries, n)

    def recall_at_1(self, queries: np.ndarray, *, limit: int = 1024,
                    seed: int = 0) -> float | None:
        """Share of ``queries (..., D)`` (at most ``limit`` of them, drawn with ``seed``)
        whose nearest item by the index is a nearest item by the exact search (ties
        count: an item as near as the exact one is a hit); None when the index is exact."""
        if self.exact:
            return None
        flat = np.asarray(queries, dtype=np.float32).reshape(-1, queries.shape[-1])
        if len(flat) == 0:
            return None
        if len(flat) > limit:
            flat = flat[np.random.default_rng(seed).choice(len(flat), limit, replace=False)]
        approx = self._search(flat[:, None], 1)[:, 0, 0]  # (Q,)
        exact = self._exact_search(flat[:, None], 1)[:, 0, 0]
        reps = self.representations.numpy().astype(np.float64)
        q = flat.astype(np.float64)

        def distance(positions: np.ndarray) -> np.ndarray:
            safe = np.maximum(positions, 0)
            return np.where(positions >= 0, ((q - reps[safe]) ** 2).sum(axis=1), np.inf)

        nearest = distance(exact)
        return float(np.mean(distance(approx) <= nearest * (1 + 1e-6) + 1e-9))

    def _exact_search(self, queries: np.ndarray, n: int) -> np.ndarray:
        """The exact ``_search``: chunked ``[q, 1] @ [-2c; |c|^2]`` and a blocked arg-min."""
        flat = torch.from_numpy(np.ascontiguousarray(queries, dtype=np.float32)).reshape(
            -1, queries.shape[-1])
        flat = torch.cat([flat, torch.ones(flat.shape[0], 1)], dim=1)  # (B*q, D + 1)
        out = torch.empty(flat.shape[0], n, dtype=torch.int64)
        with torch.no_grad(), self._lock:
            if self._scores.shape[0] < min(self.chunk, flat.shape[0]):
                self._scores = torch.empty(min(self.chunk, flat.shape[0]),
                                           self._augmented.shape[1])
            for start in range(0, flat.shape[0], self.chunk):
                rows = flat[start : start + self.chunk]
                scores = self._scores[: rows.shape[0]]  # (c, N')
                torch.mm(rows, self._augmented, out=scores)
                if n == 1:
                    out[start : start + rows.shape[0], 0] = _first_argmin(scores)
                else:
                    out[start : start + rows.shape[0]] = _smallest(scores, n)
        return out.numpy().reshape(*queries.shape[:-1], n)

    def retrieve(self, queries: np.ndarray, per_query: int = 1) -> np.ndarray:
        """Candidates of the queries ``(B, q, D)`` -> ``(B, q * per_query)`` positions by the
        package's one candidate rule (``flair_rec.candidates``): query j's ``per_query``
        nearest items, distinct across queries for slates (m > 1), one search call."""
        per_query = min(per_query, self.num_items)
        distinct = self.slate_size > 1 and queries.shape[1] > 1
        fetch = candidate_rule.fetch_size(per_query, queries.shape[1], distinct=distinct,
                                          num_items=self.num_items)
        return candidate_rule.candidates(self._search(queries, fetch), per_query=per_query,
                                         distinct=distinct)

    def neighbours(self, queries: np.ndarray, n: int) -> np.ndarray:
        """The n nearest items of each query: ``(B, q, D)`` -> ``(B, q * n)`` positions."""
        positions = self._search(queries, min(n, self.num_items))
        return positions.reshape(queries.shape[0], -1)

    def items(self, positions: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Positions ``(B, n)`` -> representations ``(B, n, D)`` float32."""
        return self.representations[torch.as_tensor(positions, dtype=torch.int64)]


__all__ = ["CandidateRetriever", "index_params"]
