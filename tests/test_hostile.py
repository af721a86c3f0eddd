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

from test_serving import make_tiny_bundle  # noqa: E402

from flair_rec.catalog import synthesize_catalog, write_table  # noqa: E402
from flair_rec.errors import BundleError, CheckpointError  # noqa: E402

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


# ----------------------------------------------------------------------------- 2. --overwrite


@pytest.fixture(scope="module")
def bundle(trained, tmp_path_factory):
    """The trained run exported in-process: a real bundle of a real agent."""
    from flair_rec.export import export_bundle

    return export_bundle(trained[0], tmp_path_factory.mktemp("export") / "bundle")


def test_export_overwrite_replaces_only_a_bundle(trained, bundle, tmp_path):
    run = copy_run(trained, tmp_path / "runs" / "run")
    before = _snapshot(run)
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("precious")
    a_file = tmp_path / "file.txt"
    a_file.write_text("precious")
    cases = [
        (run, "is the run folder"),
        (tmp_path / "runs", "is the run folder"),  # contains the run
        (other, "is not a flair-rec bundle"),
        (a_file, "is not a bundle folder"),
    ]
    for out, message in cases:
        one_error_line(cli("export", run, "--out", out, "--overwrite"), str(out), message)
    assert _snapshot(run) == before
    assert (other / "keep.txt").read_text() == "precious" and a_file.read_text() == "precious"
    # a real bundle is replaced
    target = tmp_path / "bundle"
    shutil.copytree(bundle, target)
    done = cli("export", run, "--out", target, "--overwrite")
    assert done.returncode == 0, done.stderr
    assert json.loads((target / "manifest.json").read_text())["run"] == str(run.resolve())


# ----------------------------------------------------------------------------- 3. file modes


def _modes(folder: Path) -> set[tuple[str, int]]:
    return {(p.name, p.stat().st_mode & 0o777) for p in [folder, *folder.iterdir()]}


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_atomic_writes_respect_the_umask(trained, tmp_path, umask):
    run = copy_run(trained, tmp_path / "run")
    file_mode, dir_mode = 0o666 & ~umask, 0o777 & ~umask
    done = subprocess.run(
        [sys.executable, "-c", f"import os, sys; os.umask({umask}); "
         "from flair_rec.cli.main import main; main()", "export", str(run), "--out",
         str(tmp_path / "bundle")], capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    assert _modes(tmp_path / "bundle") == {
        ("bundle", dir_mode), *((name, file_mode) for name in os.listdir(tmp_path / "bundle"))}
    done = subprocess.run(
        [sys.executable, "-c", f"import os; os.umask({umask}); "
         "from flair_rec.cli.main import main; main()", "catalog", "synth", "--items", "50",
         "--dim", "4", "--out", str(tmp_path / "items.parquet")],
        capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "items.parquet").stat().st_mode & 0o777 == file_mode
    old = os.umask(umask)
    try:
        from flair_rec.utils import atomic_write_json

        atomic_write_json(tmp_path / "x.json", {"a": 1})
    finally:
        os.umask(old)
    assert (tmp_path / "x.json").stat().st_mode & 0o777 == file_mode


# ----------------------------------------------------------------------------- 4. hashes


def test_a_replaced_bundle_part_is_refused_at_load(bundle, tmp_path):
    from flair_rec.serving import Recommender

    other, *_ = make_tiny_bundle(tmp_path / "other")
    for name, replacement in [("index.faiss", None), ("actor.onnx", None),
                              ("item_ids.npy", None)]:
        copy = tmp_path / f"b-{name}"
        shutil.copytree(bundle, copy)
        data = bytearray((copy / name).read_bytes())
        data[-1] ^= 1  # one bit: still a readable file
        (copy / name).write_bytes(bytes(data) if replacement is None else replacement)
        with pytest.raises(BundleError, match=rf"{name}: sha256 .* does not match manifest"):
            Recommender(copy)
        one_error_line(cli("recommend", copy, "--state", ",".join(["0.1"] * 10)),
                       str(copy / name), "sha256")
    # another bundle's actor (a valid graph of another model): served under the old version
    # before; refused now
    copy = tmp_path / "b-swapped"
    shutil.copytree(bundle, copy)
    shutil.copyfile(other / "actor.onnx", copy / "actor.onnx")
    one_error_line(cli("serve", copy, "--port", "1"), "actor.onnx", "does not match")


def test_manifest_fields_of_the_wrong_type_are_one_line_errors(bundle, tmp_path):
    manifest = json.loads((bundle / "manifest.json").read_text())
    cases = [({"m": 1e400}, "field 'm'"), ({"num_items": 2**70}, "field 'num_items'"),
             ({"policy_version": 7}, "field 'policy_version' must be a string"),
             ({"index": [1, 2]}, "field 'index' must be a JSON object"),
             ({"parity_max_abs_diff": "x"}, "field 'parity_max_abs_diff'"),
             ({"files": {"evil.sh": "00"}}, "field 'files' entry 'evil.sh'")]
    for change, message in cases:
        copy = tmp_path / f"b{len(list(tmp_path.iterdir()))}"
        shutil.copytree(bundle, copy)
        text = json.dumps({**manifest, **change}).replace("Infinity", "1e400")
        (copy / "manifest.json").write_text(text)
        one_error_line(cli("recommend", copy, "--state", "0.1"), "manifest.json", message)


def test_collect_refuses_another_catalog(bundle, trained, tmp_path):
    other = tmp_path / "other.parquet"
    write_table(synthesize_catalog(150, 6, seed=5), other)  # same size, other content
    one_error_line(cli("collect", bundle, "--catalog", other, "--episodes", "2", "--out",
                       tmp_path / "log"), str(other), "differs from the policy's catalog")
    assert not (tmp_path / "log").exists()
    done = cli("collect", bundle, "--catalog", trained[1], "--episodes", "2", "--out",
               tmp_path / "log")
    assert done.returncode == 0, done.stderr


# ----------------------------------------------------------------------------- 13. messages


def test_out_naming_a_folder_names_the_folder(bundle, trained, tmp_path):
    folder = tmp_path / "existing"
    folder.mkdir()
    one_error_line(cli("catalog", "synth", "--items", "20", "--dim", "3", "--out", folder),
                   f"error: {folder}: is a directory")
    log = tmp_path / "log"
    done = cli("collect", bundle, "--catalog", trained[1], "--episodes", "2", "--out", log)
    assert done.returncode == 0, done.stderr
    one_error_line(cli("evaluate", "--logs", log, "--policy", bundle, "--out", folder),
                   f"error: {folder}: is a directory")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp file left


def _full_disk_command(mount: Path, size: str, args: list[str]) -> list[str]:
    """``flair-rec ARGS`` in a private mount namespace where ``mount`` is a tiny tmpfs."""
    if shutil.which("unshare") is None:
        pytest.skip("needs unshare(1)")
    if subprocess.run(["unshare", "-Urm", "true"], capture_output=True).returncode != 0:
        pytest.skip("user + mount namespaces are not available here")
    mount.mkdir(exist_ok=True)
    quoted = " ".join(f"'{a}'" for a in args)
    return ["unshare", "-Urm", "sh", "-c",
            f"mount -t tmpfs -o size={size} tmpfs '{mount}' && exec '{sys.executable}' -m "
            f"flair_rec.cli.main {quoted}"]


def test_disk_full_names_the_file_and_enospc(trained, tmp_path):
    full = tmp_path / "full"
    done = subprocess.run(_full_disk_command(full, "64k", [
        "catalog", "synth", "--items", "20000", "--dim", "30", "--out", f"{full}/items.parquet"]),
        capture_output=True, text=True, timeout=120)
    one_error_line(done, f"error: {full}/items.parquet: No space left on device (ENOSPC)")
    # training: the checkpoint, the decision log or the episode log, whichever fills it
    done = subprocess.run(_full_disk_command(full, "256k", [
        "train", "--catalog", str(trained[1]), "--steps", "320", "--out", f"{full}/run",
        "--no-progress", *[a for s in TINY for a in ("--set", s)]]),
        capture_output=True, text=True, timeout=180)
    line = one_error_line(done, f"error: {full}/run/", "No space left on device (ENOSPC)")
    assert ".tmp" not in line


def test_killed_export_leaves_a_temporary_folder_the_next_export_removes(trained, tmp_path):
    import signal
    import time

    run, _ = trained
    out = tmp_path / "bundle"
    process = subprocess.Popen([sys.executable, "-m", "flair_rec.cli.main", "export", str(run),
                                "--out", str(out)], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list(tmp_path.glob(".bundle.*.tmp/actor.onnx")):
        assert process.poll() is None
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    stale = list(tmp_path.glob(".bundle.*.tmp"))
    assert stale and not out.exists()
    live = tmp_path / f".bundle.pid{os.getpid()}-inuse.tmp"  # a running export's: kept
    live.mkdir()
    done = cli("export", run, "--out", out)
    assert done.returncode == 0, done.stderr
    assert [p.name for p in tmp_path.glob(".bundle.*")] == [live.name]
