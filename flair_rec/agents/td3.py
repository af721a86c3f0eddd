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
state and export are DDPG's. A discrete env is a ConfigError. It is DDPG with the three
changes of the option ``agent.td3`` always on (``DDPGKnnAgent.update`` runs them,
``flair_rec.agents.twin.TD3Tricks``): ``ddpg`` with ``td3 = ["twin", "smoothing",
"delay"]`` is the same agent.
"""

from __future__ import annotations

from flair_rec.agents.ddpg import DDPGAgent
from flair_rec.spec import QUERY_NOISE_OPTIONS, TD3_SCHEDULE_OPTIONS, TD3_TRICKS


class TD3Agent(DDPGAgent):
    """DDPG with twin critics, target policy smoothing and delayed actor updates."""

    name = "td3"
    OPTIONS = ("actor_lr", "actor_hidden", *QUERY_NOISE_OPTIONS, *TD3_SCHEDULE_OPTIONS)
    td3_tricks = TD3_TRICKS  # all three, whatever agent.td3 says (not an option of td3)


__all__ = ["TD3Agent"]
