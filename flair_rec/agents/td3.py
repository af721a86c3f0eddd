"""TD3 (Fujimoto et al. 2018, "Addressing Function Approximation Error in Actor-Critic
Methods") for continuous envs (Reacher).

DDPG (``flair_rec.agents.ddpg``) with TD3's three changes, from the pieces SAVO uses too
(``flair_rec.agents.twin``):

1. clipped double Q: twin critics ``Q_1, Q_2`` both regress ``y = r + gamma (1-d)
   min(Q_1,targ, Q_2,targ)(s', a')``; acting and ``selection_module()`` score with the min;
2. target policy smoothing: ``a' = clip(mu_targ(s') + clip(eps, -c, c))``, ``eps ~ N(0,
   target_noise)``, ``c = target_noise_clip`` (both in units of the action range);
3. delayed policy updates: every ``policy_delay`` updates the actor ascends ``Q_1(s,
   mu(s))`` (the paper's first critic) and the target actor and target critics move by
   polyak; on the other updates only the critics move.

Acting, exploration (Gaussian action noise by the ``query_noise_*`` schedule, no ε),
state and export are DDPG's. A discrete env is a ConfigError.
"""

from __future__ import annotations

import torch

from flair_rec.agents.ddpg import DDPGAgent
from flair_rec.agents.selection import flat_state
from flair_rec.agents.twin import TwinSelectionLearner, target_smoothing
from flair_rec.replay import Batch
from flair_rec.spec import AgentConfig, EnvSpec
from flair_rec.utils import polyak_update


class TD3Agent(DDPGAgent):
    """DDPG with twin critics, target policy smoothing and delayed actor updates."""

    name = "td3"
    selection_learner = TwinSelectionLearner

    def __init__(self, *, spec: EnvSpec, config: AgentConfig, seed: int = 0) -> None:
        super().__init__(spec=spec, config=config, seed=seed)
        low, high = spec.query_bounds()
        self.action_low, self.action_high = torch.from_numpy(low), torch.from_numpy(high)

    def update(self, batch: Batch) -> dict[str, float]:
        c = self.config
        state = flat_state(batch.obs, self.spec.state_dim)
        next_state = flat_state(batch.next_obs, self.spec.state_dim)
        with torch.no_grad():
            next_actions = target_smoothing(self.actor_target(next_state), self.action_low,
                                            self.action_high, c, self.rng)  # (B, 1, A)
        target = self.core.next_state_target(batch.rewards, batch.terminated, next_state,
                                              next_actions)  # twin-min target (B,)
        metrics = self.core.selection.update(state, self.core.action_items(batch.actions), target)
        if self.updates % c.policy_delay == 0:
            first = self.core.selection.q.members[0]
            metrics.update(self.training.update(
                state, batch, target, actor=self.actor, actor_optimizer=self.actor_optimizer,
                selection_q=first))
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), c.tau)
            self.core.selection.polyak()
        self.updates += 1
        return metrics


__all__ = ["TD3Agent"]
