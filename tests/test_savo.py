"""SAVO (``flair_rec/agents/savo.py``): pruned surrogate targets, per-actor gradients, the
delayed TD3 schedule across a checkpoint, export + serving through the CLI, and a learning
test on the tiny RecSim of ``test_learning.py``."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from support.agents import Coordinate, assert_same_updates, loaded_through_bytes, replay_batch
from support.learning import (
    RECSIM_CONFIG,
    recsim_gap_closed,
)
from support.settings import EXPORT_TINY
from typer.testing import CliRunner

from flair_rec.agents import AgentConfig, EnvSpec, make_agent
from flair_rec.agents.savo import pruned_targets
from flair_rec.agents.twin import TwinSelectionQ
from flair_rec.errors import ConfigError

SMALL = dict(k=3, batch_size=32, selection_hidden=(16, 8), actor_hidden=(16, 16, 16),
             critic_hidden=(16,), encoder_dim=8)


def _spec(seed: int = 0) -> EnvSpec:
    reps = np.random.default_rng(seed).random((60, 5), dtype=np.float32)
    return EnvSpec(obs_shape=(6,), discrete=True, representations=reps, action_dim=5)


def test_surrogate_targets_are_the_cumulative_max_of_the_target_critic():
    # 4 items in D = 2; the twin target critic is min(c_x + s_0, c_y + s_0), so the items
    # are worth min(1, 2) = 1, min(3, 0) = 0, min(2, 2) = 2, min(0, 5) = 0 (plus s_0)
    reps = np.array([[1, 2], [3, 0], [2, 2], [0, 5]], dtype=np.float32)
    spec = EnvSpec(obs_shape=(2,), discrete=True, representations=reps, action_dim=2)
    agent = make_agent("savo", spec=spec, config=AgentConfig(**SMALL), seed=0)
    agent.core.selection.q_target = TwinSelectionQ(Coordinate(0), Coordinate(1))
    state = torch.tensor([[0.0, 0.0], [10.0, 0.0]])
    lists = [[2, 1, 0], [1, 0, 3]]  # each proposal sits next to one item: its 1-NN
    proposals = torch.from_numpy(reps[lists] + 0.1)  # (B=2, K=3, D=2)
    targets = agent._surrogate_targets(state, proposals)
    # row 0: values [2, 0, 1] -> [2, 2, 2]; row 1: values [10, 11, 10] -> [10, 11, 11]
    torch.testing.assert_close(targets, torch.tensor([[2.0, 2.0, 2.0], [10.0, 11.0, 11.0]]))
    torch.testing.assert_close(pruned_targets(torch.tensor([[3.0, -1.0, 4.0, 1.0]])),
                               torch.tensor([[3.0, 3.0, 4.0, 4.0]]))


def test_surrogate_targets_on_continuous_proposals_and_twin_min():
    spec = EnvSpec(obs_shape=(4,), discrete=False, representations=None, action_dim=2)
    agent = make_agent("savo", spec=spec, config=AgentConfig(**SMALL), seed=0)
    agent.core.selection.q_target = TwinSelectionQ(Coordinate(0), Coordinate(1))
    state = torch.zeros(1, 4)
    proposals = torch.tensor([[[0.5, -0.5], [0.2, 0.3], [0.9, 0.1]]])  # the candidates
    # twin-min values [-0.5, 0.2, 0.1] -> cumulative max [-0.5, 0.2, 0.2]
    torch.testing.assert_close(agent._surrogate_targets(state, proposals),
                               torch.tensor([[-0.5, 0.2, 0.2]]))


def test_each_actors_gradients_flow_only_into_its_own_parameters():
    spec = _spec()
    agent = make_agent("savo", spec=spec, config=AgentConfig(**SMALL), seed=0)
    state = torch.from_numpy(np.random.default_rng(1).random((16, 6), dtype=np.float32))
    losses = agent._actor_losses(state)  # (K,)
    assert losses.shape == (3,)
    modules = (agent.actor, agent.surrogate)
    for i in range(3):
        for module in modules:
            module.zero_grad(set_to_none=True)
        losses[i].backward(retain_graph=True)
        for layer in agent.actor.actors.layers:  # batched: member j is slice j
            for grad in (layer.weight.grad, layer.bias.grad):
                norms = grad.flatten(1).norm(dim=1)  # (K,)
                assert norms[i] > 0
                assert torch.all(norms[torch.arange(3) != i] == 0)
        assert all(p.grad is None for p in agent.actor.encoder.parameters())
        assert all(p.grad is None for p in agent.surrogate.parameters())
    # the surrogates are trainable again after the frozen actor pass
    assert all(p.requires_grad for p in agent.surrogate.parameters())


def test_actors_and_targets_update_every_policy_delay_updates():
    spec = _spec()
    agent = make_agent("savo", spec=spec, config=AgentConfig(**SMALL, policy_delay=3), seed=0)
    batch = replay_batch(agent, spec)

    def moved(before, params) -> bool:
        return any(not torch.equal(a, b) for a, b in zip(before, params, strict=True))

    seen = []
    for _ in range(6):
        actor = [p.detach().clone() for p in agent.actor.actor_parameters()]
        target = [p.detach().clone() for p in agent.core.selection.q_target.parameters()]
        metrics = agent.update(batch)
        actor_moved = moved(actor, agent.actor.actor_parameters())
        target_moved = moved(target, agent.core.selection.q_target.parameters())
        assert actor_moved == target_moved == ("losses/actor_0" in metrics)
        assert {f"losses/surrogate_{i}" for i in range(3)} <= set(metrics)
        seen.append(actor_moved)
    assert seen == [True, False, False, True, False, False]
    with pytest.raises(ConfigError, match="agent.policy_delay"):
        AgentConfig(policy_delay=0)
    with pytest.raises(ConfigError, match="agent.target_noise"):
        AgentConfig(target_noise=-0.1)


def test_state_dict_round_trip_keeps_the_delayed_schedule():
    spec = _spec()
    config = AgentConfig(**SMALL, gamma=0.9)  # gamma > 0: the target smoothing draws noise
    agent = make_agent("savo", spec=spec, config=config, seed=0)
    batch = replay_batch(agent, spec)
    for _ in range(3):  # an odd count: the next update skips the actors
        agent.update(batch)
    restored = loaded_through_bytes(make_agent("savo", spec=spec, config=config, seed=1), agent)
    obs = np.random.default_rng(5).random((4, 6), dtype=np.float32)
    a, b = agent.act(obs, explore=True, step=3), restored.act(obs, explore=True, step=3)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.queries, b.queries)
    assert_same_updates(agent, restored, batch, times=2)
    for x, y in zip(agent.selection_module().parameters(), restored.selection_module().parameters(),
                    strict=True):
        torch.testing.assert_close(x, y)


def test_cli_train_export_recommend_round_trip(tmp_path):
    import onnxruntime as ort

    from flair_rec.cli.main import app
    from flair_rec.serving import load_bundle
    from flair_rec.training import load_run

    runner = CliRunner()
    run_dir, bundle = tmp_path / "run", tmp_path / "bundle"
    sets = [arg for item in EXPORT_TINY for arg in ("--set", item)]
    result = runner.invoke(app, ["train", "--env", "recsim", "--agent", "savo", "--steps", "300",
                                 "--out", str(run_dir), "--no-progress", *sets])
    assert result.exit_code == 0, result.output
    assert "savo on recsim" in result.output
    result = runner.invoke(app, ["export", str(run_dir), "--out", str(bundle)])
    assert result.exit_code == 0, result.output
    manifest = load_bundle(bundle).manifest
    assert manifest.agent == "savo" and manifest.k == 4
    assert (manifest.num_queries, manifest.neighbours_per_query) == (4, 1)

    # onnxruntime equals torch: the K actors and the twin-min critic
    run = load_run(run_dir)
    rng = np.random.default_rng(0)
    states = rng.standard_normal((64, manifest.state_dim)).astype(np.float32)
    reps = np.load(bundle / "representations.npy")
    items = reps[rng.integers(0, 200, (64, 9))]  # a different n than at export
    actor = ort.InferenceSession(str(bundle / "actor.onnx"), providers=["CPUExecutionProvider"])
    scorer = ort.InferenceSession(str(bundle / "selection.onnx"),
                                  providers=["CPUExecutionProvider"])
    with torch.no_grad():
        want_q = run.agent.retrieval_module()(torch.from_numpy(states)).numpy()
        want_s = run.agent.selection_module()(torch.from_numpy(states),
                                              torch.from_numpy(items)).numpy()
    np.testing.assert_allclose(actor.run(None, {"state": states})[0], want_q, atol=1e-5)
    np.testing.assert_allclose(scorer.run(None, {"state": states, "items": items})[0], want_s,
                               atol=1e-5)

    # `flair-rec recommend` serves the agent's own greedy item and candidates
    state = states[:1]
    result = runner.invoke(app, ["recommend", str(bundle), "--json", "--state",
                                 ",".join(f"{v:.9g}" for v in state[0])])
    assert result.exit_code == 0, result.output
    row = json.loads(result.output.strip().splitlines()[-1])
    decision = run.agent.act(state, explore=False)
    assert row["items"] == run.item_ids[decision.actions[0]].tolist()
    assert set(row["candidates"]) == set(run.item_ids[decision.candidate_ids[0]].tolist())


# The tiny RecSim of test_learning.py with the RecSim presets' forms, as FLAIR's learning test:
# two-tower critic and surrogates, gamma 0 (FLAIR's critic_target / selection_anchor do not
# apply); SAVO's TD3 settings are the AgentConfig defaults (policy_delay 2). Seeds 0 / 1 / 2
# closed 57% / 67% / 70% of the gap (FLAIR's test, seed 0: 69%).
SAVO_RECSIM_CONFIG = dataclasses.replace(RECSIM_CONFIG, gamma=0.0, selection_form="two-tower",
                                         critic_form="two-tower")


def test_recsim_savo_closes_a_clear_margin_of_the_gap():
    gap = recsim_gap_closed("savo", SAVO_RECSIM_CONFIG, steps=24_000, updates_per_step=2)
    assert gap >= 0.4
