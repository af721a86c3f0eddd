"""Agents: FLAIR, its baselines and its successor SAVO behind one interface
(``flair_rec.spec``).

``AGENTS`` maps a name to an agent class; ``make_agent(name, spec=..., config=..., seed=...)``
builds one. The names live in ``flair_rec.registry``; a new agent is one new file here
plus one line there.

Importing this package imports torch (the agents are torch modules); ``flair_rec.spec`` and
``flair_rec.registry`` do not.
"""

from __future__ import annotations

from flair_rec.registry import AGENT_NAMES, agent_class
from flair_rec.spec import Agent, AgentConfig, Decision, EnvSpec

AGENTS: dict[str, type] = {name: agent_class(name) for name in AGENT_NAMES}


def make_agent(name: str, *, spec: EnvSpec, config: AgentConfig, seed: int) -> Agent:
    """Build the agent registered as ``name`` for ``spec`` with ``config``, seeded."""
    return agent_class(name)(spec=spec, config=config, seed=seed)


__all__ = ["AGENTS", "AGENT_NAMES", "Agent", "AgentConfig", "Decision", "EnvSpec", "make_agent"]
