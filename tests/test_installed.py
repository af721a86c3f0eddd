"""flair-rec as an installed package: a wheel built from this tree and installed outside
it lists and copies its shipped configs, estimates an experiment's cost, and does not offer
``bench`` (whose harness lives in the source checkout's benchmarks/)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("flair_rec", "envs", "serving", "cli", "pipelines", "pyproject.toml", "README.md")


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    root = tmp_path_factory.mktemp("wheel")
    source = root / "src"
    source.mkdir()
    for name in SOURCES:  # build from a copy: setuptools writes build/ into the tree
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, source / name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        else:
            shutil.copy(path, source / name)
    pip = [sys.executable, "-m", "pip", "-q", "--disable-pip-version-check"]
    done = subprocess.run([*pip, "wheel", str(source), "--no-deps", "--no-build-isolation",
                           "-w", str(root / "dist")], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    wheel = next((root / "dist").glob("flair_rec-*.whl"))
    done = subprocess.run([*pip, "install", "--no-deps", "--target", str(root / "site"),
                           str(wheel)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    work = root / "elsewhere"
    work.mkdir()
    return {"site": root / "site", "work": work}


def flair_rec(installed, *args) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(installed["site"])}
    return subprocess.run([sys.executable, "-c", "from flair_rec.cli.main import main; main()",
                           *map(str, args)], capture_output=True, text=True, timeout=120,
                          cwd=installed["work"], env=env)


def test_the_installed_package_is_the_wheel(installed):
    done = subprocess.run([sys.executable, "-c", "import flair_rec; print(flair_rec.__file__)"],
                          capture_output=True, text=True, cwd=installed["work"],
                          env={**os.environ, "PYTHONPATH": str(installed["site"])})
    assert done.stdout.strip().startswith(str(installed["site"])), done.stdout


def test_shipped_configs_are_listed_and_copied(installed):
    listed = flair_rec(installed, "pipeline", "configs")
    assert listed.returncode == 0, listed.stderr
    names = [line.split()[0] for line in listed.stdout.splitlines() if not line.startswith("(")]
    assert {"offline", "recsim", "mineworld", "reacher"} <= set(names)
    assert str(installed["site"]) in listed.stdout
    done = flair_rec(installed, "pipeline", "configs", "--copy", "recsim", "--to", "grid.toml")
    assert done.returncode == 0 and (installed["work"] / "grid.toml").is_file(), done.stderr
    again = flair_rec(installed, "pipeline", "configs", "--copy", "recsim", "--to", "grid.toml")
    assert again.returncode == 2 and "already exists" in again.stderr
    bad = flair_rec(installed, "pipeline", "configs", "--copy", "nope")
    assert bad.returncode == 2 and "valid: " in bad.stderr
    # the copy runs: the grid's cost is printed before anything starts
    plan = flair_rec(installed, "experiment", "run", "grid.toml", "--seeds", "1", "--budget",
                     "0.01", "--dry-run")
    assert plan.returncode == 0, plan.stderr
    assert "grid: 4 runs, 4 to run" in plan.stdout and "estimated time:" in plan.stdout


def test_bench_is_not_offered_without_its_harness(installed):
    done = flair_rec(installed, "bench", "retrieval")
    assert done.returncode == 2 and "No such command 'bench'" in done.stderr
    helped = flair_rec(installed, "--help")
    assert "bench" not in helped.stdout and "pipeline" in helped.stdout


def test_cost_estimate_prefers_speeds_of_finished_runs(tmp_path):
    import json

    from flair_rec.pipelines.experiment import RunSpec, estimate_cost

    runs = [RunSpec("recsim", "flair", seed, 36_000, ()) for seed in range(3)]
    runs.append(RunSpec("mine-world", "flair", 0, 1000, ()))
    done = runs[0].folder(tmp_path)
    done.mkdir(parents=True)
    (done / "summary.json").write_text(json.dumps({"finished": True, "steps_per_second": 600}))
    cost = estimate_cost(runs, tmp_path, workers=2)
    assert (cost.runs, cost.to_run, cost.steps_to_run) == (4, 3, 73_000)
    assert cost.run_seconds is None and cost.unknown == ["mine-world/flair"]
    cost = estimate_cost(runs[:3], tmp_path, workers=2)
    assert cost.run_seconds == pytest.approx(120.0) and cost.wall_seconds == pytest.approx(60)
    assert "600 steps/s from 1 finished run" in " ".join(cost.lines())


def test_reference_speeds_name_real_pairs_and_give_the_train_estimate():
    from flair_rec.cli.train import _time_estimate
    from flair_rec.config import ENV_PRESETS
    from flair_rec.registry import AGENT_NAMES
    from flair_rec.training.speeds import REFERENCE_STEPS_PER_SECOND

    for env, agent in REFERENCE_STEPS_PER_SECOND:  # a typo here would be a silent "unknown"
        assert env in ENV_PRESETS and agent in AGENT_NAMES, (env, agent)
    speed = REFERENCE_STEPS_PER_SECOND[("mine-world-small", "cem")]
    assert _time_estimate("mine-world-small", "cem", round(speed * 180)) == (
        f"about 3 min at ~{speed:.0f} env steps/s, as measured for cem on mine-world-small; ")
    assert _time_estimate("recsim", "flair", 1000).startswith("under a minute at ~357")
    assert _time_estimate("mine-world", "flair", 1000) == ""  # never measured: no guess
