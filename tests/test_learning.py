"""Learning tests: tiny configs where the agents must actually learn (default suite).

They use a minimal loop of their own (act -> step -> store -> updates per vector step,
``tests/support/learning.py``, with the tiny RecSim and its configs that the other agent
modules' learning tests share) so that they test the agents, not the training loop.
Returns are asserted against the random policy and the env's best-item reference, and
printed (``pytest -s``).

Tiny RecSim: 500 items, D = 8, interests evolving, non-linear complexity, and
``score_scale=2`` (the 10k-calibrated default of 1 makes clicks so rare that no agent
learns in a test budget; the nearest-representation heuristic still earns little of the
best-item return: 1.97 vs 12.66, random 1.50). Hyper-parameters (a small sweep, see the
report in docs/architecture.md "Agents"): smaller networks than Table 1, batch 64,
gamma 0.5, Adam 1e-3 everywhere, tau 0.01, epsilon-mixing over the *catalog* (with the
candidate pool FLAIR closed 30% of the gap, with the catalog 48-61%), exploration decayed
within the budget, 24k env steps (FLAIR: 16k) with 2 updates per vector step of 16 envs.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from support.learning import (
    FLAIR_RECSIM_CONFIG,
    RECSIM,
    RECSIM_CONFIG,
    agent_policy,
    evaluate,
    recsim_gap_closed,
    recsim_references,
    train,
)

import flair_rec.envs
from flair_rec.agents import AgentConfig
from flair_rec.diagnostics import RetrievalDiagnostics, item_value_function


def test_recsim_oracle_closes_half_the_gap():
    gap = recsim_gap_closed("dqn-oracle", RECSIM_CONFIG, steps=24_000, updates_per_step=2)
    assert gap >= 0.5


@pytest.mark.parametrize("index", [{}, {"index_kind": "ivf", "index_nlist": 16,
                                        "index_nprobe": 8}], ids=["exact", "ivf"])
def test_recsim_flair_retrieves_top_items_and_closes_half_the_gap(index):
    """The retrieval itself is checked, not only the return: in at least half of the
    evaluation decisions the k candidates hold one of the catalog's 10 best items for that
    user (measured with the env's exact item values), and the queries depend on the state.
    ``ivf``: every search of training and acting goes through an approximate index that
    probes 8 of its 16 lists (the large-catalog presets' path); its recall@1 on the
    evaluation's queries is measured against the exact search."""
    start = time.perf_counter()
    random_return, best_return = recsim_references(RECSIM)
    agent = train("flair", "FlairRec/RecSim-v0", RECSIM,
                  dataclasses.replace(FLAIR_RECSIM_CONFIG, **index), steps=16_000,
                  updates_per_step=2)
    env = flair_rec.envs.make_vector("FlairRec/RecSim-v0", 1, seed=123, **RECSIM)
    low, high = agent.spec.query_bounds()
    diagnostics = RetrievalDiagnostics(item_value_function(env), low, high)  # the catalog's
    env.close()

    def observed_policy(env, obs):  # greedy, with the retrieval diagnostics of every decision
        decision = agent.act(obs, explore=False)
        diagnostics.observe(obs, decision.candidate_ids, decision.candidate_scores,
                            decision.queries)
        return decision.actions

    learned, _ = evaluate(observed_policy, "FlairRec/RecSim-v0", RECSIM)
    figures = diagnostics.summary()
    gap = (learned - random_return) / (best_return - random_return)
    recall = agent.core.retriever.recall_at_1(np.concatenate(diagnostics.queries))
    print(f"flair ({index or 'exact'}): random {random_return:.2f} best-item "
          f"{best_return:.2f} learned {learned:.2f} gap closed {gap:.0%} top-10 share "
          f"{figures['top10_share']:.0%} query spread {figures['query_spread']:.3f} index "
          f"recall@1 {recall} ({time.perf_counter() - start:.0f}s)")
    assert (recall is None) == (not index)
    if index:
        assert recall >= 0.9
    assert best_return > random_return + 5.0  # the task is not trivial
    assert figures["top10_share"] >= 0.5
    assert figures["query_spread"] > 0.1  # collapsed queries measured ~0.03
    assert gap >= 0.5


# MineWorld-small (10 tools = 14 actions, the preset's D = 30 lifted representations) with
# 10 mines on one fixed map (layout_seed=0: agent (2, 0), goal (4, 4), the mines' types
# re-drawn at every reset). With new cells at every reset (the paper's setting) nothing
# learns in a test budget: the agents must generalise over mazes (DQN oracle, no mines at
# all, 20k steps: 3% of episodes at the goal, random 9%). gamma 0.9 (the route is 6 steps;
# 0.99 propagated the goal reward too slowly through the no-op tool actions' self-loops),
# epsilon-greedy over the catalog from 1.0 (random play reaches the goal in ~9% of
# episodes: that is where the learning signal comes from).
MINEWORLD = dict(num_mines=10, layout_seed=0, representation_dim=30)

MINEWORLD_CONFIG = AgentConfig(
    k=4, gamma=0.9, batch_size=64, lr=1e-3, actor_lr=1e-3, critic_lr=1e-3,
    selection_hidden=(128, 128), actor_hidden=(64, 64, 64), critic_hidden=(64,),
    encoder_dim=32, query_noise_start=0.2, query_noise_end=0.02, query_noise_decay=6_400,
    epsilon_start=1.0, epsilon_end=0.02, epsilon_decay=6_400, tau=0.01,
    exploration_pool="catalog",
)


def mineworld_references(env_kwargs: dict) -> tuple[float, float, float]:
    """Random policy's return and goal rate, and the optimal planner's mean return."""
    from flair_rec.envs.mineworld_planner import optimal_return

    rng = np.random.default_rng(7)
    random_return, random_goal = evaluate(lambda env, obs: rng.integers(0, 14, size=(len(obs), 1)),
                                          "FlairRec/MineWorld-small-v0", env_kwargs)
    env = flair_rec.envs.make_vector("FlairRec/MineWorld-small-v0", 32, seed=123, **env_kwargs)
    optimal = float(np.mean([optimal_return(e.unwrapped) for e in env.envs]))
    env.close()
    return random_return, float(random_goal.mean()), optimal


# FLAIR reaches the goal here only with its selection anchor (AgentConfig.selection_anchor,
# on by default): with the critic alone its queries saturated in a corner of the query box
# or became state-independent, and the right move was not among the k candidates (0-100%
# of episodes by seed; docs/results/learning-notes.md "MineWorld learning check"). Seed 0
# here. At 16 000 env steps (exploration decayed over 6 400) seeds 0-2 of FLAIR and 0-1 of
# the oracle reach the goal in every evaluation episode (learned 10.06 each; at 24 000 steps
# seeds 0-4 of FLAIR did too): 120-130 CPU s for FLAIR against 197 at 24 000, 30 for the
# oracle against 55, so CI still checks that FLAIR learns MineWorld.
@pytest.mark.parametrize("agent_name", ["dqn-oracle", "flair"])
def test_mineworld_reaches_the_goal(agent_name):
    start = time.perf_counter()
    random_return, random_goal, optimal = mineworld_references(MINEWORLD)
    agent = train(agent_name, "FlairRec/MineWorld-small-v0", MINEWORLD, MINEWORLD_CONFIG,
                  steps=16_000, num_envs=8, seed=0)
    learned, ended = evaluate(agent_policy(agent, agent.spec), "FlairRec/MineWorld-small-v0",
                              MINEWORLD)
    print(f"{agent_name}: random {random_return:.2f} (goal {random_goal:.0%}) optimal "
          f"{optimal:.2f} learned {learned:.2f} goal {ended.mean():.0%} "
          f"({time.perf_counter() - start:.0f}s)")
    assert random_goal < 0.25  # the task is not trivial
    assert ended.mean() > 0.5
    assert learned > random_return + 4.0
