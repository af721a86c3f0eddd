"""The offline pipeline end to end and experiment grids on tiny configs."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from flair_rec.pipelines.experiment import run_experiment
from flair_rec.pipelines.offline import PipelineError, run_pipeline
from flair_rec.pipelines.report import write_report

# A tiny RecSim training run: seconds, not minutes.
TINY_TRAIN_SET = {
    "num_envs": 4,
    "warmup_steps": 200,
    "eval_every": 400,
    "eval_episodes": 4,
    "eval_envs": 4,
    "reference_episodes": 4,
    "buffer_size": 5000,
    "checkpoint_every": 400,
    "agent.batch_size": 32,
}


def _tiny_pipeline() -> dict:
    return {
        "pipeline": {"name": "tiny", "threads": 1},
        "catalog": {"items": 300, "dim": 8, "seed": 0},
        "index": {"kind": "flat"},
        "train": {"agent": "flair", "steps": 800, "seed": 0, "set": dict(TINY_TRAIN_SET)},
        "export": {},
        "collect": {"episodes": 4, "epsilon": 0.3, "seed": 1},
        "evaluate": {"estimators": ["ips", "snips", "dr"], "bootstrap": 20},
    }


def test_offline_pipeline_runs_skips_and_reruns_from_a_changed_step(tmp_path: Path) -> None:
    out = tmp_path / "run"
    config = _tiny_pipeline()
    first = run_pipeline(config, out)
    assert [o.status for o in first.outcomes] == ["ran"] * 7
    report = json.loads((out / "evaluate" / "report.json").read_text())
    assert report  # the evaluation report is written and parses
    for step in ("catalog", "index", "train", "export", "collect", "evaluate"):
        assert json.loads((out / step / "step.json").read_text())["digest"]

    again = run_pipeline(config, out)
    assert [o.status for o in again.outcomes] == ["skipped"] * 7

    config["collect"]["epsilon"] = 0.5
    changed = run_pipeline(config, out)
    assert [o.status for o in changed.outcomes] == ["skipped"] * 5 + ["ran", "ran"]

    forced = run_pipeline(config, out, from_step="evaluate")
    assert forced.status("evaluate") == "ran" and forced.status("collect") == "skipped"


def test_failing_step_is_named(tmp_path: Path) -> None:
    config = _tiny_pipeline()
    config["train"]["set"]["no_such_setting"] = 3
    with pytest.raises(PipelineError, match="pipeline step 'train' failed"):
        run_pipeline(config, tmp_path / "run")
    # Earlier steps finished and are kept for the next try.
    assert (tmp_path / "run" / "index" / "step.json").exists()


def _tiny_grid() -> dict:
    return {
        "experiment": {"name": "tiny", "envs": ["recsim"], "agents": ["flair", "ddpg-knn"],
                       "steps": 600, "seeds": 1},
        "set": {**TINY_TRAIN_SET, "env.num_items": 200, "env.dim": 8},
    }


def _finished_runs(exp_dir: Path) -> set[str]:
    return {str(p.parent.relative_to(exp_dir)) for p in exp_dir.glob("*/*/seed-*/summary.json")}


@pytest.mark.xdist_group("ray")  # with tests/test_ope_ray.py on one worker of make test
def test_grid_local_and_ray_give_the_same_runs(tmp_path: Path, monkeypatch) -> None:
    local_dir, ray_dir = tmp_path / "local", tmp_path / "ray"
    local = run_experiment(_tiny_grid(), local_dir, executor="local", workers=2)
    assert [o.status for o in local] == ["finished", "finished"]

    pytest.importorskip("ray")
    import ray

    # the workers at the test's priority: at Ray's default niceness 15 the other pytest
    # worker starved them (383 s for this test in make test, against ~40 s)
    monkeypatch.setenv("RAY_worker_niceness", "0")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    try:
        remote = run_experiment(_tiny_grid(), ray_dir, executor="ray")
    finally:
        ray.shutdown()
    assert [o.status for o in remote] == ["finished", "finished"]
    assert _finished_runs(local_dir) == _finished_runs(ray_dir) == {
        os.path.join("recsim", "flair", "seed-0"), os.path.join("recsim", "ddpg-knn", "seed-0")}

    # A re-run skips the finished runs; the report renders from the grid.
    assert [o.status for o in run_experiment(_tiny_grid(), local_dir)] == ["skipped"] * 2
    written = write_report(local_dir)
    assert (local_dir / "recsim.png") in written
    assert "| flair | 1 |" in (local_dir / "report.md").read_text()
