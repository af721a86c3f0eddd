"""Real bundles from tiny torch modules with the agents' export signatures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from flair_rec.export import write_bundle

STATE_DIM, DIM = 6, 5


class TinyActor(nn.Module):
    """state (B,S) -> queries (B,q,D) in [0,1] (like the cascade's squashed queries)."""

    def __init__(self, state_dim: int, num_queries: int, dim: int) -> None:
        super().__init__()
        self.num_queries, self.dim = num_queries, dim
        self.net = nn.Sequential(nn.Linear(state_dim, 32), nn.Tanh(),
                                 nn.Linear(32, num_queries * dim))
        self.register_buffer("obs_scale", torch.full((state_dim,), 0.5))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        out = torch.sigmoid(self.net(state * self.obs_scale))
        return out.reshape(-1, self.num_queries, self.dim)


class TinySelection(nn.Module):
    """state (B,S), items (B,n,D) -> scores (B,n)."""

    def __init__(self, state_dim: int, dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(state_dim + dim, 32), nn.ReLU(), nn.Linear(32, 1))

    def forward(self, state: torch.Tensor, items: torch.Tensor) -> torch.Tensor:
        expanded = state.unsqueeze(1).expand(-1, items.shape[1], -1)
        return self.net(torch.cat([expanded, items], dim=-1)).squeeze(-1)


def make_tiny_bundle(out: Path, *, num_items: int = 200, k: int = 4, num_queries: int = 4,
                     item_ids: np.ndarray | None = None, seed: int = 0, m: int = 1,
                     index_kind: str = "flat", **bundle_options):
    """A real bundle from tiny modules; returns (path, actor, selection, ids, reps)."""
    torch.manual_seed(seed)
    actor = TinyActor(STATE_DIM, num_queries, DIM).eval()
    selection = TinySelection(STATE_DIM, DIM).eval()
    reps = np.random.default_rng(seed).random((num_items, DIM), dtype=np.float32)
    ids = np.arange(num_items, dtype=np.int64) if item_ids is None else item_ids
    path = write_bundle(out, retrieval=actor, selection=selection, state_dim=STATE_DIM,
                        item_ids=ids, representations=reps, agent="tiny", k=k, m=m,
                        index_kind=index_kind, run_id="test-run", **bundle_options)
    return path, actor, selection, ids, reps


def random_states(n: int, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((n, STATE_DIM)).astype(np.float32)


class ShortSelection(TinySelection):
    """Scores only the first candidate: output (B, 1) instead of (B, n)."""

    def forward(self, state: torch.Tensor, items: torch.Tensor) -> torch.Tensor:
        return super().forward(state, items)[:, :1]


class InterestActor(torch.nn.Module):
    """queries = the user's interests plus fixed offsets: candidates near the interests."""

    def __init__(self, dim: int, num_queries: int) -> None:
        super().__init__()
        offsets = 0.3 * torch.randn(num_queries, dim, generator=torch.Generator().manual_seed(0))
        self.register_buffer("offsets", offsets)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return state.unsqueeze(1) + self.offsets


class AffinitySelection(torch.nn.Module):
    """scores = <state, item>: with identity features, the user's own affinity, so the greedy
    slate is the best of its candidates (a target clearly better than the exploring logger)."""

    def forward(self, state: torch.Tensor, items: torch.Tensor) -> torch.Tensor:
        return (items * state.unsqueeze(1)).sum(dim=-1)
