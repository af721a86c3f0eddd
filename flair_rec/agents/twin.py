"""TD3's pieces (Fujimoto et al. 2018, "Addressing Function Approximation Error in
Actor-Critic Methods"), shared by the agents that use them (``savo`` and ``td3`` always;
``flair``, ``ddpg-knn`` and their subclasses by the option ``agent.td3``):

* ``TwinSelectionQ``: clipped double Q, two critics scoring ``(state, items)``, their
  minimum the score every caller sees (acting, TD targets, ``selection.onnx``);
* ``TwinSelectionLearner``: the twin, its target copy, its optimiser and its TD regression
  (squared error, or each member's cross-entropy with ``selection_link = "logistic"``),
  the ``SelectionLearner`` interface with the target's polyak step left to the agent
  (TD3 moves the targets on its delayed schedule);
* ``target_smoothing``: TD3's target policy smoothing, clipped Gaussian noise on the
  target actors' proposals at ``s'``;
* ``TD3Tricks``: which of the three an agent runs (``agent.td3``, or all three for savo and
  td3) and the rule of each: the smoothing of the target actors' queries, which updates
  move the actors (``policy_delay``) and the twin target's polyak step with them.

What moves on an actor update is each agent's: its actors, their targets, and
``TD3Tricks.move_targets`` for the selection learner's target.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from flair_rec.agents.gradients import clip_and_step
from flair_rec.agents.selection import QLearner
from flair_rec.networks import SelectionQNetwork
from flair_rec.spec import TD3_TRICKS, AgentConfig, EnvSpec
from flair_rec.utils import polyak_update


class TwinSelectionQ(nn.Module):
    """TD3's clipped double Q as a selection critic: ``forward(state (B, S), items (B, n, D))
    -> (B, n)`` is the minimum of its two members' scores (what acting, the TD target and
    ``selection.onnx`` use)."""

    def __init__(self, first: nn.Module, second: nn.Module) -> None:
        super().__init__()
        self.members = nn.ModuleList([first, second])

    def both(self, state: torch.Tensor, items: torch.Tensor) -> torch.Tensor:
        """Each member's scores: ``(2, B, n)``."""
        return torch.stack([member(state, items) for member in self.members])

    def forward(self, state: torch.Tensor, items: torch.Tensor) -> torch.Tensor:
        first, second = self.members
        return torch.minimum(first(state, items), second(state, items))

    def score_catalog(self, state: torch.Tensor, representations: torch.Tensor) -> torch.Tensor:
        """``(B, S)``, ``(N, D)`` -> ``(B, N)`` twin-min scores of a whole catalog."""
        return self.catalog_scorer(representations)(state)

    def catalog_scorer(self, representations: torch.Tensor
                       ) -> Callable[[torch.Tensor], torch.Tensor]:
        """``score_catalog`` of fixed ``representations`` as a function of the states, each
        member's catalog side computed once (``SelectionQNetwork.catalog_scorer``)."""
        first, second = (member.catalog_scorer(representations) for member in self.members)
        return lambda state: torch.minimum(first(state), second(state))


class TwinSelectionLearner(QLearner):
    """The twin selection critic, its target copy, its optimiser and its TD regression: the
    ``SelectionLearner`` interface, except that the target's polyak step is the agent's
    (``polyak``, on TD3's delayed schedule). ``td_target``'s ``Q_targ`` is the twin min."""

    def __init__(self, spec: EnvSpec, config: AgentConfig) -> None:
        super().__init__(TwinSelectionQ(SelectionQNetwork(spec, config),
                                        SelectionQNetwork(spec, config)), config)

    def update(self, state: torch.Tensor, action_items: torch.Tensor,
               target: torch.Tensor) -> dict[str, float]:
        """Both members regress ``target (B,)`` for every executed item ``action_items
        (B, m, D)``; one step on the sum of their losses (squared error, or with the
        logistic link the cross-entropy of each member's logits: the min of two logits is
        the logit of the smaller probability)."""
        q = self.q.both(state, action_items)  # (2, B, m)
        losses = self.regression_loss(q, target)  # (2,)
        clip_and_step(self.optimizer, losses.sum(), list(self.q.parameters()),
                      self.config.grad_clip)
        return {
            "losses/selection": float(losses.detach().sum()),
            "charts/q_mean": float(self.value(q.detach().min(dim=0).values).mean()),
            "charts/target_mean": float(target.mean()),
        }

    def polyak(self) -> None:
        polyak_update(self.q.parameters(), self.q_target.parameters(), self.config.tau)


def target_smoothing(proposals: torch.Tensor, low: torch.Tensor, high: torch.Tensor,
                     config: AgentConfig, rng: np.random.Generator) -> torch.Tensor:
    """TD3 target smoothing: ``proposals (B, q, D)`` plus Gaussian noise of std
    ``config.target_noise``, clipped to +- ``config.target_noise_clip`` (both in units of the
    query range ``high - low``, ``(D,)`` tensors), then clipped to the query box. The noise
    comes from ``rng`` (the agent's, checkpointed). Unchanged when ``target_noise`` is 0 or
    ``gamma`` is 0 (the TD target does not look at s'; no draw is made)."""
    if config.target_noise == 0.0 or config.gamma == 0.0:
        return proposals
    span = high - low  # (D,)
    noise = torch.from_numpy(rng.standard_normal(proposals.shape, dtype=np.float32))
    clip = config.target_noise_clip * span
    noise = torch.clamp(noise * config.target_noise * span, -clip, clip)
    return torch.clamp(proposals + noise, low, high)


class TD3Tricks:
    """Which of TD3's changes an agent runs and their rules. ``tricks`` None: the user's
    ``config.td3`` (the option of the retrieval agents); savo and td3 pass ``TD3_TRICKS``.

    * ``twin``: the agent installs a ``TwinSelectionLearner`` as its core's selection
      learner; its target then moves by :meth:`move_targets`, on the actors' updates
      (``SelectionLearner`` moves its own target inside every ``update``);
    * ``smoothing``: :meth:`smooth` the target actors' queries at ``s'``;
    * ``delay``: :meth:`actor_turn` is true on every ``policy_delay``-th update only.

    With none of them every method is the identity of the plain agent: no RNG draw, no
    config read."""

    def __init__(self, spec: EnvSpec, config: AgentConfig,
                 tricks: tuple[str, ...] | None = None) -> None:
        self.config = config
        tricks = config.td3 if tricks is None else tricks
        self.twin, self.smoothing, self.delay = (name in tricks for name in TD3_TRICKS)
        low, high = spec.query_bounds()
        self.low, self.high = torch.from_numpy(low), torch.from_numpy(high)  # (D,)

    def smooth(self, queries: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        """The target actors' ``queries (B, q, D)`` at ``s'``, smoothed (``target_smoothing``,
        noise from ``rng``) when ``smoothing`` is on."""
        if not self.smoothing:
            return queries
        return target_smoothing(queries, self.low, self.high, self.config, rng)

    def actor_turn(self, updates: int) -> bool:
        """Whether update number ``updates`` (0, 1, ...) moves the actors and their targets:
        every update, or with ``delay`` updates 0, ``policy_delay``, 2 ``policy_delay``..."""
        return not self.delay or updates % self.config.policy_delay == 0

    def move_targets(self, selection: TwinSelectionLearner) -> None:
        """On an actor turn: the twin's target polyak step (without the twin the core's
        ``SelectionLearner`` moved its target in its own update: nothing to do)."""
        if self.twin:
            selection.polyak()


__all__ = ["TD3Tricks", "TwinSelectionLearner", "TwinSelectionQ", "target_smoothing"]
