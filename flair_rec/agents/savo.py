"""SAVO: successive actors with pruned surrogate critics (Jain, Kosaka et al., "Mitigating
Suboptimality of Deterministic Policy Gradients in Complex Q-functions", arXiv 2410.11833).

K = ``agent.k`` successive actors, one candidate each. Actor i maps ``(s, E(a_<i))`` to a
proposal ``a_i``: the state and the earlier actors' proposals, summarised by the list
encoder ``E`` (FLAIR's cascade, ``CascadedActor``). In discrete envs each proposal maps to
its nearest item (1-NN) and the selection critic picks the best of the K; in continuous
envs (Reacher) the K proposals are the candidates. The selection critic is a TD3 twin
``Q_1, Q_2`` that scores with ``Q = min(Q_1, Q_2)``.

Surrogate i, ``Psi_i(s, E(a_<i), a)`` (a ``CascadedCritic`` member), approximates the
Q-landscape pruned below what the earlier actors already found,
``max(Q(s, a), max_{j<i} Q(s, a_j))``: flat wherever ``a`` is no better than the best of
``a_<i``, so actor i, ascending it, is only pulled towards actions that beat the earlier
proposals (``Psi_0``'s target is Q itself). The pruned function has no gradient in its flat
part; the fitted surrogate has one, which is why it is learned, not computed.

Update, top to bottom:

1. TD target ``y = r + gamma (1-d) max_{a' in A'(s')} Q_targ(s', c_a')``, ``Q_targ`` the
   twin-min target critic and ``A'(s')`` retrieved from the *target* actors' proposals at
   ``s'`` plus clipped Gaussian noise (TD3 target smoothing; gamma 0: ``y = r``);
2. both selection critics regress ``y`` on the executed item(s);
3. surrogate i regresses, on the stored list ``a_1..a_K`` of the transition,
   ``max(Q_targ(s, c_i), max_{j<i} Q_targ(s, c_j))``, the cumulative max along the list of
   the target critic's values, ``c_j`` the candidate of ``a_j`` (``_surrogate_targets``);
4. every ``policy_delay`` updates (TD3's delayed policy update): actor i ascends ``Psi_i``
   at its own proposal, the prefix ``a_<i`` from the current actors without gradient, so
   each loss reaches its own actor only; the K losses are summed into one step; then polyak
   updates of the target actors and the target critics. The surrogates have no target
   copies: their targets come from the target critic.

Export and serving are FLAIR's: ``retrieval_module()`` is the whole cascade ``state (B, S)
-> proposals (B, K, D)``, ``selection_module()`` the twin-min critic ``state, items -> (B,
n)``. ``critic_target``, ``selection_anchor`` and ``selection_ascent`` are FLAIR's and not
used here.
"""

from __future__ import annotations

import copy

import torch

from flair_rec.agents.base import AgentBase
from flair_rec.agents.gradients import adam, clip_and_step, frozen
from flair_rec.agents.retrieval_core import RetrievalCore
from flair_rec.agents.twin import TD3Tricks, TwinSelectionLearner
from flair_rec.networks import (
    CascadedActor,
    CascadedCritic,
    initialize,
    make_list_encoder,
)
from flair_rec.replay import Batch
from flair_rec.spec import (
    ACTOR_OPTIONS,
    CRITIC_OPTIONS,
    TD3_SCHEDULE_OPTIONS,
    TD3_TRICKS,
    AgentConfig,
    EnvSpec,
)
from flair_rec.utils import polyak_update


def pruned_targets(values: torch.Tensor) -> torch.Tensor:
    """Surrogate targets from the target critic's values ``(B, K)`` of a list's candidates:
    column i is ``max(values[:, i], max_{j<i} values[:, j])``, the cumulative max -> ``(B, K)``."""
    return torch.cummax(values, dim=1).values


class SavoAgent(AgentBase):
    """K successive actors ascending pruned surrogates of a twin selection critic."""

    name = "savo"
    OPTIONS = (*RetrievalCore.OPTIONS, *ACTOR_OPTIONS, *CRITIC_OPTIONS, "list_encoder",
               "encoder_dim", *TD3_SCHEDULE_OPTIONS)
    PARTS = ("actor", "actor_target", "surrogate", "actor_optimizer", "surrogate_optimizer",
             "core.selection")

    def __init__(self, *, spec: EnvSpec, config: AgentConfig, seed: int = 0) -> None:
        k = config.k  # K actors, one candidate each
        super().__init__(spec=spec, config=config, seed=seed, query_shape=(k, spec.action_dim))
        # the surrogate targets score the stored proposals' candidates: kept from acting
        self.candidate_shape: tuple[int, ...] | None = (k,) if spec.discrete else None
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.core = RetrievalCore(spec, config, rng=self.rng)
            # the core's acting and TD target read `core.selection`: SAVO's is the twin
            self.core.selection = TwinSelectionLearner(spec, config)
            encoder = make_list_encoder(config.list_encoder, spec.action_dim, config.encoder_dim)
            self.actor = CascadedActor(spec, config, k=k, encoder=encoder)
            self.surrogate = CascadedCritic(spec, config, k=k, summary_dim=encoder.out_dim)
            initialize(self.actor, config.init, config.init_std)
            initialize(self.surrogate, config.init, config.init_std)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.actor_optimizer = adam(self.actor.actor_parameters(), lr=config.actor_lr)
        # the list encoder is shared by actors and surrogates and trained by the surrogate loss
        self.surrogate_params = list(self.surrogate.parameters()) + list(encoder.parameters())
        self.surrogate_optimizer = adam(self.surrogate_params, lr=config.critic_lr)
        self.tricks = TD3Tricks(spec, config, TD3_TRICKS)  # the smoothing and the schedule

    # ------------------------------------------------------------------ learning

    def update(self, batch: Batch) -> dict[str, float]:
        assert batch.queries is not None, "SAVO needs the executed proposals in the replay buffer"
        state, next_state = self.states(batch)
        target = self.core.td_target(batch, next_state, lambda: self.tricks.smooth(
            self.actor_target(next_state), self.rng), draws=self.tricks.smoothing)  # (B,)
        metrics = self.core.selection.update(state, self.core.action_items(batch.actions), target)

        proposals = batch.queries  # (B, K, D) the stored (explored) list
        surrogate_targets = self._surrogate_targets(state, proposals,
                                                    batch.candidates)  # (B, K)
        summaries = self.actor.encoder.encode_prefixes(proposals)  # (B, K, E)
        predicted = self.surrogate(state, summaries, proposals)  # (B, K)
        surrogate_losses = ((predicted - surrogate_targets) ** 2).mean(dim=0)  # (K,)
        clip_and_step(self.surrogate_optimizer, surrogate_losses.sum(), self.surrogate_params,
                      self.config.grad_clip)

        if self.tricks.actor_turn(self.updates):
            actor_losses = self._actor_losses(state)  # (K,)
            clip_and_step(self.actor_optimizer, actor_losses.sum(),
                          self.actor.actor_parameters(), self.config.grad_clip)
            polyak_update(self.actor.parameters(), self.actor_target.parameters(),
                          self.config.tau)
            self.tricks.move_targets(self.core.selection)
            for i, value in enumerate(actor_losses.detach().tolist()):
                metrics[f"losses/actor_{i}"] = value
        self.updates += 1

        for i, value in enumerate(surrogate_losses.detach().tolist()):
            metrics[f"losses/surrogate_{i}"] = value
        metrics["charts/surrogate_mean"] = float(predicted.detach().mean())
        return metrics

    @torch.no_grad()
    def _surrogate_targets(self, state: torch.Tensor, proposals: torch.Tensor,
                           candidates: torch.Tensor | None = None) -> torch.Tensor:
        """What surrogate i regresses for the stored list ``proposals (B, K, D)`` -> ``(B, K)``:
        ``max(Q_targ(s, c_i), max_{j<i} Q_targ(s, c_j))`` with ``Q_targ`` the twin-min target
        critic and ``c_j`` the candidate of proposal j (its 1-NN item, distinct per row for
        slates; continuous envs: the proposal itself), ``candidates (B, K)`` the replay buffer's
        positions of them (None: searched again)."""
        items = self.core.stored_items(proposals, candidates)  # (B, K, D)
        values = self.core.selection.q_target(state, items)  # (B, K)
        return pruned_targets(values)

    def _actor_losses(self, state: torch.Tensor) -> torch.Tensor:
        """``-Psi_i(s, E(a_<i), a_i)``, batch mean, per actor -> ``(K,)``. The prefix ``a_<i``
        comes from the current actors without gradient and the surrogates are frozen, so
        loss i has gradients in actor i's own parameters only (and in the actors' shared
        state encoder where there is one: MineWorld's cell embeddings)."""
        with frozen(self.surrogate):
            proposed, prefix = self.actor.cascade_detached_prefixes(state)  # (B,K,D), (B,K,E)
            return -self.surrogate(state, prefix, proposed).mean(dim=0)
