"""Every registered FlairRec env: check_env, same-seed determinism, pickling, make_vector.

Parametrised over the registry, so an env is covered as soon as it is registered
and its module exists (ids whose module is missing are skipped with the reason).
"""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from flair_rec.envs import ENV_IDS, entry_module, is_available, make_vector

FLAIR_IDS = sorted(env_id for env_id in gym.registry if env_id.startswith("FlairRec/"))
# Small settings keep the whole file fast; each id still runs its own code paths.
FAST_KWARGS = {"FlairRec/RecSim-v0": {"num_items": 500},
               "FlairRec/RecSim-d60-v0": {"num_items": 500}}


def _make(env_id: str, **kwargs):
    if not is_available(env_id):
        pytest.skip(f"{env_id}: module {entry_module(env_id)} does not exist yet")
    return gym.make(env_id, **{**FAST_KWARGS.get(env_id, {}), **kwargs})


def _rollout(env, seed: int, steps: int):
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    trace = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        trace.append((obs, reward, terminated, truncated))
        if terminated or truncated:
            obs, _ = env.reset()
            trace.append(obs)
    return trace


def _assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        if isinstance(x, tuple):
            for u, v in zip(x, y, strict=True):
                np.testing.assert_array_equal(u, v)
        else:
            np.testing.assert_array_equal(x, y)


def test_registry_has_every_id():
    assert set(ENV_IDS) <= set(FLAIR_IDS)
    for env_id in ("FlairRec/RecSim-v0", "FlairRec/MineWorld-v0", "FlairRec/MineWorld-small-v0",
                   "FlairRec/Reacher-v0", "FlairRec/Reacher-d5-v0"):
        assert env_id in FLAIR_IDS
    assert gym.spec("FlairRec/RecSim-v0").max_episode_steps == 20
    assert gym.spec("FlairRec/MineWorld-v0").max_episode_steps == 100
    assert gym.spec("FlairRec/Reacher-v0").max_episode_steps == 250
    assert gym.spec("FlairRec/MineWorld-small-v0").kwargs == {"num_tools": 10}
    assert gym.spec("FlairRec/Reacher-d5-v0").kwargs == {"action_dim": 5}


@pytest.mark.parametrize("env_id", FLAIR_IDS)
def test_check_env_passes_without_warnings(env_id):
    env = _make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("env_id", FLAIR_IDS)
def test_same_seed_same_trajectory(env_id):
    first = _rollout(_make(env_id), seed=7, steps=50)
    second = _rollout(_make(env_id), seed=7, steps=50)
    _assert_same(first, second)
    other = _rollout(_make(env_id), seed=8, steps=50)
    assert not np.array_equal(first[0], other[0])  # the seed matters


@pytest.mark.parametrize("env_id", FLAIR_IDS)
def test_vector_env_state_continues_identically_without_pickle(env_id, tmp_path):
    """The checkpointed env state (plain data, weights_only) continues the same episodes."""
    import torch

    from flair_rec.checkpoints import env_state, load_env_state, read_checkpoint, save_checkpoint

    if not is_available(env_id):
        pytest.skip(f"{env_id}: module {entry_module(env_id)} does not exist yet")
    kwargs = FAST_KWARGS.get(env_id, {})
    env = make_vector(env_id, 2, seed=3, **kwargs)
    env.action_space.seed(3)
    for _ in range(5):
        env.step(env.action_space.sample())
    state = env_state(env)
    assert isinstance(state, dict) and state
    save_checkpoint(tmp_path / "env.pt", {"env": state})
    torch.load(tmp_path / "env.pt", weights_only=True)  # plain data only
    clone = make_vector(env_id, 2, seed=99, **kwargs)  # another seed: all state comes from the file
    load_env_state(clone, read_checkpoint(tmp_path / "env.pt")["env"])
    for _ in range(30):
        action = env.action_space.sample()
        a, b = env.step(action), clone.step(action)
        for x, y in zip(a[:4], b[:4], strict=True):
            np.testing.assert_array_equal(x, y)
    env.close()
    clone.close()


@pytest.mark.parametrize("env_id", FLAIR_IDS)
def test_pickled_env_continues_identically(env_id):
    env = _make(env_id)
    env.reset(seed=3)
    env.action_space.seed(3)
    for _ in range(3):
        env.step(env.action_space.sample())
    clone = pickle.loads(pickle.dumps(env))
    actions = [env.action_space.sample() for _ in range(10)]
    for action in actions:
        a = env.step(action)
        b = clone.step(action)
        for x, y in zip(a[:4], b[:4], strict=True):
            np.testing.assert_array_equal(x, y)
        if a[2] or a[3]:
            break
    env.close()
    clone.close()


@pytest.mark.parametrize("env_id", FLAIR_IDS)
def test_make_vector_steps_batches(env_id):
    if not is_available(env_id):
        pytest.skip(f"{env_id}: module {entry_module(env_id)} does not exist yet")
    envs = make_vector(env_id, 3, seed=0, **FAST_KWARGS.get(env_id, {}))
    assert envs.num_envs == 3
    obs, _ = envs.reset()
    assert obs.shape == (3, *envs.single_observation_space.shape)
    obs, rewards, terminated, truncated, _ = envs.step(envs.action_space.sample())
    assert obs.shape[0] == rewards.shape[0] == terminated.shape[0] == truncated.shape[0] == 3
    assert envs.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP) \
        == gym.vector.AutoresetMode.NEXT_STEP
    if gym.spec(env_id).vector_entry_point is not None:
        assert type(envs).__name__.endswith("VectorEnv") and not isinstance(
            envs, gym.vector.SyncVectorEnv)
    envs.close()


def test_make_vector_seed_makes_runs_reproducible():
    runs = []
    for _ in range(2):
        envs = make_vector("FlairRec/RecSim-v0", 4, seed=5, num_items=500)
        obs, _ = envs.reset()
        trace = [obs]
        for _ in range(25):
            trace.append(envs.step(envs.action_space.sample())[0])
        runs.append(np.stack(trace))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_importing_envs_does_not_import_torch_or_mujoco():
    import subprocess
    import sys

    code = ("import sys, flair_rec.envs, gymnasium as gym; gym.make('FlairRec/RecSim-v0', "
            "num_items=50); assert 'torch' not in sys.modules; assert 'mujoco' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_cli_envs_list_names_every_id():
    from typer.testing import CliRunner

    from flair_rec.cli.main import app

    result = CliRunner().invoke(app, ["envs", "list"])
    assert result.exit_code == 0, result.output
    for env_id in ENV_IDS:
        assert env_id in result.output
    assert "native vector env" in result.output
