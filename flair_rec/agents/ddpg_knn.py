"""DDPG k-NN (Wolpertinger, Dulac-Arnold et al. 2015): one actor query, k nearest items.

The actor maps ``s`` to one query ``q`` (B, 1, D); the candidates are its k nearest
items (one faiss search with n = k; continuous envs: ``q`` plus k-1 Gaussian samples
around it); the selection Q picks among them. The selection Q is trained on the TD
target over the *target* actor's candidates at ``s'``; the actor ascends
``Q_sel(s, actor(s))`` directly (Wolpertinger's actor is trained through the critic
that selects).

Export: ``retrieval_module`` outputs ``(B, 1, D)``; serving must search
``neighbours_per_query = k`` neighbours of the query (the bundle manifest field).
"""

from __future__ import annotations

import copy

import numpy as np
import torch

from flair_rec.agents.selection import (
    RetrievalCore,
    adam,
    clip_and_step,
    flat_state,
    frozen,
)
from flair_rec.networks import CascadedActor, IdentityListEncoder, initialize
from flair_rec.replay import Batch
from flair_rec.spec import AgentConfig, Decision, EnvSpec
from flair_rec.utils import polyak_update


class DDPGKnnAgent:
    """Wolpertinger: one DDPG actor, k-NN candidates, actor trained through Q_sel."""

    name = "ddpg-knn"

    def __init__(self, *, spec: EnvSpec, config: AgentConfig, seed: int = 0) -> None:
        self.spec, self.config = spec, config
        self.rng = np.random.default_rng(seed)
        self.query_shape: tuple[int, ...] | None = (1, spec.action_dim)
        self.neighbours_per_query = config.k
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.core = RetrievalCore(spec, config, rng=self.rng,
                                      neighbours_per_query=config.k)
            self.actor = CascadedActor(spec, config, k=1,
                                       encoder=IdentityListEncoder(spec.action_dim, 0))
            initialize(self.actor, config.init, config.init_std)
            self._build_extra()
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.actor_optimizer = adam(self.actor.parameters(), lr=config.actor_lr)
        self.updates = 0

    def _build_extra(self) -> None:
        """Hook for variants that own more networks (DDPG2's retrieval critic)."""

    def act(self, obs: np.ndarray, *, explore: bool, step: int = 0) -> Decision:
        state = flat_state(obs, self.spec.state_dim)
        with torch.no_grad():
            queries = self.actor(state).numpy()  # (B, 1, D)
        return self.core.act_from_queries(state, queries, explore=explore, step=step)

    def update(self, batch: Batch) -> dict[str, float]:
        state = flat_state(batch.obs, self.spec.state_dim)
        next_state = flat_state(batch.next_obs, self.spec.state_dim)
        with torch.no_grad():
            next_queries = self.actor_target(next_state)  # (B, 1, D)
        target = self.core.next_state_target(batch.rewards, batch.terminated, next_state,
                                              next_queries)
        metrics = self.core.selection.update(state, self.core.action_items(batch.actions), target)
        metrics.update(self._update_retrieval(state, batch, target))
        polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.config.tau)
        self.updates += 1
        return metrics

    def _update_retrieval(self, state: torch.Tensor, batch: Batch,
                          target: torch.Tensor) -> dict[str, float]:
        """Actor ascends the selection Q at its own query."""
        q_sel = self.core.selection.q
        with frozen(q_sel):
            value = q_sel(state, self.actor(state))  # (B, 1)
            loss = -value.mean()
            clip_and_step(self.actor_optimizer, loss, list(self.actor.parameters()),
                          self.config.grad_clip)
        return {"losses/actor_0": float(loss.detach())}

    def _extra_state(self) -> dict:
        return {}

    def _load_extra_state(self, state: dict) -> None:
        """Variants restore their extra networks here."""

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "selection": self.core.selection.state_dict(),
            "rng": self.rng.bit_generator.state,
            "updates": self.updates,
            **self._extra_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.core.selection.load_state_dict(state["selection"])
        self.rng.bit_generator.state = state["rng"]
        self.updates = int(state["updates"])
        self._load_extra_state(state)

    def retrieval_module(self) -> torch.nn.Module:
        """state (B, S) -> one query (B, 1, D); serving searches k neighbours of it."""
        return self.actor

    def selection_module(self) -> torch.nn.Module:
        return self.core.selection.q
