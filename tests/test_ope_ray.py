"""``flair-rec evaluate --executor ray``: a real local Ray cluster of 2 CPUs on 127.0.0.1,
started and stopped here; the same numbers as the local run (bootstrap included)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

pytest.importorskip("ray")
pytest.importorskip("torch")

from support.ope import DIM, linear_bundle, log_columns, world  # noqa: E402

from flair_rec.evaluation.distributed import split_slices  # noqa: E402
from flair_rec.evaluation.slices import LogSlice  # noqa: E402
from flair_rec.logs import DecisionLogWriter  # noqa: E402

# make test runs the suite on 2 workers (pytest-xdist, --dist loadgroup): every test that
# starts Ray runs on one of them, so two Ray clusters never share the 2 cores
pytestmark = pytest.mark.xdist_group("ray")

ESTIMATORS = "ips,snips,dm,dr,sndr,switch-dr,dros,iips,rips,cascade-dr"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def ray_cluster():
    """``ray start --head --block`` on 127.0.0.1 with 2 CPUs; SIGTERM stops all it started."""
    port = _free_port()
    temp_dir = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # short: Ray's socket paths
    # Ray >= 2.5x starts clusters with token authentication; this one lives on 127.0.0.1 for
    # the module's tests only: without it, for the head and for this process's client
    saved_auth = os.environ.get("RAY_AUTH_MODE")
    os.environ["RAY_AUTH_MODE"] = "disabled"
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "OMP_NUM_THREADS": "1",
           "RAY_worker_niceness": "0"}  # Ray's default 15 starves its workers under load
    head = subprocess.Popen(
        [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block",
         "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2",
         "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={temp_dir}"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True)
    try:
        address = f"127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:  # the GCS port answers once the head is up
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if head.poll() is not None or time.monotonic() > deadline:
                    raise AssertionError(f"ray head did not start: {head.stdout.read()}") from None
                time.sleep(0.2)
        yield address
    finally:
        head.send_signal(signal.SIGTERM)
        try:
            head.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
        shutil.rmtree(temp_dir, ignore_errors=True)
        if saved_auth is None:
            os.environ.pop("RAY_AUTH_MODE", None)
        else:
            os.environ["RAY_AUTH_MODE"] = saved_auth


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", "from flair_rec.cli.main import main; main()", *args],
        capture_output=True, text=True, timeout=300)


def _close(a, b, path=""):
    """Every number of two JSON reports agrees to 1e-9 (timings and executor aside)."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for key in a:
            if key not in ("timings", "executor", "logs"):
                _close(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert b == pytest.approx(a, rel=1e-9, abs=1e-12), path
    else:
        assert a == b, path


def test_ray_executor_gives_the_local_numbers(tmp_path, ray_cluster):
    rng, reps = world(11)
    bundle = linear_bundle(tmp_path / "bundle", reps, DIM)
    columns = log_columns(rng, reps, 3_000, 2)
    with DecisionLogWriter(tmp_path / "log", rows_per_part=700, row_group_size=250) as writer:
        writer.write(columns)
    common = ["evaluate", "--logs", str(tmp_path / "log"), "--policy", str(bundle),
              "--estimators", ESTIMATORS, "--bootstrap", "40", "--seed", "5",
              "--batch-size", "500", "--target-epsilon", "0.2", "--reservoir", "800",
              "--estimator-param", "switch-dr.lambda=3", "--estimator-param", "dros.lambda=2"]
    local = _cli(*common, "--out", str(tmp_path / "local.json"))
    assert local.returncode == 0, local.stderr
    remote = _cli(*common, "--executor", "ray", "--ray-address", ray_cluster, "--ray-tasks", "3",
                  "--out", str(tmp_path / "ray.json"))
    assert remote.returncode == 0, remote.stderr
    assert "on ray (3 tasks)" in remote.stdout
    local_report = json.loads((tmp_path / "local.json").read_text())
    ray_report = json.loads((tmp_path / "ray.json").read_text())
    assert ray_report["executor"]["kind"] == "ray" and ray_report["executor"]["tasks"] == 3
    assert ray_report["executor"]["cluster_cpus"] == 2
    assert ray_report["num_decisions"] == 3_000
    _close(local_report, ray_report)
    boot = ray_report["estimates"]["rips"]
    assert boot["ci_low"] < boot["value"] < boot["ci_high"]

    # a stochastic target given by its probabilities (per item, a Parquet file) too
    from flair_rec.catalog import ItemCatalog

    ItemCatalog.from_arrays(reps).write(tmp_path / "items.parquet")
    probs = np.random.default_rng(3).dirichlet(np.ones(len(reps)), size=3_000)
    pq.write_table(pa.table({"decision": np.arange(3_000), "probs": list(probs)}),
                   tmp_path / "probs.parquet")
    common = ["evaluate", "--logs", str(tmp_path / "log"), "--target-probs",
              str(tmp_path / "probs.parquet"), "--catalog", str(tmp_path / "items.parquet"),
              "--estimators", "iips,dm", "--batch-size", "500", "--bootstrap", "20"]
    local = _cli(*common, "--out", str(tmp_path / "local-probs.json"))
    assert local.returncode == 0, local.stderr
    remote = _cli(*common, "--executor", "ray", "--ray-address", ray_cluster, "--ray-tasks", "3",
                  "--out", str(tmp_path / "ray-probs.json"))
    assert remote.returncode == 0, remote.stderr
    local_report = json.loads((tmp_path / "local-probs.json").read_text())
    ray_report = json.loads((tmp_path / "ray-probs.json").read_text())
    _close(local_report, ray_report)

    # the first impossible value of the log is reported, whichever task found it
    pscore = columns["slate_pscore"].copy()
    pscore[[2_100, 2_900]] = 1.5
    with DecisionLogWriter(tmp_path / "bad", rows_per_part=700, row_group_size=250) as writer:
        writer.write({**columns, "slate_pscore": pscore})
    failed = _cli("evaluate", "--logs", str(tmp_path / "bad"), "--policy", str(bundle),
                  "--executor", "ray", "--ray-address", ray_cluster, "--ray-tasks", "3",
                  "--batch-size", "500")
    assert failed.returncode == 1
    lines = failed.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert ("column 'slate_pscore' row 2100 (row 0 of part-00003.parquet) is 1.5; a "
            "probability is between 0 and 1") in lines[0], lines


def test_split_slices_is_contiguous_and_balanced():
    slices = [LogSlice("p", (i,), 100 * i, 100) for i in range(10)]
    for shards in (1, 2, 3, 4, 10, 25):
        groups = split_slices(slices, shards)
        assert [s for group in groups for s in group] == slices
        assert len(groups) == min(shards, 10)
        sizes = [sum(s.num_rows for s in group) for group in groups]
        assert max(sizes) - min(sizes) <= 100
    assert split_slices([], 3) == []
    assert np.sum([len(g) for g in split_slices(slices[:1], 4)]) == 1
