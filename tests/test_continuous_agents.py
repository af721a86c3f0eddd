"""The continuous-action baselines ``ddpg``, ``td3`` and ``cem`` (``flair_rec/agents/ddpg.py``,
``td3.py``, ``cem.py``): what each update moves, TD3's delayed schedule, twin-min target and
smoothing, the CEM search on hand-made critics, propensities, state round trips, the CLI
and experiment grids, and learning tests on a short Reacher (D = 5) and the tiny RecSim of
``test_learning.py``."""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import pytest
import torch
from support.agents import Coordinate, assert_same_updates, loaded_through_bytes, replay_batch
from support.learning import (
    RECSIM_CONFIG,
    agent_policy,
    evaluate,
    recsim_gap_closed,
    train,
)
from torch import nn
from typer.testing import CliRunner

from flair_rec.agents import AgentConfig, EnvSpec, make_agent
from flair_rec.agents.cem import cem_search, top_distinct
from flair_rec.agents.twin import TwinSelectionQ, target_smoothing
from flair_rec.errors import ConfigError

SMALL = dict(k=3, batch_size=32, selection_hidden=(16, 8), actor_hidden=(16, 16),
             critic_hidden=(16,), encoder_dim=8)


def _continuous(action_dim: int = 3) -> EnvSpec:
    return EnvSpec(obs_shape=(7,), discrete=False, representations=None, action_dim=action_dim,
                   action_low=(-1.0,) * action_dim, action_high=(1.0,) * action_dim)


def _discrete(slate_size: int = 1, items: int = 200, dim: int = 4) -> EnvSpec:
    reps = np.random.default_rng(0).random((items, dim), dtype=np.float32)
    return EnvSpec(obs_shape=(6,), discrete=True, representations=reps, action_dim=dim,
                   slate_size=slate_size)


def _agent(name: str, spec: EnvSpec | None = None, seed: int = 3, **changes):
    spec = spec or _continuous()
    return make_agent(name, spec=spec, config=AgentConfig(**{**SMALL, **changes}), seed=seed)


def _batch(agent, rows: int = 64, seed: int = 0):
    return replay_batch(agent, agent.spec, rows, seed)


def _copy(module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def _moved(before, module) -> bool:
    return any(not torch.equal(a, b.detach()) for a, b in zip(before, module.parameters(),
                                                             strict=True))


def _all_moved(before, module) -> bool:
    return all(not torch.equal(a, b.detach()) for a, b in zip(before, module.parameters(),
                                                             strict=True))


# ---------------------------------------------------------------------------- DDPG


def test_ddpg_acts_with_gaussian_action_noise_only():
    agent = _agent("ddpg", query_noise_start=0.3, epsilon_start=0.5)
    obs = np.random.default_rng(1).random((5, 7), dtype=np.float32)
    greedy, noisy = agent.act(obs, explore=False), agent.act(obs, explore=True, step=0)
    with torch.no_grad():
        mu = agent.actor(torch.from_numpy(obs)).numpy()  # (B, 1, A)
    assert mu.shape == (5, 1, 3) and agent.query_shape == (1, 3)
    np.testing.assert_allclose(greedy.actions, mu[:, 0], atol=1e-6)  # the actor's action
    assert greedy.candidate_scores.shape == (5, 1)
    assert noisy.epsilon == 0.0 and noisy.query_noise == pytest.approx(0.3)  # no ε
    assert noisy.actions.shape == (5, 3) and np.all(np.abs(noisy.actions) <= 1.0)
    np.testing.assert_array_equal(noisy.actions, noisy.queries[:, 0])  # stored = executed
    assert not np.allclose(noisy.actions, greedy.actions)
    assert noisy.slate_pscore is None and noisy.pscore_item_position is None


def test_ddpg_update_moves_what_it_should():
    agent = _agent("ddpg", tau=0.1)
    batch = _batch(agent)
    actor, critic = _copy(agent.actor), _copy(agent.core.selection.q)
    actor_target, critic_target = _copy(agent.actor_target), _copy(agent.core.selection.q_target)
    metrics = agent.update(batch)
    assert {"losses/selection", "losses/actor_0", "charts/q_mean"} <= set(metrics)
    assert _moved(actor, agent.actor) and _moved(critic, agent.core.selection.q)
    for old, new, online in zip(actor_target + critic_target,
                                [*agent.actor_target.parameters(),
                                 *agent.core.selection.q_target.parameters()],
                                [*agent.actor.parameters(), *agent.core.selection.q.parameters()],
                                strict=True):
        torch.testing.assert_close(new, 0.9 * old + 0.1 * online.detach())
    # the critic alone (actor_lr 0), the actor alone (lr 0)
    agent = _agent("ddpg", actor_lr=0.0)
    actor, critic = _copy(agent.actor), _copy(agent.core.selection.q)
    agent.update(_batch(agent))
    assert not _moved(actor, agent.actor) and _moved(critic, agent.core.selection.q)
    agent = _agent("ddpg", lr=0.0)
    actor, critic = _copy(agent.actor), _copy(agent.core.selection.q)
    agent.update(_batch(agent))
    assert _moved(actor, agent.actor) and not _moved(critic, agent.core.selection.q)


def test_ddpg_td_target_is_the_target_actors_action():
    agent = _agent("ddpg", gamma=0.9)
    batch = _batch(agent)
    next_state = batch.next_obs.reshape(len(batch.next_obs), -1)
    with torch.no_grad():
        next_q = agent.core.selection.q_target(next_state, agent.actor_target(next_state))[:, 0]
    expected = batch.rewards + 0.9 * (1 - batch.terminated) * next_q
    got = agent.core.next_state_target(batch.rewards, batch.terminated, next_state,
                                       agent.actor_target(next_state).detach())
    torch.testing.assert_close(got, expected)


# ---------------------------------------------------------------------------- TD3


def test_td3_actor_and_targets_move_every_policy_delay_updates():
    agent = _agent("td3", policy_delay=3, gamma=0.9)
    batch = _batch(agent)
    seen = []
    for _ in range(6):
        actor, actor_target = _copy(agent.actor), _copy(agent.actor_target)
        critics, critic_target = _copy(agent.core.selection.q), _copy(agent.core.selection.q_target)
        metrics = agent.update(batch)
        delayed = _moved(actor, agent.actor)
        assert delayed == _moved(actor_target, agent.actor_target) \
            == _moved(critic_target, agent.core.selection.q_target) \
            == ("losses/actor_0" in metrics)
        assert _all_moved(critics, agent.core.selection.q)  # both critics, every update
        seen.append(delayed)
    assert seen == [True, False, False, True, False, False]


def test_td3_actor_ascends_the_first_critic():
    agent = _agent("td3", gamma=0.9)
    batch = _batch(agent)
    state = batch.obs.reshape(len(batch.obs), -1)
    with torch.no_grad():  # the second critic far below the first: their min is Q_2
        agent.core.selection.q.members[1].q[-1].bias.sub_(10.0)
    actor_before = [p.detach().clone() for p in agent.actor.parameters()]
    metrics = agent.update(batch)  # update 0: critics, then the actor on the new critics
    with torch.no_grad():
        for p, old in zip(agent.actor.parameters(), actor_before, strict=True):
            p.copy_(old)  # the actor the loss was computed with
        proposed = agent.actor(state)
        first, second = agent.core.selection.q.members
        q1, q2 = first(state, proposed), second(state, proposed)
    assert metrics["losses/actor_0"] == pytest.approx(float(-q1.mean()), rel=1e-5)
    assert (q2 < q1 - 5).all()  # so the min would have given a loss ~10 larger


def test_td3_td_target_is_the_twin_min_and_smoothing_is_clipped():
    agent = _agent("td3", gamma=0.5, target_noise=0.0)
    agent.core.selection.q_target = TwinSelectionQ(Coordinate(0), Coordinate(1))
    state = torch.tensor([[1.0] + [0.0] * 6, [0.0] * 7])
    actions = torch.tensor([[[0.5, -0.5, 0.0]], [[0.2, 0.3, 0.0]]])  # (B, 1, A)
    rewards, terminated = torch.tensor([1.0, 2.0]), torch.tensor([0.0, 1.0])
    target = agent.core.next_state_target(rewards, terminated, state, actions)
    # row 0: min(0.5, -0.5) + 1 = 0.5 -> 1 + 0.5 * 0.5; row 1 terminated -> 2
    torch.testing.assert_close(target, torch.tensor([1.25, 2.0]))

    low, high = -torch.ones(3), torch.ones(3)
    config = AgentConfig(target_noise=10.0, target_noise_clip=0.25, gamma=0.9)
    rng = np.random.default_rng(0)
    proposals = torch.zeros(400, 1, 3)
    smoothed = target_smoothing(proposals, low, high, config, rng)
    assert smoothed.abs().max() <= 0.25 * 2 + 1e-6  # clipped at 0.25 of the range 2
    assert (smoothed.abs() > 0.49).float().mean() > 0.9  # std 20: nearly always clipped
    state_before = rng.bit_generator.state
    for quiet in (AgentConfig(target_noise=0.0, gamma=0.9), AgentConfig(gamma=0.0)):
        assert target_smoothing(proposals, low, high, quiet, rng) is proposals
    assert rng.bit_generator.state == state_before  # no draw when smoothing is off
    edge = target_smoothing(torch.ones(50, 1, 3), low, high, config, rng)
    assert edge.max() <= 1.0  # clipped to the action box


# ---------------------------------------------------------------------------- CEM


class _Quadratic(nn.Module):
    """A fixed critic ``Q(s, a) = -|a - a*(s)|^2`` with ``a*(s) = 0.8 tanh(s[:, :D])``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def best(self, state: torch.Tensor) -> torch.Tensor:
        return 0.8 * torch.tanh(state[:, : self.dim])

    def forward(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return -((actions - self.best(state)[:, None, :]) ** 2).sum(dim=-1)


# the error |a - a*| over 256 states, seeds 3 / 4: 1 iteration median 0.21 / 0.20; 2 (the
# default) median 0.077 / 0.086, 90% below 0.14; 6 median 0.0015 / 0.0009, 90% below 0.018
# (a few rows collapse early, max ~0.26: the elites' std shrinks before the mean arrives)
@pytest.mark.parametrize("iterations,median,p90", [(2, 0.12, 0.2), (6, 0.005, 0.03)])
def test_cem_finds_the_maximum_of_a_quadratic_critic(iterations, median, p90):
    agent = _agent("cem", cem_iterations=iterations)
    critic = _Quadratic(3)
    agent.core.selection.q = critic
    state = torch.from_numpy(np.random.default_rng(0).standard_normal((256, 7),
                                                                       dtype=np.float32))
    decision = agent.act(state.numpy(), explore=False)
    error = np.linalg.norm(decision.actions - critic.best(state).numpy(), axis=1)  # (B,)
    assert np.median(error) < median and np.quantile(error, 0.9) < p90
    assert decision.actions.shape == (256, 3) and decision.candidate_scores.shape == (256, 1)
    np.testing.assert_allclose(decision.candidate_scores[:, 0],
                               critic(state, torch.from_numpy(decision.actions[:, None]))[:, 0],
                               rtol=1e-5, atol=1e-6)
    again = agent.act(state.numpy(), explore=False)  # greedy: the fixed draws
    np.testing.assert_array_equal(again.actions, decision.actions)


def test_cem_search_refits_to_the_elites():
    # one iteration of N samples at mean 0, std 1 with the identity projection: the refitted
    # Gaussian is the mean / population std of the e best samples
    draws = torch.from_numpy(np.random.default_rng(1).standard_normal((1, 50, 2),
                                                                       dtype=np.float32))
    found = cem_search(lambda a: a[..., 0], torch.zeros(1, 2), torch.ones(1, 2), draws,
                       elites=5, project=lambda raw: (raw, None))
    elites = draws[0][torch.topk(draws[0, :, 0], 5).indices]
    torch.testing.assert_close(found.mean, elites.mean(dim=0, keepdim=True))
    assert found.actions.shape == (1, 50, 2) and found.scores.shape == (1, 50)
    ids, scores = top_distinct(torch.tensor([[4, 2, 4, 7, 2]]),
                               torch.tensor([[1.0, 3.0, 1.0, 0.5, 3.0]]), 4)
    assert ids.tolist() == [[2, 4, 7, 2]] and scores.tolist() == [[3.0, 1.0, 0.5, 3.0]]


@pytest.mark.parametrize("slate_size", [1, 3])
def test_cem_on_a_catalog_finds_the_best_item_of_a_known_critic(slate_size):
    spec = _discrete(slate_size=slate_size, items=300, dim=4)
    agent = _agent("cem", spec, k=4)
    critic = _Quadratic(4)
    agent.core.selection.q = critic
    state = torch.from_numpy(np.random.default_rng(2).standard_normal((128, 6),
                                                                       dtype=np.float32) * 0.5)
    decision = agent.act(state.numpy(), explore=False)
    reps = torch.from_numpy(spec.representations)
    with torch.no_grad():
        values = critic(state, reps[None].expand(128, -1, -1))  # (B, N)
    best = values.argmax(dim=1).numpy()
    hit = (decision.actions[:, 0] == best).mean()
    regret = (values.max(dim=1).values - values[torch.arange(128),
                                                torch.from_numpy(decision.actions[:, 0])])
    random_regret = values.max(dim=1).values - values.mean(dim=1)  # a uniform item's
    # measured (seeds 3 / 4 / 5): the best item in 91% / 78% / 65% of the states, mean regret
    # 0.006 / 0.021 / 0.033 against a uniform item's 1.41
    assert hit >= 0.5 and float(regret.mean()) < 0.05 * float(random_regret.mean())
    # candidates: k distinct items, best first, scored by the critic on the item
    assert decision.candidate_ids.shape == (128, 4)
    assert all(len(set(row)) == 4 for row in decision.candidate_ids.tolist())
    assert (np.diff(decision.candidate_scores, axis=1) <= 0).all()
    np.testing.assert_allclose(
        decision.candidate_scores,
        critic(state, reps[torch.from_numpy(decision.candidate_ids)]).numpy(), rtol=1e-5,
        atol=1e-5)
    assert all(len(set(row)) == slate_size for row in decision.actions.tolist())
    np.testing.assert_allclose(decision.slate_pscore, 1.0)  # greedy: exact


def test_cem_propensities_exact_when_greedy_none_when_the_search_explores():
    from flair_rec.propensity import slate_probability

    agent = _agent("cem", _discrete(slate_size=2), k=4, epsilon_start=0.3)
    obs = np.random.default_rng(3).random((8, 6), dtype=np.float32)
    explored = agent.act(obs, explore=True, step=0)
    assert explored.epsilon == pytest.approx(0.3) and explored.query_noise == 0.0
    assert explored.slate_pscore is None and explored.pscore_item_position is None
    assert explored.queries is None and agent.query_shape is None
    greedy = agent.act(obs, explore=False)
    expected = slate_probability(greedy.actions, greedy.candidate_ids, greedy.candidate_scores,
                                 epsilon=0.0, pool=agent.config.exploration_pool,
                                 num_items=agent.spec.num_items)
    np.testing.assert_allclose(greedy.slate_pscore, expected)
    np.testing.assert_allclose(greedy.slate_pscore, 1.0)


@pytest.mark.parametrize("discrete", [False, True])
def test_cem_update_moves_only_the_critic_and_its_target_by_polyak(discrete):
    agent = _agent("cem", _discrete() if discrete else None, tau=0.1, gamma=0.9)
    batch = _batch(agent)
    online, target = _copy(agent.core.selection.q), _copy(agent.core.selection.q_target)
    draws = agent.greedy_draws.clone()
    metrics = agent.update(batch)
    assert {"losses/selection", "charts/q_mean", "charts/target_mean"} <= set(metrics)
    assert _all_moved(online, agent.core.selection.q)
    for old, new, now in zip(target, agent.core.selection.q_target.parameters(),
                             agent.core.selection.q.parameters(), strict=True):
        torch.testing.assert_close(new, 0.9 * old + 0.1 * now.detach())
    torch.testing.assert_close(agent.greedy_draws, draws)  # the greedy bank is fixed
    assert agent.greedy_draws.shape == (2, 64, agent.spec.action_dim)


def test_cem_td_target_is_the_searched_max_of_the_target_critic():
    agent = _agent("cem", gamma=0.5, cem_iterations=4)
    critic = _Quadratic(3)  # max 0 at a*(s') inside the box
    agent.core.selection.q_target = critic
    batch = _batch(agent)
    seen = {}

    def spy(state, items, target, **kwargs):  # the critic's regression, not run
        seen["target"] = target
        return {}

    agent.core.selection.update = spy
    agent.update(batch)
    # y = r + 0.5 (1 - d) max_a Q_targ(s', a) with the max ~0: y ~ r, never above it
    gap = seen["target"] - batch.rewards
    assert (gap <= 1e-6).all() and (gap > -0.01).all()


def test_cem_config_is_validated():
    for field, value in (("cem_samples", 0), ("cem_elites", 0), ("cem_iterations", 0)):
        with pytest.raises(ConfigError, match=f"agent.{field}: invalid value {value}"):
            AgentConfig(**{field: value})
    with pytest.raises(ConfigError, match="agent.cem_elites: invalid value 65"):
        AgentConfig(cem_elites=65)
    AgentConfig(cem_samples=8, cem_elites=8, cem_iterations=1)  # elites = samples is fine


# ------------------------------------------------------------------ state round trips


@pytest.mark.parametrize("name,discrete", [("ddpg", False), ("td3", False), ("cem", False),
                                           ("cem", True)])
def test_state_round_trip_gives_the_same_actions(name, discrete):
    spec = _discrete() if discrete else _continuous()
    agent = _agent(name, spec, gamma=0.9)
    batch = _batch(agent)
    for _ in range(3):  # td3: an odd count, so the next update skips the actor
        agent.update(batch)
    # another seed: everything is loaded
    restored = loaded_through_bytes(_agent(name, spec, seed=11, gamma=0.9), agent)
    obs = np.random.default_rng(5).random((6, *spec.obs_shape), dtype=np.float32)
    for explore in (False, True):
        a, b = agent.act(obs, explore=explore, step=3), restored.act(obs, explore=explore, step=3)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.candidate_scores, b.candidate_scores)
    assert_same_updates(agent, restored, batch, times=2)


# ------------------------------------------------------------------ CLI and grids

REACHER_TINY = [
    "num_envs=2", "warmup_steps=60", "eval_every=0", "eval_episodes=2", "eval_envs=2",
    "reference_episodes=2", "checkpoint_every=0", "buffer_size=2000", "env.max_episode_steps=20",
    "agent.batch_size=16", "agent.actor_hidden=[16, 16]", "agent.selection_hidden=[16, 16]",
    "agent.cem_samples=16", "agent.cem_elites=4", "log_decisions=false",
]


def _main(capsys, *argv: str) -> tuple[int, str]:
    """``flair-rec ARGV`` as the console script runs it: (exit code, stderr)."""
    from flair_rec.cli.main import main

    try:
        main(list(argv))
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return code, capsys.readouterr().err


@pytest.mark.parametrize("name", ["ddpg", "td3", "cem"])
def test_cli_trains_on_reacher_and_export_refuses_the_continuous_run(tmp_path, capsys, name):
    from flair_rec.cli.main import app
    from flair_rec.training import load_run

    runner = CliRunner()
    run_dir = tmp_path / "run"
    from flair_rec.config import agent_sets

    sets = [arg for item in agent_sets(name, REACHER_TINY) for arg in ("--set", item)]
    result = runner.invoke(app, ["train", "--env", "reacher-d5", "--agent", name, "--steps",
                                 "200", "--out", str(run_dir), "--no-progress", *sets])
    assert result.exit_code == 0, result.output
    assert f"{name} on reacher-d5" in result.output
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["finished"] and summary["agent"] == name and summary["updates"] > 0
    run = load_run(run_dir)
    assert type(run.agent).name == name and run.agent.updates == summary["updates"]
    code, err = _main(capsys, "export", str(run_dir), "--out", str(tmp_path / "bundle"))
    assert code == 1 and err.startswith("error: ")
    assert "acts in a continuous env; bundles serve item catalogs only" in err


def test_cli_refuses_ddpg_on_a_catalog_and_export_refuses_cem(tmp_path, capsys):
    from flair_rec.cli.main import app

    runner = CliRunner()
    tiny = ["env.num_items=100", "env.dim=4", "num_envs=2", "warmup_steps=40", "eval_every=0",
            "eval_episodes=2", "eval_envs=2", "reference_episodes=2", "checkpoint_every=0",
            "buffer_size=1000", "agent.batch_size=16", "agent.selection_hidden=[16]",
            "log_decisions=false"]
    sets = [arg for item in tiny for arg in ("--set", item)]
    code, err = _main(capsys, "train", "--env", "recsim", "--agent", "ddpg", "--steps", "100",
                      "--out", str(tmp_path / "ddpg"), "--no-progress", *sets)
    assert code == 2 and err.startswith("error: agent ddpg: needs a continuous env")
    assert len(err.strip().splitlines()) == 1
    result = runner.invoke(app, ["train", "--env", "recsim", "--agent", "cem", "--steps", "100",
                                 "--out", str(tmp_path / "cem"), "--no-progress", *sets])
    assert result.exit_code == 0, result.output
    code, err = _main(capsys, "export", str(tmp_path / "cem"), "--out", str(tmp_path / "bundle"))
    assert code == 1 and err.startswith("error: ") and "no retrieval actor" in err
    assert not (tmp_path / "bundle").exists()


# ------------------------------------------------------------------ learning

# Reacher with D = 5 (the paper's Table 1 action size) and 50-step episodes: the random
# policy's return is about -50 (torques of random actions cost -|u|^2 at every step), a
# still arm's (zero action) about -14. 4 envs, 1 update per vector step, gamma 0.9, every
# lr 1e-3, exploration decayed over the run. The tests (seed 0, 32 evaluation episodes):
# random -52.3, ddpg -14.7 (17 s), td3 -11.2 (15 s), cem -13.9 (21 s) on the shared 2-core
# machine under load ~5. Seeds 0 / 1 / 2 with 16 evaluation episodes (random -50.0): ddpg
# 10k steps -14.4 / -12.4 / -11.1, td3 10k -11.0 / -12.9 / -13.1, cem 8k -13.8 / -25.2 /
# -18.3 (seeds 3 / 4: -17.0 / -15.4): the threshold, 60% of random's return, has room.
REACHER = dict(max_episode_steps=50)
REACHER_ID = "FlairRec/Reacher-d5-v0"
REACHER_STEPS = {"ddpg": 10_000, "td3": 10_000, "cem": 8_000}


def _reacher_config(steps: int) -> AgentConfig:
    return AgentConfig(k=3, gamma=0.9, batch_size=64, lr=1e-3, actor_lr=1e-3, critic_lr=1e-3,
                       selection_hidden=(64, 64), actor_hidden=(64, 64), tau=0.01,
                       query_noise_start=0.2, query_noise_end=0.05, query_noise_decay=steps,
                       epsilon_start=0.2, epsilon_end=0.02, epsilon_decay=steps)


@pytest.mark.parametrize("name", ["ddpg", "td3", "cem"])
def test_reacher_beats_random_by_a_clear_margin(name):
    start = time.perf_counter()
    rng = np.random.default_rng(7)
    random_return, _ = evaluate(
        lambda env, obs: rng.uniform(-1, 1, (len(obs), 5)).astype(np.float32), REACHER_ID,
        REACHER)
    steps = REACHER_STEPS[name]
    agent = train(name, REACHER_ID, REACHER, _reacher_config(steps), steps=steps, num_envs=4)
    learned, _ = evaluate(agent_policy(agent, agent.spec), REACHER_ID, REACHER)
    print(f"{name}: random {random_return:.2f} learned {learned:.2f} "
          f"({time.perf_counter() - start:.0f}s)")
    assert random_return < -40.0  # random torques are expensive
    assert learned > 0.6 * random_return  # at least 40% of random's cost removed


# CEM on the tiny RecSim of test_learning.py with the presets' two-tower selection Q and
# gamma 0 (a bandit target: no search at s'): seeds 0 / 1 / 2 closed 71% / 75% / 79% of the
# random -> best-item gap (~20 s each on the shared 2-core machine).
CEM_RECSIM_CONFIG = dataclasses.replace(RECSIM_CONFIG, gamma=0.0, selection_form="two-tower")


def test_recsim_cem_closes_half_the_gap():
    gap = recsim_gap_closed("cem", CEM_RECSIM_CONFIG, steps=24_000, updates_per_step=2)
    assert gap >= 0.5
