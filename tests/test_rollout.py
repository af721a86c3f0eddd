"""The shared ``rollout``: its two ways of handing out episodes and of resetting sub-envs
(``flair-rec collect`` uses ``queue=True, spend_autoreset=True``)."""

from __future__ import annotations

import numpy as np

from flair_rec.envs.recsim import RecSimVectorEnv
from flair_rec.training.rollout import rollout

N, EPISODES, SEED = 3, 7, 11  # a seed where queueing and spending both matter


def _env() -> RecSimVectorEnv:
    # a time budget: episodes end after different numbers of steps
    return RecSimVectorEnv(num_envs=N, num_items=20, dim=4, time_budget=6.0)


def _policy(rng: np.random.Generator):
    return lambda obs: rng.integers(0, 20, (len(obs), 1))


def _own_loop(env, policy, episodes: int, seed: int):
    """How ``flair-rec collect`` stepped its envs before it used ``rollout``: a slot takes
    the next episode when it frees up; the env's auto-reset step is spent, not logged."""
    obs, _ = env.reset(seed=seed)
    n = env.num_envs
    started, returns, steps = n, [], []
    active, resetting = np.ones(n, dtype=bool), np.zeros(n, dtype=bool)
    running, lengths = np.zeros(n), np.zeros(n, dtype=np.int64)
    while active.any():
        logged = active & ~resetting
        actions = policy(obs)
        next_obs, reward, terminated, truncated, _ = env.step(actions[:, 0])
        done = terminated | truncated
        steps.append((obs[logged].tolist(), actions[logged].tolist(), lengths[logged].tolist()))
        running[logged] += reward[logged]
        lengths[logged] += 1
        for i in np.flatnonzero(logged & done):
            returns.append(float(running[i]))
            running[i], lengths[i] = 0.0, 0
            if started < episodes:
                started += 1
            else:
                active[i] = False
        resetting = done & logged
        obs = next_obs
    return returns, steps


def test_queue_and_spent_autoreset_step_as_collect_did():
    expected_returns, expected_steps = _own_loop(_env(), _policy(np.random.default_rng(0)),
                                                 EPISODES, SEED)
    steps, lengths_seen = [], []

    def on_step(step):
        a = step.active
        steps.append((step.obs[a].tolist(), step.output[a].tolist(), step.lengths[a].tolist()))

    returns = rollout(_env(), _policy(np.random.default_rng(0)), EPISODES, seed=SEED,
                      on_step=on_step, on_episode=lambda i, r, n: lengths_seen.append(n),
                      queue=True, spend_autoreset=True)
    assert returns == expected_returns and steps == expected_steps
    assert len(returns) == EPISODES and len(set(lengths_seen)) > 1  # lengths differ
    for queue, spend in ((False, True), (True, False)):  # either alone steps otherwise
        other = []
        rollout(_env(), _policy(np.random.default_rng(0)), EPISODES, seed=SEED,
                on_step=lambda step, other=other: other.append(step.obs[step.active].tolist()),
                queue=queue, spend_autoreset=spend)
        assert other != [obs for obs, _, _ in expected_steps]


def test_default_splits_episodes_evenly():
    per_env = np.zeros(N, dtype=int)

    def on_episode(i, ret, length):
        per_env[i] += 1

    returns = rollout(_env(), _policy(np.random.default_rng(0)), EPISODES, seed=SEED,
                      on_episode=on_episode)
    assert len(returns) == EPISODES and per_env.tolist() == [3, 2, 2]
