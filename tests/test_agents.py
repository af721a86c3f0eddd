"""Agents: act/update shapes, which parameters an update moves, propensities, state_dict
round trips, export modules, EnvSpec from real envs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from support.agents import (
    DISCRETE,
    KINDS,
    SMALL,
    SUPPORTED,
    assert_same_updates,
    loaded_through_bytes,
    replay_batch,
    tiny_spec,
)

from flair_rec.agents import AGENTS, AgentConfig, EnvSpec, make_agent
from flair_rec.errors import ConfigError, UsageError
from flair_rec.propensity import slate_probability
from flair_rec.registry import agent_info

NO_ACTOR = {name for name in AGENTS if not agent_info(name).exports}  # retrieval_module raises
NO_EPSILON = {"ddpg", "td3"}  # one candidate, the action: Gaussian action noise only


def _uses_query_noise(name: str, kind: str) -> bool:
    """Whether exploring adds Gaussian noise to queries / actions (Decision.query_noise)."""
    return name != "dqn-oracle" and not (name == "cem" and kind != "continuous")


CASES = [(name, kind) for name in AGENTS for kind in SUPPORTED.get(name, KINDS)]
UNSUPPORTED = [(name, kind) for name in AGENTS for kind in KINDS
               if kind not in SUPPORTED.get(name, KINDS)]


def test_every_agent_declares_the_env_kinds_it_takes():
    assert all(SUPPORTED.values())
    assert SUPPORTED["dqn-oracle"] == DISCRETE and SUPPORTED["ddpg"] == ("continuous",)
    assert NO_ACTOR == {"dqn-oracle", "cem"}


@pytest.mark.parametrize("name,kind", UNSUPPORTED)
def test_unsupported_env_kinds_are_config_errors(name, kind):
    with pytest.raises(ConfigError, match=f"^agent {name}: needs a"):
        _agent(name, kind)


def _agent(name, kind, **changes):
    spec = tiny_spec(kind)
    return make_agent(name, spec=spec, config=AgentConfig(**{**SMALL, **changes}), seed=3), spec


@pytest.mark.parametrize("name,kind", CASES)
def test_act_shapes(name, kind):
    agent, spec = _agent(name, kind)
    obs = np.random.default_rng(1).random((5, *spec.obs_shape), dtype=np.float32)
    for explore in (False, True):
        d = agent.act(obs, explore=explore, step=10)
        if spec.discrete:
            assert d.actions.shape == (5, spec.slate_size) and d.actions.dtype == np.int64
            assert ((d.actions >= 0) & (d.actions < spec.num_items)).all()
            # slates never repeat an item
            assert all(len(set(row)) == spec.slate_size for row in d.actions.tolist())
            assert d.candidate_ids.shape == (5, agent.config.k)
            assert d.candidate_scores.shape == (5, agent.config.k)
        else:
            assert d.actions.shape == (5, spec.action_dim) and d.actions.dtype == np.float32
            assert np.all(np.abs(d.actions) <= 1.0)
            assert d.slate_pscore is None and d.pscore_item_position is None
        if agent.query_shape is None:
            assert d.queries is None
        else:
            assert d.queries.shape == (5, *agent.query_shape)
        assert (d.epsilon > 0) == (explore and name not in NO_EPSILON)
        assert (d.query_noise > 0) == (explore and _uses_query_noise(name, kind))


@pytest.mark.parametrize("name,kind", CASES)
def test_update_metrics_and_targets_move_by_polyak(name, kind):
    agent, spec = _agent(name, kind, tau=0.1)
    batch = replay_batch(agent, spec)
    selection = agent.selection if name == "dqn-oracle" else agent.core.selection
    target_before = [p.detach().clone() for p in selection.q_target.parameters()]
    online_before = [p.detach().clone() for p in selection.q.parameters()]
    actor_target_before = (None if name in NO_ACTOR
                           else [p.detach().clone() for p in agent.actor_target.parameters()])
    metrics = agent.update(batch)
    assert "losses/selection" in metrics and "charts/q_mean" in metrics
    assert all(math.isfinite(v) for v in metrics.values())
    if name == "flair":
        assert {f"losses/critic_{i}" for i in range(4)} <= set(metrics)
        assert {f"losses/actor_{i}" for i in range(4)} <= set(metrics)
    elif name not in NO_ACTOR:
        assert "losses/actor_0" in metrics
    # online selection moved; its target moved exactly by polyak towards the new online
    assert any(_changed(online_before, selection.q.parameters()))
    for old, new, online in zip(target_before, selection.q_target.parameters(),
                                selection.q.parameters(), strict=True):
        torch.testing.assert_close(new, 0.9 * old + 0.1 * online.detach())
    if actor_target_before is not None:
        for old, new, online in zip(actor_target_before, agent.actor_target.parameters(),
                                    agent.actor.parameters(), strict=True):
            torch.testing.assert_close(new, 0.9 * old + 0.1 * online.detach())


def _params(module):
    return [p.detach().clone() for p in module]


def _changed(before, module) -> list[bool]:
    return [not torch.equal(a, b.detach()) for a, b in zip(before, module, strict=True)]


@pytest.mark.parametrize("encoder", ["deepset", "bilstm", "transformer", "identity"])
def test_flair_update_moves_only_what_it_should(encoder):
    # actor_lr = 0: only the critics, the shared encoder and the selection Q move
    agent, spec = _agent("flair", "m1", actor_lr=0.0, list_encoder=encoder)
    batch = replay_batch(agent, spec)
    actor_only = _params(agent.actor.actor_parameters())
    critic = _params(agent.critic.parameters())
    enc = _params(agent.actor.encoder.parameters())
    agent.update(batch)
    assert not any(_changed(actor_only, agent.actor.actor_parameters()))
    assert all(_changed(critic, agent.critic.parameters()))
    if encoder != "identity":
        assert any(_changed(enc, agent.actor.encoder.parameters()))
    # critic_lr = 0 and lr = 0: only the actors move (the encoder is the critic's)
    agent, spec = _agent("flair", "m1", critic_lr=0.0, lr=0.0, list_encoder=encoder)
    batch = replay_batch(agent, spec)
    actor_only = _params(agent.actor.actor_parameters())
    critic = _params(agent.critic.parameters())
    enc = _params(agent.actor.encoder.parameters())
    selection = _params(agent.core.selection.q.parameters())
    agent.update(batch)
    assert any(_changed(actor_only, agent.actor.actor_parameters()))
    assert not any(_changed(critic, agent.critic.parameters()))
    assert not any(_changed(enc, agent.actor.encoder.parameters()))
    assert not any(_changed(selection, agent.core.selection.q.parameters()))


@pytest.mark.parametrize("kind", ["m1", "slate", "grid"])
def test_flair_selection_anchor_pulls_queries_onto_items(kind):
    # the anchor is the selection Q's best item near each query; with the critics and the
    # selection Q frozen, a strong anchor shrinks the query -> anchor distance
    agent, spec = _agent("flair", kind, lr=0.0, critic_lr=0.0, actor_lr=1e-2,
                         selection_anchor=100.0)
    batch = replay_batch(agent, spec)
    distances = [agent.update(batch)["charts/anchor_distance"] for _ in range(100)]
    assert distances[-1] < 0.5 * distances[0]
    off, spec = _agent("flair", kind, selection_anchor=0.0)
    assert "charts/anchor_distance" not in off.update(replay_batch(off, spec))
    with pytest.raises(ConfigError, match="agent.selection_anchor"):
        AgentConfig(selection_anchor=-1.0)


@pytest.mark.parametrize("name", ["ddpg-knn", "ddpg2-knn"])
def test_knn_actor_is_trained_through_its_critic(name):
    agent, spec = _agent(name, "m1", lr=0.0, critic_lr=0.0)
    batch = replay_batch(agent, spec)
    actor = _params(agent.actor.parameters())
    selection = _params(agent.core.selection.q.parameters())
    agent.update(batch)
    assert any(_changed(actor, agent.actor.parameters()))
    assert not any(_changed(selection, agent.core.selection.q.parameters()))
    if name == "ddpg2-knn":
        # with actor_lr = 0 the retrieval critic still learns
        agent, spec = _agent(name, "m1", actor_lr=0.0)
        batch = replay_batch(agent, spec)
        critic = _params(agent.training.critic.parameters())
        actor = _params(agent.actor.parameters())
        agent.update(batch)
        assert all(_changed(critic, agent.training.critic.parameters()))
        assert not any(_changed(actor, agent.actor.parameters()))


@pytest.mark.parametrize("name", ["flair", "ddpg-knn", "ddpg2-knn", "dqn-oracle", "joint",
                                  "flair-no-cascade", "flair-diversity"])
@pytest.mark.parametrize("kind", ["m1", "slate"])
def test_propensities_none_with_query_noise_exact_without(name, kind):
    obs = np.random.default_rng(2).random((8, 6), dtype=np.float32)
    noisy, spec = _agent(name, kind, query_noise_start=0.3, epsilon_start=0.3)
    d = noisy.act(obs, explore=True, step=0)
    if name == "dqn-oracle":  # no queries, never noise: always exact
        assert ((d.slate_pscore > 0) & (d.slate_pscore <= 1)).all()
    else:
        assert d.query_noise == pytest.approx(0.3)
        assert d.slate_pscore is None and d.pscore_item_position is None
    clean, spec = _agent(name, kind, query_noise_start=0.0, query_noise_end=0.0,
                         epsilon_start=0.3)
    d = clean.act(obs, explore=True, step=0)
    assert d.query_noise == 0.0 and d.epsilon == pytest.approx(0.3)
    pool = "catalog" if name == "dqn-oracle" else clean.config.exploration_pool
    expected = slate_probability(d.actions, d.candidate_ids, d.candidate_scores, epsilon=0.3,
                                 pool=pool, num_items=spec.num_items)
    np.testing.assert_allclose(d.slate_pscore, expected)
    assert d.pscore_item_position.shape == (8, spec.slate_size)
    assert np.all((d.slate_pscore > 0) & (d.slate_pscore <= 1))
    greedy = clean.act(obs, explore=False)
    np.testing.assert_allclose(greedy.slate_pscore, 1.0)
    # the greedy slate is the top-m candidates by selection score
    order = np.argsort(-greedy.candidate_scores, axis=1, kind="stable")
    top = np.take_along_axis(greedy.candidate_ids, order, axis=1)
    for row, slate in zip(top, greedy.actions, strict=True):
        unique = list(dict.fromkeys(row.tolist()))
        assert slate.tolist() == unique[: spec.slate_size]


def test_query_noise_and_epsilon_decay_linearly():
    agent, spec = _agent("flair", "m1", query_noise_start=0.4, query_noise_end=0.0,
                         query_noise_decay=100, epsilon_start=0.5, epsilon_end=0.1,
                         epsilon_decay=200)
    obs = np.zeros((2, 6), dtype=np.float32)
    d = agent.act(obs, explore=True, step=50)
    assert d.query_noise == pytest.approx(0.2) and d.epsilon == pytest.approx(0.4)
    d = agent.act(obs, explore=True, step=10_000)
    assert d.query_noise == 0.0 and d.epsilon == pytest.approx(0.1)
    assert ((d.slate_pscore > 0) & (d.slate_pscore <= 1)).all()  # noise decayed: exact again


@pytest.mark.parametrize("name,kind", [c for c in CASES if c[1] in ("m1", "continuous")])
def test_retrieval_and_selection_modules_match_act(name, kind):
    agent, spec = _agent(name, kind)
    obs = np.random.default_rng(4).random((6, *spec.obs_shape), dtype=np.float32)
    state = torch.from_numpy(obs.reshape(6, -1))
    greedy = agent.act(obs, explore=False)
    selection = agent.selection_module()
    if name in NO_ACTOR:
        with pytest.raises(UsageError, match="no retrieval actor"):
            agent.retrieval_module()
    else:
        module = agent.retrieval_module()
        with torch.no_grad():
            first, second = module(state), module(state)
        torch.testing.assert_close(first, second)
        np.testing.assert_allclose(first.numpy(), greedy.queries, atol=1e-6)
        assert first.shape == (6, *agent.query_shape)
    if spec.discrete:
        items = torch.from_numpy(spec.representations[greedy.candidate_ids])
    elif name in ("flair", "savo", "ddpg", "td3"):  # the queries are the candidates
        items = torch.from_numpy(greedy.queries)
    elif name == "cem":  # the best action found
        items = torch.from_numpy(greedy.actions[:, None])
    else:  # k-NN baselines: the query and Gaussian samples around it
        items = None
    if items is not None:
        with torch.no_grad():
            scores = selection(state, items)
        np.testing.assert_allclose(scores.numpy(), greedy.candidate_scores, atol=1e-5)


@pytest.mark.parametrize("name,kind", [c for c in CASES if c[1] in ("m1", "continuous")])
def test_state_dict_round_trip(name, kind):
    agent, spec = _agent(name, kind)
    batch = replay_batch(agent, spec)
    agent.update(batch)
    copy = loaded_through_bytes(_agent(name, kind)[0], agent)
    obs = np.random.default_rng(5).random((4, *spec.obs_shape), dtype=np.float32)
    a, b = agent.act(obs, explore=True, step=3), copy.act(obs, explore=True, step=3)
    np.testing.assert_array_equal(a.actions, b.actions)  # same nets and same RNG state
    assert_same_updates(agent, copy, batch)  # same optimiser state


def test_make_agent_errors_and_seeding():
    spec = tiny_spec("m1")
    with pytest.raises(ConfigError, match="unknown agent"):
        make_agent("sac", spec=spec, config=AgentConfig(), seed=0)
    with pytest.raises(ConfigError, match="discrete"):
        make_agent("dqn-oracle", spec=tiny_spec("continuous"), config=AgentConfig(), seed=0)
    with pytest.raises(ConfigError, match="agent.k"):
        make_agent("flair", spec=tiny_spec("slate"), config=AgentConfig(k=2), seed=0)
    with pytest.raises(ConfigError, match="agent.list_encoder"):
        AgentConfig(list_encoder="gru")
    a = make_agent("flair", spec=spec, config=AgentConfig(**SMALL), seed=1)
    b = make_agent("flair", spec=spec, config=AgentConfig(**SMALL), seed=1)
    c = make_agent("flair", spec=spec, config=AgentConfig(**SMALL), seed=2)
    pa, pb, pc = (next(x.actor.parameters()) for x in (a, b, c))
    assert torch.equal(pa, pb) and not torch.equal(pa, pc)


def test_env_spec_from_real_envs():
    import gymnasium as gym

    import flair_rec.envs  # noqa: F401  (registers the ids)

    env = gym.make("FlairRec/RecSim-v0", num_items=100, dim=8)
    spec = EnvSpec.from_env(env)
    assert spec.discrete and spec.obs_shape == env.observation_space.shape
    assert spec.representations.shape == (100, 8) and spec.action_dim == 8
    assert spec.slate_size == 1 and not spec.obs_encoder
    vec = flair_rec.envs.make_vector("FlairRec/RecSim-v0", 3, seed=0, num_items=100, dim=8,
                                     slate_size=2)
    spec = EnvSpec.from_env(vec)
    assert spec.slate_size == 2 and spec.representations.shape == (100, 8)
    mine = gym.make("FlairRec/MineWorld-small-v0")
    spec = EnvSpec.from_env(mine)
    assert spec.obs_shape == (8, 8, 3) and spec.obs_encoder and spec.num_items == 14
    agent = make_agent("flair", spec=spec, config=AgentConfig(**SMALL), seed=0)
    obs, _ = mine.reset(seed=0)
    d = agent.act(obs[None], explore=True)
    mine.step(int(d.actions[0, 0]))


@pytest.mark.parametrize("m", [1, 3])
def test_exact_torch_search_matches_faiss(m):
    from flair_rec.agents.retriever import CandidateRetriever

    rng = np.random.default_rng(0)
    reps = rng.random((700, 6), dtype=np.float32)
    spec = EnvSpec(obs_shape=(6,), discrete=True, representations=reps, action_dim=6,
                   slate_size=m)
    retriever = CandidateRetriever(spec, AgentConfig(), chunk=64)
    assert retriever.exact
    queries = rng.random((100, 4, 6), dtype=np.float32)
    exact_nearest, exact_knn = retriever.retrieve(queries), retriever.neighbours(queries, 5)
    retriever.exact = False  # through faiss IndexFlatL2
    np.testing.assert_array_equal(exact_nearest, retriever.retrieve(queries))
    np.testing.assert_array_equal(exact_knn, retriever.neighbours(queries, 5))
    if m > 1:  # slates get distinct candidates per row
        assert all(len(set(row)) == 4 for row in exact_nearest.tolist())
    # brute force
    distances = ((queries[:, :, None, :] - reps[None, None]) ** 2).sum(-1)  # (B, 4, N)
    if m == 1:
        np.testing.assert_array_equal(exact_nearest, distances.argmin(-1))


@pytest.mark.parametrize("kind", ["m1", "slate"])
def test_flair_selection_critic_targets_ignore_explored_actions(kind):
    """critic_target="selection": critic i regresses max_{j<=i} Q_sel_targ(s, item(q_j)) for
    the stored list, whatever item was executed (an ε-explored item is not in the list)."""
    agent, spec = _agent("flair", kind, critic_target="selection")
    batch = replay_batch(agent, spec)
    state = torch.as_tensor(batch.obs).reshape(len(batch.obs), -1)
    queries = batch.queries
    targets = agent._critic_targets(state, queries, batch.rewards)
    positions = agent.core.retriever.retrieve(queries.numpy())  # (B, k) the list's items
    items = torch.as_tensor(spec.representations[positions])
    with torch.no_grad():
        values = agent.core.selection.q_target(state, items).numpy()  # (B, k)
    expected = np.maximum.accumulate(values, axis=1)
    np.testing.assert_allclose(targets.numpy(), expected, rtol=1e-6, atol=1e-6)
    # monotone along the list: a later critic's target is never below an earlier one
    assert (np.diff(targets.numpy(), axis=1) >= 0).all()
    # independent of the executed (possibly explored) action and of its reward
    other = agent._critic_targets(state, queries, batch.rewards * 0 + 123.0)
    np.testing.assert_array_equal(other.numpy(), targets.numpy())


def test_flair_td_critic_targets_are_the_executed_td_target():
    agent, spec = _agent("flair", "m1", critic_target="td")
    batch = replay_batch(agent, spec)
    state = torch.as_tensor(batch.obs).reshape(len(batch.obs), -1)
    target = torch.arange(len(batch.obs), dtype=torch.float32)
    out = agent._critic_targets(state, batch.queries, target)
    assert out.shape == (len(batch.obs), agent.config.k)
    np.testing.assert_array_equal(out.numpy(), target[:, None].expand(-1, 4).numpy())


@pytest.mark.parametrize("skip", [False, True])
@pytest.mark.parametrize("name", ["flair", "dqn-oracle"])
def test_two_tower_forms_score_like_forward(name, skip):
    agent, spec = _agent(name, "m1", selection_form="two-tower", critic_form="two-tower",
                         tower_skip=skip)
    q = (agent.core.selection if name == "flair" else agent.selection).q
    state = torch.rand(3, 6)
    reps = torch.from_numpy(spec.representations)
    with torch.no_grad():
        catalog = q.score_catalog(state, reps)  # (3, N)
        direct = q(state, reps[None].expand(3, -1, -1))
    np.testing.assert_allclose(catalog.numpy(), direct.numpy(), rtol=1e-5, atol=1e-5)
    if name == "flair":  # the two-tower critics train like the MLP ones
        metrics = agent.update(replay_batch(agent, spec))
        assert all(math.isfinite(v) for v in metrics.values())


def test_logistic_selection_link_fits_click_probabilities():
    """selection_link="logistic": the selection Q's output is a logit fitted by binary
    cross-entropy, so on a fixed batch with a constant click rate its sigmoid converges to
    that rate (a squared-error fit of the same batch would converge to the rate itself)."""
    from flair_rec.agents.selection import SelectionLearner

    spec = tiny_spec("m1")
    config = AgentConfig(**{**SMALL, "gamma": 0.0, "selection_link": "logistic",
                            "lr": 0.05, "grad_clip": 0.0})
    torch.manual_seed(0)
    learner = SelectionLearner(spec, config)
    state = torch.rand(256, 6)
    items = torch.as_tensor(spec.representations[np.arange(256) % 60])[:, None, :]
    clicks = (torch.arange(256) % 4 == 0).to(torch.float32)  # rate 0.25 over the batch
    for _ in range(300):
        learner.update(state, items, clicks)
    with torch.no_grad():
        logits = learner.q(state, items)[:, 0]
    assert abs(float(torch.sigmoid(logits).mean()) - 0.25) < 0.02
    metrics = learner.update(state, items, clicks)
    # the loss is the cross-entropy of the logits, the chart a probability
    expected = torch.nn.functional.binary_cross_entropy_with_logits(logits, clicks)
    assert metrics["losses/selection"] == pytest.approx(float(expected), rel=1e-5)
    assert metrics["charts/q_mean"] == pytest.approx(float(torch.sigmoid(logits).mean()),
                                                     rel=1e-5)
    with pytest.raises(ConfigError, match="rewards in \\[0, 1\\]"):
        learner.update(state, items, clicks * 2.0)


def test_logistic_selection_link_needs_a_bandit_target():
    with pytest.raises(ConfigError, match="selection_link='logistic'.*gamma=0"):
        AgentConfig(selection_link="logistic", gamma=0.99)
    with pytest.raises(ConfigError, match="agent.selection_link"):
        AgentConfig(selection_link="probit", gamma=0.0)


def test_tower_skip_is_a_linear_path_around_the_item_tower():
    """tower_skip: the item embedding is the tower's output plus a linear map of the item, so
    with the tower's output layer zeroed the score is exactly bilinear in (state, item)."""
    agent, spec = _agent("dqn-oracle", "m1", selection_form="two-tower", tower_skip=True)
    q = agent.selection.q
    with torch.no_grad():
        q.item_tower[-1].weight.zero_()
        q.item_tower[-1].bias.zero_()
        reps = torch.from_numpy(spec.representations)
        state = torch.rand(3, 6)
        left = q.state_tower(q.state_encoder(state))  # (3, T + 1)
        right = reps @ q.item_skip.weight.T  # (N, T + 1)
        expected = left[:, :-1] @ right[:, :-1].T + left[:, -1:] + right[None, :, -1]
        np.testing.assert_allclose(q.score_catalog(state, reps).numpy(), expected.numpy(),
                                   rtol=1e-5, atol=1e-5)
    with pytest.raises(ConfigError, match="tower_skip"):
        AgentConfig(tower_skip=True, selection_form="mlp")


@pytest.mark.parametrize("init", ["diverse", "shared"])
def test_cascade_init_shared_starts_every_actor_and_critic_as_the_first(init):
    agent, _ = _agent("flair", "m1", cascade_init=init)
    layers = [m for net in (agent.actor, agent.critic) for m in net.modules()
              if hasattr(m, "forward_member") and hasattr(m, "weight")]
    assert layers  # the batched layers of the k actors and k critics
    for layer in layers:
        same = all(torch.equal(layer.weight[i], layer.weight[0])
                   for i in range(1, layer.weight.shape[0]))
        assert same == (init == "shared")
    # the target actor starts equal to the actor either way
    for p, t in zip(agent.actor.parameters(), agent.actor_target.parameters(), strict=True):
        assert torch.equal(p, t)
