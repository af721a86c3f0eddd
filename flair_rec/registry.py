"""The agent registry by name, torch-free: config checks, the CLI's help and the
experiment grids read the names here without importing torch.

A new agent is one new file under ``flair_rec/agents/`` plus one line here, and its name
in the entries of ``flair_rec.spec.AGENT_OPTIONS`` for the agent-specific options it reads
(docs/architecture.md "Adding an agent").
"""

from __future__ import annotations

import difflib
import importlib
import re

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
    """``name`` if it is a registered agent, else ConfigError with the nearest registered
    name (when one is close) and the valid ones."""
    if name not in AGENT_CLASSES:
        close = difflib.get_close_matches(str(name), AGENT_NAMES, n=1, cutoff=0.6)
        hint = f"; did you mean {close[0]!r}?" if close else ";"
        raise ConfigError(f"unknown agent {name!r}{hint} valid: {', '.join(AGENT_NAMES)}")
    return name


def agent_description(name: str) -> str:
    """The first sentence of the agent class's docstring, read from its source file with
    ``ast`` (torch-free: the module is not imported)."""
    import ast
    from pathlib import Path

    module, _, cls = AGENT_CLASSES[check_agent_name(name)].partition(":")
    root = Path(__file__).resolve().parent  # flair_rec/
    path = root.joinpath(*module.split(".")[1:]).with_suffix(".py")
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, ast.ClassDef) and node.name == cls:
            return first_sentence(ast.get_docstring(node) or "")
    return ""


def first_sentence(text: str) -> str:
    """The first sentence of a docstring's first paragraph, on one line."""
    paragraph = " ".join(text.strip().split("\n\n")[0].split())
    match = re.search(r"(?<=\S)(?<!e\.g)(?<!i\.e)\.(?=\s|$)", paragraph)
    return paragraph[: match.end()] if match else paragraph


def agent_class(name: str) -> type:
    """The agent class registered as ``name`` (imports its module, and so torch)."""
    module, _, cls = AGENT_CLASSES[check_agent_name(name)].partition(":")
    return getattr(importlib.import_module(module), cls)
