"""What every agent shares: its declaration, its state from declared parts, its export.

An agent class declares, next to its code (``flair_rec.registry`` reads these class
attributes from the source with ``ast``, without importing torch, for the CLI, the config
checks, the grids and the tests):

* ``ENVS``: the env kinds it runs on, ``"discrete"`` (an item catalog: RecSim, MineWorld)
  and / or ``"continuous"`` (an action box: Reacher);
* ``EXPORTS``: whether it has a retrieval actor that ``flair-rec export`` writes as
  ``actor.onnx`` (``NOT_EXPORTED_BECAUSE`` says why not, in the refusal);
* ``OPTIONS``: the agent-specific ``AgentConfig`` fields it reads (the fields every agent
  reads are ``flair_rec.spec.SHARED_OPTIONS``), and ``OFFLINE_OPTIONS``: those read when it
  trains from a decision log (empty: ``flair-rec train --logs`` does not train it).

And for its state and export:

* ``PARTS``: attribute paths of what ``state_dict`` saves, each under its last name
  (``"core.selection"`` -> ``"selection"``): modules, optimisers, learners (anything with
  ``state_dict`` / ``load_state_dict``) and plain tensors (saved as a copy); the agent's
  numpy RNG and update counter follow;
* ``RETRIEVAL``: the path of the module exported as ``actor.onnx``; ``SELECTION``: of the
  one exported as ``selection.onnx``.

The defaults do nothing special (Pearl-style): an agent on both kinds of env, exported,
with no options of its own and nothing saved but its RNG and counter.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from flair_rec.errors import UsageError
from flair_rec.profiling import stage
from flair_rec.replay import Batch
from flair_rec.spec import AgentConfig, Decision, EnvSpec


def flat_state(obs: np.ndarray | torch.Tensor, state_dim: int) -> torch.Tensor:
    """Observations ``(B, *obs_shape)`` -> float32 ``(B, S)`` tensor."""
    tensor = torch.as_tensor(np.asarray(obs) if not torch.is_tensor(obs) else obs)
    return tensor.reshape(-1, state_dim).to(torch.float32)


def _attribute(owner: object, path: str) -> Any:
    for name in path.split("."):
        owner = getattr(owner, name)
    return owner


class Parts:
    """``state_dict`` / ``load_state_dict`` from the declared ``PARTS`` (see the module
    docstring); the selection learners and the actor-training parts use it too."""

    PARTS: tuple[str, ...] = ()

    def parts(self) -> tuple[str, ...]:
        """The paths saved, in order (``PARTS``; an agent with a plugged-in part adds its)."""
        return self.PARTS

    def state_dict(self) -> dict:
        state: dict = {}
        for path in self.parts():
            part = _attribute(self, path)
            state[path.rpartition(".")[2]] = (part.clone() if torch.is_tensor(part)
                                              else part.state_dict())
        return state

    def load_state_dict(self, state: dict) -> None:
        for path in self.parts():
            owner_path, _, name = path.rpartition(".")
            owner = _attribute(self, owner_path) if owner_path else self
            if torch.is_tensor(getattr(owner, name)):
                setattr(owner, name, state[name].clone())
            else:
                getattr(owner, name).load_state_dict(state[name])


class AgentBase(Parts):
    """The base of every agent: declarations with do-nothing defaults, the state of its
    ``PARTS`` plus its RNG (``self.rng``) and update counter (``self.updates``), and the
    modules export takes."""

    name: str = ""
    ENVS: tuple[str, ...] = ("discrete", "continuous")
    EXPORTS: bool = True
    NOT_EXPORTED_BECAUSE: str = ""
    OPTIONS: tuple[str, ...] = ()
    OFFLINE_OPTIONS: tuple[str, ...] = ()
    RETRIEVAL: str = "actor"
    SELECTION: str = "core.selection.q"

    rng: np.random.Generator
    updates: int
    candidate_shape: tuple[int, ...] | None = None
    """The replay buffer's stored candidates per row (None: it stores none)."""
    epsilon_mixing: bool = True
    """Whether acting ε-mixes over the candidates (DDPG / TD3 have one: the action)."""

    def __init__(self, *, spec: EnvSpec, config: AgentConfig, seed: int = 0,
                 query_shape: tuple[int, ...] | None = None) -> None:
        """What every agent holds: its env's spec, its config, its exploration RNG (seeded),
        its update counter and ``query_shape``, the replay buffer's stored queries per row
        (None: it stores none)."""
        self.spec, self.config = spec, config
        self.rng = np.random.default_rng(seed)
        self.query_shape = query_shape
        self.updates = 0

    def act(self, obs: np.ndarray, *, explore: bool, step: int = 0) -> Decision:
        """The actor's queries for ``obs``, acted on by the retrieval core (the agents with
        an ``actor`` and a ``core``; the others act their own way)."""
        state = flat_state(obs, self.spec.state_dim)  # (B, S)
        with stage("act/actor"), torch.no_grad():
            queries = self.actor(state).numpy()  # (B, q, D)
        return self.core.act_from_queries(state, queries, explore=explore, step=step,
                                          epsilon_mixing=self.epsilon_mixing)

    def states(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """A batch's flattened states and next states, ``(B, S)`` each."""
        return (flat_state(batch.obs, self.spec.state_dim),
                flat_state(batch.next_obs, self.spec.state_dim))

    def state_dict(self) -> dict:
        """Networks, targets, optimisers (``PARTS``), the exploration RNG, the counter."""
        return {**super().state_dict(), "rng": self.rng.bit_generator.state,
                "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.rng.bit_generator.state = state["rng"]
        self.updates = int(state["updates"])

    def stored_candidates(self, queries: np.ndarray) -> np.ndarray | None:
        """The replay buffer's ``candidates`` of stored queries ``(B, q, D)`` the agent did
        not act on (the warm-up, logged decisions, an older checkpoint), as its retrieval
        core finds them; None for an agent that stores no candidates."""
        if self.candidate_shape is None:
            return None
        return self.core.stored_candidates(queries)

    def retrieval_module(self) -> torch.nn.Module:
        """state (B, S) -> queries (B, q, D): ``actor.onnx``; UsageError without one."""
        if not self.EXPORTS:
            raise UsageError(f"agent {self.name} has no retrieval actor "
                             f"({self.NOT_EXPORTED_BECAUSE}); it cannot be exported as a "
                             f"retrieval bundle")
        return _attribute(self, self.RETRIEVAL)

    def selection_module(self) -> torch.nn.Module:
        """state (B, S), items (B, n, D) -> scores (B, n): ``selection.onnx``."""
        return _attribute(self, self.SELECTION)


__all__ = ["AgentBase", "Parts", "flat_state"]
