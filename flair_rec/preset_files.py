"""The packaged env presets (``flair_rec/presets/<env>.toml``, Table 1 of the paper):
their names, reading them (``extends``), and their per-agent ``[agent.NAME]`` tables. How a
preset becomes a run's config is :func:`flair_rec.config.resolve_config`'s job."""

from __future__ import annotations

import importlib.resources
from pathlib import Path
from typing import Any

from flair_rec.errors import ConfigError
from flair_rec.registry import check_agent_name
from flair_rec.toml_io import read_toml

ENV_PRESETS = ("recsim", "recsim-5k", "recsim-100k", "recsim-1m", "mine-world",
               "mine-world-small", "reacher", "reacher-d5")
RECSIM_PRESETS = tuple(env for env in ENV_PRESETS if env.startswith("recsim"))
"""The presets a ``--catalog`` (a RecSim catalog) can train with."""


def preset_path(env: str) -> Path:
    """Path of the packaged preset of ``env``."""
    return Path(str(importlib.resources.files("flair_rec") / "presets" / f"{env}.toml"))


def load_preset(env: str, _seen: tuple[str, ...] = ()) -> dict[str, Any]:
    """The preset of ``env`` as a raw ``{"run", "env", "agent"}`` dict; an ``[agent.NAME]``
    sub-table (options for agent NAME only, :func:`agent_preset_tables`) stays nested.

    A preset that starts with ``extends = "BASE"`` is preset BASE with its own values over
    BASE's, table by table (recsim-100k.toml: recsim.toml with more items and an IVF index).
    """
    if env not in ENV_PRESETS:
        raise ConfigError(f"unknown env {env!r}; valid: {', '.join(ENV_PRESETS)}")
    preset = read_toml(preset_path(env))
    base = preset.pop("extends", None)
    if base is None:
        return preset
    if base in (*_seen, env):
        raise ConfigError(f"preset {env}: extends = {base!r} extends itself")
    merged = load_preset(base, (*_seen, env))
    _merge_tables(merged, preset)
    return merged


def _merge_tables(into: dict[str, Any], over: dict[str, Any]) -> None:
    """``over``'s values into ``into``, sub-tables merged key by key."""
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge_tables(into[key], value)
        else:
            into[key] = value


def agent_preset_tables(preset: dict[str, Any], origin: str) -> dict[str, dict[str, Any]]:
    """Pop a preset's ``[agent.NAME]`` sub-tables out of its ``[agent]`` table: the options
    it sets for agent NAME only, over the ``[agent]`` options every agent of the env gets
    (the RecSim presets give FLAIR and its ablations the selection Q's logistic link)."""
    agent_table = preset.get("agent", {})
    tables = {name: agent_table.pop(name) for name in
              [key for key, value in agent_table.items() if isinstance(value, dict)]}
    for name in tables:
        try:
            check_agent_name(name)
        except ConfigError as error:
            raise ConfigError(f"{origin}: [agent.{name}]: {error}") from None
    return tables
