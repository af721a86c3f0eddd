"""The learning tests' tiny worlds and their minimal loop (``tests/test_learning.py`` and the
learning tests of the other agent modules).

The loop is their own (act -> step -> store -> updates per vector step) so that they test
the agents, not the training loop. Tiny RecSim: 500 items, D = 8, interests evolving,
non-linear complexity, ``score_scale=2`` (why: the docstring of ``tests/test_learning.py``).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

import flair_rec.envs
from flair_rec.agents import AgentConfig, EnvSpec, make_agent
from flair_rec.replay import ReplayBuffer
from flair_rec.training import RolloutStep, rollout

RECSIM = dict(num_items=500, dim=8, freeze_interests=False, complexity="nonlinear",
              score_scale=2.0)


def _to_env_actions(spec: EnvSpec, actions: np.ndarray) -> np.ndarray:
    if spec.discrete and spec.slate_size == 1:
        return actions[:, 0]
    return actions


def train(agent_name: str, env_id: str, env_kwargs: dict, config: AgentConfig, *,
          steps: int, num_envs: int = 16, warmup: int = 1_000, updates_per_step: int = 1,
          seed: int = 0):
    """Minimal off-policy loop; returns the trained agent."""
    torch.set_num_threads(1)
    env = flair_rec.envs.make_vector(env_id, num_envs, seed=seed, **env_kwargs)
    spec = EnvSpec.from_env(env)
    agent = make_agent(agent_name, spec=spec, config=config, seed=seed)
    buffer = ReplayBuffer(steps, spec.obs_shape, spec.action_shape, spec.action_dtype,
                          query_shape=agent.query_shape)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    resetting = np.zeros(num_envs, dtype=bool)  # next-step autoreset: not a transition
    for vector_step in range(steps // num_envs):
        global_step = vector_step * num_envs
        decision = agent.act(obs, explore=True, step=global_step)
        next_obs, rewards, terminated, truncated, _ = env.step(
            _to_env_actions(spec, decision.actions))
        valid = ~resetting
        buffer.add(obs[valid], decision.actions[valid], rewards[valid], next_obs[valid],
                   terminated[valid],
                   queries=None if decision.queries is None else decision.queries[valid])
        resetting = terminated | truncated
        obs = next_obs
        if global_step >= warmup and len(buffer) >= config.batch_size:
            for _ in range(updates_per_step):
                agent.update(buffer.sample(config.batch_size, rng))
    env.close()
    return agent


def evaluate(policy, env_id: str, env_kwargs: dict, *, episodes: int = 32, seed: int = 123
             ) -> tuple[float, np.ndarray]:
    """Mean undiscounted return of ``policy(env, obs) -> (B, m) actions`` over one episode
    per sub-env (the package's ``rollout``); also, per episode, whether it *terminated*
    (MineWorld: reached the goal)."""
    env = flair_rec.envs.make_vector(env_id, episodes, seed=seed, **env_kwargs)
    ended = np.zeros(episodes, dtype=bool)

    def on_step(step: RolloutStep) -> None:
        ended[step.active & step.terminated] = True

    returns = rollout(env, lambda obs: policy(env, obs), episodes, seed=seed, on_step=on_step)
    env.close()
    return float(np.mean(returns)), ended


def agent_policy(agent, spec: EnvSpec):
    return lambda env, obs: agent.act(obs, explore=False).actions


def recsim_references(env_kwargs: dict) -> tuple[float, float]:
    rng = np.random.default_rng(7)
    n = env_kwargs["num_items"]
    random_return, _ = evaluate(lambda env, obs: rng.integers(0, n, size=(len(obs), 1)),
                                "FlairRec/RecSim-v0", env_kwargs)
    best_return, _ = evaluate(
        lambda env, obs: env.best_item_reference(obs), "FlairRec/RecSim-v0",
        env_kwargs)
    return random_return, best_return


RECSIM_CONFIG = AgentConfig(
    k=4, gamma=0.5, batch_size=64, lr=1e-3, actor_lr=1e-3, critic_lr=1e-3,
    selection_hidden=(64, 32), actor_hidden=(64, 64, 64), critic_hidden=(64,), encoder_dim=32,
    query_noise_start=0.2, query_noise_end=0.02, query_noise_decay=15_000,
    epsilon_start=0.3, epsilon_end=0.02, epsilon_decay=15_000, tau=0.01,
    exploration_pool="catalog",
)


# FLAIR with the RecSim presets' retrieval settings (docs/results/learning-notes.md
# "RecSim-10k: what made FLAIR learn"): two-tower selection Q and critics, critic i
# regressing the selection Q's value of the list's first i+1 candidates, no selection
# anchor, gamma 0.
FLAIR_RECSIM_CONFIG = dataclasses.replace(
    RECSIM_CONFIG, gamma=0.0, selection_form="two-tower", critic_form="two-tower",
    critic_target="selection", selection_anchor=0.0, selection_link="logistic")


def recsim_gap_closed(agent_name: str, config: AgentConfig, *, steps: int,
                      updates_per_step: int = 1, label: str | None = None) -> float:
    """Train ``agent_name`` on the tiny RecSim; the share of the gap from the random policy's
    return to the best-item reference's that its greedy policy closes, printed with the
    returns (``pytest -s``) under ``label`` (default: the agent's name)."""
    start = time.perf_counter()
    random_return, best_return = recsim_references(RECSIM)
    agent = train(agent_name, "FlairRec/RecSim-v0", RECSIM, config, steps=steps,
                  updates_per_step=updates_per_step)
    learned, _ = evaluate(agent_policy(agent, agent.spec), "FlairRec/RecSim-v0", RECSIM)
    gap = (learned - random_return) / (best_return - random_return)
    print(f"{label or agent_name}: random {random_return:.2f} best-item {best_return:.2f} "
          f"learned {learned:.2f} gap closed {gap:.0%} ({time.perf_counter() - start:.0f}s)")
    assert best_return > random_return + 5.0  # the task is not trivial
    return gap
