"""Run folders: reading a trained run back (``load_run``), its catalog record and the
checkpoint's state adapters."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flair_rec.agents import make_agent
from flair_rec.checkpoints import (
    load_env_state,
    read_checkpoint,
    set_global_rng_states,
)
from flair_rec.config import TrainConfig, config_from_dict
from flair_rec.errors import CheckpointError, ConfigError
from flair_rec.item_keys import ITEM_KEYS_FILE, read_item_keys
from flair_rec.spec import AgentConfig, EnvSpec, config_arguments
from flair_rec.toml_io import read_toml

CHECKPOINT_FORMAT = 2  # 2: plain data only (weights_only); 1 pickled the env
CHECKPOINT_KEYS = ("format", "config", "run_id", "spec", "global_step", "vector_step", "agent",
                   "replay", "rng", "global_rngs", "env_state", "obs", "episode_ids",
                   "episode_returns", "episode_lengths", "next_episode", "episodes_done",
                   "eval_count", "eval_history", "recent_returns", "updates", "log_parts",
                   "references")


@dataclass
class LoadedRun:
    """A trained run, as export and rollouts need it."""

    agent: Any
    """The agent with the checkpoint's weights (``flair_rec.spec.Agent``)."""
    config: TrainConfig
    spec: Any
    """``flair_rec.spec.EnvSpec`` the agent was built for."""
    item_ids: np.ndarray | None
    """``(N,)`` int64 user-facing item ids of the catalog positions (discrete envs)."""
    representations: np.ndarray | None
    """``(N, D)`` float32 representations the agent retrieved over (discrete envs)."""
    catalog_info: dict[str, Any]
    """``catalog.json``: source, sha256, normalizer, num_items, dim, id_col, embedding_cols."""
    global_step: int
    """Env steps the checkpoint was taken at."""
    run_id: str
    item_keys: np.ndarray | None = None
    """``(N,)`` the string ids of a string-id catalog (``item_keys.parquet``), else None."""


def load_run(run_dir: str | Path, checkpoint: str | Path | None = None) -> LoadedRun:
    """Load ``RUN_DIR`` (config.toml + checkpoint.pt + catalog files); CheckpointError if bad.

    ``checkpoint``: another checkpoint file of the run instead of its latest, e.g. one kept
    by ``keep_checkpoints`` (``RUN_DIR/checkpoint-<step>.pt``)."""

    run_dir = Path(run_dir)
    if not (run_dir / "config.toml").is_file() or not (run_dir / "checkpoint.pt").is_file():
        raise CheckpointError(f"{run_dir}: not a run folder (needs config.toml and checkpoint.pt)")
    ckpt_path = run_dir / "checkpoint.pt" if checkpoint is None else Path(checkpoint)
    if not ckpt_path.is_file():
        raise CheckpointError(f"{ckpt_path}: checkpoint file not found")
    config = config_from_dict(read_toml(run_dir / "config.toml"), str(run_dir / "config.toml"))
    ckpt = read_run_checkpoint(ckpt_path)
    try:
        spec = EnvSpec(**ckpt["spec"])
    except TypeError as exc:
        raise CheckpointError(f"{ckpt_path}: entry 'spec' does not describe an env ({exc})"
                              ) from None
    agent = make_agent(config.agent, spec=spec, config=build_agent_config(AgentConfig, config),
                       seed=config.seed)
    load_into(ckpt_path, "agent", agent, ckpt["agent"])
    info: dict[str, Any] = {}
    item_ids = representations = None
    if (run_dir / "catalog.json").is_file():
        info = read_catalog_info(run_dir / "catalog.json")
        item_ids = load_npy(run_dir / "item_ids.npy")
        representations = load_npy(run_dir / "representations.npy")
    item_keys = None

    if info.get("string_ids") and (run_dir / ITEM_KEYS_FILE).is_file():
        # older runs of string-id catalogs have no keys file: their logs hold dense ids only
        item_keys = read_item_keys(run_dir / ITEM_KEYS_FILE,
                                   len(item_ids) if item_ids is not None else 0,
                                   CheckpointError)
    return LoadedRun(agent=agent, config=config, spec=spec, item_ids=item_ids,
                     representations=representations, catalog_info=info,
                     global_step=int(ckpt["global_step"]), run_id=str(ckpt["run_id"]),
                     item_keys=item_keys)


def read_run_checkpoint(path: Path) -> dict[str, Any]:
    """The checkpoint as plain data (``weights_only=True``: never unpickles an object)."""
    return read_checkpoint(path, required=CHECKPOINT_KEYS, format_version=CHECKPOINT_FORMAT)


def load_into(path: Path, entry: str, target: Any, state: Any) -> None:
    """``target.load_state_dict(state)``; one-line CheckpointError when it does not fit."""
    try:
        target.load_state_dict(state)
    except CheckpointError as exc:
        raise CheckpointError(f"{path}: entry {entry!r}: {exc}") from None
    except (RuntimeError, KeyError, ValueError, TypeError, IndexError, AttributeError,
            AssertionError) as exc:
        lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
        detail = "; ".join(lines[:2])[:300] if lines else type(exc).__name__
        if isinstance(exc, KeyError):
            detail = f"missing key {exc}"
        raise CheckpointError(f"{path}: entry {entry!r} does not fit this run's "
                              f"{type(target).__name__} ({detail})") from None


def load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:  # an empty file is an EOFError
        raise CheckpointError(f"{path}: cannot be read as a .npy array "
                              f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
                              ) from None


CATALOG_INFO_FIELDS = {"sha256": str, "num_items": int, "dim": int, "normalizer": dict}
MAX_CATALOG_INT = 2**40  # sizes beyond this are not a real catalog


def read_catalog_info(path: Path) -> dict[str, Any]:
    """``RUN_DIR/catalog.json``, with its fields type-checked (CheckpointError naming one)."""
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError) as exc:  # ValueError: bad JSON, 5000 digits
        reason = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)[:200]
        raise CheckpointError(f"{path}: cannot be read as JSON ({reason})".splitlines()[0]
                              ) from None
    if not isinstance(info, dict):
        raise CheckpointError(f"{path}: expected a JSON object, got {type(info).__name__}")
    for name, kind in CATALOG_INFO_FIELDS.items():
        if name not in info:
            raise CheckpointError(f"{path}: missing field {name!r}")
        value = info[name]
        if not isinstance(value, kind) or isinstance(value, bool) or (
                kind is int and not 1 <= value <= MAX_CATALOG_INT):
            shown = repr(value) if len(repr(value)) <= 60 else repr(value)[:57] + "..."
            raise CheckpointError(f"{path}: field {name!r} must be "
                                  f"{'a positive integer' if kind is int else kind.__name__}"
                                  f"{f' up to {MAX_CATALOG_INT}' if kind is int else ''}, "
                                  f"got {shown}")
    source = info.get("source")
    if source is not None and not isinstance(source, str):
        raise CheckpointError(f"{path}: field 'source' must be a path or null, got {source!r}")
    return info


def build_agent_config(cls: type, config: TrainConfig) -> Any:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(config.agent_config) - names)
    if unknown:
        raise ConfigError(f"agent.{unknown[0]}: unknown agent key; valid: "
                          f"{', '.join(sorted(names))}")
    return cls(**config_arguments(config.agent_config))


def recorded_catalog_config(config: TrainConfig) -> TrainConfig:
    """``config`` as a run records it: the catalog by absolute path (it resumes on it).

    RecSim ignores env.num_items / env.dim (the generated catalog's size) when it simulates
    a catalog file: dropped, so config.toml never states a wrong size; the file's real size
    and dim are recorded in its [catalog] table."""
    if not config.catalog:
        return config
    env_kwargs = {key: value for key, value in config.env_kwargs.items()
                  if key not in ("num_items", "dim")}
    return dataclasses.replace(config, catalog=str(Path(config.catalog).resolve()),
                               env_kwargs=env_kwargs)


class BitGeneratorState:
    """``load_state_dict`` adapter: a numpy Generator's ``bit_generator.state``."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def load_state_dict(self, state: dict) -> None:
        self.rng.bit_generator.state = state


class GlobalRngs:
    """``load_state_dict`` adapter: python's, numpy's and torch's global RNGs."""

    def load_state_dict(self, state: dict) -> None:
        set_global_rng_states(state)


class EnvState:
    """``load_state_dict`` adapter: the training vector env (``checkpoints.env_state``)."""

    def __init__(self, env: Any) -> None:
        self.env = env

    def load_state_dict(self, state: dict) -> None:
        load_env_state(self.env, state)


def config_diff(a: TrainConfig, b: TrainConfig) -> str:
    da, db = a.to_dict(), b.to_dict()
    diffs = []
    for table in ("run", "env", "agent"):
        for key in sorted(set(da[table]) | set(db[table])):
            if da[table].get(key) != db[table].get(key):
                diffs.append(f"{table}.{key} ({da[table].get(key)!r} != {db[table].get(key)!r})")
    return ", ".join(diffs[:3]) + (" ..." if len(diffs) > 3 else "")


