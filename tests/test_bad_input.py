"""Bad input and faults: each case reproduces a problem with real files,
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
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from support.bundles import make_tiny_bundle, random_states  # noqa: E402
from support.cli import cli, one_error_line, run_cli  # noqa: E402

from flair_rec.catalog import synthesize_catalog, write_table  # noqa: E402
from flair_rec.errors import BundleError, CheckpointError, ConfigError  # noqa: E402

# A tiny RecSim run over a catalog file: a few seconds.
TINY = [
    "num_envs=4", "warmup_steps=64", "eval_every=160", "eval_episodes=4", "eval_envs=4",
    "reference_episodes=4", "checkpoint_every=160", "buffer_size=5000", "agent.batch_size=32",
    "agent.actor_hidden=[32, 32]", "agent.critic_hidden=[32]", "agent.encoder_dim=16",
    "rows_per_part=200",
]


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


# ---------------------------------------------------------------------- checkpoints are not pickles


class Payload:
    """Pickles to ``os.system('touch MARKER')``: runs on any unpickling load."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize(("env", "agent", "sets", "named"), [
    ("recsim", "flair", ["agent.gamma=0.9"], "agent.selection_link='logistic'"),
    ("reacher-d5", "cem", ["agent.cem_elites=9", "agent.cem_samples=4"], "agent.cem_elites")])
def test_options_that_contradict_each_other_stop_train_before_it_writes(tmp_path, env, agent,
                                                                        sets, named):
    """The checks across agent options (the logistic link with gamma > 0, more CEM elites
    than samples) are one-line errors before the run folder exists."""
    out = tmp_path / "run"
    args = [f"--set={item}" for item in sets]
    one_error_line(run_cli("train", "--env", env, "--agent", agent, "--steps", "50", *args,
                           "--out", out), named)
    assert not out.exists()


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
        done = run_cli(*args)
        one_error_line(done, "checkpoint.pt", "refused")
        assert not marker.exists(), f"payload ran on {args[0]}"
    assert {p.name: p.stat().st_mtime_ns for p in run.iterdir()} == before  # nothing touched
    assert not (tmp_path / "bundle").exists()


def test_broken_checkpoints_are_one_line_errors(trained, tmp_path):
    run = copy_run(trained, tmp_path / "run")
    honest = torch.load(run / "checkpoint.pt", weights_only=True)
    # an entry missing
    torch.save({k: v for k, v in honest.items() if k != "replay"}, run / "checkpoint.pt")
    one_error_line(run_cli("train", "--out", run, "--resume", "--no-progress"),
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
        one_error_line(run_cli(*args), "checkpoint.pt", "entry 'agent' does not fit")
    # not a checkpoint at all
    (run / "checkpoint.pt").write_bytes(b"not a zip file")
    one_error_line(run_cli("export", run, "--out", tmp_path / "b"), "checkpoint.pt",
                   "cannot read checkpoint")


# ------------------------------------------------------------------------------------------- resume


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def test_resume_refuses_another_catalog_before_touching_the_run(tmp_path, monkeypatch):
    from flair_rec.config import resolve_config
    from flair_rec.training import Trainer, train

    catalog = tmp_path / "items.parquet"
    write_table(synthesize_catalog(150, 6, seed=0), catalog)
    work = tmp_path / "work"
    work.mkdir()
    # a relative catalog path: the run records where it resolved to
    monkeypatch.chdir(work)
    done = run_cli("train", "--catalog", "../items.parquet", "--steps", "480", "--out", "run",
               "--no-progress", *[a for s in TINY for a in ("--set", s)],
               "--set", "checkpoint_every=160")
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
    one_error_line(run_cli("train", "--out", run, "--resume", "--no-progress"),
                   str(catalog.resolve()), "catalog changed since the run started")
    with pytest.raises(CheckpointError, match="catalog changed"):
        train(config, run, resume=True)
    assert _snapshot(run) == before  # representations.npy / catalog.json not overwritten
    catalog.write_bytes(original)

    # 2. a relative path given from elsewhere names another file
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    write_table(synthesize_catalog(150, 6, seed=2), elsewhere / "items.parquet")
    monkeypatch.chdir(elsewhere)
    one_error_line(run_cli("train", "--catalog", "items.parquet", "--steps", "480", "--out", run,
                           "--resume", "--no-progress", *[a for s in TINY for a in ("--set", s)],
                           "--set", "checkpoint_every=160"),
                   "run.catalog")
    assert _snapshot(run) == before

    # 3. the real catalog, from anywhere: resumes and finishes
    done = run_cli("train", "--out", run, "--resume", "--no-progress")  # from elsewhere
    assert done.returncode == 0, done.stderr
    assert json.loads((run / "summary.json").read_text())["finished"]


# -------------------------------------------------------------------------------------- --overwrite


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
        one_error_line(run_cli("export", run, "--out", out, "--overwrite"), str(out), message)
    assert _snapshot(run) == before
    assert (other / "keep.txt").read_text() == "precious" and a_file.read_text() == "precious"
    # a real bundle is replaced
    target = tmp_path / "bundle"
    shutil.copytree(bundle, target)
    done = run_cli("export", run, "--out", target, "--overwrite")
    assert done.returncode == 0, done.stderr
    assert json.loads((target / "manifest.json").read_text())["run"] == str(run.resolve())


# --------------------------------------------------------------------------------------- file modes


def _modes(folder: Path) -> set[tuple[str, int]]:
    return {(p.name, p.stat().st_mode & 0o777) for p in [folder, *folder.iterdir()]}


@pytest.mark.parametrize("umask", [0o022, 0o027], ids=["umask022", "umask027"])
def test_atomic_writes_respect_the_umask(trained, tmp_path, umask):
    run = copy_run(trained, tmp_path / "run")
    file_mode, dir_mode = 0o666 & ~umask, 0o777 & ~umask
    old = os.umask(umask)  # process-wide: put back below, whatever happens
    try:
        done = run_cli("export", run, "--out", tmp_path / "bundle")
        assert done.returncode == 0, done.stderr
        assert _modes(tmp_path / "bundle") == {
            ("bundle", dir_mode), *((name, file_mode) for name in os.listdir(tmp_path / "bundle"))}
        done = run_cli("catalog", "synth", "--items", "50", "--dim", "4", "--out",
                       tmp_path / "items.parquet")
        assert done.returncode == 0, done.stderr
        assert (tmp_path / "items.parquet").stat().st_mode & 0o777 == file_mode
        from flair_rec.utils import atomic_write_json

        atomic_write_json(tmp_path / "x.json", {"a": 1})
    finally:
        os.umask(old)
    assert (tmp_path / "x.json").stat().st_mode & 0o777 == file_mode


# ---------------------------------------------------------------------- bundle hashes and manifests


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
        one_error_line(run_cli("recommend", copy, "--state", ",".join(["0.1"] * 10)),
                       str(copy / name), "sha256")
    # another bundle's actor (a valid graph of another model): served under the old version
    # before; refused now
    copy = tmp_path / "b-swapped"
    shutil.copytree(bundle, copy)
    shutil.copyfile(other / "actor.onnx", copy / "actor.onnx")
    # a child: serve sets PROMETHEUS_MULTIPROC_DIR for prometheus_client, which reads it when
    # first imported; in this process that mode would stay for every later in-process server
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
        one_error_line(run_cli("recommend", copy, "--state", "0.1"), "manifest.json", message)


@pytest.mark.parametrize("text, fragment", [
    ("[" * 100_000 + "]" * 100_000, "cannot be read as JSON (nested too deeply)"),
    ('{"num_items": ' + "9" * 5000 + "}", "cannot be read as JSON (Exceeds the limit"),
    ("{\"m\": 1", "cannot be read as JSON (Expecting"),
    ("\udcff".encode("utf-8", "surrogatepass").decode("latin-1"), "cannot be read as JSON"),
])
def test_a_hostile_manifest_json_is_one_line(tmp_path, text, fragment):
    from flair_rec.serving import load_bundle

    path, *_ = make_tiny_bundle(tmp_path / "b", num_items=20)
    (path / "manifest.json").write_text(text, encoding="latin-1")
    with pytest.raises(BundleError) as raised:
        load_bundle(path)
    message = str(raised.value)
    assert message.startswith(f"{path / 'manifest.json'}: ") and fragment in message
    assert "\n" not in message and len(message) < 400


@pytest.mark.parametrize("change, message", [
    ({"files": {}, "policy_version": ""}, "field 'files' is empty and field 'policy_version' "
                                          "is blank: nothing verifies the bundle's files"),
    ({"files": {}, "index_version": " "}, "field 'index_version' is blank"),
    ({"files": {}, "representations_sha256": ""}, "field 'representations_sha256' is blank"),
    ({"files": {}, "policy_version": "", "index_version": "", "representations_sha256": ""},
     "field 'policy_version' is blank"),
    ("blank files", "field 'files' has a blank sha256 of actor.onnx"),
])
def test_a_manifest_with_blank_digests_verifies_nothing_and_is_refused(tmp_path, change,
                                                                       message):
    from flair_rec.serving import load_bundle

    path, *_ = make_tiny_bundle(tmp_path / "b", num_items=20)
    manifest = json.loads((path / "manifest.json").read_text())
    if change == "blank files":
        change = {"files": {name: "" for name in manifest["files"]}}
    (path / "manifest.json").write_text(json.dumps({**manifest, **change}))
    with pytest.raises(BundleError) as raised:
        load_bundle(path)
    assert str(raised.value).startswith(f"{path / 'manifest.json'}: ") and message in str(
        raised.value) and str(raised.value).endswith("re-export the bundle")
    load_bundle(path, verify_hash=False)  # the digests are what is refused, nothing else
    if change.get("files") == {}:  # the versions alone still verify a pre-'files' bundle
        (path / "manifest.json").write_text(json.dumps({**manifest, "files": {}}))
        load_bundle(path)


def test_collect_refuses_another_catalog(bundle, trained, tmp_path):
    other = tmp_path / "other.parquet"
    write_table(synthesize_catalog(150, 6, seed=5), other)  # same size, other content
    one_error_line(run_cli("collect", bundle, "--catalog", other, "--episodes", "2", "--out",
                       tmp_path / "log"), str(other), "differs from the policy's catalog")
    assert not (tmp_path / "log").exists()
    done = run_cli("collect", bundle, "--catalog", trained[1], "--episodes", "2", "--out",
               tmp_path / "log")
    assert done.returncode == 0, done.stderr


# ----------------------------------------------------------------------------------------- messages


def test_out_naming_a_folder_names_the_folder(bundle, trained, tmp_path):
    folder = tmp_path / "existing"
    folder.mkdir()
    one_error_line(run_cli("catalog", "synth", "--items", "20", "--dim", "3", "--out", folder),
                   f"error: {folder}: is a directory")
    log = tmp_path / "log"
    done = run_cli("collect", bundle, "--catalog", trained[1], "--episodes", "2", "--out", log)
    assert done.returncode == 0, done.stderr
    one_error_line(run_cli("evaluate", "--logs", log, "--policy", bundle, "--out", folder),
                   f"error: {folder}: is a directory")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp file left


def test_json_files_are_always_valid_json(tmp_path):
    from flair_rec.utils import atomic_write_json

    atomic_write_json(tmp_path / "r.json", {"ips": float("inf"), "ess": np.float32("nan"),
                                            "curve": np.array([1.0, np.nan])})
    assert strict_json((tmp_path / "r.json").read_text()) == {
        "ips": None, "ess": None, "curve": [1.0, None]}


def _full_disk_command(mount: Path, size: str, args: list[str], *,
                       read_only: bool = False) -> list[str]:
    """``flair-rec ARGS`` in a private mount namespace where ``mount`` is a tiny tmpfs
    (``read_only``: mounted read-only; root ignores permission bits, not a read-only mount)."""
    if shutil.which("unshare") is None:
        pytest.skip("needs unshare(1)")
    if subprocess.run(["unshare", "-Urm", "true"], capture_output=True).returncode != 0:
        pytest.skip("user + mount namespaces are not available here")
    mount.mkdir(exist_ok=True)
    quoted = " ".join(f"'{a}'" for a in args)
    return ["unshare", "-Urm", "sh", "-c",
            f"mount -t tmpfs -o {'ro,' if read_only else ''}size={size} tmpfs '{mount}' && exec "
            f"'{sys.executable}' -m "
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
    # export: the bundle is named, not the temporary folder it was written into
    done = subprocess.run(_full_disk_command(full, "64k", [
        "export", str(trained[0]), "--out", f"{full}/bundle"]),
        capture_output=True, text=True, timeout=180)
    line = one_error_line(done, f"error: {full}/bundle", "No space left on device (ENOSPC)")
    assert ".tmp" not in line and "ONNX export failed" not in line


def test_killed_export_leaves_a_temporary_folder_the_next_export_removes(trained, tmp_path):
    import signal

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
    # a running export's (another live process: the export below runs in this one, whose own
    # temporary folders it removes as stale): kept
    live = tmp_path / f".bundle.pid{os.getppid()}-inuse.tmp"
    live.mkdir()
    done = run_cli("export", run, "--out", out)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in tmp_path.glob(".bundle.*")) == [".bundle.lock", live.name]


# --------------------------------------------------------------------------------------------- HTTP

BIG = 2**62  # ids near 2^62: float64 cannot tell 2^62 + 1 from 2^62


class NanActor(torch.nn.Module):
    """Queries in [0,1]; NaN queries for states with state[0] < 0 (a broken actor)."""

    def __init__(self, state_dim: int, num_queries: int, dim: int) -> None:
        super().__init__()
        self.shape = (num_queries, dim)
        self.net = torch.nn.Linear(state_dim, num_queries * dim)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        broken = torch.log(state[:, :1]) * 0.0  # NaN where state[0] < 0, else 0
        return (torch.sigmoid(self.net(state)) + broken).reshape(-1, *self.shape)


class NanSelection(torch.nn.Module):
    """Scores; NaN scores for states with state[1] < 0 (a broken selection network)."""

    def __init__(self, state_dim: int, dim: int) -> None:
        super().__init__()
        self.net = torch.nn.Linear(state_dim + dim, 1)

    def forward(self, state: torch.Tensor, items: torch.Tensor) -> torch.Tensor:
        expanded = state.unsqueeze(1).expand(-1, items.shape[1], -1)
        broken = torch.log(state[:, 1:2]) * 0.0
        return self.net(torch.cat([expanded, items], dim=-1)).squeeze(-1) + broken


def make_hostile_bundle(out: Path, *, state_dim: int = 6, num_items: int = 200, k: int = 4,
                        m: int = 2) -> tuple[Path, np.ndarray]:
    from flair_rec.export import write_bundle

    torch.manual_seed(0)
    ids = BIG + np.arange(num_items, dtype=np.int64)
    reps = np.random.default_rng(0).random((num_items, 5), dtype=np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        path = write_bundle(out, retrieval=NanActor(state_dim, k, 5).eval(),
                            selection=NanSelection(state_dim, 5).eval(), state_dim=state_dim,
                            item_ids=ids, representations=reps, agent="tiny", k=k, m=m,
                            index_kind="flat", run_id="hostile", parity_seed=0)
    return path, ids


def start_server(bundle: Path, *args: str, prefix: list[str] | None = None):
    """``flair-rec serve`` on a free 127.0.0.1 port; returns (process, base url)."""
    from support.server import free_port, wait_healthy

    port = free_port()
    argv = [sys.executable, "-m", "flair_rec.cli.main", "serve", str(bundle), "--port",
            str(port), *args]
    if prefix is not None:  # prefix ends with a shell script to which the command is appended
        argv = [*prefix[:-1], prefix[-1] + " " + " ".join(f"'{a}'" for a in argv)]
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    wait_healthy(base, process)
    return process, base


def strict_json(text: str):
    """JSON that refuses NaN / Infinity (invalid JSON that Python would otherwise accept)."""
    def refuse(name):
        raise AssertionError(f"non-finite number {name} in JSON")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def hostile_server(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile-http")
    path, ids = make_hostile_bundle(root / "bundle")
    process, base = start_server(path, "--log-dir", str(root / "log"), "--header-timeout", "1",
                                 "--body-timeout", "1")
    try:
        yield {"base": base, "ids": ids, "process": process, "bundle": path}
    finally:
        process.kill()
        process.wait()


def test_int64_ids_near_2_62_are_excluded_exactly(hostile_server):
    import httpx

    base, ids = hostile_server["base"], hostile_server["ids"]
    state = [0.3, 0.2, -0.1, 0.5, 0.1, 0.9]
    first = httpx.post(f"{base}/v1/recommend", json={"state": state, "m": 1}).json()["items"]
    assert first[0] in set(ids.tolist()) and first[0] > BIG  # exact, not rounded to 2^62
    # The greedy item is excluded exactly: before, the id went through float64 and the
    # exclusion hit 2^62 (another item) instead.
    again = httpx.post(f"{base}/v1/recommend",
                       json={"state": state, "m": 1, "exclude": first}).json()["items"]
    assert again != first and again[0] in set(ids.tolist())
    # floats are not item ids (2^62 + 1 as a float is 2^62)
    bad = httpx.post(f"{base}/v1/recommend", json={"state": state, "exclude": [float(BIG)]})
    assert bad.status_code == 422 and "exclude" in bad.json()["detail"]
    too_big = httpx.post(f"{base}/v1/recommend", content=json.dumps(
        {"state": state, "exclude": [2**63]}), headers={"content-type": "application/json"})
    assert too_big.status_code == 422
    # the CLI parses ids as integers too
    done = run_cli("recommend", hostile_server["bundle"], "--state", ",".join(map(str, state)),
               "--m", "1", "--exclude", str(first[0]), "--json")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["items"] == again


def test_no_padding_id_and_no_non_finite_number_is_served(hostile_server):
    import httpx

    base, ids = hostile_server["base"], hostile_server["ids"]
    catalog = set(ids.tolist())
    client = httpx.Client(base_url=base, timeout=10.0)
    nan_queries = [-0.5, 0.2, 0.1, 0.1, 0.1, 0.1]  # the actor gives NaN queries
    nan_scores = [0.5, -0.2, 0.1, 0.1, 0.1, 0.1]  # the selection network gives NaN scores
    for state in (nan_queries, nan_scores, [-0.5, -0.2, 0, 0, 0, 0]):
        response = client.post("/v1/recommend", json={"state": state, "m": 2})
        assert response.status_code == 200, response.text
        out = strict_json(response.text)
        assert len(out["items"]) == 2 and set(out["items"]) <= catalog
        assert -1 not in out["candidates"] and set(out["candidates"]) <= catalog
        assert out["slate_pscore"] == 1.0
    # NaN queries retrieve nothing: the documented fill, the catalog's first items
    out = client.post("/v1/recommend", json={"state": nan_queries, "m": 2,
                                             "exclude": [int(ids[0])]}).json()
    assert sorted(out["items"]) == [int(ids[1]), int(ids[2])]
    out = strict_json(client.post("/v1/recommend", json={"state": nan_scores}).text)
    assert out["scores"] == [None, None]
    # not even m items left: 422, not a padded slate
    response = client.post("/v1/recommend", json={"state": nan_scores, "m": 2,
                                                  "exclude": ids[:199].tolist()})
    assert response.status_code == 422 and "fewer than m=2" in response.json()["detail"]
    response = client.post("/v1/recommend", json={"state": nan_scores, "m": 1,
                                                  "exclude": ids[:199].tolist()})
    assert response.status_code == 200 and response.json()["items"] == [int(ids[199])]


def test_work_per_request_is_bounded(hostile_server):
    import httpx

    base, ids = hostile_server["base"], hostile_server["ids"]
    client = httpx.Client(base_url=base, timeout=10.0)
    states = random_states(1024, seed=3).tolist()
    start = time.monotonic()
    response = client.post("/v1/recommend", json={"states": states,
                                                  "exclude": ids[:1000].tolist()})
    assert response.status_code == 422 and "neighbours" in response.json()["detail"]
    response = client.post("/v1/recommend", json={"state": states[0],
                                                  "exclude": list(range(2000))})
    assert response.status_code == 422 and "exclude" in response.json()["detail"]
    assert time.monotonic() - start < 5.0
    ok = client.post("/v1/recommend", json={"states": states[:16], "exclude": ids[:50].tolist()})
    assert ok.status_code == 200


def test_idle_and_slow_connections_are_dropped(hostile_server):
    import socket

    port = int(hostile_server["base"].rsplit(":", 1)[1])

    def closed_within(sock: socket.socket, seconds: float) -> bytes:
        sock.settimeout(seconds)
        data = b""
        try:
            while chunk := sock.recv(4096):
                data += chunk
        except TimeoutError:
            raise AssertionError("the server kept the connection open") from None
        return data

    start = time.monotonic()
    with socket.create_connection(("127.0.0.1", port)) as idle:  # sends nothing
        assert closed_within(idle, 5.0) == b""
    with socket.create_connection(("127.0.0.1", port)) as slow:  # headers a byte at a time
        for byte in b"POST /v1/recommend HTTP/1.1\r\nHost: x\r\n":
            try:
                slow.sendall(bytes([byte]))
            except OSError:
                break
            time.sleep(0.1)
        assert closed_within(slow, 5.0) == b""
    with socket.create_connection(("127.0.0.1", port)) as trickle:  # body never completes
        trickle.sendall(b"POST /v1/recommend HTTP/1.1\r\nHost: x\r\nContent-Type: "
                        b"application/json\r\nContent-Length: 100\r\n\r\n{\"state\": [")
        reply = closed_within(trickle, 5.0)
        assert reply.startswith(b"HTTP/1.1 408"), reply
    assert time.monotonic() - start < 12.0
    import httpx

    assert httpx.get(f"{hostile_server['base']}/healthz").status_code == 200


def test_kill_9_loses_at_most_the_last_flush_interval(tmp_path):
    import signal

    import httpx

    from flair_rec.logs import open_decisions

    path, ids = make_hostile_bundle(tmp_path / "bundle")
    log = tmp_path / "log"
    process, base = start_server(path, "--log-dir", str(log))
    try:
        client = httpx.Client(base_url=base, timeout=10.0)
        states = random_states(464, seed=4)
        states[::7, 0] = -1.0  # some NaN queries: filled slates, logged without -1
        states[::5, 1] = -1.0  # some NaN scores: logged as null
        for state in states:
            assert client.post("/v1/recommend", json={"state": state.tolist()}).status_code == 200
        time.sleep(2.5)  # > the 1 s flush interval
        health = client.get("/healthz").json()["decision_log"]
        assert health["rows_logged"] == 464 and health["rows_dropped"] == 0
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    table = open_decisions(log).to_table()
    assert table.num_rows == 464
    slates = np.concatenate(table.column("slate_ids").to_numpy(zero_copy_only=False))
    candidates = np.concatenate(table.column("candidate_ids").to_numpy(zero_copy_only=False))
    assert np.isin(slates, ids).all() and np.isin(candidates, ids).all()
    scores = table.column("candidate_scores").combine_chunks().flatten()
    values = scores.to_numpy(zero_copy_only=False)
    assert scores.null_count > 0 and np.isfinite(values[~np.isnan(values)]).all()
    import pyarrow.compute as pc

    assert not pc.any(pc.is_nan(scores.drop_null())).as_py()
    pscores = table.column("slate_pscore").to_numpy()
    assert ((pscores > 0) & (pscores <= 1)).all()


def test_full_log_disk_keeps_serving_and_counts_dropped_rows(tmp_path):
    import httpx

    if shutil.which("unshare") is None or subprocess.run(
            ["unshare", "-Urm", "true"], capture_output=True).returncode != 0:
        pytest.skip("user + mount namespaces are not available here")
    path, _ = make_hostile_bundle(tmp_path / "bundle", state_dim=400)
    log = tmp_path / "full"
    log.mkdir()
    prefix = ["unshare", "-Urm", "sh", "-c",
              f"mount -t tmpfs -o size=64k tmpfs '{log}' && exec"]
    process, base = start_server(path, "--log-dir", str(log / "log"), prefix=prefix)
    try:
        client = httpx.Client(base_url=base, timeout=10.0)
        rng = np.random.default_rng(5)
        served = 0
        deadline = time.monotonic() + 60
        # Rows far larger than the disk, fresh values every request (the log compresses
        # repeated ones), until a flush has met the full disk: on a loaded machine fewer
        # requests land per flush interval, so wait for it rather than for a fixed time.
        while True:
            for _ in range(20):
                states = np.abs(rng.standard_normal((20, 400))).astype(np.float32)
                response = client.post("/v1/recommend", json={"states": states.tolist()})
                assert response.status_code == 200, response.text
                served += len(states)
            time.sleep(0.5)
            dropped = client.get("/healthz").json()["decision_log"]["rows_dropped"]
            if dropped > 0 or time.monotonic() > deadline:
                break
        time.sleep(1.5)
        health = client.get("/healthz").json()
        log_stats = health["decision_log"]
        assert log_stats["rows_dropped"] > 0 and "ENOSPC" in (log_stats["last_error"] or "")
        assert (log_stats["rows_logged"] + log_stats["rows_dropped"]
                + log_stats["rows_pending"] == served)
    finally:
        process.kill()
        stderr = process.communicate()[1]
    assert "No space left on device" in stderr and "Traceback" not in stderr


def test_read_only_log_folder_is_refused_at_start(tmp_path):
    path, _ = make_hostile_bundle(tmp_path / "bundle", state_dim=8)
    log = tmp_path / "ro"
    for option in ("--log-dir", "--feedback-dir"):
        done = subprocess.run(_full_disk_command(log, "64k", [
            "serve", str(path), "--port", "1", option, str(log)], read_only=True),
            capture_output=True, text=True, timeout=120)
        one_error_line(done, f"error: {option} {log}: cannot write there (Read-only file "
                             f"system (EROFS)); every log row would be lost")


# ------------------------------------------------------------------------------------------ configs


@pytest.mark.parametrize(("sets", "fragment"), [
    (["agent.lrr=0.1"], "agent.lrr = 0.1: unknown agent key 'lrr'; did you mean 'lr'?"),
    (["env.num_itmes=50"], "env.num_itmes = 50: unknown env key 'num_itmes'; did you mean "
                           "'num_items'?"),
    (["env.complexity=3"], "env.complexity = 3: expected str"),
    (["seeed=1"], "unknown run key 'seeed'; did you mean 'seed'?"),
    (["seed=-1"], "seed = -1: must be in 0.."),
    (["agent.lr=nan"], "agent.lr = nan: expected a number"),
    (["agent.lr=0"], "agent.lr = 0.0: must be > 0"),
    (["agent.gamma=1.5"], "agent.gamma = 1.5: must be in [0, 1]"),
    (["buffer_size=16", "agent.batch_size=32"], "buffer_size = 16: smaller than "
                                                "agent.batch_size = 32"),
    (["agent.actor_hidden=[64, 0]"], "agent.actor_hidden = [64, 0]: must be a list"),
])
def test_bad_train_settings_are_one_line_errors(sets, fragment):
    from flair_rec.config import resolve_config

    with pytest.raises(ConfigError) as info:
        resolve_config("recsim", sets=sets)
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_mineworld_env_keys_are_checked_too():
    from flair_rec.config import resolve_config

    with pytest.raises(ConfigError, match="unknown env key 'num_tool'; did you mean 'num_tools'"):
        resolve_config("mine-world-small", sets=["env.num_tool=5"])


PIPELINE = """
[pipeline]
name = "bad"
[catalog]
items = 500
[train]
steps = 100
"""


@pytest.mark.parametrize(("text", "fragment"), [
    (PIPELINE.replace("items = 500", "itmes = 500"),
     "catalog.itmes = 500: unknown key 'itmes'; did you mean 'items'?"),
    (PIPELINE.replace("items = 500", 'items = "500"'), "catalog.items = '500': expected int"),
    (PIPELINE + "[evaluat]\n", "unknown section 'evaluat'; did you mean 'evaluate'?"),
    (PIPELINE + "[train.set]\nbufer_size = 10\n",
     "[train]: --set: run.bufer_size = 10: unknown run key 'bufer_size'; did you mean "
     "'buffer_size'?"),
    (PIPELINE + "[collect]\nepsilon = 2.0\n", "collect.epsilon = 2.0: must be in [0, 1]"),
])
def test_bad_pipeline_configs_are_one_line_errors(tmp_path, text, fragment):
    path = tmp_path / "pipeline.toml"
    path.write_text(text)
    one_error_line(run_cli("pipeline", "run", path, "--out", tmp_path / "out"), str(path), fragment)
    assert not (tmp_path / "out").exists()


GRID = """
[experiment]
envs = ["recsim"]
agents = ["flair", "ddpg-knn"]
steps = 100
seeds = 1
"""


@pytest.mark.parametrize(("text", "fragment"), [
    (GRID.replace("seeds = 1", "sedes = 1"),
     "experiment.sedes = 1: unknown key 'sedes'; did you mean 'seeds'?"),
    (GRID.replace('envs = ["recsim"]', 'envs = "recsim"'),
     "experiment.envs = 'recsim': expected list, got str"),
    (GRID.replace('"ddpg-knn"]', '"ddpg-knn", "flair"]'), "'flair' is listed twice"),
    (GRID.replace('"ddpg-knn"]', '"ddpg-kn"]'), "unknown agent 'ddpg-kn'; did you mean "
                                                "'ddpg-knn'?"),
    (GRID + "[set]\n\"agent.bach_size\" = 3\n", "did you mean 'batch_size'?"),
    (GRID + "[env.recsm]\nsteps = 10\n", "unknown key 'recsm'; did you mean 'recsim'?"),
])
def test_bad_experiment_configs_are_one_line_errors(tmp_path, text, fragment):
    path = tmp_path / "grid.toml"
    path.write_text(text)
    one_error_line(run_cli("experiment", "run", path, "--out", tmp_path / "out"), str(path),
                   fragment)
    assert not (tmp_path / "out").exists()


def test_cli_seed_and_lr_are_checked_before_a_run_starts(tmp_path):
    one_error_line(run_cli("train", "--seed", "-1", "--out", tmp_path / "r"), "seed = -1")
    one_error_line(run_cli("train", "--set", "agent.lr=nan", "--out", tmp_path / "r"),
                   "agent.lr = nan")
    assert not (tmp_path / "r").exists()


# ---------------------------------------------------------------------------------------- pipelines


def test_rerun_pipeline_resumes_a_killed_train_step(tmp_path):
    import signal

    import pyarrow.parquet as pq

    from flair_rec.logs import open_decisions

    sets = "\n".join(f"{key} = {value}" for key, value in (s.split("=", 1) for s in TINY)
                     if not key.startswith("agent.") and key != "checkpoint_every")
    config = tmp_path / "pipeline.toml"
    config.write_text(f"""
[pipeline]
name = "killed"
[catalog]
items = 150
dim = 6
[index]
kind = "flat"
[train]
steps = 1600
[train.set]
{sets}
checkpoint_every = 400
"agent.batch_size" = 32
"agent.actor_hidden" = [32, 32]
"agent.critic_hidden" = [32]
"agent.encoder_dim" = 16
[collect]
episodes = 4
[evaluate]
estimators = ["ips"]
bootstrap = 0
""")
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "flair_rec.cli.main", "pipeline", "run", str(config), "--out",
            str(out)]
    process = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + 120
    checkpoint = out / "train" / "checkpoint.pt"
    while time.monotonic() < deadline and not checkpoint.exists():
        assert process.poll() is None, "the pipeline ended before its train step checkpointed"
        time.sleep(0.05)
    time.sleep(0.5)
    os.killpg(process.pid, signal.SIGKILL)  # the pipeline and its train child
    process.wait()
    summary = json.loads((out / "train" / "summary.json").read_text())
    assert not summary["finished"] and checkpoint.exists()
    first_steps = summary["global_step"]

    done = run_cli("pipeline", "run", config, "--out", out)
    assert done.returncode == 0, done.stderr
    assert "[train] killed before it finished: resuming from its checkpoint" in done.stdout
    summary = json.loads((out / "train" / "summary.json").read_text())
    assert summary["finished"] and summary["global_step"] == 1600 >= first_steps
    assert "--resume" in json.loads((out / "train" / "step.json").read_text())["command"]
    episodes = pq.read_table(out / "train" / "episodes.parquet").to_pylist()
    train_ids = [row["episode"] for row in episodes if not row["eval"]]
    assert len(train_ids) == len(set(train_ids)) == 1600 // 20  # no episode lost or repeated
    table = open_decisions(out / "train" / "slates").to_table(columns=["episode_id", "step"])
    keys = list(zip(table["episode_id"].to_pylist(), table["step"].to_pylist(), strict=True))
    assert len(keys) == len(set(keys))
    assert (out / "evaluate" / "report.json").exists()
