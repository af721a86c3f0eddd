"""The paper's other comparison agents (Figures 4 and 6): ``sac-knn``, ``joint``,
``flair-no-cascade`` and ``flair-diversity``: their updates, their defining properties,
`flair-rec train` and experiment grids, and a learning test each on the tiny RecSim of
``test_learning.py``. Export round trips: ``tests/test_export.py`` (parametrised)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from support.agents import assert_same_updates, loaded_through_bytes, replay_batch
from support.learning import (
    FLAIR_RECSIM_CONFIG,
    RECSIM_CONFIG,
    recsim_gap_closed,
)
from support.settings import EXPORT_TINY
from typer.testing import CliRunner

from flair_rec.agents import AgentConfig, EnvSpec, make_agent
from flair_rec.agents.flair_diversity import query_diversity
from flair_rec.errors import ConfigError
from flair_rec.propensity import slate_probability

NEW_AGENTS = ["sac-knn", "joint", "flair-no-cascade", "flair-diversity"]
SMALL = dict(k=4, batch_size=32, selection_hidden=(16, 8), actor_hidden=(16, 16, 16),
             critic_hidden=(16,), encoder_dim=8)


def _spec(slate: int = 1) -> EnvSpec:
    reps = np.random.default_rng(0).random((60, 5), dtype=np.float32)
    return EnvSpec(obs_shape=(6,), discrete=True, representations=reps, action_dim=5,
                   slate_size=slate)


def _agent(name: str, *, slate: int = 1, seed: int = 3, **changes):
    spec = _spec(slate)
    return make_agent(name, spec=spec, config=AgentConfig(**{**SMALL, **changes}), seed=seed), spec




def _params(parameters) -> list[torch.Tensor]:
    return [p.detach().clone() for p in parameters]


def _moved(before, parameters) -> list[bool]:
    return [not torch.equal(a, b.detach()) for a, b in zip(before, parameters, strict=True)]


# --------------------------------------------------------------------------- sac-knn


def test_sac_policy_samples_squashed_queries_with_their_log_density():
    agent, spec = _agent("sac-knn")
    policy = agent.actor
    state = torch.from_numpy(np.random.default_rng(1).random((7, 6), dtype=np.float32))
    noise = torch.randn(7, 1, 5, generator=torch.Generator().manual_seed(0))
    queries, log_prob = policy.sample(state, noise)
    assert queries.shape == (7, 1, 5) and log_prob.shape == (7,)
    low, high = spec.query_bounds()
    assert (queries.detach().numpy() >= low).all() and (queries.detach().numpy() <= high).all()
    # the density of tanh(u), u ~ N(mean, std), as torch's transformed distribution gives it
    mean, log_std = policy.distribution(state)
    squashed = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()),
        [torch.distributions.TanhTransform(cache_size=1)])
    pre = mean + log_std.exp() * noise[:, 0]
    want = squashed.log_prob(torch.tanh(pre)).sum(-1)
    torch.testing.assert_close(log_prob, want, rtol=1e-4, atol=1e-3)
    # the deterministic mean is what the exported retrieval module gives
    with torch.no_grad():
        torch.testing.assert_close(agent.retrieval_module()(state),
                                   policy.squash(mean.detach()))


def test_sac_update_moves_actor_twin_critics_temperature_and_selection():
    agent, spec = _agent("sac-knn")
    batch = replay_batch(agent, spec)
    parts = {"actor": agent.actor.parameters, "critic": agent.training.critic.parameters,
             "temperature": agent.training.temperature.parameters,
             "selection": agent.core.selection.q.parameters}
    before = {name: _params(get()) for name, get in parts.items()}
    metrics = agent.update(batch)
    for name, get in parts.items():
        assert any(_moved(before[name], get())), name
    assert {"losses/critic_0", "losses/critic_1", "losses/actor_0", "losses/alpha",
            "charts/alpha", "charts/entropy"} <= set(metrics)
    assert all(math.isfinite(v) for v in metrics.values())
    assert agent.training.critic.critics.members == 2  # the twin, one batched MLP
    # actor_lr = 0: the actor and the temperature (it shares the actor's lr) stay, the
    # critics still learn
    agent, spec = _agent("sac-knn", actor_lr=0.0)
    batch = replay_batch(agent, spec)
    actor, critic = _params(agent.actor.parameters()), _params(agent.training.critic.parameters())
    alpha = float(agent.training.temperature.alpha.detach())
    agent.update(batch)
    assert not any(_moved(actor, agent.actor.parameters()))
    assert all(_moved(critic, agent.training.critic.parameters()))
    assert float(agent.training.temperature.alpha.detach()) == alpha


@pytest.mark.parametrize("target,direction", [(-20.0, -1), (20.0, +1)])
def test_sac_alpha_moves_toward_the_target_entropy(target, direction):
    # the initial policy's entropy lies between -20 and +20 nats per dimension: alpha falls
    # when the policy is more random than the target, rises when it is less random
    agent, spec = _agent("sac-knn", sac_target_entropy=target, actor_lr=1e-2)
    batch = replay_batch(agent, spec)
    alphas = [float(agent.training.temperature.alpha.detach())]
    for _ in range(5):
        metrics = agent.update(batch)
        alphas.append(metrics["charts/alpha"])
        assert (metrics["charts/entropy"] - target * spec.action_dim) * direction < 0
    assert all(np.sign(np.diff(alphas)) == direction)
    assert alphas[0] == pytest.approx(agent.config.sac_alpha_init)
    assert agent.training.target_entropy == target * spec.action_dim
    with pytest.raises(ConfigError, match="agent.sac_alpha_init"):
        AgentConfig(sac_alpha_init=0.0)


@pytest.mark.parametrize("slate", [1, 3])
def test_sac_explores_by_sampling_without_propensities(slate):
    agent, spec = _agent("sac-knn", slate=slate, epsilon_start=0.3, query_noise_start=0.5)
    obs = np.random.default_rng(2).random((8, 6), dtype=np.float32)
    mean = agent.retrieval_module()(torch.from_numpy(obs)).detach().numpy()
    d = agent.act(obs, explore=True, step=0)
    assert d.queries.shape == (8, 1, 5) and not np.allclose(d.queries, mean)
    assert d.slate_pscore is None and d.pscore_item_position is None
    assert d.query_noise > 0 and d.epsilon == pytest.approx(0.3)
    # the configured query noise is not added on top of the policy's own sampling
    low, high = spec.query_bounds()
    assert d.query_noise == pytest.approx(
        float(np.sqrt((((d.queries - mean) / (high - low)) ** 2).mean())), rel=1e-5)
    greedy = agent.act(obs, explore=False)
    np.testing.assert_allclose(greedy.queries, mean, atol=1e-6)
    assert greedy.query_noise == 0.0
    np.testing.assert_allclose(greedy.slate_pscore, 1.0)
    expected = slate_probability(greedy.actions, greedy.candidate_ids, greedy.candidate_scores,
                                 epsilon=0.0, num_items=spec.num_items)
    np.testing.assert_allclose(greedy.slate_pscore, expected)


def test_sac_checkpoint_continues_the_sampling_exactly():
    config = AgentConfig(**SMALL, gamma=0.9)  # gamma > 0: the soft target samples at s'
    spec = _spec()
    agent = make_agent("sac-knn", spec=spec, config=config, seed=0)
    batch = replay_batch(agent, spec)
    agent.update(batch)
    restored = loaded_through_bytes(make_agent("sac-knn", spec=spec, config=config, seed=1),
                                    agent)
    obs = np.random.default_rng(5).random((4, 6), dtype=np.float32)
    np.testing.assert_array_equal(agent.act(obs, explore=True).queries,
                                  restored.act(obs, explore=True).queries)
    assert_same_updates(agent, restored, batch, times=2)


# ----------------------------------------------------------------------------- joint


def test_joint_actor_outputs_k_queries_from_one_network():
    agent, spec = _agent("joint")
    state = torch.from_numpy(np.random.default_rng(1).random((9, 6), dtype=np.float32))
    with torch.no_grad():
        queries = agent.actor(state)
    assert queries.shape == (9, 4, 5)
    last = agent.actor.net[-1]
    assert last.out_features == 4 * 5  # one MLP emits the whole list
    low, high = spec.query_bounds()
    assert (queries.numpy() >= low).all() and (queries.numpy() <= high).all()
    d = agent.act(state.numpy(), explore=False)
    assert d.candidate_ids.shape == (9, 4)
    np.testing.assert_array_equal(d.candidate_ids, agent.core.retriever.retrieve(queries.numpy()))


def test_joint_critic_reads_every_query_of_the_list():
    agent, _ = _agent("joint")
    state = torch.rand(5, 6)
    queries = torch.rand(5, 4, 5)
    with torch.no_grad():
        base = agent.critic(state, queries)
        assert base.shape == (5,)
        for j in range(4):
            other = queries.clone()
            other[:, j] += 0.5
            assert not torch.allclose(agent.critic(state, other), base)


def test_joint_update_moves_what_it_should():
    agent, spec = _agent("joint", actor_lr=0.0)
    batch = replay_batch(agent, spec)
    actor, critic = _params(agent.actor.parameters()), _params(agent.critic.parameters())
    metrics = agent.update(batch)
    assert {"losses/selection", "losses/critic_0", "losses/actor_0"} <= set(metrics)
    assert not any(_moved(actor, agent.actor.parameters()))
    assert all(_moved(critic, agent.critic.parameters()))
    agent, spec = _agent("joint", critic_lr=0.0, lr=0.0)
    batch = replay_batch(agent, spec)
    actor, critic = _params(agent.actor.parameters()), _params(agent.critic.parameters())
    selection = _params(agent.core.selection.q.parameters())
    agent.update(batch)
    assert any(_moved(actor, agent.actor.parameters()))
    assert not any(_moved(critic, agent.critic.parameters()))
    assert not any(_moved(selection, agent.core.selection.q.parameters()))


def test_joint_critic_targets():
    agent, spec = _agent("joint", critic_target="selection")
    batch = replay_batch(agent, spec)
    state = batch.obs.reshape(len(batch.obs), -1)
    target = torch.arange(len(batch.obs), dtype=torch.float32)
    got = agent.critic_target(state, batch.queries, target)
    items = torch.from_numpy(spec.representations[agent.core.retriever.retrieve(
        batch.queries.numpy())])
    with torch.no_grad():
        want = agent.core.selection.q_target(state, items).max(dim=1).values
    torch.testing.assert_close(got, want)  # the list's value, whatever was executed
    td, _ = _agent("joint", critic_target="td")
    torch.testing.assert_close(td.critic_target(state, batch.queries, target), target)


# ------------------------------------------------------------------ flair-no-cascade


def test_no_cascade_actor_ignores_the_earlier_queries():
    agent, _ = _agent("flair-no-cascade")
    assert agent.config.list_encoder == "identity"
    state = torch.rand(6, 6)
    lists = [torch.rand(6, 4, 5) for _ in range(2)]
    with torch.no_grad():
        outputs = [agent.actor.forward_given_prefixes(
            state, agent.actor.encoder.encode_prefixes(q)) for q in lists]
        torch.testing.assert_close(outputs[0], outputs[1])  # list input perturbed: same
        torch.testing.assert_close(outputs[0], agent.actor(state))
        # and the critics score (s, q_i) alone: another prefix, the same values
        scores = [agent.critic(state, agent.actor.encoder.encode_prefixes(q), lists[0])
                  for q in lists]
        torch.testing.assert_close(scores[0], scores[1])
    # FLAIR itself does read the list (the contrast the ablation removes)
    flair, _ = _agent("flair")
    with torch.no_grad():
        outputs = [flair.actor.forward_given_prefixes(
            state, flair.actor.encoder.encode_prefixes(q)) for q in lists]
    torch.testing.assert_close(outputs[0][:, 0], outputs[1][:, 0])  # actor 0: empty list
    assert not torch.allclose(outputs[0][:, 1:], outputs[1][:, 1:])


def test_no_cascade_refuses_another_list_encoder():
    for encoder in ("bilstm", "transformer"):
        with pytest.raises(ConfigError, match=f"agent.list_encoder = '{encoder}'"):
            _agent("flair-no-cascade", list_encoder=encoder)
    agent, spec = _agent("flair-no-cascade", list_encoder="identity")
    assert agent.config.list_encoder == "identity"
    before = _params(agent.actor.actor_parameters())
    metrics = agent.update(replay_batch(agent, spec))
    assert {f"losses/actor_{i}" for i in range(4)} <= set(metrics)
    assert any(_moved(before, agent.actor.actor_parameters()))


# ------------------------------------------------------------------- flair-diversity


def test_diversity_term_on_three_queries():
    # pairwise distances 3, 4 and 5: mean 4
    queries = torch.tensor([[[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]]], requires_grad=True)
    diversity = query_diversity(queries)
    torch.testing.assert_close(diversity, torch.tensor([4.0]))
    diversity.sum().backward()
    grad = queries.grad[0]
    # each query is pushed away from the others: the gradient is the mean of unit vectors
    # from the others to it (over the 3 pairs)
    q = queries.detach()[0]
    for i in range(3):
        want = sum((q[i] - q[j]) / (q[i] - q[j]).norm() for j in range(3) if j != i) / 3
        torch.testing.assert_close(grad[i], want)
    # a small ascent step spreads every pair
    stepped = queries.detach() + 0.1 * queries.grad
    before = torch.cdist(q, q)
    after = torch.cdist(stepped[0], stepped[0])
    off = ~torch.eye(3, dtype=torch.bool)
    assert (after[off] > before[off]).all()
    # coinciding queries: finite gradient, value ~0; one query: 0
    same = torch.zeros(1, 2, 3, requires_grad=True)
    query_diversity(same).sum().backward()
    assert torch.isfinite(same.grad).all()
    assert query_diversity(torch.rand(2, 1, 3)).tolist() == [0.0, 0.0]


def test_diversity_weight_spreads_the_queries_and_zero_is_flair():
    # critics and selection frozen, the actors trained on the diversity term mostly
    kwargs = dict(lr=0.0, critic_lr=0.0, actor_lr=1e-2, selection_anchor=0.0)
    agent, spec = _agent("flair-diversity", diversity_weight=100.0, **kwargs)
    batch = replay_batch(agent, spec)
    spread = [agent.update(batch)["charts/query_diversity"] for _ in range(30)]
    assert spread[-1] > 1.5 * spread[0]
    with pytest.raises(ConfigError, match="agent.diversity_weight"):
        AgentConfig(diversity_weight=-1.0)
    # weight 0: exactly FLAIR's update
    plain, spec = _agent("flair", seed=4)
    zero, _ = _agent("flair-diversity", seed=4, diversity_weight=0.0)
    batch = replay_batch(plain, spec)
    first, second = plain.update(batch), zero.update(batch)
    assert "charts/query_diversity" in second
    second.pop("charts/query_diversity")
    assert first == second
    for a, b in zip(plain.actor.parameters(), zero.actor.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


# --------------------------------------------------------------- train CLI and grids



@pytest.mark.parametrize("name", NEW_AGENTS)
def test_cli_trains_each_agent(name, tmp_path, capsys):
    from flair_rec.cli.main import app, main
    from flair_rec.config import agent_sets

    sets = [arg for item in agent_sets(name, EXPORT_TINY) for arg in ("--set", item)]
    result = CliRunner().invoke(app, ["train", "--env", "recsim", "--agent", name, "--steps",
                                      "200", "--out", str(tmp_path / "run"), "--no-progress",
                                      *sets])
    assert result.exit_code == 0, result.output
    assert f"{name} on recsim" in result.output
    if name == "flair-no-cascade":  # the console script's one-line error, exit 2
        with pytest.raises(SystemExit) as exited:
            main(["train", "--env", "recsim", "--agent", name, "--steps", "200", "--out",
                  str(tmp_path / "bad"), "--no-progress", *sets,
                  "--set", "agent.list_encoder=bilstm"])
        assert exited.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("error: agent.list_encoder = 'bilstm'")
        assert len(err.strip().splitlines()) == 1


def test_experiment_grids_take_every_new_agent(tmp_path):
    """A grid names the new agents like any other: every run's config resolves, with the
    grid-wide settings each agent reads (``flair-rec train --agent`` itself is tested per
    agent above, and a grid run is one such process: tests/test_pipelines.py)."""
    from flair_rec.pipelines.experiment import expand_grid, load_experiment_config

    agents = [*NEW_AGENTS, "cem", "ddpg"]
    names = ", ".join(f'"{name}"' for name in agents)
    path = tmp_path / "grid.toml"
    path.write_text(f"""
[experiment]
envs = ["recsim", "reacher-d5"]
agents = [{names}]
steps = 200
seeds = 1
[agent.ddpg]
envs = ["reacher-d5"]
[set]
"agent.cem_samples" = 16
"agent.diversity_weight" = 0.2
""")
    runs = {run.key: run for run in expand_grid(load_experiment_config(path))}
    assert {key.split("/")[1] for key in runs} == set(agents)
    assert "recsim/ddpg/seed-0" not in runs and "reacher-d5/ddpg/seed-0" in runs


# ----------------------------------------------------------------- learning tests

# The tiny RecSim and loop of test_learning.py (24k env steps, 2 updates per vector step).
# FLAIR's variants and Joint run FLAIR's test config (the RecSim presets' retrieval
# settings: two-tower forms, critic_target "selection", no anchor, gamma 0; the logistic link
# for FLAIR's variants, the squared error for Joint, as their presets); SAC k-NN the
# presets' two-tower forms and gamma 0 (as SAVO's test), SAC defaults otherwise. Gap closed
# (random -> best item) for seeds 0 / 1 / 2, measured on the shared 2-core machine: see
# docs/architecture.md "More comparison agents".
LEARNING_CONFIGS = {
    "sac-knn": dataclasses.replace(RECSIM_CONFIG, gamma=0.0, selection_form="two-tower",
                                   critic_form="two-tower"),
    "joint": FLAIR_RECSIM_CONFIG.replace(selection_link="identity"),  # as its preset
    "flair-no-cascade": FLAIR_RECSIM_CONFIG,
    "flair-diversity": FLAIR_RECSIM_CONFIG,
}
LEARNING_THRESHOLD = 0.5  # lowest of the 12 measured runs: 58% (joint, seed 0)
# FLAIR's variants with the logistic link learn in two thirds of the budget: gap closed at
# 16k steps, seeds 0 / 1 / 2: flair-no-cascade 81% / 74% / 68%, flair-diversity 82% / 75% / 75%
LEARNING_STEPS = {"flair-no-cascade": 16_000, "flair-diversity": 16_000}


@pytest.mark.parametrize("name", NEW_AGENTS)
def test_recsim_agent_closes_a_clear_margin_of_the_gap(name):
    gap = recsim_gap_closed(name, LEARNING_CONFIGS[name], steps=LEARNING_STEPS.get(name, 24_000),
                            updates_per_step=2)
    assert gap >= LEARNING_THRESHOLD
