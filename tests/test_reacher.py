"""Complex-action Reacher: Reacher-v5 behind two switching non-linear action transforms."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from flair_rec.envs.reacher import ComplexReacherEnv
from flair_rec.errors import ConfigError


@pytest.fixture(scope="module")
def env() -> ComplexReacherEnv:
    env = ComplexReacherEnv()
    env.reset(seed=0)
    return env


def test_spaces(env: ComplexReacherEnv) -> None:
    assert env.action_space.shape == (50,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    assert env.observation_space.shape == (11,)
    assert ComplexReacherEnv(action_dim=5).action_space.shape == (5,)


def test_transforms_differ_for_the_same_action(env: ComplexReacherEnv) -> None:
    actions = np.random.default_rng(0).uniform(-1, 1, (200, 50))
    t0, t1 = env.torques(actions, 0), env.torques(actions, 1)
    assert t0.shape == (200, 2)
    assert np.all(np.abs(t0 - t1).max(axis=1) > 1e-3)
    assert np.abs(t0 - t1).mean() > 0.2
    for torques in (t0, t1):  # inside the torque range, and using a good part of it
        assert np.all(np.abs(torques) < 1.0) and torques.std(axis=0).min() > 0.2


def test_transform_is_nonlinear(env: ComplexReacherEnv) -> None:
    rng = np.random.default_rng(1)
    a, b = rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50)
    for switch in (0, 1):
        middle = env.torques((a + b) / 2, switch)
        assert np.abs(middle - (env.torques(a, switch) + env.torques(b, switch)) / 2).max() > 1e-3


def test_transforms_fixed_by_transform_seed() -> None:
    action = np.linspace(-1, 1, 50)
    a, b = ComplexReacherEnv(transform_seed=3), ComplexReacherEnv(transform_seed=3)
    c = ComplexReacherEnv(transform_seed=4)
    np.testing.assert_array_equal(a.torques(action, 1), b.torques(action, 1))
    assert not np.allclose(a.torques(action, 1), c.torques(action, 1))
    before = a.torques(action, 0)
    a.reset(seed=123)  # the episode RNG does not touch the transforms
    np.testing.assert_array_equal(a.torques(action, 0), before)


def test_both_switch_values_occur_and_obs_carries_switch() -> None:
    env = ComplexReacherEnv()
    switches = []
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        assert obs.shape == (11,) and obs[-1] == info["switch"] == env.switch
        switches.append(env.switch)
        obs, *_ = env.step(env.action_space.sample())
        assert obs[-1] == env.switch
    assert set(switches) == {0, 1}


def test_step_uses_the_episode_transform_and_reports_rewards() -> None:
    env = ComplexReacherEnv()
    env.reset(seed=4)
    action = np.random.default_rng(2).uniform(-1.3, 1.3, 50).astype(np.float32)
    _, reward, terminated, truncated, info = env.step(action)
    np.testing.assert_allclose(info["torques"], env.torques(action, env.switch), atol=1e-12)
    assert info["switch"] == env.switch and not terminated and not truncated
    assert reward == pytest.approx(info["reward_dist"] + info["reward_ctrl"])
    assert info["reward_ctrl"] == pytest.approx(-np.square(info["torques"]).sum(), rel=1e-5)


def test_same_as_reacher_v5_on_the_mapped_torques() -> None:
    # the inner simulation is Reacher-v5: replaying the torques reproduces its observations
    from gymnasium.envs.mujoco.reacher_v5 import ReacherEnv

    env = ComplexReacherEnv()
    obs, _ = env.reset(seed=9)
    raw = ReacherEnv()
    raw.reset(seed=0)
    raw.set_state(env._reacher.data.qpos.copy(), env._reacher.data.qvel.copy())
    rng = np.random.default_rng(3)
    for _ in range(20):
        obs, reward, *_, info = env.step(rng.uniform(-1, 1, 50))
        raw_obs, raw_reward, *_, raw_info = raw.step(info["torques"])
        np.testing.assert_allclose(obs[:10], raw_obs, rtol=0, atol=1e-12)
        assert reward == pytest.approx(raw_reward, rel=0, abs=1e-12)
        for key in ("reward_dist", "reward_ctrl"):
            assert info[key] == pytest.approx(raw_info[key], rel=0, abs=1e-12)


def test_truncation_at_max_episode_steps() -> None:
    env = ComplexReacherEnv(action_dim=5, max_episode_steps=7)
    env.reset(seed=0)
    for t in range(7):
        *_, terminated, truncated, _ = env.step(np.zeros(5, dtype=np.float32))
        assert not terminated and truncated == (t == 6)


def test_determinism_and_pickling() -> None:
    a, b = ComplexReacherEnv(), ComplexReacherEnv()
    np.testing.assert_array_equal(a.reset(seed=5)[0], b.reset(seed=5)[0])
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (30, 50)).astype(np.float32)
    for action in actions[:10]:
        np.testing.assert_array_equal(a.step(action)[0], b.step(action)[0])
    c = pickle.loads(pickle.dumps(a))
    for action in actions[10:]:
        x, y = a.step(action), c.step(action)
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1] == y[1]
    np.testing.assert_array_equal(a.reset()[0], c.reset()[0])  # the RNG travelled too


@pytest.mark.parametrize("kwargs", [{"action_dim": 0}, {"max_episode_steps": 0}])
def test_bad_arguments(kwargs: dict) -> None:
    with pytest.raises(ConfigError, match="Reacher"):
        ComplexReacherEnv(**kwargs)


