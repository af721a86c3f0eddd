"""FLAIR: cascaded DDPG retrieval + selection Q (paper §4, Appendix B).

Retrieval: k actors; actor i maps ``(s, E(q_<i))`` to a query ``q_i``; critic i scores
``(s, E(q_<i), q_i)``; ``E`` is one list encoder shared by actors and critics (trained by
the critic loss). In discrete envs each query maps to its nearest item (1-NN) and the
selection Q picks among the k candidates; in continuous envs the k queries are the
candidates.

Update, top to bottom:

1. TD target ``y = r + gamma (1-d) max_{a' in A'(s')} Q_sel_targ(s', c_a')`` with
   ``A'(s')`` retrieved by the *target* cascade at ``s'``;
2. selection Q regresses ``y`` on the executed item(s);
3. critic i regresses, on the stored queries of the list, either the same ``y`` (as in
   cascaded DQN; ``critic_target = "td"``, the paper) or the value of the list's first
   i+1 candidates under the target selection Q (``"selection"``, see ``_critic_targets``);
4. actor i ascends critic i, with the list prefix ``q_<i`` from the current actors
   (detached), all k actors and critics in one batched op; in discrete envs its loss also
   holds the *selection anchor* ``w * |q_i - c*_i|^2``, ``c*_i`` the item the selection Q
   ranks best among the nearest items of ``q_i`` that are not the 1-NN of an earlier
   query (``selection_anchor``; 0 = the paper's loss). With the critic alone the queries
   ran into a corner of the sigmoid box on MineWorld, where their gradient vanished and
   the candidates froze without the move the selection Q preferred;
5. polyak update of the target cascade (the critics need no targets: their target is
   the selection's).

``agent.td3`` adds TD3's changes (``flair_rec.agents.twin.TD3Tricks``; default none):
``twin`` makes the selection Q a clipped double Q (``TwinSelectionLearner``: both regress
``y``; their min scores the candidates, the TD target's ``Q_sel_targ``, the critic targets
of step 3, the anchor and ``selection.onnx``; its target moves with the actors' targets);
``smoothing`` adds clipped Gaussian noise to the k target queries at ``s'`` before step 1
retrieves their candidates; ``delay`` runs steps 4 and 5 (and the twin's target step) once
per ``policy_delay`` updates, steps 2 and 3 every update.
"""

from __future__ import annotations

import copy

import torch

from flair_rec.agents.base import AgentBase
from flair_rec.agents.gradients import adam, clip_and_step, frozen
from flair_rec.agents.retrieval_core import RetrievalCore
from flair_rec.agents.twin import TD3Tricks, TwinSelectionLearner
from flair_rec.errors import ConfigError
from flair_rec.networks import (
    CascadedActor,
    CascadedCritic,
    initialize,
    make_list_encoder,
    share_members,
)
from flair_rec.profiling import stage
from flair_rec.replay import Batch
from flair_rec.spec import (
    ACTOR_OPTIONS,
    CRITIC_OPTIONS,
    OFFLINE_SAFEGUARD_OPTIONS,
    TD3_OPTIONS,
    AgentConfig,
    EnvSpec,
)
from flair_rec.utils import polyak_update


class FlairAgent(AgentBase):
    """Cascaded actor-critic retrieval of k queries + selection Q-network."""

    name = "flair"
    OPTIONS = (*RetrievalCore.OPTIONS, *ACTOR_OPTIONS, *CRITIC_OPTIONS, "critic_target",
               "list_encoder", "encoder_dim", "cascade_init", "selection_anchor",
               "selection_ascent", "anchor_neighbours", "anchor_rows", *TD3_OPTIONS)
    OFFLINE_OPTIONS = OFFLINE_SAFEGUARD_OPTIONS  # flair-rec train --logs trains it
    PARTS = ("actor", "actor_target", "critic", "actor_optimizer", "critic_optimizer",
             "core.selection")

    def __init__(self, *, spec: EnvSpec, config: AgentConfig, seed: int = 0) -> None:
        k = config.k
        super().__init__(spec=spec, config=config, seed=seed, query_shape=(k, spec.action_dim))
        # the critics' "selection" targets score the items the stored queries retrieved:
        # the replay buffer keeps them from acting instead of the update searching again
        self.candidate_shape: tuple[int, ...] | None = (
            (k,) if spec.discrete and config.critic_target == "selection" else None)
        self.tricks = TD3Tricks(spec, config)
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.core = RetrievalCore(spec, config, rng=self.rng)
            encoder = make_list_encoder(config.list_encoder, spec.action_dim, config.encoder_dim)
            self.actor = CascadedActor(spec, config, k=k, encoder=encoder)
            self.critic = CascadedCritic(spec, config, k=k, summary_dim=encoder.out_dim)
            initialize(self.actor, config.init, config.init_std)
            initialize(self.critic, config.init, config.init_std)
            if config.cascade_init == "shared":
                share_members(self.actor)
                share_members(self.critic)
            if self.tricks.twin:  # drawn last: the cascade starts as without the twin
                self.core.selection = TwinSelectionLearner(spec, config)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.actor_optimizer = adam(self.actor.actor_parameters(), lr=config.actor_lr)
        # the shared list encoder is trained by the critic loss
        self.critic_params = list(self.critic.parameters()) + list(encoder.parameters())
        self.critic_optimizer = adam(self.critic_params, lr=config.critic_lr)

    # ------------------------------------------------------------------ learning

    def update(self, batch: Batch, *, offline: bool = False) -> dict[str, float]:
        """One update of every network. ``offline`` (a batch of logged decisions, ``flair-rec
        train --logs``): with the ``config.offline_safeguard`` terms (``flair_rec.offline``)."""
        assert batch.queries is not None, "FLAIR needs the executed queries in the replay buffer"
        safeguard = self.config.offline_safeguard if offline else "none"
        state, next_state = self.states(batch)
        with stage("update/next_state_target"):
            target = self.core.td_target(batch, next_state, lambda: self.tricks.smooth(
                self.actor_target(next_state), self.rng), draws=self.tricks.smoothing)  # (B,)
        logged_items = self.core.action_items(batch.actions)  # (B, m, D)
        conservative = None
        if "cql" in safeguard and self.spec.discrete:
            if self.tricks.twin:
                raise ConfigError(f"agent.td3 'twin' with agent.offline_safeguard "
                                  f"{safeguard!r}: the twin has no conservative penalty; "
                                  f"use offline_safeguard 'bc' or drop 'twin'")
            conservative = self._conservative_items(state)
        metrics = self.core.selection.update(state, logged_items, target,
                                             **({} if conservative is None else {
                                                 "conservative_items": conservative,
                                                 "conservative_weight": self.config.cql_alpha}))

        queries = batch.queries  # (B, k, D)
        with stage("update/critic_targets"):
            critic_targets = self._critic_targets(state, queries, target,
                                                  batch.candidates)  # (B, k)
        with stage("update/critic/forward"):
            summaries = self.actor.encoder.encode_prefixes(queries)  # (B, k, E)
            predicted = self.critic(state, summaries, queries)  # (B, k)
            critic_losses = ((predicted - critic_targets) ** 2).mean(dim=0)  # (k,)
        clip_and_step(self.critic_optimizer, critic_losses.sum(), self.critic_params,
                      self.config.grad_clip, name="update/critic")

        actor_losses = None
        if self.tricks.actor_turn(self.updates):
            actor_losses = self._update_actors(state, logged_items, safeguard, metrics)
            with stage("update/polyak"):
                polyak_update(self.actor.parameters(), self.actor_target.parameters(),
                              self.config.tau)
            self.tricks.move_targets(self.core.selection)
        self.updates += 1

        for i, value in enumerate(critic_losses.detach().tolist()):
            metrics[f"losses/critic_{i}"] = value
        if actor_losses is not None:
            for i, value in enumerate(actor_losses.detach().tolist()):
                metrics[f"losses/actor_{i}"] = value
        metrics["charts/critic_mean"] = float(predicted.detach().mean())
        return metrics

    def _update_actors(self, state: torch.Tensor, logged_items: torch.Tensor, safeguard: str,
                       metrics: dict[str, float]) -> torch.Tensor:
        """Step 4: one step of every actor; returns the losses ``(k,)``. Actor i ascends
        critic i given the current (detached) list prefix; one cascade pass gives both the
        prefix and the queries with their gradients."""
        with frozen(self.critic):
            with stage("update/actor/forward"):
                proposed, prefix = self.actor.cascade_detached_prefixes(state)  # (B,k,D),(B,k,E)
                actor_values = self.critic(state, prefix, proposed)  # (B, k)
            actor_losses = -actor_values.mean(dim=0)  # (k,)
            if self.config.selection_ascent > 0:
                with frozen(self.core.selection.q):
                    teacher = self.core.selection.q(state, proposed)  # (B, k)
                actor_losses = actor_losses - self.config.selection_ascent * teacher.mean(dim=0)
            if "bc" in safeguard:
                # TD3+BC: -lambda Q + |q_i - logged|^2 (mean over dims), lambda = alpha/mean|Q|;
                # query i is pulled to slate item i mod m
                lam = self.config.bc_alpha / actor_values.detach().abs().mean().clamp_min(1e-6)
                slots = torch.arange(proposed.shape[1]) % logged_items.shape[1]
                behaviour = ((proposed - logged_items[:, slots]) ** 2).mean(dim=-1).mean(dim=0)
                actor_losses = lam * actor_losses + behaviour  # (k,)
                metrics["losses/bc"] = float(behaviour.detach().mean())
            if self.config.selection_anchor > 0 and self.spec.discrete:
                rows = self.config.anchor_rows or state.shape[0]
                anchor = self._anchor_distances(state[:rows], proposed[:rows])  # (k,)
                actor_losses = actor_losses + self.config.selection_anchor * anchor
                metrics["charts/anchor_distance"] = float(anchor.detach().mean())
            extra = self.extra_actor_loss(state, proposed, metrics)
            clip_and_step(self.actor_optimizer, actor_losses.sum() + extra,
                          self.actor.actor_parameters(), self.config.grad_clip,
                          name="update/actor")
        return actor_losses

    def extra_actor_loss(self, state: torch.Tensor, proposed: torch.Tensor,
                         metrics: dict[str, float]) -> torch.Tensor | float:
        """A list-level term added to the summed actor loss (the variants' hook, e.g.
        ``flair-diversity``); ``proposed (B, k, D)`` carries each actor's gradient. FLAIR: 0."""
        return 0.0

    @torch.no_grad()
    def _critic_targets(self, state: torch.Tensor, queries: torch.Tensor,
                        target: torch.Tensor, candidates: torch.Tensor | None = None
                        ) -> torch.Tensor:
        """What critic i regresses for the stored list ``queries (B, k, D)`` -> ``(B, k)``.

        ``td`` (the paper): every critic regresses the executed action's TD target ``target
        (B,)``. Under ε-exploration the executed item was drawn at random, not retrieved by
        the queries, so those rows teach the critics the value of a random item at the
        actor's queries. ``selection``: critic i regresses ``max_{j<=i} Q_sel_targ(s,
        item(q_j))``, the value the selection Q gets from the list's first i+1 candidates:
        the value of the list itself, whatever was executed. ``candidates (B, k)``: the
        positions the stored queries retrieved (the replay buffer's; None: searched again)."""
        if self.config.critic_target == "td" or not self.spec.discrete:
            return target[:, None].expand(-1, queries.shape[1])
        if self.config.critic_target == "query":
            return torch.cummax(self.core.selection.q_target(state, queries), dim=1).values
        items = self.core.stored_items(queries, candidates)  # (B, k, D)
        values = self.core.selection.q_target(state, items)  # (B, k)
        return torch.cummax(values, dim=1).values

    @torch.no_grad()
    def _conservative_items(self, state: torch.Tensor) -> torch.Tensor:
        """The items the CQL penalty pushes down at ``state (B, S)``: the candidates the
        current actors retrieve there and ``cql_samples`` uniform catalog items. (B, k+n, D)"""
        _, candidates = self.core.candidates(self.actor(state).numpy())  # (B, k, D)
        draws = self.rng.integers(0, self.spec.num_items, (state.shape[0], self.config.cql_samples))
        return torch.cat([torch.as_tensor(candidates, dtype=torch.float32),
                          self.core.retriever.items(draws)], dim=1)

    def _anchor_distances(self, state: torch.Tensor, proposed: torch.Tensor) -> torch.Tensor:
        """Mean squared distance ``(k,)`` from each query ``proposed (B, k, D)`` to its
        anchor: the best item by selection Q among the query's n nearest items, skipping
        the 1-NN of every earlier query of the row (so the anchors of a row differ)."""
        batch, k, dim = proposed.shape
        n = min(self.spec.num_items, max(self.config.anchor_neighbours, k))  # n >= k: one free
        retriever = self.core.retriever
        assert retriever is not None
        with torch.no_grad():
            positions = torch.from_numpy(
                retriever.neighbours(proposed.detach().numpy(), n)).reshape(batch, k, n)
            items = retriever.items(positions.reshape(batch, k * n))  # (B, k*n, D)
            if self.spec.num_items < k * n:
                # a small catalog (MineWorld's 14 actions): the k neighbour lists of a row
                # overlap, so score each distinct item once (B*N rows, not B*k*n) and gather
                catalog = retriever.representations.expand(batch, -1, -1)  # (B, N, D)
                scores = self.core.selection.q(state, catalog).gather(
                    1, positions.reshape(batch, k * n)).reshape(batch, k, n)
            else:
                scores = self.core.selection.q(state, items).reshape(batch, k, n)
            nearest = positions[:, :, 0]  # (B, k) each query's 1-NN
            taken = torch.zeros(batch, k, n, dtype=torch.bool)
            for i in range(1, k):  # k is small; vectorised over the batch
                taken[:, i] = (positions[:, i, :, None] == nearest[:, None, :i]).any(-1)
            best = scores.masked_fill(taken, float("-inf")).argmax(dim=-1)  # (B, k)
            anchors = items.reshape(batch, k, n, dim).gather(
                2, best[:, :, None, None].expand(-1, -1, 1, dim))[:, :, 0]  # (B, k, D)
        return ((proposed - anchors) ** 2).sum(dim=-1).mean(dim=0)
