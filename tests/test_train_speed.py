"""The exact fast paths of the training hot loop give the reference results."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flair_rec.agents import AgentConfig, EnvSpec


def test_first_argmin_matches_argmin_with_ties_and_padding():
    from flair_rec.agents.selection import _BLOCK, _first_argmin

    rng = np.random.default_rng(0)
    scores = torch.from_numpy(rng.integers(0, 5, (40, 3 * _BLOCK)).astype(np.float32))
    np.testing.assert_array_equal(_first_argmin(scores), scores.argmin(dim=1))  # many ties
    scores[:, 2 * _BLOCK :] = float("inf")  # padding never wins
    np.testing.assert_array_equal(_first_argmin(scores), scores[:, : 2 * _BLOCK].argmin(dim=1))


@pytest.mark.parametrize("n", [2, 4, 16, 40])
@pytest.mark.parametrize("blocks", [3, 8, 79])
def test_blocked_smallest_matches_topk(n, blocks):
    from flair_rec.agents.selection import _BLOCK, _smallest

    generator = torch.Generator().manual_seed(n * 100 + blocks)
    scores = torch.rand(64, blocks * _BLOCK, generator=generator)
    want = torch.topk(scores, n, dim=1, largest=False).indices  # ascending, like _smallest
    np.testing.assert_array_equal(_smallest(scores, n), want)
    scores[:, -_BLOCK:] = float("inf")  # padding block: never chosen
    np.testing.assert_array_equal(_smallest(scores, n),
                                  torch.topk(scores, n, dim=1, largest=False).indices)


@pytest.mark.parametrize("items", [5, 128, 1000])
def test_exact_search_reuses_its_buffer_across_batch_sizes(items):
    from flair_rec.agents.selection import CandidateRetriever

    rng = np.random.default_rng(1)
    reps = rng.random((items, 7), dtype=np.float32)
    spec = EnvSpec(obs_shape=(7,), discrete=True, representations=reps, action_dim=7)
    retriever = CandidateRetriever(spec, AgentConfig(), chunk=32)
    for batch in (3, 50, 1, 17):  # smaller and larger than the chunk
        queries = rng.random((batch, 2, 7), dtype=np.float32)
        distances = ((queries[:, :, None, :] - reps[None, None]) ** 2).sum(-1)  # (B, 2, N)
        np.testing.assert_array_equal(retriever.retrieve(queries), distances.argmin(-1))
        knn = retriever.neighbours(queries, 3).reshape(batch, 2, -1)
        np.testing.assert_array_equal(np.sort(knn, -1),
                                      np.sort(np.argsort(distances, -1)[..., :3], -1))
