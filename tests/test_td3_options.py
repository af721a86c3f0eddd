"""TD3's three changes as options of the retrieval agents (``agent.td3``, a subset of
twin | smoothing | delay; ``flair_rec.agents.twin.TD3Tricks``) for ``flair`` and
``ddpg-knn`` (and their subclasses): what an update moves under each, the twin-min scores,
when smoothing reaches the TD target, checkpoints, export, config errors and a short
learning check on the tiny RecSim of ``test_learning.py``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from support.agents import SMALL, assert_same_updates, loaded_through_bytes, replay_batch, tiny_spec
from support.learning import (
    FLAIR_RECSIM_CONFIG,
    recsim_gap_closed,
)

from flair_rec.agents import AgentConfig, make_agent
from flair_rec.agents.selection import SelectionLearner
from flair_rec.agents.twin import TwinSelectionLearner, TwinSelectionQ
from flair_rec.errors import ConfigError

ALL = ("twin", "smoothing", "delay")
AGENTS = ("flair", "ddpg-knn")


def _agent(name: str, kind: str = "m1", seed: int = 3, **changes):
    spec = tiny_spec(kind)
    return make_agent(name, spec=spec, config=AgentConfig(**{**SMALL, **changes}), seed=seed)


def _copy(parameters) -> list[torch.Tensor]:
    return [p.detach().clone() for p in parameters]


def _moved(before, parameters) -> bool:
    return any(not torch.equal(a, b.detach()) for a, b in zip(before, parameters, strict=True))


def _all_moved(before, parameters) -> bool:
    return all(not torch.equal(a, b.detach()) for a, b in zip(before, parameters, strict=True))


def _actor_parameters(agent) -> list[torch.Tensor]:
    """The actors' own weights (FLAIR's list encoder sits in its actor module but is trained
    by the critic loss, every update)."""
    actor = agent.actor
    return list(actor.actor_parameters() if hasattr(actor, "actor_parameters")
                else actor.parameters())


def _critic(agent):
    """The retrieval critic(s) that move every update: FLAIR's cascaded critics, DDPG2
    k-NN's retrieval critic; DDPG k-NN has none (None)."""
    if hasattr(agent, "critic"):
        return agent.critic
    return getattr(agent.training, "critic", None)


# ----------------------------------------------------------------------------- config

def test_the_option_is_validated_and_kept_as_a_tuple():
    assert AgentConfig().td3 == ()
    assert AgentConfig(td3=["delay", "twin"]).td3 == ("delay", "twin")
    with pytest.raises(ConfigError, match=r"^agent\.td3: invalid value \['bogus'\]"):
        AgentConfig(td3=["bogus"])
    with pytest.raises(ConfigError, match=r"^agent\.td3: invalid value 'twin'"):
        AgentConfig(td3="twin")  # a list of names, not one name


def test_twin_with_the_logistic_link_fits_click_probabilities():
    """Each member's logits are fitted by cross-entropy: on a fixed batch with a click rate of
    0.25 both members' sigmoids converge to it, the loss is the sum of the two
    cross-entropies and the chart is the probability of the min logit."""
    config = AgentConfig(**{**SMALL, "gamma": 0.0, "selection_link": "logistic", "lr": 0.05,
                            "grad_clip": 0.0, "td3": ("twin",)})
    spec = tiny_spec("m1")
    torch.manual_seed(0)
    learner = TwinSelectionLearner(spec, config)
    state = torch.rand(256, 6)
    items = torch.as_tensor(spec.representations[np.arange(256) % 60])[:, None, :]
    clicks = (torch.arange(256) % 4 == 0).to(torch.float32)
    for _ in range(300):
        learner.update(state, items, clicks)
    with torch.no_grad():
        both = learner.q.both(state, items)[:, :, 0]  # (2, B)
    for member in both:
        assert abs(float(torch.sigmoid(member).mean()) - 0.25) < 0.02
    metrics = learner.update(state, items, clicks)
    expected = sum(float(torch.nn.functional.binary_cross_entropy_with_logits(member, clicks))
                   for member in both)
    assert metrics["losses/selection"] == pytest.approx(expected, rel=1e-5)
    assert metrics["charts/q_mean"] == pytest.approx(
        float(torch.sigmoid(both.min(dim=0).values).mean()), rel=1e-5)
    with pytest.raises(ConfigError, match="rewards in \\[0, 1\\]"):
        learner.update(state, items, clicks * 2.0)


def test_the_option_belongs_to_the_retrieval_agents_only():
    from flair_rec.config import resolve_config

    sets = ['agent.td3=["twin", "delay"]']
    for agent in ("flair", "flair-no-cascade", "flair-diversity", "ddpg-knn", "ddpg2-knn"):
        config = resolve_config("recsim", agent=agent, sets=sets)
        assert config.agent_config["td3"] == ["twin", "delay"]
    for agent in ("savo", "sac-knn", "joint"):
        with pytest.raises(ConfigError, match=f"agent {agent} has no option td3"):
            resolve_config("recsim", agent=agent, sets=sets)
    with pytest.raises(ConfigError, match="agent td3 has no option td3"):
        resolve_config("reacher", agent="td3", sets=sets)
    with pytest.raises(ConfigError, match="agent.td3 = 'twin': expected tuple"):
        resolve_config("recsim", agent="flair", sets=["agent.td3=twin"])


def test_agents_show_lists_the_option():
    from support.cli import run_main

    code, out, _ = run_main("agents", "show", "flair")
    assert code == 0
    row = next(line for line in out.splitlines() if line.startswith("  td3 "))
    assert row.split()[:3] == ["td3", "=", "[]"]
    assert "policy_delay" in out and "target_noise_clip" in out


def test_flair_offline_twin_takes_bc_and_refuses_cql():
    agent = _agent("flair", td3=ALL, offline_safeguard="bc")
    batch = replay_batch(agent, agent.spec)
    assert "losses/bc" in agent.update(batch, offline=True)  # update 0: an actor update
    agent = _agent("flair", td3=["twin"], offline_safeguard="cql+bc")
    with pytest.raises(ConfigError, match="agent.td3 'twin' with agent.offline_safeguard"):
        agent.update(batch, offline=True)
    agent.update(batch)  # online the safeguard is not used


# ----------------------------------------------------------------------------- twin

@pytest.mark.parametrize("name", [*AGENTS, "ddpg2-knn", "flair-diversity"])
@pytest.mark.parametrize("kind", ["m1", "continuous"])
def test_twin_has_two_members_and_acts_by_their_minimum(name, kind):
    agent = _agent(name, kind, td3=["twin"])
    plain = _agent(name, kind)
    assert isinstance(plain.core.selection, SelectionLearner)
    selection = agent.core.selection
    assert isinstance(selection, TwinSelectionLearner)
    assert isinstance(selection.q, TwinSelectionQ) and len(selection.q.members) == 2
    first, second = selection.q.members
    assert any(not torch.equal(a, b) for a, b in zip(first.parameters(), second.parameters(),
                                                     strict=True))  # drawn independently
    assert agent.selection_module() is selection.q
    if name.startswith("flair"):  # the twin is drawn last: the cascade starts the same
        for a, b in zip(agent.actor.parameters(), plain.actor.parameters(), strict=True):
            torch.testing.assert_close(a, b)
    spec = agent.spec
    obs = np.random.default_rng(4).random((6, *spec.obs_shape), dtype=np.float32)
    greedy = agent.act(obs, explore=False)
    state = torch.from_numpy(obs.reshape(6, -1))
    if spec.discrete:
        items = torch.from_numpy(spec.representations[greedy.candidate_ids])
    elif name.startswith("flair"):  # the queries are the candidates
        items = torch.from_numpy(greedy.queries)
    else:
        items = None  # the query and Gaussian samples around it
    if items is not None:
        with torch.no_grad():
            both = selection.q.both(state, items)  # (2, B, n)
        np.testing.assert_allclose(greedy.candidate_scores, both.min(dim=0).values.numpy(),
                                   atol=1e-6)
        assert not torch.allclose(both[0], both[1])


@pytest.mark.parametrize("name", [*AGENTS, "ddpg2-knn"])
def test_twin_without_delay_moves_both_members_and_its_target_by_polyak(name):
    agent = _agent(name, td3=["twin"], tau=0.1)
    selection = agent.core.selection
    batch = replay_batch(agent, agent.spec)
    online = [_copy(member.parameters()) for member in selection.q.members]
    target = _copy(selection.q_target.parameters())
    actor_target = _copy(agent.actor_target.parameters())
    metrics = agent.update(batch)
    assert "losses/actor_0" in metrics
    for before, member in zip(online, selection.q.members, strict=True):
        assert _moved(before, member.parameters())
    for old, new, now in zip(target, selection.q_target.parameters(), selection.q.parameters(),
                             strict=True):
        torch.testing.assert_close(new, 0.9 * old + 0.1 * now.detach())  # once, not twice
    for old, new, now in zip(actor_target, agent.actor_target.parameters(),
                             agent.actor.parameters(), strict=True):
        torch.testing.assert_close(new, 0.9 * old + 0.1 * now.detach())


def test_ddpg_knn_twin_actor_ascends_the_first_critic():
    # TD3's rule: the actor's gradient comes from Q_1 alone; with Q_2 moved far away the
    # actor's step is the same
    agent = _agent("ddpg-knn", td3=["twin"], lr=0.0)
    other = _agent("ddpg-knn", td3=["twin"], lr=0.0)
    with torch.no_grad():
        for p in other.core.selection.q.members[1].parameters():
            p.mul_(-3.0)
    batch = replay_batch(agent, agent.spec)
    agent.update(batch)
    other.update(batch)
    for a, b in zip(agent.actor.parameters(), other.actor.parameters(), strict=True):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("mode", ["selection", "query"])
def test_flair_critic_targets_and_anchor_read_the_twin_minimum(mode):
    agent = _agent("flair", td3=["twin"], critic_target=mode)
    batch = replay_batch(agent, agent.spec)
    state = torch.as_tensor(batch.obs, dtype=torch.float32).reshape(len(batch.obs), -1)
    queries = batch.queries
    got = agent._critic_targets(state, queries, torch.zeros(len(state)))
    if mode == "query":
        items = queries
    else:
        items = torch.as_tensor(agent.core.candidates(queries.numpy())[1])
    with torch.no_grad():
        values = agent.core.selection.q_target.both(state, items).min(dim=0).values
    torch.testing.assert_close(got, torch.cummax(values, dim=1).values)
    metrics = agent.update(batch)  # the anchor scores with the twin min: it runs
    assert np.isfinite(metrics["charts/anchor_distance"])


# ----------------------------------------------------------------------------- smoothing

@pytest.mark.parametrize("name", AGENTS)
@pytest.mark.parametrize("kind", ["m1", "continuous"])
def test_smoothing_changes_the_td_target_only_with_gamma_and_noise(name, kind):
    noise = dict(target_noise=0.5, target_noise_clip=1.0)  # large: new 1-NN items in m1

    def target_after_update(**changes):
        agent = _agent(name, kind, **changes)
        metrics = agent.update(batch)
        return metrics["charts/target_mean"], _copy(agent.core.selection.q.parameters()), \
            agent.rng.bit_generator.state

    batch = replay_batch(_agent(name, kind), tiny_spec(kind))
    plain = target_after_update(**noise)
    smoothed = target_after_update(td3=["smoothing"], **noise)
    assert smoothed[0] != plain[0]
    assert _moved(plain[1], smoothed[1])
    for changes in (dict(gamma=0.0, **noise), dict(target_noise=0.0)):
        plain = target_after_update(**changes)
        smoothed = target_after_update(td3=["smoothing"], **changes)
        assert smoothed[0] == plain[0]
        assert not _moved(plain[1], smoothed[1])
        assert smoothed[2] == plain[2]  # no noise drawn from the agent's RNG


# ----------------------------------------------------------------------------- delay

@pytest.mark.parametrize("name", [*AGENTS, "ddpg2-knn", "flair-no-cascade"])
@pytest.mark.parametrize("tricks", [("delay",), ALL])
def test_delay_moves_the_actors_every_policy_delay_updates_the_critics_always(name, tricks):
    agent = _agent(name, td3=tricks, policy_delay=3, tau=0.1)
    selection = agent.core.selection
    batch = replay_batch(agent, agent.spec)
    critic = _critic(agent)
    for update in range(6):
        actor = _copy(_actor_parameters(agent))
        actor_target = _copy(agent.actor_target.parameters())
        online = _copy(selection.q.parameters())
        target = _copy(selection.q_target.parameters())
        critic_before = None if critic is None else _copy(critic.parameters())
        metrics = agent.update(batch)
        turn = update % 3 == 0
        assert _moved(actor, _actor_parameters(agent)) == turn, update
        assert _moved(actor_target, agent.actor_target.parameters()) == turn, update
        assert ("losses/actor_0" in metrics) == turn
        assert _moved(online, selection.q.parameters())  # the selection Q: every update
        if critic is not None:
            assert _all_moved(critic_before, critic.parameters()), update
            assert "losses/critic_0" in metrics
        # the twin's target moves with the actors; the single Q's in its own update
        assert _moved(target, selection.q_target.parameters()) == (turn or "twin" not in tricks)
    assert agent.updates == 6


def test_ddpg_with_all_three_is_the_td3_agent():
    spec = tiny_spec("continuous")
    td3 = make_agent("td3", spec=spec, config=AgentConfig(**SMALL), seed=5)
    ddpg = make_agent("ddpg", spec=spec, config=AgentConfig(**SMALL, td3=ALL), seed=5)
    batch = replay_batch(make_agent("ddpg", spec=spec, config=AgentConfig(**SMALL), seed=1), spec)
    for _ in range(3):
        assert td3.update(batch) == ddpg.update(batch)
    for a, b in zip(td3.state_dict()["selection"]["q_target"].values(),
                    ddpg.state_dict()["selection"]["q_target"].values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert td3.rng.bit_generator.state == ddpg.rng.bit_generator.state


# ----------------------------------------------------------------------------- state

@pytest.mark.parametrize("name", [*AGENTS, "ddpg2-knn"])
@pytest.mark.parametrize("kind", ["m1", "continuous"])
def test_state_dict_round_trip_with_every_trick(name, kind):
    agent = _agent(name, kind, td3=ALL, policy_delay=2)
    batch = replay_batch(agent, agent.spec)
    agent.update(batch)  # the next update is an off one: the counter must come back
    copy = loaded_through_bytes(_agent(name, kind, td3=ALL, policy_delay=2), agent)
    assert copy.updates == 1
    obs = np.random.default_rng(5).random((4, *agent.spec.obs_shape), dtype=np.float32)
    for explore in (False, True):
        a, b = agent.act(obs, explore=explore, step=3), copy.act(obs, explore=explore, step=3)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.candidate_scores, b.candidate_scores)
    # an off update, then an actor update: the same smoothing draws
    assert_same_updates(agent, copy, batch, times=2)
    # a plain agent cannot take a twin's checkpoint
    with pytest.raises(RuntimeError):
        _agent(name, kind).load_state_dict(agent.state_dict())


# ----------------------------------------------------------------------------- export

TINY = [
    "env.num_items=200", "env.dim=8", "num_envs=4", "warmup_steps=64", "eval_every=0",
    "eval_episodes=4", "eval_envs=4", "reference_episodes=4", "checkpoint_every=0",
    "buffer_size=2000", "agent.batch_size=32", "agent.actor_hidden=[32, 32]",
    "agent.critic_hidden=[32]", "agent.encoder_dim=16", "agent.selection_hidden=[32]",
    "log_decisions=false", 'agent.td3=["twin", "smoothing", "delay"]',
]


@pytest.mark.parametrize("name", AGENTS)
def test_export_round_trip_scores_the_twin_minimum(name, tmp_path):
    import onnxruntime as ort

    from flair_rec.config import agent_sets, resolve_config
    from flair_rec.export import export_bundle
    from flair_rec.serving import Recommender
    from flair_rec.threads import onnx_session_options
    from flair_rec.training import load_run
    from flair_rec.training import train as train_run

    config = resolve_config("recsim", agent=name, sets=agent_sets(name, TINY), steps=200,
                            seed=0)
    train_run(config, tmp_path / "run")
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["updates"] > 0
    loaded = load_run(tmp_path / "run")
    assert loaded.agent.config.td3 == ALL
    selection = loaded.agent.selection_module().eval()
    assert isinstance(selection, TwinSelectionQ)
    bundle = export_bundle(tmp_path / "run", tmp_path / "bundle")

    scorer = ort.InferenceSession(str(bundle / "selection.onnx"), onnx_session_options(1),
                                  providers=["CPUExecutionProvider"])
    actor = ort.InferenceSession(str(bundle / "actor.onnx"), onnx_session_options(1),
                                 providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    states = rng.standard_normal((64, loaded.spec.state_dim)).astype(np.float32)
    reps = np.load(bundle / "representations.npy")
    items = reps[rng.integers(0, 200, (64, 4))]
    with torch.no_grad():
        both = selection.both(torch.from_numpy(states), torch.from_numpy(items)).numpy()
        queries = loaded.agent.retrieval_module()(torch.from_numpy(states)).numpy()
    got = scorer.run(None, {"state": states, "items": items})[0]
    np.testing.assert_allclose(got, both.min(axis=0), atol=1e-5)
    assert np.abs(got - both[0]).max() > 1e-4  # the min, not the first member
    np.testing.assert_allclose(actor.run(None, {"state": states})[0], queries, atol=1e-5)
    # the bundle's greedy slate is the agent's
    obs = rng.standard_normal((200, loaded.spec.state_dim)).astype(np.float32)
    decision = loaded.agent.act(obs, explore=False)
    out = Recommender(bundle).recommend(obs, m=1)
    assert (out.item_ids[:, 0] == loaded.item_ids[decision.actions[:, 0]]).mean() >= 0.99


# ----------------------------------------------------------------------------- learning

# ~30 s on an idle core, a variant of test_learning's FLAIR check: outside `make test` (its
# 8-minute budget); `pytest -m slow` runs it
@pytest.mark.slow
def test_flair_with_every_trick_beats_random_on_the_tiny_recsim():
    # FLAIR's learning-test config with gamma 0.5 (at its gamma 0 the smoothing has no s'
    # to reach), on half the budget of test_learning's FLAIR test. Gap closed, seeds 0 / 1:
    # 46% / 58% with every trick, 60% / 46% without (shared 2-core machine, ~30 s a run)
    config = FLAIR_RECSIM_CONFIG.replace(gamma=0.5, td3=ALL, selection_link="identity")
    gap = recsim_gap_closed("flair", config, steps=12_000, updates_per_step=2,
                            label=f"flair td3={list(ALL)}")
    assert gap >= 0.25
