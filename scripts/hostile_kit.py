"""The harness of ``scripts/hostile.py``: the ``flair-rec`` command in a child process, the
checks of its outcome, the world the cases share (a tiny trained run and its bundle), the
files they make and the fault-injected runs (``tests/faults``) that trace or kill a command
at its n-th commit."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]
FAULTS = REPO / "tests" / "faults"
TINY = ["num_envs=4", "warmup_steps=64", "eval_every=160", "eval_episodes=4", "eval_envs=4",
        "reference_episodes=4", "checkpoint_every=160", "buffer_size=5000",
        "agent.batch_size=32", "agent.actor_hidden=[32, 32]", "agent.critic_hidden=[32]",
        "agent.encoder_dim=16", "rows_per_part=200"]


def flair_rec(*args, env: dict | None = None, timeout: float = 180,
              cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flair_rec.cli.main", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})


def ok(done: subprocess.CompletedProcess) -> None:
    assert done.returncode == 0, f"exit {done.returncode}: {done.stderr.strip()[-300:]}"


def one_error_line(done: subprocess.CompletedProcess, *fragments: str) -> str:
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode not in (0, None), f"exit 0, expected an error ({fragments})"
    assert "Traceback" not in done.stderr, done.stderr[-400:]
    assert len(lines) == 1 and lines[0].startswith("error: "), f"not one error line: {lines}"
    for fragment in fragments:
        assert fragment in lines[0], f"{fragment!r} not in {lines[0]!r}"
    return lines[0]


def tiny_sets(*extra: str) -> list[str]:
    return [a for s in (*TINY, *extra) for a in ("--set", s)]


@dataclass
class World:
    """What the cases share (built once): a catalog, a tiny trained run, its bundle."""

    root: Path
    catalog: Path
    run: Path
    bundle: Path
    n: int = 0

    def fresh(self, name: str) -> Path:
        self.n += 1
        path = self.root / f"{self.n:02d}-{name}"
        path.mkdir()
        return path

    def bundle_copy(self, where: Path, name: str = "b") -> Path:
        return Path(shutil.copytree(self.bundle, where / name))


def build_world(root: Path) -> World:
    from flair_rec.catalog import synthesize_catalog, write_table

    catalog = root / "items.parquet"
    write_table(synthesize_catalog(150, 6, seed=0), catalog)
    run = root / "run"
    ok(flair_rec("train", "--catalog", catalog, "--steps", 320, "--out", run, "--no-progress",
                 *tiny_sets(), timeout=600))
    bundle = root / "bundle"
    ok(flair_rec("export", run, "--out", bundle, timeout=300))
    return World(root=root, catalog=catalog, run=run, bundle=bundle)


def items_file(path: Path, ids, dim: int = 6, seed: int = 1) -> Path:
    from flair_rec.catalog import write_table

    emb = np.random.default_rng(seed).random((len(ids), dim), dtype=np.float32)
    write_table(pa.table({"item_id": pa.array(np.asarray(ids, dtype=np.int64)),
                          "embedding": pa.FixedSizeListArray.from_arrays(
                              pa.array(emb.reshape(-1)), dim)}), path)
    return path


def served_logs(where: Path, decisions: int = 40, m: int = 1, shared: bool = True,
                ids: list[str] | None = None) -> tuple[Path, Path]:
    """A served decision log and its feedback log, as a server writes them."""
    from flair_rec.logs import FEEDBACK_SCHEMA, DecisionLogWriter

    ids = ids or [f"r{i}" for i in range(decisions)]
    now = 1.7e9
    with DecisionLogWriter(where / "served", shared=shared) as writer:
        writer.write({"request_id": ids, "slate_ids": np.arange(len(ids) * m).reshape(-1, m) % 150,
                      "slate_pscore": 0.5, "pscore_item_position": np.full((len(ids), m), 0.5),
                      "state": np.zeros((len(ids), 6), np.float32),
                      "timestamp": now + np.arange(len(ids))})
    with DecisionLogWriter(where / "feedback", shared=True, schema=FEEDBACK_SCHEMA) as writer:
        writer.write({"request_id": ids[::2], "reward": 1.0, "timestamp": now})
    return where / "served", where / "feedback"


def commits_of(args: list, env: dict | None = None) -> list[str]:
    """The commits (renames, swaps, fsyncs) ``flair-rec ARGS`` makes, in order."""
    trace = Path(tempfile.mktemp(suffix=".trace"))
    done = flair_rec(*args, env={"PYTHONPATH": str(FAULTS), "FLAIR_REC_FAULT_TRACE": str(trace),
                                 **(env or {})})
    ok(done)
    lines = trace.read_text().splitlines()
    trace.unlink()
    return lines


def killed_after(args: list, n: int, env: dict | None = None) -> None:
    done = flair_rec(*args, env={"PYTHONPATH": str(FAULTS), "FLAIR_REC_KILL_AT": str(n),
                                 **(env or {})})
    assert done.returncode == -signal.SIGKILL, f"not killed at commit {n}: {done.returncode}"


# the cases register themselves in order (``@case``); ``main`` runs them one by one
CASES: list[tuple[str, str, str, Callable[[World], None]]] = []


def case(severity: str, owner: str = "reliability"):
    def register(function: Callable[[World], None]):
        CASES.append((function.__name__, severity, owner, function))
        return function
    return register


class SkipCase(Exception):
    """A case that cannot run on this machine (reported SKIP, not FAIL)."""


class Result(NamedTuple):
    name: str
    severity: str
    owner: str
    outcome: str  # PASS | SKIP | FAIL
    detail: str


def run_case(function: Callable[[World], None], world: World) -> tuple[str, str]:
    """A case's outcome and its detail: the skip's reason or the failure's first line."""
    try:
        function(world)
        return "PASS", ""
    except SkipCase as exc:
        return "SKIP", str(exc)
    except Exception as exc:  # noqa: BLE001 - a failed case is a finding
        detail = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
        if not isinstance(exc, AssertionError):
            detail += " | " + traceback.format_exc().splitlines()[-1][:200]
        return "FAIL", detail


def run_cases(world: World, only: str = "") -> list[Result]:
    """Every registered case whose name contains ``only``, one line each as it ends."""
    results = []
    for name, severity, owner, function in CASES:
        if only not in name:
            continue
        began = time.monotonic()
        outcome, detail = run_case(function, world)
        results.append(Result(name, severity, owner, outcome, detail))
        print(f"{outcome} [{severity}{'' if owner == 'reliability' else ', ' + owner}] "
              f"{name} ({time.monotonic() - began:.0f} s){': ' + detail if detail else ''}",
              flush=True)
    return results


def print_tally(results: list[Result]) -> None:
    """The share of clean cases, the reliability ones alone and all of them."""
    for owners, label in ((("reliability",), "reliability cases"),
                          (("reliability", "serving"), "all cases")):
        rows = [r for r in results if r.owner in owners and r.outcome != "SKIP"]
        passed = sum(r.outcome == "PASS" for r in rows)
        severe = sum(r.outcome == "FAIL" and r.severity == "severe" for r in rows)
        share = 100.0 * passed / max(1, len(rows))
        skipped = sum(r.outcome == "SKIP" for r in results if r.owner in owners)
        print(f"{label}: {passed}/{len(rows)} clean ({share:.1f}%), {severe} severe failing, "
              f"{skipped} skipped")


def files_of(folder: Path) -> dict[str, bytes]:
    """Every file of a folder and its bytes: to show a refused command wrote nothing."""
    return {p.name: p.read_bytes() for p in folder.iterdir()}


def overflow_catalog(where: Path) -> Path:
    """A catalog with two float32 values near the largest: min-max scaling overflows."""
    x = np.random.default_rng(0).random((50, 4), dtype=np.float32)
    x[3, 1], x[7, 1] = 3.0e38, -3.0e38
    path = where / "huge.parquet"
    pq.write_table(pa.table({"item_id": np.arange(50), "embedding": list(x)}), path)
    return path


def three_decision_log(where: Path, name: str, **change) -> Path:
    """A complete three-decision log (m = 1), with ``change`` replacing columns."""
    from flair_rec.logs import DecisionLogWriter

    columns = {"slate_ids": np.array([[1], [2], [3]]), "slate_pscore": [0.5, 0.5, 0.5],
               "pscore_item_position": np.full((3, 1), 0.5), "reward": [1.0, 0.0, 1.0],
               "state": np.zeros((3, 6), np.float32), **change}
    with DecisionLogWriter(where / name) as writer:
        writer.write(columns)
    return where / name
