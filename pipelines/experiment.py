"""Experiment grids: agents × env presets × seeds, run locally or on Ray.

A grid config (TOML) names the envs, the agents, the step budget and the
seeds, plus ``--set`` overrides for every run, per env and per agent::

    [experiment]
    name = "recsim"
    envs = ["recsim"]
    agents = ["flair", "ddpg-knn", "ddpg2-knn", "dqn-oracle"]
    steps = 640000            # full Table 1 budget; `--budget 0.05` runs 5% of it
    seeds = 3

    [set]                     # every run (an "agent.x" option only in runs of the
    eval_every = 16000        # agents it applies to: grid_sets_for)

    [env.recsim.set]          # runs of one env
    [agent.dqn-oracle]        # runs of one agent
    envs = ["recsim"]         # restrict an agent to some envs (e.g. no oracle on Reacher)

    [variant.flair-bilstm]    # an agent with its own overrides, beside the agents
    agent = "flair"           # (ablations: one variant per setting compared)
    set = { "agent.list_encoder" = "bilstm" }

Every run is one ``flair-rec train`` process writing ``EXP/<env>/<agent>/seed-<s>/``
(``<agent>`` is the variant's name for a variant's runs).
The same folder layout comes out of either executor. A run with a
``summary.json`` is finished and skipped; a run folder with a checkpoint but
no summary was interrupted and is resumed (``--resume``), so a killed grid
re-run picks up where it stopped.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flair_rec.config import INT64_MAX, check_table, resolve_config, unknown_key_error
from flair_rec.errors import ConfigError, FlairError
from flair_rec.pipelines.commands import CommandResult, run_flair_rec, set_args
from flair_rec.preset_files import ENV_PRESETS
from flair_rec.registry import AGENT_NAMES, option_applies
from flair_rec.toml_io import read_toml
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
    variant: str | None = None
    """The variant's name (``[variant.<name>]``), None for a run of ``experiment.agents``."""

    @property
    def label(self) -> str:
        """What the run's curve is called: the variant's name, else the agent's."""
        return self.variant or self.agent

    @property
    def key(self) -> str:
        """``env/label/seed-s``: the run's name in logs and outcomes."""
        return f"{self.env}/{self.label}/seed-{self.seed}"

    def folder(self, exp_dir: Path) -> Path:
        """The run folder ``EXP/<env>/<label>/seed-<s>``."""
        return Path(exp_dir) / self.env / self.label / f"seed-{self.seed}"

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


EXPERIMENT_KEYS = {"name": str, "envs": list, "agents": list, "steps": int, "seeds": int,
                   "first_seed": int}
ENV_TABLE_KEYS = {"steps": int, "catalog": str, "set": dict}
AGENT_TABLE_KEYS = {"envs": list, "set": dict}
VARIANT_TABLE_KEYS = {"agent": str, "envs": list, "set": dict}
VARIANT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


def load_experiment_config(path: Path) -> dict[str, Any]:
    """Read an experiment TOML and check it (:func:`check_experiment_config`), including
    every run's ``set`` overrides, resolved as ``flair-rec train`` would resolve them."""
    config = read_toml(path)
    check_experiment_config(config, str(path))
    for run in expand_grid(config):
        try:
            resolve_config(run.env, agent=run.agent, sets=set_args(dict(run.sets))[1::2],
                           steps=run.steps, seed=run.seed)
        except ConfigError as exc:
            raise ConfigError(f"{path}: run {run.key}: {exc}") from None
    return config


def check_experiment_config(config: dict[str, Any], where: str = "experiment config") -> None:
    """Sections, keys and types of a grid; known, distinct env presets and agents.

    One-line ConfigError naming the key and the value (with the nearest known key).
    """
    sections = ("experiment", "set", "env", "agent", "variant")
    for section in config:
        if section not in sections:
            raise unknown_key_error(f"{where}: [{section}]", section, "...", sections,
                                    "section")
    if "experiment" not in config:
        raise ConfigError(f"{where}: missing [experiment] section")
    experiment = check_table(f"{where}: experiment", config["experiment"], EXPERIMENT_KEYS)
    variants = config.get("variant", {})
    if not isinstance(variants, dict):
        raise ConfigError(f"{where}: variant = {variants!r}: expected [variant.<name>] tables")
    for field_name in ("envs", "agents", "steps"):
        if field_name not in experiment and not (field_name == "agents" and variants):
            raise ConfigError(f"{where}: [experiment] needs '{field_name}'")
    for field_name, known in (("envs", ENV_PRESETS), ("agents", AGENT_NAMES)):
        names = experiment.get(field_name, [])
        if not names and not (field_name == "agents" and variants):
            raise ConfigError(f"{where}: experiment.{field_name} = []: name at least one")
        for name in names:
            if name not in known:
                raise unknown_key_error(f"{where}: experiment.{field_name}", str(name), names,
                                        known, field_name[:-1])
            if names.count(name) > 1:
                raise ConfigError(f"{where}: experiment.{field_name} = {names!r}: {name!r} is "
                                  f"listed twice (its runs would share one folder)")
    for field_name, low in (("steps", 1), ("seeds", 1), ("first_seed", 0)):
        if experiment.get(field_name, low) < low:
            raise ConfigError(f"{where}: experiment.{field_name} = {experiment[field_name]}: "
                              f"must be >= {low}")
    _check_sets(f"{where}: set", config.get("set", {}))
    for name, table in variants.items():
        _check_variant(f"{where}: variant.{name}", name, table, experiment.get("agents", []))
    for section, known, keys in (("env", ENV_PRESETS, ENV_TABLE_KEYS),
                                 ("agent", AGENT_NAMES, AGENT_TABLE_KEYS)):
        tables = check_table(f"{where}: {section}", config.get(section, {}),
                             dict.fromkeys(known, dict))
        for name, table in tables.items():
            check_table(f"{where}: {section}.{name}", table, keys)
            _check_sets(f"{where}: {section}.{name}.set", table.get("set", {}))
            for env in table.get("envs", []):
                if env not in ENV_PRESETS:
                    raise unknown_key_error(f"{where}: agent.{name}.envs", str(env),
                                            table["envs"], ENV_PRESETS, "env")
        if section == "env":
            for name, table in tables.items():
                if table.get("steps", 1) < 1:
                    raise ConfigError(f"{where}: env.{name}.steps = {table['steps']}: must "
                                      f"be >= 1")


def _check_variant(where: str, name: str, table: Any, agents: list) -> None:
    """A ``[variant.<name>]`` table: a folder-safe name that is no agent of the grid, a
    registered ``agent``, known ``envs`` and ``set`` overrides."""
    if not VARIANT_NAME.fullmatch(name):
        raise ConfigError(f"{where}: the name {name!r} must be letters, digits, '.', '_' or "
                          f"'-' (it names the runs' folder)")
    if name in agents:
        raise ConfigError(f"{where}: {name!r} is also in experiment.agents (their runs would "
                          f"share one folder)")
    check_table(where, table, VARIANT_TABLE_KEYS)
    if "agent" not in table:
        raise ConfigError(f"{where}: needs 'agent' (the registered agent it varies)")
    if table["agent"] not in AGENT_NAMES:
        raise unknown_key_error(f"{where}.agent", table["agent"], table["agent"], AGENT_NAMES,
                                "agent")
    for env in table.get("envs", []):
        if env not in ENV_PRESETS:
            raise unknown_key_error(f"{where}.envs", str(env), table["envs"], ENV_PRESETS, "env")
    _check_sets(f"{where}.set", table.get("set", {}))


def _check_sets(where: str, sets: Any) -> None:
    if not isinstance(sets, dict):
        raise ConfigError(f"{where} = {sets!r}: expected a table of key = value overrides")
    for key, value in sets.items():
        if isinstance(value, dict):
            raise ConfigError(f"{where}: {key} = {value!r}: expected a value, got a table "
                              f"(write \"{key}.name\" = value)"[:300])


def expand_grid(
    config: dict[str, Any], *, seeds: int | None = None, budget: float = 1.0
) -> list[RunSpec]:
    """All runs of the grid, in a stable order (env, agents then variants, seed)."""
    if not (math.isfinite(budget) and budget > 0):
        raise ConfigError(f"--budget {budget}: must be a finite number > 0")
    check_experiment_config(config)
    experiment = config["experiment"]
    num_seeds = int(seeds if seeds is not None else experiment.get("seeds", 3))
    if num_seeds < 1:
        raise ConfigError(f"--seeds {num_seeds}: must be >= 1")
    first_seed = int(experiment.get("first_seed", 0))
    runs = []
    for env in experiment["envs"]:
        env_table = config.get("env", {}).get(env, {})
        steps = max(1, int(round(int(env_table.get("steps", experiment["steps"])) * budget)))
        if steps > INT64_MAX:
            raise ConfigError(f"--budget {budget}: gives {env} runs of {steps:.3g} steps, more "
                              f"than 2**63 - 1")
        cells = [(agent, None, {}) for agent in experiment.get("agents", [])]
        cells += [(table["agent"], name, table)
                  for name, table in config.get("variant", {}).items()]
        for agent, variant, variant_table in cells:
            agent_table = config.get("agent", {}).get(agent, {})
            if "envs" in agent_table and env not in agent_table["envs"]:
                continue
            if "envs" in variant_table and env not in variant_table["envs"]:
                continue
            sets = {
                **grid_sets_for(agent, config.get("set", {})),
                **grid_sets_for(agent, env_table.get("set", {})),
                **agent_table.get("set", {}),
                **variant_table.get("set", {}),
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
                        variant=variant,
                    )
                )
    return runs


def grid_sets_for(agent: str, sets: dict[str, Any]) -> dict[str, Any]:
    """The grid-wide ``sets`` (``[set]``, ``[env.<env>.set]``: every agent's runs) a run of
    ``agent`` gets: an ``"agent.x"`` option that applies to other agents only (the agents'
    declared options, ``flair_rec.registry.option_applies``) is left out, as the env presets
    set options of some agents for all. ``[agent.<name>.set]`` and ``[variant.<name>.set]``
    are one agent's and pass whole: there such an option is an error of ``flair-rec
    train``."""
    out = {}
    for key, value in sets.items():
        table, _, name = str(key).partition(".")
        if table == "agent" and name and not option_applies(name, agent):
            continue
        out[key] = value
    return out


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


def _run_one(args: list[str], log_file: str,
             stream: Callable[[str], None] | None = None) -> CommandResult:
    return run_flair_rec(args, threads=1, log_file=Path(log_file), stream=stream)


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
        # the child's lines as they come (its progress lines included), prefixed by the run
        result = _run_one(args, log_file, stream=lambda line: echo(f"  [{run.key}] {line}"))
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
        else:  # a local cluster: its workers at this process's priority (Ray's default is
            # niceness 15, so a loaded machine starved the runs); the user's setting wins
            os.environ.setdefault("RAY_worker_niceness", "0")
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


@dataclass
class CostEstimate:
    """What a grid costs: runs, env steps, and a rough time from measured speeds."""

    runs: int
    to_run: int
    steps_to_run: int
    run_seconds: float | None
    """Summed run time of the runs to do (None: no speed known for some of them)."""
    wall_seconds: float | None
    """``run_seconds`` spread over the parallel workers."""
    unknown: list[str]
    """``env/agent`` pairs without a measured speed."""
    sources: list[str]

    def lines(self) -> list[str]:
        out = [f"grid: {self.runs} runs, {self.to_run} to run ({self.runs - self.to_run} "
               f"finished before), {self.steps_to_run:,} env steps to run"]
        if self.run_seconds is not None:
            out.append(f"estimated time: {_duration(self.run_seconds)} of training, about "
                       f"{_duration(self.wall_seconds or 0.0)} wall time on the parallel "
                       f"workers (speeds: {'; '.join(self.sources) or 'none needed'})")
        else:
            out.append(f"estimated time: unknown (no measured speed for "
                       f"{', '.join(sorted(self.unknown))}; speeds known: "
                       f"{'; '.join(self.sources) or 'none'})")
        return out


def estimate_cost(runs: list[RunSpec], exp_dir: Path, *, workers: int) -> CostEstimate:
    """The cost of the unfinished ``runs``: speeds of finished runs of the same env and agent
    in ``exp_dir`` (their ``summary.json``) first, else the reference speeds of
    :mod:`flair_rec.training.speeds`."""
    measured: dict[tuple[str, str], list[float]] = {}
    todo = []
    for run in runs:
        folder = run.folder(exp_dir)
        if run_state(folder) == "finished":
            try:
                speed = json.loads((folder / "summary.json").read_text()).get(
                    "steps_per_second")
            except (OSError, ValueError):
                speed = None
            if isinstance(speed, int | float) and speed > 0:
                measured.setdefault((run.env, run.agent), []).append(float(speed))
        else:
            todo.append(run)
    # imported here: flair_rec.training's package imports gymnasium, which the base
    # (serving) install lacks, and `import flair_rec.cli.main` imports this module
    from flair_rec.training.speeds import reference_speed

    speeds, sources, unknown = {}, [], set()
    for pair in sorted({(run.env, run.agent) for run in todo}):
        if pair in measured:
            speeds[pair] = sum(measured[pair]) / len(measured[pair])
            sources.append(f"{pair[0]}/{pair[1]} {speeds[pair]:.0f} steps/s from "
                           f"{len(measured[pair])} finished run(s)")
        elif (reference := reference_speed(*pair)) is not None:
            speeds[pair] = reference
            sources.append(f"{pair[0]}/{pair[1]} {reference:.0f} steps/s measured on 2 cores "
                           f"(flair_rec/training/speeds.py)")
        else:
            unknown.add(f"{pair[0]}/{pair[1]}")
    seconds = None
    wall = None
    if not unknown:
        per_run = [run.steps / speeds[(run.env, run.agent)] for run in todo]
        seconds = float(sum(per_run))
        # runs share the cores: each of `workers` parallel runs gets one; greedy longest first
        lanes = [0.0] * max(1, min(workers, len(per_run) or 1))
        for duration in sorted(per_run, reverse=True):
            lanes[lanes.index(min(lanes))] += duration
        wall = max(lanes) if per_run else 0.0
    return CostEstimate(runs=len(runs), to_run=len(todo),
                        steps_to_run=sum(run.steps for run in todo), run_seconds=seconds,
                        wall_seconds=wall, unknown=sorted(unknown), sources=sources)


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
