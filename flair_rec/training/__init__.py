"""Training, split by job (docs/training.md):

* ``loop``: the ``Trainer`` (the one training loop for every agent and env) and ``train``;
* ``rollout``: vector envs, stepping them, and rolling a policy out for a mean return;
* ``run_folder``: reading a trained run back (``load_run``), its catalog record and the
  checkpoint's state adapters.

Imports torch (the agents do); ``import flair_rec`` does not import this package.
"""

from __future__ import annotations

from flair_rec.training.loop import Trainer, gap_closed, train
from flair_rec.training.rollout import RolloutStep, Stepper, make_envs, rollout, rollout_returns
from flair_rec.training.run_folder import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_KEYS,
    LoadedRun,
    build_agent_config,
    load_run,
    read_catalog_info,
    recorded_catalog_config,
)

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_KEYS", "LoadedRun", "RolloutStep", "Stepper",
           "Trainer", "build_agent_config", "gap_closed", "load_run", "make_envs",
           "read_catalog_info", "recorded_catalog_config", "rollout", "rollout_returns",
           "train"]
