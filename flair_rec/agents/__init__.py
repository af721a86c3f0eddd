"""Agents: FLAIR, its baselines and its successor SAVO behind one interface
(``flair_rec.spec``).

``AGENTS`` maps a name to an agent class; ``make_agent(name, spec=..., config=..., seed=...)``
builds one. The names live in ``flair_rec.registry``; a new agent is one new file here
plus one line there. Each agent derives from ``base.AgentBase`` and declares there what
it is (its env kinds, whether it exports, its options) and what it saves.

The shared toolkit, one job per module: ``base`` (the declarations, state and export of
an agent), ``gradients`` (freezing, one optimiser step, Adam), ``retriever`` (the training
index), ``retrieval_core`` (acting from queries: candidates, ε-mixing, propensities; the TD
target), ``selection`` (the selection Q's learner), ``twin`` (TD3's pieces).

Importing this package imports torch (the agents are torch modules); ``flair_rec.spec`` and
``flair_rec.registry`` do not.
"""

from __future__ import annotations

from flair_rec.errors import ConfigError
from flair_rec.registry import AGENT_NAMES, agent_class, agent_names
from flair_rec.spec import Agent, AgentConfig, Decision, EnvSpec

AGENTS: dict[str, type] = {name: agent_class(name) for name in AGENT_NAMES}

_KINDS = {"discrete": "a discrete env (an item catalog)",
          "continuous": "a continuous env (an action box, e.g. --env reacher-d5)"}


def make_agent(name: str, *, spec: EnvSpec, config: AgentConfig, seed: int) -> Agent:
    """Build the agent registered as ``name`` for ``spec`` with ``config``, seeded;
    ConfigError when it does not run on this kind of env (its ``ENVS``)."""
    cls = agent_class(name)
    kind = "discrete" if spec.discrete else "continuous"
    if kind not in cls.ENVS:
        others = [other for other in agent_names() if kind in agent_class(other).ENVS]
        raise ConfigError(f"agent {name}: needs {' or '.join(_KINDS[k] for k in cls.ENVS)}; "
                          f"for {_KINDS[kind].split(' (')[0]} use {', '.join(others)}")
    return cls(spec=spec, config=config, seed=seed)


__all__ = ["AGENTS", "AGENT_NAMES", "Agent", "AgentConfig", "Decision", "EnvSpec", "make_agent"]
