"""A small simulated world for off-policy evaluation: items, a multinomial-logit click
model, logs of epsilon-mixing slates with their exact propensities, and a linear bundle."""

from __future__ import annotations

import numpy as np
import pytest

from flair_rec.evaluation.targets import ScoringTarget
from flair_rec.propensity import sample_slates

NUM_ITEMS, DIM = 200, 5


NO_CLICK = 1.5  # log-weight of the no-click option


def world(seed: int = 0):
    rng = np.random.default_rng(seed)
    reps = rng.normal(size=(NUM_ITEMS, DIM)).astype(np.float32)
    return rng, reps


def click_probabilities(states, reps, slates):
    """Multinomial logit over the slate with a no-click option. (B, m)"""
    v = np.exp(np.einsum("bd,bmd->bm", states, reps[slates]))
    return v / (np.exp(NO_CLICK) + v.sum(axis=1, keepdims=True))


def dot_scores(states, reps):
    return states @ reps.T


def neg_l2_scores(states, reps):
    """Nearest first: minus the squared distance from each state to each item. (B, N)"""
    return -((states[:, None, :] - reps[None, :, :]) ** 2).sum(axis=2)


def _order_the_top4(pool, order):
    """``order``'s scores on the 4 best items by ``pool``, -1e9 on every other item."""
    top = np.argpartition(-pool, 3, axis=1)[:, :4]
    scores = np.full_like(pool, -1e9)
    np.put_along_axis(scores, top, np.take_along_axis(order, top, axis=1), axis=1)
    return scores


def dot_among_nearest4(states, reps):
    """Dot-product order among the 4 nearest items (a nearest-4 logging policy's candidates,
    so the two share their support)."""
    return _order_the_top4(neg_l2_scores(states, reps), dot_scores(states, reps))


def nearest_among_dot4(states, reps):
    """Nearest-first among the 4 best items by dot product (a dot-4 logging policy's pool)."""
    return _order_the_top4(dot_scores(states, reps), neg_l2_scores(states, reps))


def log_columns(rng, reps, n, m, epsilon=0.5, pool="catalog", k=10):
    states = rng.normal(size=(n, DIM)).astype(np.float32)
    logging = ScoringTarget(dot_scores, representations=reps, state_dim=DIM, k=k)
    cands = logging.candidates(states, m)
    sample = sample_slates(cands.candidate_pos, cands.candidate_scores, m=m, epsilon=epsilon,
                           pool=pool, num_items=NUM_ITEMS, rng=rng)
    probs = click_probabilities(states, reps, sample.slate)
    u = rng.random(n)[:, None]
    upper = probs.cumsum(axis=1)
    clicks = ((u < upper) & (u >= upper - probs)).astype(np.int8)
    return {
        "state": states,
        "slate_ids": sample.slate,
        "slate_pscore": sample.slate_pscore,
        "pscore_item_position": sample.pscore_item_position,
        "pscore_cascade": sample.pscore_cascade,
        "clicks": clicks,
        "reward": clicks.sum(axis=1).astype(np.float64),
        "epsilon": np.full(n, epsilon, dtype=np.float32),
    }


def linear_bundle(path, reps, state_dim, k=4, seed=0):
    """A real exported bundle whose actor and selection are fixed random linear rules."""
    torch = pytest.importorskip("torch")
    from flair_rec.export import write_bundle

    dim = reps.shape[1]

    class Actor(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.linear = torch.nn.Linear(state_dim, k * dim)

        def forward(self, state):
            return torch.sigmoid(self.linear(state)).reshape(-1, k, dim)

    class Selection(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.linear = torch.nn.Linear(state_dim, dim)

        def forward(self, state, items):
            return (items * self.linear(state).unsqueeze(1)).sum(-1)

    torch.manual_seed(seed)
    return write_bundle(path, retrieval=Actor().eval(), selection=Selection().eval(),
                        state_dim=state_dim, item_ids=np.arange(len(reps), dtype=np.int64),
                        representations=np.asarray(reps, dtype=np.float32), agent="rule", k=k,
                        m=1, index_kind="flat", run_id="rule-run")
