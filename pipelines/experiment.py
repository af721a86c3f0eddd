"""Experiment grids: agents × env presets × seeds, run locally or on Ray.

A grid config (TOML) names the envs, the agents, the step budget and the
seeds, plus ``--set`` overrides for every run, per env and per agent::

    [experiment]
    name = "recsim"
    envs = ["recsim"]
    agents = ["flair", "ddpg-knn", "ddpg2-knn", "dqn-oracle"]
    steps = 640000            # full Table 1 budget; `--budget 0.05` runs 5% of it
    seeds = 3

    [set]                     # every run
    eval_every = 16000

    [env.recsim.set]          # runs of one env
    [agent.dqn-oracle]        # runs of one agent
    envs = ["recsim"]         # restrict an agent to some envs (e.g. no oracle on Reacher)

Every run is one ``flair-rec train`` process writing ``EXP/<env>/<agent>/seed-<s>/``.
The same folder layout comes out of either executor. A run with a
``summary.json`` is finished and skipped; a run folder with a checkpoint but
no summary was interrupted and is resumed (``--resume``), so a killed grid
re-run picks up where it stopped.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flair_rec.config import read_toml
from flair_rec.errors import ConfigError, FlairError
from flair_rec.pipelines.commands import CommandResult, run_flair_rec, set_args
from flair_rec.utils import atomic_write_json

EXECUTORS = ("local", "ray")


@dataclass(frozen=True)
class RunSpec:
    """One cell of the grid."""

    env: str
    agent: str
    seed: int
    steps: int
    sets: tuple[tuple[str, Any], ...]
    catalog: str | None = None

    @property
    def key(self) -> str:
        """``env/agent/seed-s``: the run's name in logs and outcomes."""
        return f"{self.env}/{self.agent}/seed-{self.seed}"

    def folder(self, exp_dir: Path) -> Path:
        """The run folder ``EXP/<env>/<agent>/seed-<s>``."""
        return Path(exp_dir) / self.env / self.agent / f"seed-{self.seed}"

    def train_args(self, exp_dir: Path) -> list[str]:
        """``flair-rec train`` arguments of the run (``--resume`` when it was interrupted)."""
        args = [
            "train",
            "--env",
            self.env,
            "--agent",
            self.agent,
            "--seed",
            str(self.seed),
            "--steps",
            str(self.steps),
            "--out",
            str(self.folder(exp_dir)),
            "--no-progress",
        ]
        if self.catalog:
            args += ["--catalog", self.catalog]
        args += set_args(dict(self.sets))
        if run_state(self.folder(exp_dir)) == "interrupted":
            args.append("--resume")
        return args


@dataclass(frozen=True)
class RunOutcome:
    """How one run of the grid ended; ``message`` is the error line of a failed run."""

    key: str
    status: str  # "finished" | "skipped" | "failed"
    message: str = ""


def load_experiment_config(path: Path) -> dict[str, Any]:
    """Read an experiment TOML; needs ``[experiment]``, refuses unknown sections by name."""
    config = read_toml(path)
    if "experiment" not in config:
        raise ConfigError(f"{path}: missing [experiment] section")
    unknown = sorted(set(config) - {"experiment", "set", "env", "agent"})
    if unknown:
        raise ConfigError(
            f"{path}: unknown section(s) {', '.join(unknown)}; valid: experiment, set, env, agent"
        )
    for field_name in ("envs", "agents", "steps"):
        if field_name not in config["experiment"]:
            raise ConfigError(f"{path}: [experiment] needs '{field_name}'")
    return config


def expand_grid(
    config: dict[str, Any], *, seeds: int | None = None, budget: float = 1.0
) -> list[RunSpec]:
    """All runs of the grid, in a stable order (env, agent, seed)."""
    if budget <= 0:
        raise ConfigError(f"--budget {budget}: must be > 0")
    experiment = config["experiment"]
    num_seeds = int(seeds if seeds is not None else experiment.get("seeds", 3))
    if num_seeds < 1:
        raise ConfigError(f"--seeds {num_seeds}: must be >= 1")
    first_seed = int(experiment.get("first_seed", 0))
    runs = []
    for env in experiment["envs"]:
        env_table = config.get("env", {}).get(env, {})
        steps = max(1, int(round(int(env_table.get("steps", experiment["steps"])) * budget)))
        for agent in experiment["agents"]:
            agent_table = config.get("agent", {}).get(agent, {})
            if "envs" in agent_table and env not in agent_table["envs"]:
                continue
            sets = {
                **config.get("set", {}),
                **env_table.get("set", {}),
                **agent_table.get("set", {}),
            }
            for offset in range(num_seeds):
                runs.append(
                    RunSpec(
                        env=env,
                        agent=agent,
                        seed=first_seed + offset,
                        steps=steps,
                        sets=tuple(sorted(sets.items())),
                        catalog=env_table.get("catalog"),
                    )
                )
    return runs


def run_state(folder: Path) -> str:
    """``finished`` (summary written), ``interrupted`` (a checkpoint only) or ``new``."""
    folder = Path(folder)
    if (folder / "summary.json").exists():
        try:
            if json.loads((folder / "summary.json").read_text()).get("finished", True):
                return "finished"
        except json.JSONDecodeError:
            pass
    if (folder / "checkpoint.pt").exists():
        return "interrupted"
    return "new"


def _run_one(args: list[str], log_file: str) -> CommandResult:
    return run_flair_rec(args, threads=1, log_file=Path(log_file))


def run_experiment(
    config: dict[str, Any],
    exp_dir: Path,
    *,
    seeds: int | None = None,
    budget: float = 1.0,
    executor: str = "local",
    workers: int | None = None,
    address: str | None = None,
    echo: Callable[[str], None] = lambda _msg: None,
) -> list[RunOutcome]:
    """Run every unfinished run of the grid; returns one outcome per run."""
    if executor not in EXECUTORS:
        raise ConfigError(f"--executor {executor!r}: unknown; valid: {', '.join(EXECUTORS)}")
    exp_dir = Path(exp_dir)
    exp_dir.mkdir(parents=True, exist_ok=True)
    runs = expand_grid(config, seeds=seeds, budget=budget)
    outcomes: dict[str, RunOutcome] = {}
    todo = []
    for run in runs:
        if run_state(run.folder(exp_dir)) == "finished":
            outcomes[run.key] = RunOutcome(run.key, "skipped", "already finished")
            echo(f"[{run.key}] finished before, skipped")
        else:
            todo.append(run)
    atomic_write_json(exp_dir / "grid.json",
                      {"runs": [r.key for r in runs], "budget": budget, "config": config})
    jobs = [
        (run, run.train_args(exp_dir), str(exp_dir / "logs" / f"{run.key.replace('/', '_')}.log"))
        for run in todo
    ]
    if executor == "local":
        results = _run_local(jobs, workers or max(1, os.cpu_count() or 1), echo)
    else:
        results = _run_ray(jobs, address, echo)
    for run, result in zip(todo, results, strict=True):
        if result.returncode == 0:
            outcomes[run.key] = RunOutcome(run.key, "finished")
        else:
            outcomes[run.key] = RunOutcome(run.key, "failed", result.error_line)
            echo(f"[{run.key}] FAILED: {result.error_line}")
    return [outcomes[run.key] for run in runs]


def _run_local(
    jobs: Iterable[tuple[RunSpec, list[str], str]], workers: int, echo: Callable[[str], None]
) -> list[CommandResult]:
    """Processes sized to the cores: each run is a child process with one thread."""
    jobs = list(jobs)

    def work(job: tuple[RunSpec, list[str], str]) -> CommandResult:
        run, args, log_file = job
        echo(f"[{run.key}] started")
        result = _run_one(args, log_file)
        echo(f"[{run.key}] exit {result.returncode}")
        return result

    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(work, jobs))


def _run_ray(
    jobs: Iterable[tuple[RunSpec, list[str], str]], address: str | None, echo: Callable[[str], None]
) -> list[CommandResult]:
    """Each run is a Ray task with ``num_cpus=1`` on a running or a local cluster."""
    try:
        import ray
    except ImportError:
        raise FlairError("--executor ray needs Ray: pip install 'flair-rec[ray]'") from None
    jobs = list(jobs)
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=os.cpu_count() or 1, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(_run_one)
        refs = []
        for run, args, log_file in jobs:
            echo(f"[{run.key}] submitted to ray")
            refs.append(task.remote(args, log_file))
        return list(ray.get(refs))
    finally:
        if started_here:
            ray.shutdown()
