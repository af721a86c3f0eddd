"""DDPG k-NN (Wolpertinger, Dulac-Arnold et al. 2015): one actor query, k nearest items.

The actor maps ``s`` to one query ``q`` (B, 1, D); the candidates are its k nearest
items (one faiss search with n = k; continuous envs: ``q`` plus k-1 Gaussian samples
around it); the selection Q picks among them. The selection Q is trained on the TD
target over the *target* actor's candidates at ``s'``; the actor ascends
``Q_sel(s, actor(s))`` directly (Wolpertinger's actor is trained through the critic
that selects).

``agent.td3`` adds TD3's changes (``flair_rec.agents.twin.TD3Tricks``): ``twin`` makes the
selection Q a clipped double Q (acting, the TD target and export use the min of the two;
the actor ascends the first, as TD3's; the twin's target moves with the actor);
``smoothing`` adds clipped noise to the target actor's query at ``s'``; ``delay`` moves the
actor and its target once per ``policy_delay`` updates (ddpg2-knn's retrieval critic and
the selection Q every update). DDPG with all three is the ``td3`` agent.

Export: ``retrieval_module`` outputs ``(B, 1, D)``; serving must search
``neighbours_per_query = k`` neighbours of the query (the bundle manifest field).
"""

from __future__ import annotations

import copy

import torch

from flair_rec.agents.base import AgentBase
from flair_rec.agents.gradients import adam, clip_and_step, frozen
from flair_rec.agents.retrieval_core import RetrievalCore
from flair_rec.agents.twin import TD3Tricks, TwinSelectionLearner
from flair_rec.networks import CascadedActor, IdentityListEncoder, initialize
from flair_rec.replay import Batch
from flair_rec.spec import (
    TD3_OPTIONS,
    AgentConfig,
    EnvSpec,
)
from flair_rec.utils import polyak_update


class SelectionAscent:
    """How DDPG k-NN trains its actor: it ascends the selection Q at its own query."""

    PARTS: tuple[str, ...] = ()  # owns no module: the selection Q is the agent's

    def __init__(self, spec: EnvSpec, config: AgentConfig) -> None:
        self.config = config

    def update(self, state: torch.Tensor, batch: Batch, target: torch.Tensor, *,
               actor: torch.nn.Module, actor_optimizer: torch.optim.Optimizer,
               selection_q: torch.nn.Module, move_actor: bool = True) -> dict[str, float]:
        """One step of the actor; ``move_actor`` False (an off update of ``agent.td3``'s
        delay): nothing to do, the selection Q is the agent's."""
        if not move_actor:
            return {}
        with frozen(selection_q):
            loss = -selection_q(state, actor(state)).mean()  # (B, 1) values at the query
            clip_and_step(actor_optimizer, loss, list(actor.parameters()), self.config.grad_clip)
        return {"losses/actor_0": float(loss.detach())}


class DDPGKnnAgent(AgentBase):
    """Wolpertinger: one DDPG actor, k-NN candidates, the actor trained by
    ``actor_training`` (here through Q_sel; DDPG2 k-NN plugs in its own critic)."""

    name = "ddpg-knn"
    OPTIONS = (*RetrievalCore.OPTIONS, "actor_lr", "actor_hidden", *TD3_OPTIONS)
    actor_training: type = SelectionAscent
    td3_tricks: tuple[str, ...] | None = None
    """TD3's changes the agent runs (``TD3Tricks``): None = the user's ``agent.td3``; the
    ``td3`` agent: all three."""
    PARTS = ("actor", "actor_target", "actor_optimizer")
    """Saved with the parts of ``actor_training`` and the selection learner (``parts``)."""

    def __init__(self, *, spec: EnvSpec, config: AgentConfig, seed: int = 0) -> None:
        super().__init__(spec=spec, config=config, seed=seed, query_shape=(1, spec.action_dim))
        self.neighbours_per_query = self.candidates_per_query(config)
        self.tricks = TD3Tricks(spec, config, self.td3_tricks)
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.core = RetrievalCore(spec, config, rng=self.rng,
                                      neighbours_per_query=self.neighbours_per_query)
            self.actor = CascadedActor(spec, config, k=1,
                                       encoder=IdentityListEncoder(spec.action_dim, 0))
            initialize(self.actor, config.init, config.init_std)
            self.training = self.actor_training(spec, config)
            if self.tricks.twin:
                self.core.selection = TwinSelectionLearner(spec, config)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.actor_optimizer = adam(self.actor.parameters(), lr=config.actor_lr)

    @staticmethod
    def candidates_per_query(config: AgentConfig) -> int:
        """Candidates of the one query: its k nearest items (continuous: the query and k-1
        Gaussian samples around it)."""
        return config.k

    def update(self, batch: Batch) -> dict[str, float]:
        state, next_state = self.states(batch)
        target = self.core.td_target(batch, next_state, lambda: self.tricks.smooth(
            self.actor_target(next_state), self.rng), draws=self.tricks.smoothing)  # (B,)
        metrics = self.core.selection.update(state, self.core.action_items(batch.actions), target)
        actor_turn = self.tricks.actor_turn(self.updates)
        selection_q = self.core.selection.q
        if self.tricks.twin:  # TD3: the actor ascends the first of the two critics
            selection_q = selection_q.members[0]
        metrics.update(self.training.update(
            state, batch, target, actor=self.actor, actor_optimizer=self.actor_optimizer,
            selection_q=selection_q, move_actor=actor_turn))
        if actor_turn:
            polyak_update(self.actor.parameters(), self.actor_target.parameters(),
                          self.config.tau)
            self.tricks.move_targets(self.core.selection)
        self.updates += 1
        return metrics

    def parts(self) -> tuple[str, ...]:
        """The actor's, those of the actor training plugged in, the selection learner."""
        return (*self.PARTS, *(f"training.{name}" for name in self.training.PARTS),
                "core.selection")
