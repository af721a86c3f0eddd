"""Hostile input and faults (issue 12): each case reproduces a problem with real files,
real processes and a real server on 127.0.0.1, and asserts the fixed behaviour.

Bad input must end with one line ``error: ...`` naming the file / field / value and a
non-zero exit code, never a traceback.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")


from flair_rec.catalog import synthesize_catalog, write_table  # noqa: E402
from flair_rec.errors import CheckpointError  # noqa: E402

# A tiny RecSim run over a catalog file: a few seconds.
TINY = [
    "num_envs=4", "warmup_steps=64", "eval_every=160", "eval_episodes=4", "eval_envs=4",
    "reference_episodes=4", "checkpoint_every=160", "buffer_size=5000", "agent.batch_size=32",
    "agent.actor_hidden=[32, 32]", "agent.critic_hidden=[32]", "agent.encoder_dim=16",
    "rows_per_part=200",
]


def cli(*args: str, cwd: Path | None = None, env: dict | None = None,
        timeout: float = 180) -> subprocess.CompletedProcess:
    """``flair-rec ARGS`` in a child process."""
    return subprocess.run([sys.executable, "-m", "flair_rec.cli.main", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})


def one_error_line(done: subprocess.CompletedProcess, *fragments: str) -> str:
    """The single ``error: ...`` line of a failed command (asserts the format)."""
    assert done.returncode != 0, done.stdout + done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), done.stderr
    assert "Traceback" not in done.stderr
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def train_tiny(run: Path, catalog: Path, steps: int = 320, extra: tuple[str, ...] = ()) -> None:
    from flair_rec.config import resolve_config
    from flair_rec.training import train

    config = resolve_config("recsim", agent="flair", sets=[*TINY, *extra], steps=steps,
                            catalog=str(catalog))
    train(config, run)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A finished tiny run over a 150-item catalog: (run folder, catalog path)."""
    root = tmp_path_factory.mktemp("trained")
    catalog = root / "items.parquet"
    write_table(synthesize_catalog(150, 6, seed=0), catalog)
    train_tiny(root / "run", catalog)
    return root / "run", catalog


def copy_run(trained, dest: Path) -> Path:
    run, _ = trained
    shutil.copytree(run, dest)
    return dest


# ----------------------------------------------------------------------------- 1. no pickle


class Payload:
    """Pickles to ``os.system('touch MARKER')``: runs on any unpickling load."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_checkpoint_loads_with_weights_only(trained):
    run, _ = trained
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ckpt["format"] == 2 and ckpt["env_state"]["kind"] == "native"


def test_planted_pickle_payload_runs_on_no_entry_point(trained, tmp_path):
    run = copy_run(trained, tmp_path / "run")
    marker = tmp_path / "PAYLOAD-RAN"
    honest = torch.load(run / "checkpoint.pt", weights_only=True)
    torch.save({**honest, "agent": Payload(marker)}, run / "checkpoint.pt")
    before = {p.name: p.stat().st_mtime_ns for p in run.iterdir()}
    logs = tmp_path / "logs"
    logs.mkdir()
    commands = [
        ("export", run, "--out", tmp_path / "bundle"),
        ("collect", run, "--out", tmp_path / "collected", "--episodes", "2"),
        ("evaluate", "--logs", logs, "--policy", run),
        ("train", "--out", run, "--resume", "--no-progress"),
    ]
    for args in commands:
        done = cli(*args)
        one_error_line(done, "checkpoint.pt", "refused")
        assert not marker.exists(), f"payload ran on {args[0]}"
    assert {p.name: p.stat().st_mtime_ns for p in run.iterdir()} == before  # nothing touched
    assert not (tmp_path / "bundle").exists()


def test_broken_checkpoints_are_one_line_errors(trained, tmp_path):
    run = copy_run(trained, tmp_path / "run")
    honest = torch.load(run / "checkpoint.pt", weights_only=True)
    # an entry missing
    torch.save({k: v for k, v in honest.items() if k != "replay"}, run / "checkpoint.pt")
    one_error_line(cli("train", "--out", run, "--resume", "--no-progress"),
                   "checkpoint.pt", "no entry 'replay'")
    # weights of another network size: torch's 9-line size-mismatch becomes one line
    agent = dict(honest["agent"])
    actor = dict(agent["actor"])
    name = next(iter(actor))
    actor[name] = torch.zeros(3, 3)
    agent["actor"] = actor
    torch.save({**honest, "agent": agent}, run / "checkpoint.pt")
    for args in (("train", "--out", run, "--resume", "--no-progress"),
                 ("export", run, "--out", tmp_path / "b")):
        one_error_line(cli(*args), "checkpoint.pt", "entry 'agent' does not fit")
    # not a checkpoint at all
    (run / "checkpoint.pt").write_bytes(b"not a zip file")
    one_error_line(cli("export", run, "--out", tmp_path / "b"), "checkpoint.pt",
                   "cannot read checkpoint")


# ----------------------------------------------------------------------------- 9. resume


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def test_resume_refuses_another_catalog_before_touching_the_run(tmp_path):
    from flair_rec.config import resolve_config
    from flair_rec.training import Trainer, train

    catalog = tmp_path / "items.parquet"
    write_table(synthesize_catalog(150, 6, seed=0), catalog)
    work = tmp_path / "work"
    work.mkdir()
    # a relative catalog path: the run records where it resolved to
    done = cli("train", "--catalog", "../items.parquet", "--steps", "480", "--out", "run",
               "--no-progress", *[a for s in TINY for a in ("--set", s)],
               "--set", "checkpoint_every=160", cwd=work)
    assert done.returncode == 0, done.stderr
    run = work / "run"
    config_text = (run / "config.toml").read_text()
    assert f'catalog = "{catalog.resolve()}"' in config_text
    # make it look killed after its first checkpoint: rerun a cut copy in-process
    shutil.rmtree(run)
    config = resolve_config("recsim", agent="flair", sets=TINY, steps=480, catalog=str(catalog))
    trainer = Trainer(config, run)
    trainer.run(stop_after_vector_steps=45)
    trainer.close()
    before = _snapshot(run)

    # 1. same path, other content (a smaller catalog)
    original = catalog.read_bytes()
    write_table(synthesize_catalog(120, 6, seed=1), catalog)
    one_error_line(cli("train", "--out", run, "--resume", "--no-progress"),
                   str(catalog.resolve()), "catalog changed since the run started")
    with pytest.raises(CheckpointError, match="catalog changed"):
        train(config, run, resume=True)
    assert _snapshot(run) == before  # representations.npy / catalog.json not overwritten
    catalog.write_bytes(original)

    # 2. a relative path given from elsewhere names another file
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    write_table(synthesize_catalog(150, 6, seed=2), elsewhere / "items.parquet")
    one_error_line(cli("train", "--catalog", "items.parquet", "--steps", "480", "--out", run,
                       "--resume", "--no-progress", *[a for s in TINY for a in ("--set", s)],
                       "--set", "checkpoint_every=160", cwd=elsewhere),
                   "run.catalog")
    assert _snapshot(run) == before

    # 3. the real catalog, from anywhere: resumes and finishes
    done = cli("train", "--out", run, "--resume", "--no-progress", cwd=elsewhere)
    assert done.returncode == 0, done.stderr
    assert json.loads((run / "summary.json").read_text())["finished"]
