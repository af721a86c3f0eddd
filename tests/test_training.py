"""The training loop: config resolution, run folder, logs, resume after SIGKILL, determinism."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from support.cli import run_cli  # noqa: E402
from support.settings import TINY  # noqa: E402

from flair_rec.config import TrainConfig, config_from_dict, parse_set, resolve_config
from flair_rec.errors import CheckpointError, ConfigError
from flair_rec.preset_files import ENV_PRESETS, load_preset
from flair_rec.toml_io import dumps_toml, read_toml


def tiny_config(steps: int = 320, seed: int = 0, extra: list[str] | None = None) -> TrainConfig:
    return resolve_config("recsim", agent="flair", sets=TINY + (extra or []), steps=steps,
                          seed=seed)


# ----------------------------------------------------------------------------- config

def test_every_preset_resolves_to_table1_values() -> None:
    for env in ENV_PRESETS:
        config = resolve_config(env)
        assert config.env == env and config.agent == "flair"
    recsim = resolve_config("recsim")
    assert recsim.steps == 640_000 and recsim.num_envs == 16
    assert recsim.env_kwargs == {"num_items": 10_000, "dim": 30}
    assert recsim.agent_config["k"] == 4 and recsim.agent_config["actor_lr"] == 1e-4
    assert resolve_config("recsim-5k").env_kwargs == {"num_items": 5000, "dim": 60}
    assert resolve_config("mine-world").agent_config["selection_hidden"] == [128, 128]
    assert resolve_config("reacher").agent_config["k"] == 3
    assert resolve_config("reacher-d5").env_kwargs["action_dim"] == 5


def test_overrides_file_then_set_then_options(tmp_path: Path) -> None:
    path = tmp_path / "my.toml"
    path.write_text("[run]\nsteps = 999\nseed = 3\n[agent]\nk = 7\n[env]\nnum_items = 300\n")
    config = resolve_config("recsim", config_file=path, sets=["agent.k=3", "run.seed=5"],
                            steps=1234)
    assert config.steps == 1234  # explicit option beats --set and the file
    assert config.seed == 5  # --set beats the file
    assert config.agent_config["k"] == 3
    assert config.env_kwargs["num_items"] == 300  # file beats the preset
    assert config.env_kwargs["dim"] == 30  # the preset stays where nothing overrides it
    # values are TOML literals; bare words are strings; ints widen to floats
    assert parse_set("agent.selection_hidden=[8, 4]") == ("agent.selection_hidden", [8, 4])
    assert parse_set("env.complexity=identity") == ("env.complexity", "identity")
    assert resolve_config("recsim", sets=["agent.lr=1"]).agent_config["lr"] == 1.0


@pytest.mark.parametrize(
    ("sets", "fragment"),
    [
        (["agent.kk=3"], "agent.kk = 3: unknown agent key 'kk'; did you mean 'k'?"),
        (["stepz=3"], "stepz = 3: unknown run key 'stepz'; did you mean 'steps'?"),
        (["foo.bar=1"], "unknown table 'foo'"),
        (["steps=abc"], "steps = 'abc': expected int"),
        (["agent.k=1.5"], "agent.k = 1.5: expected int"),
        (["env.num_items=\"many\""], "env.num_items = 'many': expected int"),
        (["steps"], "expected key=value"),
        (["steps=0"], "steps = 0: must be > 0"),
        # beyond int64: refused at start, not by a C++ backtrace or a run that never ends
        (["steps=1000000000000000000000000000000"],
         "run.steps: an integer of 31 digits is out of range (at most 2**63 - 1"),
        (["agent.k=100000000000000000000"], "agent.k: an integer of 21 digits is out of range"),
        ([f"steps={'9' * 5000}"], "--set steps: a number of 5000 characters is out of range"),
        # limits that depend on the catalog: checked before anything starts
        (["agent.k=2000", "env.num_items=1000"],
         "agent.k = 2000: more candidates per decision than the 1000 items of env.num_items"),
        (["run.env_id=Bogus-v9"], "env_id = 'Bogus-v9': not a registered environment"),
        (["run.env_id=FlairRec/RecSim-v1"], "did you mean 'FlairRec/RecSim-v0'?"),
        (["seed=-1"], "seed = -1: must be in 0..4294967295"),
    ],
)
def test_bad_overrides_are_config_errors(sets: list[str], fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        resolve_config("recsim", sets=sets)
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)


def test_agent_k_is_checked_against_the_catalog_file(tmp_path: Path) -> None:
    from flair_rec.catalog import synthesize_catalog, write_table

    write_table(synthesize_catalog(50, 3, seed=0), tmp_path / "items.parquet")
    catalog = str(tmp_path / "items.parquet")
    with pytest.raises(ConfigError, match=r"agent.k = 51: .* the 50 items of catalog .*"
                                          r"items.parquet; agent.k must be at most 50"):
        resolve_config("recsim", sets=["agent.k=51"], catalog=catalog)
    assert resolve_config("recsim", sets=["agent.k=50"], catalog=catalog).agent_config["k"] == 50


def test_bad_files_and_names(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="config file not found"):
        resolve_config("recsim", config_file=tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\nsteps = 1\n")
    with pytest.raises(ConfigError, match="bad.toml: invalid TOML"):
        resolve_config("recsim", config_file=bad)
    table = tmp_path / "table.toml"
    table.write_text("[training]\nsteps = 1\n")
    with pytest.raises(ConfigError, match=r"unknown table \[training\]"):
        resolve_config("recsim", config_file=table)
    with pytest.raises(ConfigError, match="unknown env 'atari'"):
        resolve_config("atari")
    with pytest.raises(ConfigError, match="unknown agent 'ppo'"):
        resolve_config("recsim", agent="ppo")


def test_config_toml_round_trip(tmp_path: Path) -> None:
    config = resolve_config("mine-world-small", agent="ddpg-knn", sets=["agent.k=2"], seed=4)
    path = tmp_path / "config.toml"
    path.write_text(dumps_toml(config.to_dict()))
    assert config_from_dict(read_toml(path), str(path)) == config
    assert load_preset("recsim")["run"]["env_id"] == "FlairRec/RecSim-v0"


# ----------------------------------------------------------------------------- runs

def test_tiny_run_writes_the_run_folder(tmp_path: Path) -> None:
    from flair_rec.logs import DECISION_SCHEMA, EPISODE_SCHEMA, open_decisions
    from flair_rec.training import load_run, train

    # query noise 0 and exploration over the candidates: every decision has a propensity
    config = tiny_config(extra=["agent.query_noise_start=0.0", "agent.query_noise_end=0.0"])
    run = tmp_path / "run"
    summary = train(config, run)
    assert summary["finished"] and summary["global_step"] == 320
    for name in ("config.toml", "checkpoint.pt", "episodes.parquet", "summary.json",
                 "representations.npy", "item_ids.npy", "catalog.json"):
        assert (run / name).is_file(), name
    assert config_from_dict(read_toml(run / "config.toml"), "config.toml") == config
    saved = json.loads((run / "summary.json").read_text())
    assert isinstance(saved["random_return"], float) and saved["random_return"] >= 0
    assert saved["reference"] == "best-item"
    assert saved["reference_return"] > saved["random_return"]
    import faiss
    import torch
    versions = saved["versions"]  # provenance: the installed versions behind the result
    assert versions["torch"] == torch.__version__
    assert versions["faiss-cpu"] == faiss.__version__ and versions["numpy"] == np.__version__

    episodes = pq.read_table(run / "episodes.parquet")
    assert episodes.schema.names == EPISODE_SCHEMA.names
    train_rows = episodes.filter(episodes["eval"].to_numpy(zero_copy_only=False) == False)  # noqa: E712
    assert train_rows.num_rows == 320 // 20  # 4 envs x 80 steps / 20 steps per episode
    assert set(train_rows["length"].to_pylist()) == {20}
    assert episodes.num_rows - train_rows.num_rows == 2 * 4  # 2 evaluations x 4 episodes

    table = open_decisions(run / "slates").to_table()
    assert table.schema.names == DECISION_SCHEMA.names
    # every training decision (320) and every eval decision (2 x 4 x 20) is logged
    assert table.num_rows == 320 + 2 * 4 * 20
    assert table["slate_pscore"].null_count == 0
    assert table["pscore_item_position"].null_count == 0
    assert table["clicks"].null_count == 0
    pscores = table["slate_pscore"].to_numpy()
    assert ((pscores > 0) & (pscores <= 1)).all()
    learned = table.filter(table["candidate_ids"].is_valid())
    assert learned.num_rows == 320 - 64 + 2 * 4 * 20  # all but the random warm-up
    assert {len(c) for c in learned["candidate_ids"].to_pylist()} == {4}
    assert {len(s) for s in table["state"].to_pylist()} == {8}
    catalog = json.loads((run / "catalog.json").read_text())
    assert set(table["index_version"].to_pylist()) == {catalog["sha256"]}
    assert all(v.startswith(summary["run_id"] + "@") for v in table["policy_version"].to_pylist())

    loaded = load_run(run)
    assert loaded.config == config and loaded.global_step == 320
    assert loaded.representations.shape == (200, 8) and loaded.item_ids.shape == (200,)
    obs = np.random.default_rng(0).random((3, 8), dtype=np.float32)
    decision = loaded.agent.act(obs, explore=False, step=0)
    assert decision.actions.shape == (3, 1)


def test_query_noise_gives_null_propensities(tmp_path: Path) -> None:
    from flair_rec.logs import open_decisions
    from flair_rec.training import train

    config = tiny_config(steps=160, extra=["agent.query_noise_start=0.3", "eval_every=0",
                                           "reference_episodes=0"])
    train(config, tmp_path / "run")
    table = open_decisions(tmp_path / "run" / "slates").to_table()
    noisy = table.filter(table["query_noise"].to_numpy() > 0)
    assert noisy.num_rows > 0 and noisy["slate_pscore"].null_count == noisy.num_rows


def test_same_seed_same_returns(tmp_path: Path) -> None:
    from flair_rec.training import train

    first = train(tiny_config(seed=7), tmp_path / "a")
    second = train(tiny_config(seed=7), tmp_path / "b")
    other = train(tiny_config(seed=8), tmp_path / "c")
    returns = [pq.read_table(p / "episodes.parquet")["return"].to_pylist()
               for p in (tmp_path / "a", tmp_path / "b", tmp_path / "c")]
    assert returns[0] == returns[1]
    assert returns[0] != returns[2]
    assert first["eval_history"] == second["eval_history"]
    assert other["run_id"] != first["run_id"]


def test_each_evaluation_measures_the_best_item_on_its_own_users(tmp_path: Path) -> None:
    """Every evaluation also runs the best-item policy on its users (same seed, same episode
    count); the extra episodes leave the agent's evaluations and training untouched."""
    from flair_rec.envs.capabilities import capabilities
    from flair_rec.training import make_envs, train
    from flair_rec.training.evaluator import EVAL_SEED_OFFSET
    from flair_rec.training.rollout import rollout_returns

    config = tiny_config(seed=3)
    with_reference = train(config, tmp_path / "a")
    without = train(tiny_config(seed=3, extra=["reference_episodes=0"]), tmp_path / "b")
    history = with_reference["eval_history"]
    assert len(history) == 2 and all("reference_return" not in h for h in without["eval_history"])
    assert [h["return"] for h in history] == [h["return"] for h in without["eval_history"]]
    assert (pq.read_table(tmp_path / "a" / "episodes.parquet")["return"].to_pylist()
            == pq.read_table(tmp_path / "b" / "episodes.parquet")["return"].to_pylist())
    env = make_envs(config, config.eval_envs, config.seed + EVAL_SEED_OFFSET)
    best = capabilities(env).reference().policy  # the env's declared best-item policy
    for count, entry in enumerate(history):  # evaluation i's users: seed offset + 7919 i
        seed = config.seed + EVAL_SEED_OFFSET + 7919 * count
        assert entry["reference_return"] == rollout_returns(env, best, config.eval_episodes, seed)
    assert with_reference["final_eval_reference_return"] == history[-1]["reference_return"]
    assert history[0]["reference_return"] != history[1]["reference_return"]  # other users
    assert without["final_eval_reference_return"] is None


def test_resume_in_process_equals_uninterrupted(tmp_path: Path) -> None:
    """Stopping after a checkpoint and resuming gives the very same run."""
    from flair_rec.training import Trainer, train

    config = tiny_config(steps=480)
    full = train(config, tmp_path / "full")
    trainer = Trainer(config, tmp_path / "cut")
    trainer.run(stop_after_vector_steps=50)  # checkpoint at vector step 40 (160 env steps x 1)
    trainer.close()
    resumed = train(config, tmp_path / "cut", resume=True)
    assert resumed["global_step"] == 480
    a = pq.read_table(tmp_path / "full" / "episodes.parquet").drop_columns(["wall_time", "run_id"])
    b = pq.read_table(tmp_path / "cut" / "episodes.parquet").drop_columns(["wall_time", "run_id"])
    assert a.equals(b)
    assert full["eval_history"] == resumed["eval_history"]


def test_a_resumed_runs_wall_time_counts_every_segment(tmp_path: Path) -> None:
    """summary.json's wall_time_s of a resumed run is the checkpoint's wall time plus the
    resumed segment's (steps_per_second stays the last segment's rate); an older checkpoint
    without the key resumes from 0."""
    from flair_rec.checkpoints import read_checkpoint, save_checkpoint
    from flair_rec.training import Trainer, train

    config = tiny_config(steps=480)
    trainer = Trainer(config, tmp_path / "cut")
    trainer.run(stop_after_vector_steps=50)  # checkpoint at vector step 40
    trainer.close()
    path = tmp_path / "cut" / "checkpoint.pt"
    state = read_checkpoint(path)
    assert 0 < state["wall_time_s"] < 600
    state["wall_time_s"] = 1000.0  # as if the first segment had taken 1 000 s
    save_checkpoint(path, state)
    resumed = train(config, tmp_path / "cut", resume=True)
    assert 1000.0 < resumed["wall_time_s"] < 1600.0
    assert resumed["steps_per_second"] > 440 / 600  # the resumed 440 steps, not 1 000 s
    del state["wall_time_s"]
    save_checkpoint(path, state)
    again = train(config, tmp_path / "cut", resume=True)
    assert again["wall_time_s"] < 600


def test_resume_of_a_checkpoint_without_stored_candidates_refills_them(tmp_path: Path) -> None:
    """A checkpoint written before the replay buffer kept FLAIR's candidates: the resumed run
    searches the stored queries once and continues exactly as an uninterrupted run."""
    from flair_rec.checkpoints import read_checkpoint, save_checkpoint
    from flair_rec.training import Trainer, train

    config = tiny_config(steps=480)
    full = train(config, tmp_path / "full")
    trainer = Trainer(config, tmp_path / "cut")
    assert trainer.buffer.candidates is not None  # the preset's critic_target = "selection"
    trainer.run(stop_after_vector_steps=50)
    trainer.close()
    path = tmp_path / "cut" / "checkpoint.pt"
    state = read_checkpoint(path)
    assert state["replay"]["candidates"] is not None
    del state["replay"]["candidates"], state["replay"]["candidate_shape"]
    save_checkpoint(path, state)
    resumed = train(config, tmp_path / "cut", resume=True)
    assert full["eval_history"] == resumed["eval_history"]


def test_resume_refuses_another_config(tmp_path: Path) -> None:
    from flair_rec.training import Trainer, train

    trainer = Trainer(tiny_config(steps=160), tmp_path / "run")
    trainer.run(stop_after_vector_steps=1)
    trainer.close()
    with pytest.raises(CheckpointError, match=r"differs in run\.steps"):
        train(tiny_config(steps=640), tmp_path / "run", resume=True)
    with pytest.raises(CheckpointError, match="nothing to resume"):
        train(tiny_config(), tmp_path / "empty", resume=True)


def _cli(*args: str) -> list[str]:
    """The argv of ``flair-rec ARGS`` in a child (for a run that is killed)."""
    return [sys.executable, "-m", "flair_rec.cli.main", *args]


def test_sigkill_then_resume_finishes_without_gaps(tmp_path: Path) -> None:
    from flair_rec.logs import list_parts, open_decisions

    run = tmp_path / "run"
    steps = 2400
    args = ["train", "--steps", str(steps), "--seed", "1", "--out", str(run), "--no-progress",
            *[a for s in TINY for a in ("--set", s)], "--set", "eval_every=800",
            "--set", "checkpoint_every=400"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(_cli(*args), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.time() + 90
    while time.time() < deadline and proc.poll() is None:
        if (run / "checkpoint.pt").exists() and len(list_parts(run / "slates")) >= 2:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read().decode()
    time.sleep(0.3)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    summary = json.loads((run / "summary.json").read_text())
    assert not summary["finished"]
    # `--out RUN --resume` alone reuses the run's config.toml
    done = run_cli("train", "--out", run, "--no-progress", "--resume")  # in this process
    assert done.returncode == 0, done.stderr
    summary = json.loads((run / "summary.json").read_text())
    assert summary["finished"] and summary["global_step"] == steps
    for part in list_parts(run / "slates"):  # every part readable
        pq.read_table(run / "slates" / part)
    assert not [p for p in os.listdir(run / "slates") if p.endswith(".tmp")]
    episodes = pq.read_table(run / "episodes.parquet")
    train_ids = sorted(episodes.filter(pq_not(episodes["eval"]))["episode"].to_pylist())
    assert len(train_ids) == len(set(train_ids)) == steps // 20  # no gap, no duplicate
    table = open_decisions(run / "slates").to_table(columns=["episode_id", "step"])
    keys = list(zip(table["episode_id"].to_pylist(), table["step"].to_pylist(), strict=True))
    assert len(keys) == len(set(keys))  # no decision logged twice
    assert len(keys) == steps + (steps // 800) * 4 * 20


def pq_not(column):  # noqa: ANN001, ANN201 - tiny pyarrow helper
    import pyarrow.compute as pc

    return pc.invert(column)


# ----------------------------------------------------------------------------- CLI

@pytest.mark.parametrize(
    ("args", "code", "fragment"),
    [
        (["--env", "atari"], 2, "--env 'atari': unknown"),
        (["--agent", "ppo"], 2, "unknown agent 'ppo'"),
        (["--catalog", "missing.parquet"], 2, "--catalog missing.parquet: file not found"),
        (["--set", "agent.kk=1"], 2, "unknown agent key 'kk'"),
        (["--config", "missing.toml"], 2, "missing.toml: config file not found"),
        (["--steps", "0"], 2, "--steps 0: must be > 0"),
    ],
)
def test_cli_errors_are_one_line(args: list[str], code: int, fragment: str, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str],
                                 monkeypatch: pytest.MonkeyPatch) -> None:
    from flair_rec.cli.main import main

    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as info:
        main(["train", "--out", str(tmp_path / "r"), *args])
    assert info.value.code == code
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], lines


def test_cli_trains_over_a_catalog(tmp_path: Path) -> None:
    from flair_rec.catalog import synthesize_catalog, write_table

    write_table(synthesize_catalog(150, 6, seed=0), tmp_path / "items.parquet")
    run = tmp_path / "run"
    sets = [a for s in TINY if not s.startswith("env.") for a in ("--set", s)]
    done = run_cli("train", "--catalog", tmp_path / "items.parquet", "--steps", "160", "--out",
                   run, "--no-progress", *sets)
    assert done.returncode == 0, done.stderr
    assert "final eval return" in done.stdout and "random policy" in done.stdout
    summary = json.loads((run / "summary.json").read_text())
    share = 100 * summary["final_eval_return"] / summary["final_eval_reference_return"]
    assert f"the run {share:.0f}% of it" in done.stdout  # the final evaluation's own users
    catalog = json.loads((run / "catalog.json").read_text())
    assert catalog["num_items"] == 150 and catalog["dim"] == 6
    assert catalog["source"].endswith("items.parquet")
    again = run_cli("train", "--catalog", tmp_path / "items.parquet", "--steps", "160", "--out",
                    run, "--no-progress", *sets)
    assert again.returncode == 1 and "already holds a run" in again.stderr
