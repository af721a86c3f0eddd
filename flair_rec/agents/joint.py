"""Joint: one actor proposes the whole list of k queries at once (the FLAIR paper's "Joint"
baseline: no cascade, no list encoder).

The actor is one MLP ``state -> k * D``, reshaped to ``(k, D)`` and squashed into the query
box; each query maps to its nearest item (1-NN, distinct per row for slates: the package's
one candidate rule) and the selection Q picks among the k candidates, as in FLAIR. In
continuous envs the k queries are the candidates.

One critic ``Q_joint(s, q_1..q_k)`` scores the state and *all* k queries, concatenated
(``critic_form`` mlp: an MLP on ``[s, q_1, ..., q_k]``; two-tower: a state tower and a list
tower of the ``k * D`` queries). Update, top to bottom:

1. TD target ``y = r + gamma (1-d) max_{a' in A'(s')} Q_sel_targ(s', c_a')`` with ``A'(s')``
   the candidates of the *target* actor's k queries at ``s'``;
2. the selection Q regresses ``y`` on the executed item(s);
3. the critic regresses, on the stored list of the transition, FLAIR's ``critic_target``
   for the whole list: ``td`` the executed action's ``y`` (the paper); ``selection``
   ``max_j Q_sel_targ(s, c_j)`` over the list's k candidates (the value of the list, as
   FLAIR's last critic on the RecSim presets); ``query`` the same at the queries;
4. the actor ascends ``Q_joint(s, actor(s))``: one gradient for all k outputs, so nothing
   makes query i differ from query j but what the one critic learned about the list;
5. polyak update of the target actor.

Export and serving are FLAIR's: ``actor.onnx`` outputs the k queries ``(B, k, D)``, one
neighbour each; propensities are exact when no query noise was added.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from flair_rec.agents.base import AgentBase
from flair_rec.agents.gradients import adam, clip_and_step, frozen
from flair_rec.agents.retrieval_core import RetrievalCore
from flair_rec.networks import CascadedCritic, QuerySquash, StateEncoder, initialize, mlp
from flair_rec.replay import Batch
from flair_rec.spec import (
    ACTOR_OPTIONS,
    CRITIC_OPTIONS,
    AgentConfig,
    EnvSpec,
)
from flair_rec.utils import polyak_update


class JointActor(nn.Module):
    """``forward(state (B, S)) -> queries (B, k, D)``: one MLP with ``k * D`` outputs."""

    def __init__(self, spec: EnvSpec, config: AgentConfig, *, k: int) -> None:
        super().__init__()
        self.k, self.dim = k, spec.action_dim
        self.state_encoder = StateEncoder(spec, config)
        self.net = mlp(self.state_encoder.out_dim, config.actor_hidden, k * spec.action_dim)
        low, high = spec.query_bounds()
        self.squash = QuerySquash(low, high, tanh=not spec.discrete)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        raw = self.net(self.state_encoder(state)).reshape(-1, self.k, self.dim)
        return self.squash(raw)


class JointCritic(nn.Module):
    """``forward(state (B, S), queries (B, k, D)) -> (B,)``: one critic of the whole list.

    A one-member ``CascadedCritic`` whose "query" is the concatenation of the k queries, so
    both ``critic_form``s carry over (built on a spec with ``action_dim = k * D``)."""

    def __init__(self, spec: EnvSpec, config: AgentConfig, *, k: int) -> None:
        super().__init__()
        flat = EnvSpec(obs_shape=spec.obs_shape, discrete=False, representations=None,
                       action_dim=k * spec.action_dim, obs_encoder=spec.obs_encoder)
        self.critic = CascadedCritic(flat, config, k=1, summary_dim=0)

    def forward(self, state: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        joined = queries.reshape(queries.shape[0], 1, -1)  # (B, 1, k*D)
        return self.critic(state, joined[:, :, :0], joined)[:, 0]


class JointAgent(AgentBase):
    """One actor for all k queries, one critic of the list, selection Q picks."""

    name = "joint"
    OPTIONS = (*RetrievalCore.OPTIONS, *ACTOR_OPTIONS, *CRITIC_OPTIONS, "critic_target")
    PARTS = ("actor", "actor_target", "critic", "actor_optimizer", "critic_optimizer",
             "core.selection")

    def __init__(self, *, spec: EnvSpec, config: AgentConfig, seed: int = 0) -> None:
        k = config.k
        super().__init__(spec=spec, config=config, seed=seed, query_shape=(k, spec.action_dim))
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.core = RetrievalCore(spec, config, rng=self.rng)
            self.actor = JointActor(spec, config, k=k)
            self.critic = JointCritic(spec, config, k=k)
            initialize(self.actor, config.init, config.init_std)
            initialize(self.critic, config.init, config.init_std)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.actor_optimizer = adam(self.actor.parameters(), lr=config.actor_lr)
        self.critic_optimizer = adam(self.critic.parameters(), lr=config.critic_lr)

    def update(self, batch: Batch) -> dict[str, float]:
        assert batch.queries is not None, "Joint needs the executed queries in the buffer"
        state, next_state = self.states(batch)
        target = self.core.td_target(batch, next_state,
                                     lambda: self.actor_target(next_state))  # (B,)
        metrics = self.core.selection.update(state, self.core.action_items(batch.actions), target)

        queries = batch.queries  # (B, k, D) the stored (explored) list
        predicted = self.critic(state, queries)  # (B,)
        critic_loss = ((predicted - self.critic_target(state, queries, target)) ** 2).mean()
        clip_and_step(self.critic_optimizer, critic_loss, list(self.critic.parameters()),
                      self.config.grad_clip)
        with frozen(self.critic):
            actor_loss = -self.critic(state, self.actor(state)).mean()
            clip_and_step(self.actor_optimizer, actor_loss, list(self.actor.parameters()),
                          self.config.grad_clip)
        polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.config.tau)
        self.updates += 1
        metrics.update({"losses/critic_0": float(critic_loss.detach()),
                        "losses/actor_0": float(actor_loss.detach()),
                        "charts/critic_mean": float(predicted.detach().mean())})
        return metrics

    @torch.no_grad()
    def critic_target(self, state: torch.Tensor, queries: torch.Tensor,
                      target: torch.Tensor) -> torch.Tensor:
        """What the critic regresses for the stored list ``queries (B, k, D)`` -> ``(B,)``
        (``config.critic_target``, see the module docstring)."""
        if self.config.critic_target == "td" or not self.spec.discrete:
            return target
        if self.config.critic_target == "query":
            return self.core.selection.q_target(state, queries).max(dim=1).values
        _, items = self.core.candidates(queries.numpy())  # (B, k, D)
        values = self.core.selection.q_target(state, torch.as_tensor(items))  # (B, k)
        return values.max(dim=1).values
