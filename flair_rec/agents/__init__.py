"""Agents: FLAIR and its baselines behind one interface (see ``base.py``).

``AGENTS`` maps a name to an agent class; ``make_agent(name, spec=..., config=..., seed=...)``
builds one. A new agent is one new file plus one line in ``_REGISTRY``.
"""

from __future__ import annotations

from flair_rec.agents.base import Agent, AgentConfig, Decision, EnvSpec

__all__ = ["Agent", "AgentConfig", "Decision", "EnvSpec"]
