"""Experiment report and grid expansion, on small hand-made results folders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from flair_rec.errors import ConfigError, FlairError, LogError
from flair_rec.pipelines.experiment import expand_grid, run_state
from flair_rec.pipelines.report import (
    Curve,
    area_under_curve,
    collect_results,
    read_curve,
    steps_to_reach,
    write_report,
)


def _write_run(folder: Path, steps: list[int], returns: list[float], *, episodes_per_eval=2,
               random_return=0.1, reference_return=1.0,
               same_users_reference: float | None = None, wall_time_s: float | None = None,
               versions: dict | None = None) -> None:
    folder.mkdir(parents=True)
    rows = {"global_step": [], "return": [], "eval": []}
    for step, value in zip(steps, returns, strict=True):
        # Evaluation episodes scatter around the curve value; their mean is the value.
        for offset in np.linspace(-0.05, 0.05, episodes_per_eval):
            rows["global_step"].append(step)
            rows["return"].append(value + offset)
            rows["eval"].append(True)
        rows["global_step"].append(step)  # a training episode, never on the curve
        rows["return"].append(-100.0)
        rows["eval"].append(False)
    table = pa.table({
        "global_step": pa.array(rows["global_step"], pa.int64()),
        "return": pa.array(rows["return"], pa.float64()),
        "eval": pa.array(rows["eval"], pa.bool_()),
    })
    pq.write_table(table, folder / "episodes.parquet")
    (folder / "summary.json").write_text(json.dumps(
        {"random_return": random_return, "reference_return": reference_return, "finished": True,
         "final_eval_return": returns[-1], "final_eval_reference_return": same_users_reference,
         "wall_time_s": wall_time_s, "versions": versions}))


@pytest.fixture
def exp_dir(tmp_path: Path) -> Path:
    steps = [0, 100, 200, 300]
    _write_run(tmp_path / "recsim" / "flair" / "seed-0", steps, [0.1, 0.5, 0.8, 0.9])
    _write_run(tmp_path / "recsim" / "flair" / "seed-1", steps, [0.1, 0.3, 0.7, 0.7])
    _write_run(tmp_path / "recsim" / "ddpg-knn" / "seed-0", steps, [0.1, 0.2, 0.3, 0.4])
    return tmp_path


def test_curve_averages_eval_episodes_only(exp_dir: Path) -> None:
    curve = read_curve(exp_dir / "recsim" / "flair" / "seed-0")
    assert curve is not None
    np.testing.assert_array_equal(curve.steps, [0, 100, 200, 300])
    np.testing.assert_allclose(curve.returns, [0.1, 0.5, 0.8, 0.9])


def test_auc_and_steps_to_reach() -> None:
    steps = np.array([0, 100, 200])
    assert area_under_curve(steps, np.array([0.0, 1.0, 1.0])) == pytest.approx(0.75)
    assert steps_to_reach(Curve(steps, np.array([0.0, 0.85, 0.9])), 0.8) == 100
    assert steps_to_reach(Curve(steps, np.array([0.0, 0.5, 0.6])), 0.8) is None


def test_report_writes_png_and_table(exp_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "report-out"
    written = write_report(exp_dir, out)
    png = out / "recsim.png"
    assert png in written and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    # flair: finals 0.9 and 0.7 -> 0.800 ± 0.100; reaches 0.8 at 200 on seed 0 only.
    assert "| flair | 2 | 0.800 ± 0.100 |" in report
    assert "200 (1/2 seeds)" in report
    assert "| ddpg-knn | 1 | 0.400 ± 0.000 |" in report
    assert "not reached (0/1)" in report
    assert "Random policy: 0.1; reference: 1." in report


def test_report_gives_the_final_share_of_the_same_users_reference(tmp_path: Path) -> None:
    steps = [0, 100]
    _write_run(tmp_path / "recsim" / "flair" / "seed-0", steps, [0.1, 0.9],  # 75%
               same_users_reference=1.2)
    _write_run(tmp_path / "recsim" / "flair" / "seed-1", steps, [0.1, 0.7],
               same_users_reference=1.4)
    _write_run(tmp_path / "recsim" / "ddpg-knn" / "seed-0", steps, [0.1, 0.4])  # none measured
    report = (tmp_path / "out" / "report.md")
    write_report(tmp_path, tmp_path / "out")
    text = report.read_text()
    assert "final / reference on the same users |" in text
    assert "| flair | 2 | 0.800 ± 0.100 | 0.450 | 100 (1/2 seeds) | 62% ± 12% (2/2 seeds) |" in text
    assert text.count("| — |") == 1  # ddpg-knn's row


def test_report_without_same_users_references_has_no_share_column(exp_dir: Path,
                                                                  tmp_path: Path) -> None:
    write_report(exp_dir, tmp_path / "out")
    assert "same users" not in (tmp_path / "out" / "report.md").read_text()


def test_report_gives_wall_times_and_the_recorded_packages(tmp_path: Path) -> None:
    steps, old, new = [0, 100], {"torch": "2.13.0", "numpy": "2.4.6"}, {"torch": "2.13.0",
                                                                      "numpy": "2.5.0"}
    _write_run(tmp_path / "recsim" / "flair" / "seed-0", steps, [0.1, 0.9], wall_time_s=65.0,
               versions=new)
    _write_run(tmp_path / "recsim" / "flair" / "seed-1", steps, [0.1, 0.7], wall_time_s=73.0,
               versions=new)
    _write_run(tmp_path / "recsim" / "ddpg-knn" / "seed-0", steps, [0.1, 0.4], versions=old)
    write_report(tmp_path, tmp_path / "out")
    text = (tmp_path / "out" / "report.md").read_text()
    assert "| wall time per run (min) |" in text
    assert "| flair | 2 | 0.800 ± 0.100 | 0.450 | 100 (1/2 seeds) | 1.1-1.2 |" in text
    assert "| ddpg-knn | 1 | 0.400 ± 0.000 | 0.250 | not reached (0/1) | — |" in text
    # two version sets: named, the one most runs used first
    assert ("Packages: the runs recorded 2 different sets (results across them need not "
            "match seed for seed): numpy 2.5.0, torch 2.13.0; numpy 2.4.6, torch 2.13.0.") in text


def test_report_of_runs_without_times_or_versions_says_so(exp_dir: Path, tmp_path: Path) -> None:
    write_report(exp_dir, tmp_path / "out")
    text = (tmp_path / "out" / "report.md").read_text()
    assert "wall time" not in text and "Packages: not recorded by these runs." in text


def test_report_on_empty_folder_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FlairError, match="no run with evaluation episodes"):
        collect_results(tmp_path)


def test_grid_expansion_budget_and_restrictions() -> None:
    config = {
        "experiment": {"envs": ["recsim", "reacher"], "agents": ["flair", "dqn-oracle"],
                       "steps": 1000, "seeds": 2},
        "set": {"eval_every": 100},
        "env": {"reacher": {"steps": 4000, "set": {"eval_every": 500}}},
        "agent": {"dqn-oracle": {"envs": ["recsim"]}},
    }
    runs = expand_grid(config, budget=0.5)
    keys = [r.key for r in runs]
    assert keys == ["recsim/flair/seed-0", "recsim/flair/seed-1", "recsim/dqn-oracle/seed-0",
                    "recsim/dqn-oracle/seed-1", "reacher/flair/seed-0", "reacher/flair/seed-1"]
    assert {r.steps for r in runs if r.env == "recsim"} == {500}
    assert {r.steps for r in runs if r.env == "reacher"} == {2000}
    assert dict(runs[-1].sets)["eval_every"] == 500
    assert len(expand_grid(config, seeds=3)) == 9
    with pytest.raises(ConfigError):
        expand_grid(config, budget=0)


def test_grid_variants_are_labelled_runs_of_an_agent_with_their_own_overrides() -> None:
    config = {
        "experiment": {"envs": ["recsim", "reacher"], "agents": ["flair"], "steps": 1000,
                       "seeds": 1},
        "set": {"eval_every": 100, "agent.k": 4},
        "agent": {"flair": {"set": {"agent.k": 3}}},
        "variant": {"flair-bilstm": {"agent": "flair", "set": {"agent.list_encoder": "bilstm"}},
                    "knn-5": {"agent": "ddpg-knn", "envs": ["recsim"],
                              "set": {"agent.k": 5}}},
    }
    runs = {run.key: run for run in expand_grid(config)}
    assert list(runs) == ["recsim/flair/seed-0", "recsim/flair-bilstm/seed-0",
                          "recsim/knn-5/seed-0", "reacher/flair/seed-0",
                          "reacher/flair-bilstm/seed-0"]
    bilstm = runs["recsim/flair-bilstm/seed-0"]
    # the variant trains its agent, in its own folder, over the agent's and the grid's sets
    assert bilstm.agent == "flair" and bilstm.folder(Path("E")) == Path(
        "E/recsim/flair-bilstm/seed-0")
    assert dict(bilstm.sets) == {"eval_every": 100, "agent.k": 3, "agent.list_encoder": "bilstm"}
    args = bilstm.train_args(Path("E"))
    assert args[args.index("--agent") + 1] == "flair"
    assert dict(runs["recsim/knn-5/seed-0"].sets)["agent.k"] == 5
    # a grid of variants only needs no experiment.agents
    only = {"experiment": {"envs": ["recsim"], "steps": 10, "seeds": 1},
            "variant": config["variant"]}
    assert [r.label for r in expand_grid(only)] == ["flair-bilstm", "knn-5"]
    bad = [({"flair": {"agent": "flair"}}, "also in experiment.agents"),
           ({"a/b": {"agent": "flair"}}, "must be letters"),
           ({"v": {"set": {}}}, "needs 'agent'"),
           ({"v": {"agent": "flar"}}, "did you mean 'flair'"),
           ({"v": {"agent": "flair", "envs": ["recsm"]}}, "did you mean 'recsim'"),
           ({"v": {"agent": "flair", "sett": {}}}, "did you mean 'set'")]
    for variants, fragment in bad:
        with pytest.raises(ConfigError, match=fragment):
            expand_grid({**config, "variant": variants})


def test_run_state(tmp_path: Path) -> None:
    assert run_state(tmp_path / "nothing") == "new"
    (tmp_path / "checkpoint.pt").write_bytes(b"x")
    assert run_state(tmp_path) == "interrupted"
    (tmp_path / "summary.json").write_text(json.dumps({"finished": True}))
    assert run_state(tmp_path) == "finished"


def test_report_names_a_corrupt_episode_log_or_summary(tmp_path: Path) -> None:
    run_dir = tmp_path / "recsim" / "flair" / "seed-0"
    run_dir.mkdir(parents=True)
    (run_dir / "episodes.parquet").write_text("junk")
    with pytest.raises(LogError, match="episodes.parquet: not a readable episode log"):
        collect_results(tmp_path)
    pq.write_table(pa.table({"global_step": [1], "return": [1.0], "eval": [True]}),
                   run_dir / "episodes.parquet")
    (run_dir / "summary.json").write_text("{")
    with pytest.raises(FlairError, match="summary.json: not valid JSON"):
        collect_results(tmp_path)


RESULTS_DIR = Path(__file__).resolve().parent.parent / "docs" / "results"
RESULT_CONFIGS = sorted(RESULTS_DIR.glob("*.toml"))


@pytest.mark.parametrize("path", RESULT_CONFIGS, ids=lambda path: path.name)
def test_every_shipped_results_config_still_loads(path: Path) -> None:
    # docs/results/ reports name these configs as their commands: each must still expand to
    # the grid (or train run) it describes on today's code, and a grid's header must carry
    # its own run and report commands and its measured wall time.
    from flair_rec.config import resolve_config
    from flair_rec.pipelines.experiment import load_experiment_config
    from flair_rec.toml_io import read_toml

    text = path.read_text()
    if "experiment" in read_toml(path):
        runs = expand_grid(load_experiment_config(path))
        assert runs and all(run.steps > 0 for run in runs)
        header = "".join(line for line in text.splitlines(keepends=True) if line.startswith("#"))
        assert f"flair-rec experiment run docs/results/{path.name}" in header
        assert "flair-rec experiment report runs/" in header
        assert " min" in header, "the header gives the grid's measured wall time"
    else:
        assert resolve_config(config_file=path).steps > 0
