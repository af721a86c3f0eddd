"""FLAIR without cascading (the FLAIR paper's ablation): every actor sees only the state.

The same agent as ``flair`` (``FlairAgent``: k actors, k critics, 1-NN candidates, the
selection Q) with the list encoder forced to ``identity``: actor i maps ``s`` alone to
``q_i`` and critic i scores ``(s, q_i)``, so no actor knows what the earlier ones proposed;
the k actors still differ by their own weights and their own critics. Everything else
(critic targets, selection anchor, exploration, export: ``actor.onnx`` outputs the k
queries, one neighbour each) is FLAIR's.

``agent.list_encoder`` is overridden, not read: the default (``deepset``) becomes
``identity``, and any other encoder a user sets (``bilstm``, ``transformer``) is a
ConfigError naming it, since this agent has no list input to encode. (An explicit
``deepset`` cannot be told from the default and is overridden too.) The agent's ``config``
holds the value it runs with (``identity``).
"""

from __future__ import annotations

import dataclasses

from flair_rec.agents.flair import FlairAgent
from flair_rec.errors import ConfigError
from flair_rec.spec import AgentConfig, EnvSpec

_DEFAULT_ENCODER = {f.name: f.default for f in dataclasses.fields(AgentConfig)}["list_encoder"]


def no_cascade_config(config: AgentConfig) -> AgentConfig:
    """``config`` with ``list_encoder = "identity"``; ConfigError if another encoder than the
    default or identity was asked for."""
    if config.list_encoder not in ("identity", _DEFAULT_ENCODER):
        raise ConfigError(
            f"agent.list_encoder = {config.list_encoder!r}: flair-no-cascade has no list "
            f"input (each actor sees only the state); leave it unset or set 'identity'")
    return config.replace(list_encoder="identity")


class FlairNoCascadeAgent(FlairAgent):
    """FLAIR whose k actors (and critics) see only the state."""

    name = "flair-no-cascade"
    OFFLINE_OPTIONS = ()  # training from logs is FLAIR's

    def __init__(self, *, spec: EnvSpec, config: AgentConfig, seed: int = 0) -> None:
        super().__init__(spec=spec, config=no_cascade_config(config), seed=seed)
