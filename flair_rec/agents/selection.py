"""The selection Q-network's learner (``SelectionLearner``): the network, its target copy,
its optimiser and its TD regression, and CQL's conservative penalty for training from logs.
The twin of TD3 is ``flair_rec.agents.twin.TwinSelectionLearner``."""

from __future__ import annotations

import copy

import torch
from torch import nn

from flair_rec.agents.base import Parts
from flair_rec.agents.gradients import adam, clip_and_step
from flair_rec.errors import ConfigError
from flair_rec.networks import SelectionQNetwork, initialize
from flair_rec.profiling import stage
from flair_rec.spec import AgentConfig, EnvSpec
from flair_rec.utils import polyak_update


def conservative_penalty(logged_q: torch.Tensor, other_q: torch.Tensor) -> torch.Tensor:
    """CQL's regulariser (Kumar et al. 2020, CQL(H) for discrete actions), over a sampled set
    of items instead of the whole catalog: the mean over the batch of
    ``logsumexp_{c in logged + others} Q(s, c) - mean_logged Q(s, a)``.

    ``logged_q (B, m)``: Q of the logged item(s); ``other_q (B, n)``: Q of the other items
    (the policy's candidates, uniform catalog draws). Minimising it pushes Q down where the
    policy would look and up on what was logged, so items the log never supports cannot
    out-score the logged ones by extrapolation alone."""
    every = torch.cat([logged_q, other_q], dim=1)  # (B, m + n)
    return (torch.logsumexp(every, dim=1) - logged_q.mean(dim=1)).mean()


class QLearner(Parts):
    """A Q-network ``q`` scoring ``(state (B, S), items (B, n, D)) -> (B, n)``, its target
    copy and its optimiser: the TD target and the saved parts that the selection learner
    and TD3's twin share."""

    PARTS = ("q", "q_target", "optimizer")

    def __init__(self, q: nn.Module, config: AgentConfig) -> None:
        self.config = config
        self.logistic = config.selection_link == "logistic"
        self.q = q
        initialize(self.q, config.init, config.init_std)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.optimizer = adam(self.q.parameters(), lr=config.lr)

    @torch.no_grad()
    def td_target(self, rewards: torch.Tensor, terminated: torch.Tensor,
                  next_state: torch.Tensor, next_items: torch.Tensor) -> torch.Tensor:
        """``r + gamma (1 - d) max_n Q_targ(s', items)``; ``next_items (B, n, D)`` -> ``(B,)``."""
        next_q = self.q_target(next_state, next_items).max(dim=1).values  # (B,)
        return rewards + self.config.gamma * (1.0 - terminated) * next_q

    def regression_loss(self, q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The fit of one network's scores ``q (B, m)`` (a scalar) or of stacked members'
        ``(M, B, m)`` (one loss each, ``(M,)``) to ``target (B,)``: the mean squared error,
        or with the logistic link the mean binary cross-entropy of the logits
        (``ConfigError`` unless every target is in [0, 1])."""
        if self.logistic and bool(((target < 0) | (target > 1)).any()):
            raise ConfigError("agent.selection_link='logistic' needs rewards in [0, 1]; "
                              f"a batch holds {float(target.min())}..{float(target.max())}")
        # two forms, each the exact expression its learner had before they shared this
        # method: a seeded run's numbers stay those of earlier runs (benchmarks/same_numbers.py)
        if q.dim() == 2:
            targets = target[:, None].expand_as(q)
            if self.logistic:
                return nn.functional.binary_cross_entropy_with_logits(q, targets)
            return nn.functional.mse_loss(q, targets)
        if self.logistic:
            return nn.functional.binary_cross_entropy_with_logits(
                q, target[None, :, None].expand_as(q), reduction="none").mean(dim=(1, 2))
        return ((q - target[None, :, None]) ** 2).mean(dim=(1, 2))

    def value(self, scores: torch.Tensor) -> torch.Tensor:
        """The scores as values: the scores, or their sigmoid (logistic link)."""
        return scores.sigmoid() if self.logistic else scores


class SelectionLearner(QLearner):
    """The selection Q-network, its target copy, its optimiser and its TD update."""

    def __init__(self, spec: EnvSpec, config: AgentConfig) -> None:
        super().__init__(SelectionQNetwork(spec, config), config)

    def update(self, state: torch.Tensor, action_items: torch.Tensor,
               target: torch.Tensor, *, conservative_items: torch.Tensor | None = None,
               conservative_weight: float = 0.0) -> dict[str, float]:
        """Regress ``Q(s, c_a)`` for every executed item ``action_items (B, m, D)`` on ``target
        (B,)``; then polyak-update the target network.

        ``conservative_items (B, n, D)`` with ``conservative_weight`` > 0 (training from logs):
        the loss also holds the CQL penalty (:func:`conservative_penalty`)."""
        with stage("update/selection/forward"):
            q = self.q(state, action_items)  # (B, m)
        loss = self.regression_loss(q, target)
        metrics = {}
        if conservative_items is not None and conservative_weight > 0:
            penalty = conservative_penalty(q, self.q(state, conservative_items))
            loss = loss + conservative_weight * penalty
            metrics["losses/cql_penalty"] = float(penalty.detach())
        clip_and_step(self.optimizer, loss, list(self.q.parameters()), self.config.grad_clip,
                      name="update/selection")
        with stage("update/polyak"):
            polyak_update(self.q.parameters(), self.q_target.parameters(), self.config.tau)
        return {
            "losses/selection": float(loss.detach()),
            "charts/q_mean": float(self.value(q.detach()).mean()),
            "charts/target_mean": float(target.mean()),
            **metrics,
        }


__all__ = ["QLearner", "SelectionLearner", "conservative_penalty"]
