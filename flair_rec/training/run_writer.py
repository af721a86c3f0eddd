"""Writing a run folder (docs/training.md "The run folder"), beside its reader
(``run_folder``): ``config.toml`` and the checks of ``--resume``, the catalog files,
``checkpoint.pt``, ``summary.json`` and the episode log. The online and the offline loop
write their folders with it, so both hold the same files.

A fresh run starts in an empty folder (or one killed before its first checkpoint, started
again); a resumed one must hold the run's own config and catalog, and a refused resume
changes no file of the run.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from flair_rec.catalog import ItemCatalog
from flair_rec.checkpoints import global_rng_states, keep_copy, save_checkpoint
from flair_rec.config import TrainConfig, config_from_dict
from flair_rec.errors import CheckpointError
from flair_rec.item_keys import ITEM_KEYS_FILE, KeyMap, write_item_keys
from flair_rec.logs import EpisodeLog, prune_parts
from flair_rec.toml_io import dumps_toml, read_toml
from flair_rec.training.run_folder import (
    CHECKPOINT_FORMAT,
    config_diff,
    load_npy,
    read_catalog_info,
    read_run_checkpoint,
)
from flair_rec.utils import (
    atomic_path,
    atomic_write_json,
    atomic_write_text,
    package_versions,
    sha256_arrays,
)


def read_catalog(config: TrainConfig) -> ItemCatalog | None:
    """The run's catalog file (``--catalog``), read and validated; None for generated items."""
    if not config.catalog:
        return None
    return ItemCatalog.read(config.catalog, embedding_cols=config.embedding_cols or None,
                            id_col=config.id_col)


class RunWriter:
    """The files of one run folder; ``prepare`` first."""

    def __init__(self, config: TrainConfig, run_dir: str | Path,
                 catalog: ItemCatalog | None) -> None:
        self.config = config
        self.run_dir = Path(run_dir)
        self.catalog = catalog
        self.checkpoint_path = self.run_dir / "checkpoint.pt"
        self.episode_log: EpisodeLog | None = None  # opened by prepare
        self.item_ids: np.ndarray | None = None
        self.index_version = ""
        self.key_map = None  # string-id catalogs: the keys logged next to the int64 ids
        if catalog is not None and catalog.string_ids is not None:
            self.key_map = KeyMap(catalog.item_keys)

    # ------------------------------------------------------------------ config.toml

    def prepare(self, *, resume: bool) -> dict[str, Any] | None:
        """Create the folder and its ``config.toml``, or check it for ``--resume`` (the
        run's own config and catalog); returns the checkpoint when resuming."""
        config_path = self.run_dir / "config.toml"
        if resume and config_path.is_file():
            self._check_resume_config(config_path)
            if self.checkpoint_path.is_file():
                saved = read_run_checkpoint(self.checkpoint_path)
                self._check_resume_catalog()
                self.episode_log = EpisodeLog(self.run_dir / "episodes.parquet")
                return saved
        elif resume:
            raise CheckpointError(f"{self.run_dir}: nothing to resume (no config.toml); run "
                                  "without --resume to start")
        if self.checkpoint_path.exists():
            raise CheckpointError(f"{self.run_dir}: already holds a run; pass --resume to "
                                  "continue it or choose another --out")
        # A folder without a checkpoint holds at most a run killed before its first
        # checkpoint: start it again from scratch.
        self.run_dir.mkdir(parents=True, exist_ok=True)
        for stale in ("episodes.parquet", "summary.json"):
            (self.run_dir / stale).unlink(missing_ok=True)
        if (self.run_dir / "slates").is_dir():
            shutil.rmtree(self.run_dir / "slates")
        tables = self.config.to_dict()
        if self.catalog is not None:
            tables["catalog"] = self.catalog.record()
        atomic_write_text(config_path, dumps_toml(tables))
        self.episode_log = EpisodeLog(self.run_dir / "episodes.parquet")
        return None

    def _check_resume_config(self, config_path: Path) -> None:
        saved_config = config_from_dict(read_toml(config_path), str(config_path))
        if saved_config.catalog:
            # the catalog the run started on, by absolute path (older runs stored it as
            # given; catalog.json records where that resolved to)
            recorded = self._recorded_catalog_source() or str(
                Path(saved_config.catalog).resolve())
            # runs written before env.num_items / env.dim were dropped for catalog files
            env_kwargs = {key: value for key, value in saved_config.env_kwargs.items()
                          if key not in ("num_items", "dim")}
            saved_config = dataclasses.replace(saved_config, catalog=recorded,
                                               env_kwargs=env_kwargs)
        if saved_config != self.config:
            diff = config_diff(saved_config, self.config)
            raise CheckpointError(f"{self.run_dir}: --resume needs the run's own config; "
                                  f"differs in {diff}")

    def _recorded_catalog_source(self) -> str | None:
        path = self.run_dir / "catalog.json"
        return read_catalog_info(path).get("source") if path.is_file() else None

    def _check_resume_catalog(self) -> None:
        """Resume: the catalog must be the run's own, by path and by content (catalog.json)."""
        path = self.run_dir / "catalog.json"
        if not path.is_file():
            return
        info = read_catalog_info(path)
        if self.catalog is None:
            return  # generated items: checked against representations_sha256 later
        if info.get("source") and str(info["source"]) != self.config.catalog:
            raise CheckpointError(f"{self.run_dir}: --resume needs the run's catalog "
                                  f"{info['source']}, got {self.config.catalog}")
        if self.catalog.sha256 != info["sha256"]:
            raise CheckpointError(
                f"{self.config.catalog}: catalog changed since the run started (sha256 "
                f"{self.catalog.sha256[:12]} != {path.name} {str(info['sha256'])[:12]}); "
                f"--resume needs the catalog the run was trained on")

    def restart_logs(self, saved: dict[str, Any]) -> None:
        """Resume: drop the decision-log parts and episode rows written after the checkpoint."""
        slates = self.run_dir / "slates"
        if slates.exists():
            prune_parts(slates, saved["log_parts"])
        self.episode_log.truncate(int(saved["global_step"]))

    # ------------------------------------------------------------------ catalog files

    def write_catalog_files(self, representations: np.ndarray | None, *,
                            resuming: bool) -> None:
        """``representations.npy``, ``item_ids.npy``, ``catalog.json`` (discrete envs; on
        resume only checked); sets ``item_ids`` and ``index_version`` (the catalog sha256)."""
        reps = representations
        if reps is None:
            return
        if resuming and (self.run_dir / "catalog.json").is_file():
            self.item_ids, self.index_version = self._check_catalog_files(reps)
            return
        config, catalog = self.config, self.catalog
        if catalog is not None:
            item_ids = np.asarray(catalog.item_ids, dtype=np.int64)
            info = {"source": str(Path(config.catalog).resolve()), "sha256": catalog.sha256,
                    "normalizer": catalog.normalizer.to_dict(),
                    "string_ids": catalog.string_ids is not None, **catalog.read_options}
            if catalog.string_ids is not None:
                write_item_keys(self.run_dir / ITEM_KEYS_FILE, catalog.string_ids)
                info["item_keys_file"] = ITEM_KEYS_FILE
        else:
            item_ids = np.arange(reps.shape[0], dtype=np.int64)
            info = {"source": None, "sha256": sha256_arrays(item_ids, reps),
                    "normalizer": {"kind": "none", "params": {}}, "string_ids": False}
        info.update(representations_sha256=sha256_arrays(reps), num_items=int(reps.shape[0]),
                    dim=int(reps.shape[1]), env=config.env, env_id=config.env_id,
                    item_ids_file="item_ids.npy", representations_file="representations.npy")
        for name, array in (("representations.npy", reps), ("item_ids.npy", item_ids)):
            with atomic_path(self.run_dir / name) as tmp:
                with open(tmp, "wb") as handle:
                    np.save(handle, array)
        atomic_write_json(self.run_dir / "catalog.json", info)
        self.item_ids, self.index_version = item_ids, str(info["sha256"])

    def _check_catalog_files(self, reps: np.ndarray) -> tuple[np.ndarray, str]:
        """Resume: the run's catalog files must describe these representations (not rewritten)."""
        path = self.run_dir / "catalog.json"
        info = read_catalog_info(path)
        recorded = info.get("representations_sha256")
        if (int(info["num_items"]), int(info["dim"])) != tuple(reps.shape) or (
                recorded and recorded != sha256_arrays(reps)):
            raise CheckpointError(
                f"{path}: the run was trained on {info['num_items']} items of dimension "
                f"{info['dim']} (representations sha256 {str(recorded)[:12]}), this env has "
                f"{reps.shape[0]} of dimension {reps.shape[1]} (sha256 "
                f"{sha256_arrays(reps)[:12]}); --resume needs the run's catalog")
        item_ids = load_npy(self.run_dir / "item_ids.npy")
        return np.asarray(item_ids, dtype=np.int64), str(info["sha256"])

    # ------------------------------------------------------------------ checkpoint, summary

    def save_checkpoint(self, state: dict[str, Any], global_step: int) -> None:
        """``checkpoint.pt`` atomically (``state``: :func:`checkpoint_state`), and a kept copy
        ``checkpoint-<step>.pt`` with ``keep_checkpoints``."""
        self.episode_log.flush()
        with atomic_path(self.checkpoint_path) as tmp:
            save_checkpoint(tmp, state)
        if self.config.keep_checkpoints:
            keep_copy(self.checkpoint_path, self.run_dir / f"checkpoint-{global_step}.pt")

    def write_summary(self, summary: dict[str, Any]) -> dict[str, Any]:
        atomic_write_json(self.run_dir / "summary.json", summary)
        return summary


def checkpoint_state(*, config: TrainConfig, run_id: str, spec: Any, agent: Any, replay: Any,
                     rng: np.random.Generator, env_state: Any, obs: np.ndarray,
                     episodes: Any, global_step: int, vector_step: int, updates: int,
                     eval_count: int, eval_history: list, log_parts: list[str],
                     references: dict, wall_time_s: float) -> dict[str, Any]:
    """What ``checkpoint.pt`` holds (``run_folder.CHECKPOINT_KEYS``, and ``wall_time_s``,
    the run's wall time so far, which older checkpoints lack), as plain data: ``episodes``
    is the loop's ``EpisodeBook``."""
    return {
        "format": CHECKPOINT_FORMAT,
        "config": config.to_dict(),
        "run_id": run_id,
        "spec": {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)},
        "global_step": global_step,
        "vector_step": vector_step,
        "agent": agent.state_dict(),
        "replay": replay.state_dict(),
        "rng": rng.bit_generator.state,
        "global_rngs": global_rng_states(),
        "env_state": env_state,
        "obs": np.asarray(obs).copy(),
        "episode_ids": episodes.ids.copy(),
        "episode_returns": episodes.returns.copy(),
        "episode_lengths": episodes.lengths.copy(),
        "next_episode": episodes.next_episode,
        "episodes_done": episodes.done,
        "eval_count": eval_count,
        "eval_history": list(eval_history),
        "recent_returns": list(episodes.recent),
        "updates": updates,
        "log_parts": list(log_parts),
        "references": dict(references),
        "wall_time_s": float(wall_time_s),
    }


def run_summary(*, run_id: str, config: TrainConfig, final: bool, global_step: int,
                episodes: int, updates: int, references: dict, eval_history: list,
                recent_returns: Any, wall_time: float | None,
                steps_per_second: float | None) -> dict[str, Any]:
    """``summary.json``: the run, its references and evaluations (docs/training.md)."""
    from flair_rec.training.evaluator import gap_closed

    final_return = eval_history[-1]["return"] if eval_history else None
    rnd, ref = references.get("random_return"), references.get("reference_return")
    best = max(eval_history, key=lambda h: h["return"]) if eval_history else None
    last = eval_history[-1] if eval_history else {}
    return {
        "run_id": run_id, "env": config.env, "env_id": config.env_id,
        "agent": config.agent, "seed": config.seed, "finished": final,
        "global_step": global_step, "steps": config.steps,
        "episodes": episodes, "updates": updates,
        "random_return": rnd, "reference_return": ref, "reference": references.get("reference"),
        "final_eval_return": final_return, "gap_closed_percent": gap_closed(final_return, rnd, ref),
        "final_eval_reference_return": last.get("reference_return"),
        "best_eval_return": best["return"] if best else None,
        "retrieval_recall_at_1": last.get("retrieval_recall_at_1"),
        "best_eval_step": best["global_step"] if best else None,
        "eval_history": eval_history,
        "recent_train_return": float(np.mean(recent_returns)) if recent_returns else None,
        "wall_time_s": wall_time,
        "steps_per_second": steps_per_second,
        "versions": package_versions(),
    }


__all__ = ["RunWriter", "checkpoint_state", "read_catalog", "run_summary"]
