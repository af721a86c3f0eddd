"""Agents: FLAIR, its baselines and its successor SAVO behind one interface (see ``base.py``).

``AGENTS`` maps a name to an agent class; ``make_agent(name, spec=..., config=..., seed=...)``
builds one. A new agent is one new file plus one line in ``AGENTS``.

Importing this package imports torch (the agents are torch modules); ``base.py`` alone
does not.
"""

from __future__ import annotations

from flair_rec.agents.base import Agent, AgentConfig, Decision, EnvSpec
from flair_rec.agents.ddpg2_knn import DDPG2KnnAgent
from flair_rec.agents.ddpg_knn import DDPGKnnAgent
from flair_rec.agents.dqn_oracle import DQNOracleAgent
from flair_rec.agents.flair import FlairAgent
from flair_rec.agents.savo import SavoAgent
from flair_rec.errors import ConfigError

AGENTS: dict[str, type] = {
    "flair": FlairAgent,
    "dqn-oracle": DQNOracleAgent,
    "ddpg-knn": DDPGKnnAgent,
    "ddpg2-knn": DDPG2KnnAgent,
    "savo": SavoAgent,
}


def make_agent(name: str, *, spec: EnvSpec, config: AgentConfig, seed: int) -> Agent:
    """Build the agent registered as ``name`` for ``spec`` with ``config``, seeded."""
    if name not in AGENTS:
        raise ConfigError(f"agent: unknown agent {name!r}; choose one of {', '.join(AGENTS)}")
    return AGENTS[name](spec=spec, config=config, seed=seed)


__all__ = ["AGENTS", "Agent", "AgentConfig", "Decision", "EnvSpec", "make_agent"]
