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
    from flair_rec.preset_files import ENV_PRESETS
    from flair_rec.registry import AGENT_NAMES
    from flair_rec.training.speeds import REFERENCE_STEPS_PER_SECOND

    for env, agent in REFERENCE_STEPS_PER_SECOND:  # a typo here would be a silent "unknown"
        assert env in ENV_PRESETS and agent in AGENT_NAMES, (env, agent)
    speed = REFERENCE_STEPS_PER_SECOND[("mine-world-small", "cem")]
    assert _time_estimate("mine-world-small", "cem", round(speed * 180)) == (
        f"about 3 min at ~{speed:.0f} env steps/s, as measured for cem on mine-world-small; ")
    assert _time_estimate("recsim", "flair", 1000).startswith("under a minute at ~552")
    assert _time_estimate("mine-world", "flair", 1000) == ""  # never measured: no guess


# ------------------------------------------------------------------ the torch-free install

TRAIN_EXTRA = ("torch", "gymnasium", "mujoco", "matplotlib", "onnx", "imageio")
"""Top-level modules of the ``train`` extra: a serving install (``pip install flair-rec``)
has none of them."""

TORCH_FREE = r'''
import importlib.abc, json, sys
BLOCKED = set(sys.argv[1].split(","))

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)

sys.meta_path.insert(0, Block())
bundle, work = sys.argv[2], sys.argv[3]
from flair_rec.cli.main import main

def run(*argv):
    try:
        main(list(argv))
    except SystemExit as exc:
        return exc.code or 0
    return 0

from fastapi.testclient import TestClient
from flair_rec.serving import create_app
with TestClient(create_app(bundle, f"{work}/served", feedback_dir=f"{work}/feedback",
                           epsilon=0.3, seed=0, log_flush_seconds=0.1)) as client:
    for i in range(40):
        out = client.post("/v1/recommend", json={"state": [0.1 * (i % 7)] * 6, "m": 2}).json()
        client.post("/v1/feedback", json={"request_id": out["request_id"], "clicks": [1, 0]})
codes = {
    "recommend": run("recommend", bundle, "--state", "0,0,0,0,0,0", "--json"),
    "logs join": run("logs", "join", "--decisions", f"{work}/served", "--feedback",
                     f"{work}/feedback", "--out", f"{work}/joined"),
    "evaluate": run("evaluate", "--logs", f"{work}/joined", "--policy", bundle,
                    "--estimators", "ips,snips"),
    "bundle update": run("bundle", "update", bundle, "--retire", f"{work}/retire.txt",
                         "--out", f"{work}/updated"),
    "train": run("train", "--catalog", f"{work}/items.parquet", "--steps", "10", "--out",
                 f"{work}/run"),
}
print(json.dumps({"codes": codes, "modules": sorted({m.split(".")[0] for m in sys.modules})}))
'''


def _base_distributions() -> set[str]:
    """The distributions ``pip install flair-rec`` brings: pyproject's dependencies and, as
    installed here, theirs (markers evaluated without extras), normalised names."""
    import importlib.metadata as metadata
    import re
    import tomllib

    from packaging.requirements import Requirement

    def norm(name: str) -> str:
        return re.sub(r"[-_.]+", "-", name).lower()

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    todo = [Requirement(text) for text in project["dependencies"]]
    seen: set[str] = set()
    while todo:
        requirement = todo.pop()
        if requirement.marker is not None and not requirement.marker.evaluate({"extra": ""}):
            continue
        name = norm(requirement.name)
        if name in seen:
            continue
        seen.add(name)
        todo += [Requirement(text) for text in (metadata.requires(name) or [])]
    return seen


def test_serving_and_evaluation_run_without_the_training_extra(tmp_path):
    """``flair-rec serve | recommend | evaluate | logs | bundle`` in a process where the
    ``train`` extra's modules cannot be imported, and the modules they did import all come
    from the base distribution's dependencies: so the base install serves and evaluates."""
    import importlib.metadata as metadata
    import json
    import re

    pytest.importorskip("torch")
    from support.bundles import make_tiny_bundle

    from flair_rec.catalog import synthesize_catalog, write_table

    bundle, *_ = make_tiny_bundle(tmp_path / "bundle", num_items=80, m=2)
    (tmp_path / "retire.txt").write_text("3\n4\n")
    write_table(synthesize_catalog(50, 4, seed=0), tmp_path / "items.parquet")
    # The child sees only what a base install has: every module of a distribution outside
    # the base dependencies is blocked (torch and the rest of the train extra, ray, pytest,
    # and what pyarrow would use if it were there, such as cloudpickle).
    owners = metadata.packages_distributions()
    base = _base_distributions()
    blocked = set(TRAIN_EXTRA) | {module for module, dists in owners.items() if not {
        re.sub(r"[-_.]+", "-", d).lower() for d in dists} & base and module != "flair_rec"}
    done = subprocess.run([sys.executable, "-c", TORCH_FREE, ",".join(sorted(blocked)),
                           str(bundle), str(tmp_path)], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    codes = result.pop("codes")
    assert {name: code for name, code in codes.items() if name != "train"} == {
        "recommend": 0, "logs join": 0, "evaluate": 0, "bundle update": 0}, done.stderr
    assert codes["train"] == 1
    assert re.fullmatch(rf"error: flair-rec train needs ({'|'.join(TRAIN_EXTRA)}), which "
                        r"this installation lacks \(it serves and evaluates bundles\): pip "
                        r"install 'flair-rec\[train\]'", done.stderr.strip().splitlines()[-1])
    assert "Traceback" not in done.stderr
    # every module imported is the standard library's, ours, or from a base dependency
    foreign = {}
    for module in result["modules"]:
        if (module in sys.stdlib_module_names or module == "flair_rec" or module.startswith("_")
                or module in ("cython_runtime", "swig_runtime_data5")):  # C-extension stubs
            continue
        dists = {re.sub(r"[-_.]+", "-", d).lower() for d in owners.get(module, [])}
        if not dists & base:
            foreign[module] = sorted(dists)
    assert not foreign, f"imported outside the base install's dependencies: {foreign}"
    assert not set(TRAIN_EXTRA) & base  # the metadata: the base install has no torch


def test_the_train_extra_holds_what_training_needs():
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {text.split(">")[0].split("=")[0].split("<")[0].strip().lower()
             for text in project["optional-dependencies"]["train"]}
    assert set(TRAIN_EXTRA) <= names
    make = (ROOT / "Makefile").read_text()
    assert "'.[train,dev,ray]'" in make  # the README's two commands install everything
