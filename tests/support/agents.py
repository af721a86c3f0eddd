"""Small agents on made-up env specs, for the agent tests: the specs of each test env kind,
the small networks, the env kinds each agent takes, a replay batch its own acting filled, a
stand-in critic and a state_dict round trip."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from torch import nn

from flair_rec.agents import AGENTS, EnvSpec
from flair_rec.registry import agent_info
from flair_rec.replay import ReplayBuffer

SMALL = dict(k=4, batch_size=32, selection_hidden=(16, 8), actor_hidden=(16, 16, 16),
             critic_hidden=(16,), encoder_dim=8)


def tiny_spec(kind: str) -> EnvSpec:
    """The spec of a test env kind: ``m1``, ``slate`` (m = 3) or ``grid`` over 60 items of
    dimension 5, or ``continuous`` (a Box of 3)."""
    rng = np.random.default_rng(0)
    if kind == "continuous":
        return EnvSpec(obs_shape=(7,), discrete=False, representations=None, action_dim=3,
                       action_low=(-1.0,) * 3, action_high=(1.0,) * 3)
    reps = rng.random((60, 5), dtype=np.float32)
    if kind == "grid":
        return EnvSpec(obs_shape=(4, 4, 3), discrete=True, representations=reps, action_dim=5,
                       obs_encoder=True)
    return EnvSpec(obs_shape=(6,), discrete=True, representations=reps, action_dim=5,
                   slate_size=3 if kind == "slate" else 1)


KINDS = ("m1", "slate", "continuous", "grid")
DISCRETE = ("m1", "slate", "grid")
# The test env kinds each agent takes, from the env kinds it declares (its ENVS); on the
# others making it is a ConfigError naming the agent ("agent NAME: needs a ...").
SUPPORTED = {name: tuple(kind for kind in KINDS if ("discrete" if kind in DISCRETE else
                                                    "continuous") in agent_info(name).envs)
             for name in AGENTS}


def acted_buffer(agent, spec: EnvSpec, rng: np.random.Generator, *, rows: int = 64,
                 store: bool = True) -> ReplayBuffer:
    """A replay buffer of ``rows`` transitions of the agent's own exploring decisions on random
    states (random rewards, next states and ends), with the candidates acting retrieved where
    the agent stores them (unless not ``store``)."""
    candidate_shape = getattr(agent, "candidate_shape", None) if store else None
    buffer = ReplayBuffer(1000, spec.obs_shape, spec.action_shape, spec.action_dtype,
                          query_shape=agent.query_shape, candidate_shape=candidate_shape)
    for _ in range(rows // 16):
        obs = rng.random((16, *spec.obs_shape), dtype=np.float32)
        decision = agent.act(obs, explore=True, step=0)
        buffer.add(obs, decision.actions, rng.random(16), rng.random(obs.shape),
                   rng.random(16) < 0.2, queries=decision.queries,
                   candidates=None if candidate_shape is None else decision.candidate_ids)
    return buffer


def replay_batch(agent, spec: EnvSpec, rows: int = 64, seed: int = 0):
    """A batch of 32 sampled from an ``acted_buffer`` of ``rows`` transitions."""
    rng = np.random.default_rng(seed)
    return acted_buffer(agent, spec, rng, rows=rows).sample(32, rng)


def loaded_through_bytes(fresh, agent):
    """``fresh`` (an agent of the same kind) with ``agent``'s state_dict loaded through bytes,
    as from a checkpoint: no tensor shared with ``agent``."""
    buffer = io.BytesIO()
    torch.save(agent.state_dict(), buffer)
    buffer.seek(0)
    fresh.load_state_dict(torch.load(buffer, weights_only=False))
    return fresh


def assert_same_updates(agent, other, batch, times: int = 1) -> None:
    """The two agents' next ``times`` updates on ``batch`` report the same metrics (but for
    float rounding): the same networks, optimiser states and random streams."""
    for _ in range(times):
        assert agent.update(batch) == pytest.approx(other.update(batch), rel=1e-6, abs=1e-7)


class Coordinate(nn.Module):
    """A stand-in critic: ``Q(s, a) = a[axis] + s[0]``."""

    def __init__(self, axis: int) -> None:
        super().__init__()
        self.axis = axis

    def forward(self, state: torch.Tensor, items: torch.Tensor) -> torch.Tensor:
        return items[..., self.axis] + state[:, :1]
