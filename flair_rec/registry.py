"""The agent registry by name, torch-free: config checks, the CLI's help and the
experiment grids read the names here without importing torch.

A new agent is one new file under ``flair_rec/agents/`` plus one line here
(docs/architecture.md "Adding an agent").
"""

from __future__ import annotations

import importlib

from flair_rec.errors import ConfigError

# name -> "module:Class" (imported on first use by agent_class)
AGENT_CLASSES: dict[str, str] = {
    "flair": "flair_rec.agents.flair:FlairAgent",
    "dqn-oracle": "flair_rec.agents.dqn_oracle:DQNOracleAgent",
    "ddpg-knn": "flair_rec.agents.ddpg_knn:DDPGKnnAgent",
    "ddpg2-knn": "flair_rec.agents.ddpg2_knn:DDPG2KnnAgent",
    "savo": "flair_rec.agents.savo:SavoAgent",
    "sac-knn": "flair_rec.agents.sac_knn:SacKnnAgent",
    "joint": "flair_rec.agents.joint:JointAgent",
    "flair-no-cascade": "flair_rec.agents.flair_no_cascade:FlairNoCascadeAgent",
    "flair-diversity": "flair_rec.agents.flair_diversity:FlairDiversityAgent",
    "ddpg": "flair_rec.agents.ddpg:DDPGAgent",
    "td3": "flair_rec.agents.td3:TD3Agent",
    "cem": "flair_rec.agents.cem:CEMAgent",
}
AGENT_NAMES: tuple[str, ...] = tuple(AGENT_CLASSES)


def check_agent_name(name: str) -> str:
    """``name`` if it is a registered agent, else ConfigError listing the valid ones."""
    if name not in AGENT_CLASSES:
        raise ConfigError(f"unknown agent {name!r}; valid: {', '.join(AGENT_NAMES)}")
    return name


def agent_class(name: str) -> type:
    """The agent class registered as ``name`` (imports its module, and so torch)."""
    module, _, cls = AGENT_CLASSES[check_agent_name(name)].partition(":")
    return getattr(importlib.import_module(module), cls)
