"""The offline pipeline: catalog → validate → index → train → export → collect → evaluate.

Each step writes into its own folder of the pipeline run (``OUT/<step>/``)
and records a *digest* of everything that determines its output: its own
settings and the digests of the steps it reads from. A re-run skips a step
whose digest is unchanged and whose outputs are still there; a changed
setting changes that step's digest, and therefore every later digest, so the
pipeline re-runs from that step on. ``--from STEP`` forces a re-run from STEP.

A step records its digest in ``started.json`` when it starts. A train step that
was killed (``started.json`` with the same digest and a ``checkpoint.pt``, but no
``step.json``) is resumed from its checkpoint (``flair-rec train ... --resume``)
instead of being deleted and started again.

A step runs the same ``flair-rec`` command a user would type (see
``flair_rec.pipelines.commands``); a failure stops the pipeline with a
message that names the step and repeats the command's own one-line error.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flair_rec.config import check_table, unknown_key_error
from flair_rec.errors import ConfigError, FlairError
from flair_rec.pipelines.commands import run_flair_rec, set_args
from flair_rec.toml_io import read_toml
from flair_rec.utils import atomic_path, atomic_write_json, sha256_file

STEPS = ("catalog", "validate", "index", "train", "export", "collect", "evaluate")
CATALOG_OPTIONS = "catalog_options"  # [catalog] id_col / embedding_cols, given to its readers
READS_CATALOG_FILE = ("validate", "index", "train")
DIGEST_FILE = "step.json"
STARTED_FILE = "started.json"
CATALOG_FILE = "items.parquet"


class PipelineError(FlairError):
    """A pipeline step failed; the message names the step."""


@dataclass(frozen=True)
class Step:
    """One pipeline step: its name, the steps it reads, and how to run it."""

    name: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]  # paths relative to the step folder that must exist after it ran
    # Returns the flair-rec arguments to run, or a callable doing the work in-process.
    build_args: Callable[[dict[str, Any], dict[str, Path]], list[str] | Callable[[], None]]


def _catalog_file(dirs: dict[str, Path]) -> Path:
    """The pipeline's one catalog file, read by every later step."""
    return dirs["catalog"] / CATALOG_FILE


def _options(settings: dict[str, Any], **defaults: Any) -> list[str]:
    """``--NAME VALUE`` for each of a step's settings, in the order given: its value in the
    pipeline's config, else the step's default."""
    return [arg for name, default in defaults.items()
            for arg in (f"--{name}", str(settings.get(name, default)))]


def _catalog_args(settings: dict[str, Any], dirs: dict[str, Path]) -> list[str]:
    out = _catalog_file(dirs)
    if "path" in settings:
        # A user catalog: copied in, so the run folder holds every input it used.
        return lambda: _copy_catalog(Path(settings["path"]), out)
    return ["catalog", "synth", *_options(settings, items=10_000, dim=30, seed=0), "--out",
            str(out)]


def _copy_catalog(source: Path, out: Path) -> None:
    if not source.is_file():
        raise PipelineError(f"pipeline step 'catalog': {source}: no such catalog file")
    with atomic_path(out) as tmp:
        shutil.copyfile(source, tmp)


def _catalog_options(settings: dict[str, Any]) -> list[str]:
    """``--id-col`` / ``--embedding-cols`` of a user catalog ([catalog] id_col,
    embedding_cols), passed to every step that reads the catalog file."""
    options = settings.get(CATALOG_OPTIONS, {})
    args = []
    if "id_col" in options:
        args += ["--id-col", str(options["id_col"])]
    if "embedding_cols" in options:
        cols = options["embedding_cols"]
        args += ["--embedding-cols", cols if isinstance(cols, str) else ",".join(cols)]
    return args


def _validate_args(settings: dict[str, Any], dirs: dict[str, Path]) -> list[str]:
    return ["catalog", "validate", str(_catalog_file(dirs)), *_catalog_options(settings)]


def _index_args(settings: dict[str, Any], dirs: dict[str, Path]) -> list[str]:
    return [
        "catalog",
        "index",
        str(_catalog_file(dirs)),
        "--out",
        str(dirs["index"] / "index"),  # the step folder also holds the step's records
        *_options(settings, kind="auto"),
        *_catalog_options(settings),
    ]


def _train_args(settings: dict[str, Any], dirs: dict[str, Path]) -> list[str]:
    args = [
        "train",
        "--catalog",
        str(_catalog_file(dirs)),
        *_options(settings, agent="flair", steps=20_000, seed=0),
        "--out",
        str(dirs["train"]),
        "--no-progress",
        *_catalog_options(settings),
    ]
    return args + set_args(settings.get("set", {}))


def _export_args(settings: dict[str, Any], dirs: dict[str, Path]) -> list[str]:
    return ["export", str(dirs["train"]), "--out", str(dirs["export"] / "bundle")]


def _collect_args(settings: dict[str, Any], dirs: dict[str, Path]) -> list[str]:
    args = [
        "collect",
        str(dirs["export"] / "bundle"),
        "--env",
        "recsim",
        "--catalog",
        str(_catalog_file(dirs)),
        *_options(settings, episodes=50, epsilon=0.2, seed=1),
        "--out",
        str(dirs["collect"] / "log"),
    ]
    if settings.get("freeze_interests", False):
        args.append("--freeze-interests")
    return args


def _evaluate_args(settings: dict[str, Any], dirs: dict[str, Path]) -> list[str]:
    return [
        "evaluate",
        "--logs",
        str(dirs["collect"] / "log"),
        "--policy",
        str(dirs["export"] / "bundle"),
        "--estimators",
        ",".join(settings.get("estimators", ["ips", "snips", "dm", "dr"])),
        *_options(settings, bootstrap=200),
        "--out",
        str(dirs["evaluate"] / "report.json"),
    ]


PIPELINE: tuple[Step, ...] = (
    Step("catalog", (), (CATALOG_FILE,), _catalog_args),
    Step("validate", ("catalog",), (), _validate_args),
    Step("index", ("catalog",), ("index/index.faiss", "index/manifest.json"), _index_args),
    Step("train", ("catalog",), ("summary.json",), _train_args),
    Step("export", ("train",), ("bundle/manifest.json",), _export_args),
    Step("collect", ("export", "catalog"), ("log",), _collect_args),
    Step("evaluate", ("collect", "export"), ("report.json",), _evaluate_args),
)


@dataclass
class StepOutcome:
    """One step of a pipeline run: ran or skipped (unchanged digest), with its timing."""

    name: str
    status: str  # "ran" | "skipped"
    seconds: float
    digest: str


@dataclass
class PipelineResult:
    """The outcome of every step of one ``run_pipeline`` call, in step order."""

    out_dir: Path
    outcomes: list[StepOutcome] = field(default_factory=list)

    def status(self, step: str) -> str:
        """``"ran"`` or ``"skipped"`` for the step named ``step``."""
        return next(o.status for o in self.outcomes if o.name == step)


SCHEMA: dict[str, dict[str, Any]] = {
    "pipeline": {"name": str, "threads": int},
    "catalog": {"path": str, "items": int, "dim": int, "seed": int, "id_col": str,
                "embedding_cols": (list, str)},
    "validate": {},
    "index": {"kind": str},
    "train": {"agent": str, "steps": int, "seed": int, "set": dict},
    "export": {},
    "collect": {"episodes": int, "epsilon": float, "seed": int, "freeze_interests": bool},
    "evaluate": {"estimators": list, "bootstrap": int},
}
"""Keys of each section of a pipeline config and their types."""
_AT_LEAST = {("pipeline", "threads"): 1, ("catalog", "items"): 1, ("catalog", "dim"): 1,
             ("catalog", "seed"): 0, ("train", "steps"): 1, ("train", "seed"): 0,
             ("collect", "episodes"): 1, ("collect", "seed"): 0, ("evaluate", "bootstrap"): 0}


def load_pipeline_config(path: Path) -> dict[str, Any]:
    """Read a pipeline TOML and check it: unknown sections or keys (with the nearest known
    one), values of the wrong type or range, and the train step's settings (as
    ``flair-rec train`` would) are refused in one line naming the key and the value."""
    config = read_toml(path)
    for section, table in config.items():
        if section not in SCHEMA:
            raise unknown_key_error(f"{path}: [{section}]", section, "...", SCHEMA, "section")
        check_table(f"{path}: {section}", table, SCHEMA[section])
    for (section, key), low in _AT_LEAST.items():
        value = config.get(section, {}).get(key)
        if value is not None and value < low:
            raise ConfigError(f"{path}: {section}.{key} = {value}: must be >= {low}")
    catalog = config.get("catalog", {})
    for key in ("id_col", "embedding_cols"):
        if key in catalog and "path" not in catalog:
            raise ConfigError(f"{path}: catalog.{key} = {catalog[key]!r}: describes a catalog "
                              f"file; give catalog.path too (a synthesised catalog has "
                              f"item_id and embedding)")
    epsilon = config.get("collect", {}).get("epsilon")
    if epsilon is not None and not 0.0 <= epsilon <= 1.0:
        raise ConfigError(f"{path}: collect.epsilon = {epsilon}: must be in [0, 1]")
    estimators = config.get("evaluate", {}).get("estimators", [])
    if not all(isinstance(name, str) for name in estimators):
        raise ConfigError(f"{path}: evaluate.estimators = {estimators!r}: expected a list of "
                          "estimator names")
    train = config.get("train", {})
    _check_train_settings(path, train)
    return config


def _check_train_settings(path: Path, train: dict[str, Any]) -> None:
    """The train step's agent and ``[train.set]`` resolved as ``flair-rec train`` would."""
    from flair_rec.config import resolve_config

    sets = set_args(train.get("set", {}))[1::2]
    try:
        resolve_config("recsim", agent=train.get("agent", "flair"), sets=sets,
                       steps=train.get("steps"), seed=train.get("seed"))
    except ConfigError as exc:
        raise ConfigError(f"{path}: [train]: {exc}") from None


def _digest(step: Step, settings: dict[str, Any], input_digests: list[str]) -> str:
    if step.name == "catalog" and "path" in settings and Path(settings["path"]).is_file():
        # A user catalog is an input by content, not by name.
        settings = {**settings, "sha256": sha256_file(settings["path"])}
    payload = json.dumps(
        {"step": step.name, "settings": settings, "inputs": input_digests}, sort_keys=True
    )
    return hashlib.sha256(payload.encode()).hexdigest()


def _recorded_digest(step_dir: Path, name: str = DIGEST_FILE) -> str | None:
    try:
        return json.loads((step_dir / name).read_text())["digest"]
    except (FileNotFoundError, NotADirectoryError, KeyError, TypeError, json.JSONDecodeError):
        return None


def run_pipeline(
    config: dict[str, Any],
    out_dir: Path,
    *,
    from_step: str | None = None,
    echo: Callable[[str], None] = lambda _msg: None,
) -> PipelineResult:
    """Run (or resume) the pipeline described by ``config`` into ``out_dir``."""
    if from_step is not None and from_step not in STEPS:
        raise ConfigError(f"--from {from_step!r}: unknown step; valid: {', '.join(STEPS)}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dirs = {step.name: out_dir / step.name for step in PIPELINE}
    digests: dict[str, str] = {}
    forced = False
    result = PipelineResult(out_dir)
    catalog_options = {key: value for key, value in config.get("catalog", {}).items()
                       if key in ("id_col", "embedding_cols")}
    for step in PIPELINE:
        settings = dict(config.get(step.name, {}))
        if step.name in READS_CATALOG_FILE and catalog_options:
            settings[CATALOG_OPTIONS] = catalog_options
        digest = _digest(step, settings, [digests[name] for name in step.inputs])
        digests[step.name] = digest
        step_dir = dirs[step.name]
        forced = forced or step.name == from_step
        outputs_there = all((step_dir / rel).exists() for rel in step.outputs)
        if not forced and _recorded_digest(step_dir) == digest and outputs_there:
            echo(f"[{step.name}] unchanged, skipped")
            result.outcomes.append(StepOutcome(step.name, "skipped", 0.0, digest))
            continue
        resume = (step.name == "train" and not forced
                  and _recorded_digest(step_dir, STARTED_FILE) == digest
                  and (step_dir / "checkpoint.pt").is_file())
        if step_dir.exists() and not resume:
            _clear(step_dir)
        step_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(step_dir / STARTED_FILE, {"step": step.name, "digest": digest})
        args = step.build_args(settings, dirs)
        if resume:
            echo(f"[{step.name}] killed before it finished: resuming from its checkpoint")
            args = [*args, "--resume"]
        started = time.perf_counter()
        if callable(args):
            echo(f"[{step.name}] in-process")
            args()
            args = []
        else:
            echo(f"[{step.name}] flair-rec {' '.join(args)}")
            threads = int(config.get("pipeline", {}).get("threads", 1))
            prefix = f"  [{step.name}] "
            outcome = run_flair_rec(args, threads=threads, log_file=step_dir / "command.log",
                                    stream=lambda line, prefix=prefix: echo(prefix + line))
            if outcome.returncode != 0:
                raise PipelineError(
                    f"pipeline step '{step.name}' failed ({outcome.error_line}); "
                    f"full output in {step_dir / 'command.log'}"
                )
        seconds = time.perf_counter() - started
        missing = [rel for rel in step.outputs if not (step_dir / rel).exists()]
        if missing:
            raise PipelineError(
                f"pipeline step '{step.name}' did not produce {', '.join(missing)} in {step_dir}"
            )
        atomic_write_json(
            step_dir / DIGEST_FILE,
            {
                "step": step.name,
                "digest": digest,
                "settings": settings,
                "seconds": round(seconds, 3),
                "command": ["flair-rec", *args],
            },
        )
        (step_dir / STARTED_FILE).unlink(missing_ok=True)
        # A step that ran invalidates everything after it, even if their
        # digests happen to match (their inputs were rewritten).
        forced = True
        result.outcomes.append(StepOutcome(step.name, "ran", seconds, digest))
    return result


def _clear(step_dir: Path) -> None:
    shutil.rmtree(step_dir)
