"""Training, split by job (docs/training.md):

* ``loop``: the ``Trainer`` (the online loop for every agent and env) and ``train``,
  composed of the parts below (``flair_rec.offline`` is the offline loop, from the same
  parts);
* ``run_writer``: writing the run folder (``config.toml``, the catalog files, checkpoints,
  ``summary.json``, the episode log), with the checks of ``--resume``;
* ``run_folder``: reading a trained run back (``load_run``), its catalog record and the
  checkpoint's state adapters;
* ``recorder``: the decision recorder (``slates/``), the episode book and the random
  decisions of the warm-up;
* ``evaluator``: the random and reference returns and the evaluations;
* ``rollout``: vector envs, stepping them, and rolling a policy out for a mean return.

Every module but ``rollout`` imports torch (the agents do, or the checkpoints) and their
names are imported on first use; ``rollout`` does not, so ``flair-rec collect``, which
steps its envs with ``rollout``, stays torch-free. ``import flair_rec`` does not import
this package.
"""

from __future__ import annotations

import importlib
from typing import Any

# torch-free, and bound here so that the name ``rollout`` is the function, not the module
from flair_rec.training.rollout import RolloutStep, Stepper, make_envs, rollout, rollout_returns

_MODULE_OF = {  # imported on first use: they import torch
    "Trainer": "loop", "train": "loop", "gap_closed": "evaluator",
    "CHECKPOINT_FORMAT": "run_folder", "CHECKPOINT_KEYS": "run_folder",
    "LoadedRun": "run_folder", "build_agent_config": "run_folder", "load_run": "run_folder",
    "read_catalog_info": "run_folder", "recorded_catalog_config": "run_folder",
}

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_KEYS", "LoadedRun", "RolloutStep", "Stepper",
           "Trainer", "build_agent_config", "gap_closed", "load_run", "make_envs",
           "read_catalog_info", "recorded_catalog_config", "rollout", "rollout_returns",
           "train"]


def __getattr__(name: str) -> Any:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # once imported, a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
