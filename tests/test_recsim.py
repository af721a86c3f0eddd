"""RecSim: vector env == single envs, choice model, interest update, catalog, calibration."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest

import flair_rec.envs  # noqa: F401 - registers the ids
from flair_rec.envs import make_vector
from flair_rec.envs.recsim import RecSimEnv, RecSimVectorEnv
from flair_rec.envs.recsim_model import RecSimConfig, RecSimModel, derive_features
from flair_rec.errors import ConfigError, UsageError

SMALL = {"num_items": 300, "dim": 8}


def _rollout_single_envs(env_kwargs, seeds, actions, max_steps):
    """B single envs (gym.make, TimeLimit) stepped with manual next-step autoreset."""
    envs = [gym.make("FlairRec/RecSim-v0", max_episode_steps=max_steps, **env_kwargs)
            for _ in seeds]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, seeds, strict=True)])
    done = np.zeros(len(envs), dtype=bool)
    trace = [obs]
    for action in actions:
        step_obs, rewards, terms, truncs, clicks = [], [], [], [], []
        for i, env in enumerate(envs):
            if done[i]:
                o, _ = env.reset()
                r, te, tr, c = 0.0, False, False, np.zeros(action.shape[1:] or (1,), np.int8)
            else:
                o, r, te, tr, info = env.step(action[i])
                c = info["clicks"]
            done[i] = te or tr
            step_obs.append(o)
            rewards.append(r)
            terms.append(te)
            truncs.append(tr)
            clicks.append(c)
        trace.append((np.stack(step_obs), np.array(rewards), np.array(terms), np.array(truncs),
                      np.stack(clicks)))
    return trace


@pytest.mark.parametrize("kwargs", [
    dict(SMALL, no_click_mass=0.0),
    dict(SMALL, slate_size=3, choice_model="cascade", reward="watch_time", time_budget=12.0,
         no_click_mass=0.0),
    dict(SMALL, slate_size=2, choice_model="proportional", complexity="noisy"),
])
def test_vector_env_equals_single_envs(kwargs):
    num_envs, seed, max_steps = 5, 11, 7
    rng = np.random.default_rng(0)
    m = kwargs.get("slate_size", 1)
    shape = (40, num_envs) if m == 1 else (40, num_envs, m)
    actions = rng.integers(0, SMALL["num_items"], size=shape)
    expected = _rollout_single_envs(kwargs, [seed + i for i in range(num_envs)], actions,
                                    max_steps)

    envs = make_vector("FlairRec/RecSim-v0", num_envs, max_episode_steps=max_steps, **kwargs)
    assert isinstance(envs, RecSimVectorEnv)
    obs, _ = envs.reset(seed=seed)
    np.testing.assert_array_equal(obs, expected[0])
    resets = 0
    for t, action in enumerate(actions):
        obs, rewards, terms, truncs, info = envs.step(action)
        e_obs, e_rewards, e_terms, e_truncs, e_clicks = expected[t + 1]
        np.testing.assert_array_equal(obs, e_obs, err_msg=f"step {t}")
        np.testing.assert_array_equal(rewards, e_rewards, err_msg=f"step {t}")
        np.testing.assert_array_equal(terms, e_terms)
        np.testing.assert_array_equal(truncs, e_truncs)
        np.testing.assert_array_equal(info["clicks"][info["_clicks"]],
                                      e_clicks[info["_clicks"]])
        resets += int((~info["_clicks"]).sum())
    assert resets >= num_envs * 4  # several autoresets happened (episodes of <= 7 steps)


def test_vector_env_truncates_and_autoresets_next_step():
    envs = RecSimVectorEnv(3, max_episode_steps=4, **SMALL)
    obs0, _ = envs.reset(seed=0)
    for _ in range(3):
        *_, truncs, _ = envs.step(np.zeros(3, dtype=np.int64))
        assert not truncs.any()
    obs, rewards, terms, truncs, info = envs.step(np.zeros(3, dtype=np.int64))
    assert truncs.all() and not terms.any()
    obs, rewards, terms, truncs, info = envs.step(np.zeros(3, dtype=np.int64))  # autoreset step
    assert not info["_clicks"].any() and (rewards == 0).all()
    assert not np.array_equal(obs, obs0)  # fresh users, drawn from the continuing generators
    assert envs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP


def _expected_probabilities(model: RecSimModel, u: np.ndarray, slate: np.ndarray):
    """Choice model written out independently of recsim_model."""
    cfg = model.config
    s = cfg.score_scale * np.array([float(np.dot(u.astype(np.float64),
                                                 model.features[a].astype(np.float64)))
                                    for a in slate])
    if cfg.choice_model == "mnl":
        e = np.exp(np.append(s, cfg.no_click_mass))
        return e[:-1] / e.sum()
    if cfg.choice_model == "proportional":
        w = np.maximum(np.append(s, cfg.no_click_mass) - model.min_normalizer, 0)
        return w[:-1] / w.sum()
    q = 1 / (1 + np.exp(cfg.no_click_mass - s))
    p, reach = [], 1.0
    for qj in q:
        p.append(reach * qj)
        reach *= (1 - qj) * cfg.attention_prob
    return np.array(p)


@pytest.mark.parametrize("choice_model,no_click_mass", [("mnl", 1.0), ("proportional", 1.0),
                                                         ("cascade", 0.5)])
def test_click_frequencies_match_choice_model(choice_model, no_click_mass):
    users, steps = 2000, 10
    envs = RecSimVectorEnv(users, max_episode_steps=None, freeze_interests=True,
                           choice_model=choice_model, no_click_mass=no_click_mass,
                           slate_size=3, score_scale=2.0, min_normalizer=-6.0, **SMALL)
    u = np.random.default_rng(1).uniform(-1, 1, SMALL["dim"]).astype(np.float32)
    envs.reset(seed=3, options={"interests": np.tile(u, (users, 1))})
    # A slate with spread scores: best, a middling and a poor item for this user.
    order = np.argsort(-(envs.true_features @ u))
    slate = np.array([order[0], order[len(order) // 3], order[-1]])
    expected = _expected_probabilities(envs.model, u, slate)
    counts = np.zeros(4)
    for _ in range(steps):
        _, rewards, *_, info = envs.step(np.tile(slate, (users, 1)))
        np.testing.assert_allclose(info["click_probabilities"][0], expected, rtol=1e-9)
        np.testing.assert_allclose(info["click_probabilities"].sum(1)
                                   + info["no_click_probability"], 1.0, rtol=1e-9)
        counts += np.bincount(info["click_position"] + 1, minlength=4)[[1, 2, 3, 0]]
        assert (info["clicks"].sum(axis=1) <= 1).all()
        np.testing.assert_array_equal(rewards, info["clicks"].sum(axis=1))
    n = users * steps
    frequencies = counts[:3] / n
    # 4.5 binomial standard errors (+ 1e-3): fails with probability < 1e-4 per position.
    tolerance = 4.5 * np.sqrt(expected * (1 - expected) / n) + 1e-3
    assert np.all(np.abs(frequencies - expected) <= tolerance), (frequencies, expected)
    assert expected.max() - expected.min() > 0.05  # the test is not vacuous


def test_interest_update_matches_recsim_formula():
    env = RecSimEnv(no_click_mass=-30.0, **SMALL)  # every recommendation is clicked
    model = env.model
    u = np.random.default_rng(2).uniform(-1, 1, SMALL["dim"]).astype(np.float32)
    item = 17
    f = model.features[item].astype(np.float64)
    alpha = 0.3 - 0.3 * np.abs(u.astype(np.float64))
    update = alpha * np.abs(f) * (f - u)
    towards = np.clip(np.sum((u + 1) / 2 * np.abs(f)) / np.sum(np.abs(f)), 0, 1)
    up = np.clip(u + update, -1, 1).astype(np.float32)
    down = np.clip(u - update, -1, 1).astype(np.float32)
    moved_towards = 0
    trials = 3000
    for trial in range(trials):
        env.reset(seed=trial, options={"interests": u})
        obs, reward, *_ , info = env.step(item)
        assert reward == 1.0 and info["click_position"] == 0
        if np.allclose(obs, up, atol=1e-6):
            moved_towards += 1
        else:
            np.testing.assert_allclose(obs, down, atol=1e-6)
    tolerance = 4.5 * np.sqrt(towards * (1 - towards) / trials) + 1e-3
    assert abs(moved_towards / trials - towards) <= tolerance
    assert 0.05 < towards < 0.95


def test_no_click_leaves_interests_and_freeze_keeps_them():
    env = RecSimEnv(no_click_mass=60.0, **SMALL)  # nobody clicks
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        nxt, reward, *_ = env.step(env.action_space.sample())
        assert reward == 0.0
        np.testing.assert_array_equal(nxt, obs)
    frozen = RecSimEnv(no_click_mass=-30.0, freeze_interests=True, **SMALL)
    obs, _ = frozen.reset(seed=0)
    rewards = []
    for _ in range(20):
        nxt, reward, *_ = frozen.step(frozen.action_space.sample())
        rewards.append(reward)
        np.testing.assert_array_equal(nxt, obs)
    assert sum(rewards) == 20  # clicks happened, yet the state did not move


@pytest.mark.parametrize("kwargs", [
    dict(SMALL),
    dict(SMALL, slate_size=3, choice_model="cascade", reward="watch_time"),
])
def test_expected_reward_matches_empirical_mean(kwargs):
    users, steps = 1000, 20
    envs = RecSimVectorEnv(users, max_episode_steps=None, freeze_interests=True,
                           score_scale=2.0, no_click_mass=1.0, **kwargs)
    states, _ = envs.reset(seed=5)
    m = envs.config.slate_size
    slates = np.random.default_rng(6).integers(0, envs.model.num_items, size=(users, m))
    expected = envs.expected_reward(states, slates)  # (B,)
    total = np.zeros(users)
    for _ in range(steps):
        _, rewards, *_ = envs.step(envs.to_actions(slates))
        total += rewards
    empirical = total.mean() / steps
    # standard error of the mean of users * steps draws, per-user variance bounded by E[r^2]
    second_moment = envs.expected_reward(states, slates) * envs.model.video_lengths.max() \
        if kwargs.get("reward") == "watch_time" else expected
    stderr = np.sqrt(second_moment.mean() / (users * steps))
    assert abs(empirical - expected.mean()) <= 4.5 * stderr + 1e-3
    assert expected.mean() > 0.05


def test_best_item_scans_the_whole_catalog():
    env = RecSimEnv(**SMALL)
    states = np.random.default_rng(0).uniform(-1, 1, (7, SMALL["dim"])).astype(np.float32)
    all_items = np.tile(np.arange(SMALL["num_items"]), (7, 1))
    values = np.stack([env.expected_reward(np.repeat(s[None], SMALL["num_items"], 0),
                                           all_items[0][:, None]) for s in states])
    np.testing.assert_array_equal(env.best_item(states), values.argmax(axis=1))
    slate_env = RecSimEnv(slate_size=3, **SMALL)
    slates = slate_env.best_item_reference(states)
    np.testing.assert_array_equal(slates, np.argsort(-values, axis=1)[:, :3])


@pytest.mark.parametrize("choice_model,score_scale,reward", [
    ("mnl", 1.0, "click"), ("cascade", 1.0, "click"), ("mnl", 40.0, "click"),
    ("cascade", 40.0, "click"), ("proportional", 1.0, "click"), ("mnl", 1.0, "watch_time")])
def test_best_item_from_scores_is_the_argmax_of_the_item_values(choice_model, score_scale,
                                                                reward):
    """For clicks under mnl / cascade the best item is found from the scores (the value of
    its pool of highest-scored items only); it is the first arg-max of the float32 item
    values, also where the click probability saturates and many items tie (scale 40)."""
    env = RecSimEnv(num_items=500, dim=8, choice_model=choice_model, score_scale=score_scale,
                    reward=reward)
    states = np.random.default_rng(1).uniform(-1, 1, (64, 8)).astype(np.float32)
    values = env.model.item_values(states)
    np.testing.assert_array_equal(env.model.best_items(states)[:, 0], values.argmax(axis=1))
    ties = (values == values.max(axis=1, keepdims=True)).sum(axis=1)
    assert (ties > 1).all() if score_scale > 1 else (ties == 1).all()


def _returns(envs: RecSimVectorEnv, policy: str, episodes_per_user: int = 1) -> float:
    obs, _ = envs.reset(seed=123)
    rng = np.random.default_rng(0)
    total = 0.0
    for _ in range(20 * episodes_per_user):
        if policy == "random":
            slates = rng.integers(0, envs.model.num_items, size=(envs.num_envs, 1))
        elif policy == "best":
            slates = envs.best_item_reference(obs)
        else:
            slates = envs.nearest_item_heuristic(obs)
        obs, rewards, *_ = envs.step(envs.to_actions(slates))
        total += rewards.sum()
    return total / (envs.num_envs * episodes_per_user)


def test_calibration_on_a_small_catalog():
    """Calibration (docs/envs.md), 2 000 items: random <= 15% of best; complexity opens a gap."""
    envs = RecSimVectorEnv(200, num_items=2000)
    best, random_, nearest = (_returns(envs, p) for p in ("best", "random", "nearest"))
    assert random_ <= 0.15 * best, (random_, best)
    assert nearest <= 0.5 * best, (nearest, best)
    identity = RecSimVectorEnv(200, num_items=2000, complexity="identity")
    # Without complexity the naive heuristic is much closer to the best item.
    assert _returns(identity, "nearest") >= 0.5 * _returns(identity, "best")


def test_nonlinear_features_are_a_fixed_smooth_map():
    c = np.random.default_rng(0).uniform(-1, 1, (500, 6)).astype(np.float32)
    f1 = derive_features(c, "nonlinear", seed=3)
    np.testing.assert_array_equal(f1, derive_features(c, "nonlinear", seed=3))
    assert np.abs(f1).max() < 1.0 and f1.std() > 0.3
    # Not the identity and not pure noise: nearby representations have nearby features.
    assert abs(np.corrcoef(c.ravel(), f1.ravel())[0, 1]) < 0.5
    moved = derive_features(np.concatenate([c, c + 1e-3]), "nonlinear", seed=3)
    assert np.abs(moved[:500] - moved[500:]).max() < 0.05


def test_catalog_parquet_drives_the_item_set(tmp_path):
    from flair_rec.catalog import ItemCatalog, synthesize_catalog, write_table

    path = tmp_path / "items.parquet"
    write_table(synthesize_catalog(400, 6, seed=1), path)
    catalog = ItemCatalog.read(path)
    env = gym.make("FlairRec/RecSim-v0", catalog_path=str(path))
    np.testing.assert_array_equal(env.unwrapped.action_representations, catalog.representations)
    np.testing.assert_array_equal(env.unwrapped.true_features, catalog.features)
    np.testing.assert_array_equal(env.unwrapped.item_ids, catalog.item_ids)
    assert env.action_space.n == 400 and env.observation_space.shape == (6,)
    obs, _ = env.reset(seed=0)
    env.step(3)
    # Without a features column the features derive from the representations.
    no_features = ItemCatalog.from_arrays(catalog.embeddings, normalization="minmax")
    vec = make_vector("FlairRec/RecSim-v0", 2, catalog=no_features, complexity="identity")
    np.testing.assert_array_equal(vec.true_features, no_features.representations)
    with pytest.raises(ConfigError):
        RecSimEnv(catalog=no_features, catalog_path=str(path))


def test_user_errors_are_one_line_messages():
    with pytest.raises(ConfigError, match="complexity='weird'"):
        RecSimEnv(complexity="weird", **SMALL)
    with pytest.raises(ConfigError, match="unknown option"):
        RecSimEnv(num_itemz=5)
    env = RecSimEnv(**SMALL)
    env.reset(seed=0)
    with pytest.raises(UsageError, match="outside 0..299"):
        env.step(300)
    with pytest.raises(UsageError, match="slate_size=1"):
        env.step(np.array([1, 2]))


def test_time_budget_terminates_and_rewards_watch_time():
    env = gym.make("FlairRec/RecSim-v0", reward="watch_time", time_budget=9.0,
                   no_click_mass=-30.0, **SMALL)
    env.reset(seed=0)
    total, steps = 0.0, 0
    while True:
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        total += reward
        steps += 1
        assert reward == info["reward_watch_time"] and info["reward_click"] == 1.0
        if terminated or truncated:
            break
    assert terminated and steps < 20
    assert total == pytest.approx(9.0)  # the last click watches the rest of the budget


def test_config_defaults_follow_table_1():
    cfg = RecSimConfig()
    assert (cfg.num_items, cfg.dim, cfg.slate_size, cfg.complexity) == (10_000, 30, 1,
                                                                        "nonlinear")
    env = gym.make("FlairRec/RecSim-5k-v0")
    assert env.action_space.n == 5000 and env.spec.max_episode_steps == 20
    assert env.unwrapped.action_representations.dtype == np.float32
    assert pickle.loads(pickle.dumps(env.unwrapped)).model.num_items == 5000
