"""DDPG2 k-NN: Wolpertinger whose actor has its own retrieval critic.

As DDPG k-NN (one query, its k nearest items, selection Q picks), but the actor is
trained through a separate retrieval critic ``Q_ret(s, q)`` (a 2-layer MLP on the state
and the *query*, not the item) that regresses the same TD target as the selection Q on
the executed queries stored in the replay buffer; the actor ascends ``Q_ret``.
"""

from __future__ import annotations

import torch

from flair_rec.agents.ddpg_knn import DDPGKnnAgent
from flair_rec.agents.selection import adam, clip_and_step, frozen
from flair_rec.networks import CascadedCritic, initialize
from flair_rec.replay import Batch


class DDPG2KnnAgent(DDPGKnnAgent):
    """Wolpertinger with a retrieval critic of its own."""

    name = "ddpg2-knn"

    def _build_extra(self) -> None:
        self.critic = CascadedCritic(self.spec, self.config, k=1, summary_dim=0)
        initialize(self.critic, self.config.init, self.config.init_std)
        self.critic_optimizer = adam(self.critic.parameters(), lr=self.config.critic_lr)

    def _update_retrieval(self, state: torch.Tensor, batch: Batch,
                          target: torch.Tensor) -> dict[str, float]:
        assert batch.queries is not None, "DDPG2 k-NN needs the executed queries in the buffer"
        queries = batch.queries  # (B, 1, D)
        empty = queries[:, :, :0]  # (B, 1, 0): no list input
        predicted = self.critic(state, empty, queries)  # (B, 1)
        critic_loss = ((predicted[:, 0] - target) ** 2).mean()
        clip_and_step(self.critic_optimizer, critic_loss, list(self.critic.parameters()),
                      self.config.grad_clip)
        with frozen(self.critic):
            proposed = self.actor(state)  # (B, 1, D)
            actor_loss = -self.critic(state, empty, proposed).mean()
            clip_and_step(self.actor_optimizer, actor_loss, list(self.actor.parameters()),
                          self.config.grad_clip)
        return {"losses/critic_0": float(critic_loss.detach()),
                "losses/actor_0": float(actor_loss.detach()),
                "charts/critic_mean": float(predicted.detach().mean())}

    def _extra_state(self) -> dict:
        return {"critic": self.critic.state_dict(),
                "critic_optimizer": self.critic_optimizer.state_dict()}

    def _load_extra_state(self, state: dict) -> None:
        self.critic.load_state_dict(state["critic"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
