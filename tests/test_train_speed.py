"""The exact fast paths of the training hot loop give the reference results."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from support.agents import acted_buffer

from flair_rec.agents import AgentConfig, EnvSpec


def test_first_argmin_matches_argmin_with_ties_and_padding():
    from flair_rec.agents.retriever import _BLOCK, _first_argmin

    rng = np.random.default_rng(0)
    scores = torch.from_numpy(rng.integers(0, 5, (40, 3 * _BLOCK)).astype(np.float32))
    np.testing.assert_array_equal(_first_argmin(scores), scores.argmin(dim=1))  # many ties
    scores[:, 2 * _BLOCK :] = float("inf")  # padding never wins
    np.testing.assert_array_equal(_first_argmin(scores), scores[:, : 2 * _BLOCK].argmin(dim=1))


@pytest.mark.parametrize("n", [2, 4, 16, 40])
@pytest.mark.parametrize("blocks", [3, 8, 79])
def test_blocked_smallest_matches_topk(n, blocks):
    from flair_rec.agents.retriever import _BLOCK, _smallest

    generator = torch.Generator().manual_seed(n * 100 + blocks)
    scores = torch.rand(64, blocks * _BLOCK, generator=generator)
    want = torch.topk(scores, n, dim=1, largest=False).indices  # ascending, like _smallest
    np.testing.assert_array_equal(_smallest(scores, n), want)
    scores[:, -_BLOCK:] = float("inf")  # padding block: never chosen
    np.testing.assert_array_equal(_smallest(scores, n),
                                  torch.topk(scores, n, dim=1, largest=False).indices)


@pytest.mark.parametrize("items", [5, 128, 1000])
def test_exact_search_reuses_its_buffer_across_batch_sizes(items):
    from flair_rec.agents.retriever import CandidateRetriever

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


# ----------------------------------------------------------------- the update's shortcuts

TINY = dict(k=4, batch_size=32, selection_hidden=(16, 8), actor_hidden=(16, 16, 16),
            critic_hidden=(16,), encoder_dim=8, selection_form="two-tower",
            critic_form="two-tower", critic_target="selection", tower_dim=8)


def _discrete_spec(slate_size: int = 1) -> EnvSpec:
    reps = np.random.default_rng(0).random((300, 5), dtype=np.float32)
    return EnvSpec(obs_shape=(6,), discrete=True, representations=reps, action_dim=5,
                   slate_size=slate_size)


def _parameters(agent) -> list[torch.Tensor]:
    modules = [agent.actor, agent.actor_target, agent.core.selection.q,
               agent.core.selection.q_target]
    modules.append(agent.critic if hasattr(agent, "critic") else agent.surrogate)
    return [p.detach().clone() for module in modules for p in module.state_dict().values()]


@pytest.mark.parametrize("name", ["flair", "savo", "flair-diversity"])
@pytest.mark.parametrize("slate_size", [1, 3])
def test_stored_candidates_give_the_updates_of_a_fresh_search(name, slate_size):
    """The critics' (SAVO: surrogates') targets score the candidates kept in the replay buffer
    from acting; searching the stored queries again gives the same positions, so 20 updates
    leave every parameter as they do without the buffer's candidates."""
    from flair_rec.agents import make_agent

    spec = _discrete_spec(slate_size)
    results = []
    for store in (True, False):
        agent = make_agent(name, spec=spec, config=AgentConfig(**TINY), seed=5)
        buffer = acted_buffer(agent, spec, np.random.default_rng(0), rows=128, store=store)
        if store:
            filled = len(buffer)
            np.testing.assert_array_equal(buffer.candidates[:filled],
                                          agent.stored_candidates(buffer.queries[:filled]))
        rng = np.random.default_rng(11)
        for _ in range(20):
            batch = buffer.sample(32, rng)
            assert (batch.candidates is not None) == store
            agent.update(batch)
        results.append(_parameters(agent))
    for stored, searched in zip(*results, strict=True):
        torch.testing.assert_close(stored, searched, rtol=0, atol=0)


@pytest.mark.parametrize("td3,runs", [((), False), (("smoothing",), True)])
def test_bandit_targets_skip_the_target_actors_unless_smoothing_draws(td3, runs):
    """With gamma = 0 the TD target is the reward: the target cascade does not run, except
    under TD3's target smoothing, whose noise draws keep the agent's random stream as it
    was."""
    from flair_rec.agents import make_agent

    spec = _discrete_spec()
    agent = make_agent("flair", spec=spec, config=AgentConfig(**TINY, gamma=0.0, td3=td3),
                       seed=5)
    batch = acted_buffer(agent, spec, np.random.default_rng(0), rows=128).sample(
        32, np.random.default_rng(0))
    calls = []
    agent.actor_target.register_forward_hook(lambda *args: calls.append(1))
    agent.update(batch)
    assert bool(calls) == runs


# --------------------------------------------------------------- approximate training index

def test_approximate_index_recall_is_measured_against_the_exact_search():
    from flair_rec.agents.retriever import CandidateRetriever

    rng = np.random.default_rng(2)
    reps = rng.random((2000, 6), dtype=np.float32)
    spec = EnvSpec(obs_shape=(6,), discrete=True, representations=reps, action_dim=6)
    queries = rng.random((200, 4, 6), dtype=np.float32)  # 800 queries: all of them count
    assert CandidateRetriever(spec, AgentConfig()).recall_at_1(queries) is None  # exact
    crippled = CandidateRetriever(spec, AgentConfig(index_kind="ivf", index_nlist=64,
                                                    index_nprobe=1))
    recall = crippled.recall_at_1(queries)
    approx = crippled.retrieve(queries).reshape(-1)
    distances = ((queries.reshape(-1, 1, 6) - reps[None]) ** 2).sum(-1)  # (Q, N)
    hits = distances[np.arange(len(approx)), approx] <= distances.min(axis=1) * (1 + 1e-6)
    assert recall == pytest.approx(hits.mean()) and 0.2 < recall < 0.95
    every_list = CandidateRetriever(spec, AgentConfig(index_kind="ivf", index_nlist=64,
                                                      index_nprobe=64))
    assert every_list.recall_at_1(queries) == 1.0
    assert crippled.recall_at_1(queries, limit=50) == pytest.approx(
        crippled.recall_at_1(queries, limit=50), abs=0)  # seeded subsample


def test_a_run_on_an_approximate_index_reports_its_recall(tmp_path):
    from flair_rec.config import resolve_config
    from flair_rec.training import train

    config = resolve_config("recsim", agent="flair", steps=160, seed=0, sets=[
        "env.num_items=300", "env.dim=8", "num_envs=4", "warmup_steps=64", "eval_every=80",
        "eval_episodes=4", "eval_envs=4", "reference_episodes=0", "checkpoint_every=0",
        "agent.batch_size=16", "agent.actor_hidden=[16]", "agent.critic_hidden=[16]",
        "agent.encoder_dim=8", "agent.index_kind=ivf", "agent.index_nlist=16",
        "agent.index_nprobe=2"])
    summary = train(config, tmp_path / "run")
    recalls = [entry["retrieval_recall_at_1"] for entry in summary["eval_history"]]
    assert len(recalls) == 2 and all(0.0 <= value <= 1.0 for value in recalls)
    assert summary["retrieval_recall_at_1"] == recalls[-1]
