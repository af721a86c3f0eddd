"""DDPG (Lillicrap et al. 2016) for continuous envs (Reacher): the paper's plain actor-critic
baseline, no retrieval and no candidate list.

A deterministic actor ``mu(s)`` outputs the action (tanh-squashed into the action box); one
critic ``Q(s, a)`` (the selection Q-network, ``selection_hidden``, ``lr``) regresses the TD
target ``y = r + gamma (1-d) Q_targ(s', mu_targ(s'))``; the actor ascends ``Q(s, mu(s))``;
both targets move by polyak every update. Exploration: Gaussian noise on the action, std
``query_noise x (high - low)`` by the ``query_noise_*`` schedule, clipped to the box; no
ε (``epsilon_*`` are not used).

It is DDPG k-NN with one candidate per query (the action itself, no Gaussian samples
around it) and no ε-mixing: the same actor, critic, actor training (``SelectionAscent``),
exploration noise and state. ``retrieval_module()`` is the actor, ``state (B, S) ->
actions (B, 1, A)``, as continuous FLAIR's is its k candidate actions; ``flair-rec export``
refuses continuous runs (bundles serve item catalogs). A discrete env is a ConfigError.
``agent.td3`` adds TD3's changes as for DDPG k-NN; all three make it the ``td3`` agent.
"""

from __future__ import annotations

from flair_rec.agents.ddpg_knn import DDPGKnnAgent
from flair_rec.spec import QUERY_NOISE_OPTIONS, TD3_OPTIONS, AgentConfig


class DDPGAgent(DDPGKnnAgent):
    """Deterministic actor, one critic, Gaussian action noise."""

    name = "ddpg"
    ENVS = ("continuous",)  # its actor outputs the action
    OPTIONS = ("actor_lr", "actor_hidden", *QUERY_NOISE_OPTIONS, *TD3_OPTIONS)
    epsilon_mixing = False

    @staticmethod
    def candidates_per_query(config: AgentConfig) -> int:
        """One: the actor's action is the only candidate."""
        return 1
