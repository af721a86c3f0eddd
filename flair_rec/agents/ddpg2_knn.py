"""DDPG2 k-NN: Wolpertinger whose actor has its own retrieval critic.

As DDPG k-NN (one query, its k nearest items, selection Q picks), but the actor is
trained through a separate retrieval critic ``Q_ret(s, q)`` (a 2-layer MLP on the state
and the *query*, not the item) that regresses the same TD target as the selection Q on
the executed queries stored in the replay buffer; the actor ascends ``Q_ret``. The agent
is DDPG k-NN with this actor training plugged in (``RetrievalCritic``).
"""

from __future__ import annotations

import torch

from flair_rec.agents.ddpg_knn import DDPGKnnAgent
from flair_rec.agents.gradients import adam, clip_and_step, frozen
from flair_rec.networks import CascadedCritic, initialize
from flair_rec.replay import Batch
from flair_rec.spec import AgentConfig, EnvSpec


class RetrievalCritic:
    """The actor's own critic ``Q_ret(s, q)`` on the executed queries; the actor ascends it."""

    PARTS = ("critic", "critic_optimizer")

    def __init__(self, spec: EnvSpec, config: AgentConfig) -> None:
        self.config = config
        self.critic = CascadedCritic(spec, config, k=1, summary_dim=0)
        initialize(self.critic, config.init, config.init_std)
        self.critic_optimizer = adam(self.critic.parameters(), lr=config.critic_lr)

    def update(self, state: torch.Tensor, batch: Batch, target: torch.Tensor, *,
               actor: torch.nn.Module, actor_optimizer: torch.optim.Optimizer,
               selection_q: torch.nn.Module, move_actor: bool = True) -> dict[str, float]:
        """A step of the retrieval critic, then (unless ``move_actor`` is False: an off
        update of ``agent.td3``'s delay) one of the actor."""
        assert batch.queries is not None, "DDPG2 k-NN needs the executed queries in the buffer"
        queries = batch.queries  # (B, 1, D)
        empty = queries[:, :, :0]  # (B, 1, 0): no list input
        predicted = self.critic(state, empty, queries)  # (B, 1)
        critic_loss = ((predicted[:, 0] - target) ** 2).mean()
        clip_and_step(self.critic_optimizer, critic_loss, list(self.critic.parameters()),
                      self.config.grad_clip)
        if not move_actor:
            return {"losses/critic_0": float(critic_loss.detach()),
                    "charts/critic_mean": float(predicted.detach().mean())}
        with frozen(self.critic):
            actor_loss = -self.critic(state, empty, actor(state)).mean()
            clip_and_step(actor_optimizer, actor_loss, list(actor.parameters()),
                          self.config.grad_clip)
        return {"losses/critic_0": float(critic_loss.detach()),
                "losses/actor_0": float(actor_loss.detach()),
                "charts/critic_mean": float(predicted.detach().mean())}


class DDPG2KnnAgent(DDPGKnnAgent):
    """Wolpertinger with a retrieval critic of its own."""

    name = "ddpg2-knn"
    OPTIONS = (*DDPGKnnAgent.OPTIONS, "critic_lr", "critic_hidden", "critic_form")
    actor_training = RetrievalCritic
