"""``flair-rec serve`` end to end: a real server process on 127.0.0.1, real HTTP."""

from __future__ import annotations

import math
import signal
import socket
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

pytest.importorskip("torch")

from test_serving import STATE_DIM, make_tiny_bundle, random_states  # noqa: E402

from flair_rec.logs import open_decisions  # noqa: E402
from flair_rec.serving import Recommender  # noqa: E402


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_healthy(base: str, process: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise AssertionError(f"server exited: {process.stderr.read()}")
        try:
            if httpx.get(f"{base}/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            time.sleep(0.1)
    raise AssertionError("server did not become healthy")


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("http")
    path, *_ = make_tiny_bundle(root / "bundle", m=1)
    port = free_port()
    log_dir = root / "log"
    process = subprocess.Popen(
        [sys.executable, "-c", "from flair_rec.cli.main import main; main()", "serve", str(path),
         "--port", str(port), "--log-dir", str(log_dir), "--epsilon", "0.1", "--seed", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(base, process)
        yield {"base": base, "process": process, "bundle": path, "log_dir": log_dir,
               "served": []}
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def test_http_end_to_end(served):
    base, bundle = served["base"], served["bundle"]
    client = httpx.Client(base_url=base, timeout=10.0)
    meta = client.get("/v1/metadata").json()
    assert meta["state_dim"] == STATE_DIM and meta["k"] == 4 and meta["epsilon"] == 0.1
    assert "/v1/recommend" in client.get("/openapi.json").json()["paths"]

    rec = Recommender(bundle)
    states = random_states(20, seed=11)
    served_rows = 0
    explored = 0
    for b, state in enumerate(states):
        body = {"state": state.tolist(), "m": 2, "exclude": [b, b + 1]}
        response = client.post("/v1/recommend", json=body)
        assert response.status_code == 200, response.text
        out = response.json()
        greedy = rec.recommend(state, m=2, exclude=[b, b + 1])
        # Candidates and their scores are the in-process Recommender's, exactly.
        valid = greedy.candidate_ids[0] >= 0
        assert out["candidates"] == greedy.candidate_ids[0][valid].tolist()
        np.testing.assert_allclose(out["candidate_scores"], greedy.candidate_scores[0][valid],
                                   rtol=1e-6)
        assert len(out["items"]) == 2 and not {b, b + 1} & set(out["items"])
        assert out["model_version"] == rec.manifest.policy_version
        assert 0 < out["slate_pscore"] <= 1 and len(out["pscore_item_position"]) == 2
        if out["items"] != greedy.item_ids[0].tolist():
            explored += 1
        served_rows += 1
    # Batch form: one response per row; greedy rows equal the in-process slate.
    response = client.post("/v1/recommend", json={"states": states[:3].tolist()})
    assert response.status_code == 200, response.text
    out = response.json()
    assert len(out["items"]) == 3 and all(len(row) == 1 for row in out["items"])
    served_rows += 3
    assert explored < 20  # ε = 0.1: mostly greedy

    bad = [
        {"state": [0.1] * (STATE_DIM - 1)},  # wrong dimension
        {"state": [0.1] * STATE_DIM, "m": 0},  # m < 1
        {"state": [0.1] * STATE_DIM, "m": 5},  # m > k
        {"m": 1},  # missing state
        {"state": "abc"},  # not numbers
        {"state": [0.1] * STATE_DIM, "bogus": 1},  # unknown field
        {"state": [0.1] * STATE_DIM, "exclude": ["x"]},  # bad exclude
        {"state": [1e39] + [0.1] * (STATE_DIM - 1)},  # overflows float32
        {"states": []},
        {"states": [[0.1] * STATE_DIM, [0.1] * 3]},
    ]
    for body in bad:
        response = client.post("/v1/recommend", json=body)
        assert 400 <= response.status_code < 500, (body, response.status_code, response.text)
        assert isinstance(response.json()["detail"], str)
    raw = [
        b'{"state": [NaN, 0, 0, 0, 0, 0]}',
        b'{"state": [Infinity, 0, 0, 0, 0, 0]}',
        b'{"state": [0.1,',  # broken JSON
        b"",
    ]
    for content in raw:
        response = client.post("/v1/recommend", content=content,
                               headers={"content-type": "application/json"})
        assert 400 <= response.status_code < 500, (content, response.text)
    big = b'{"state": [' + b"0.1," * 400_000 + b"0.1]}"
    response = client.post("/v1/recommend", content=big,
                           headers={"content-type": "application/json"})
    assert response.status_code == 413

    def chunks():
        for _ in range(300):
            yield b" " * 4096

    response = client.post("/v1/recommend", content=chunks(),
                           headers={"content-type": "application/json"})
    assert response.status_code == 413
    assert client.get("/healthz").status_code == 200
    assert math.isfinite(served_rows)

    # SIGTERM: graceful shutdown flushes and closes the decision log.
    process = served["process"]
    process.send_signal(signal.SIGTERM)
    # uvicorn shuts down gracefully, then re-raises SIGTERM (exit -15), as servers should.
    assert process.wait(timeout=30) in (0, -signal.SIGTERM)
    table = open_decisions(served["log_dir"]).to_table()
    assert table.num_rows == served_rows
    assert table.column("slate_pscore").null_count == 0
    assert all(0 < p <= 1 for p in table.column("slate_pscore").to_pylist())
    assert table.column("pscore_item_position").null_count == 0
    assert set(table.column("policy_version").to_pylist()) == {rec.manifest.policy_version}
    assert np.allclose(table.column("epsilon").to_numpy(), 0.1)
    first = table.slice(0, 1).to_pylist()[0]
    np.testing.assert_allclose(first["state"], states[0], rtol=1e-6)
    assert len(first["slate_ids"]) == 2


def test_serve_refuses_bad_settings(tmp_path):
    cases = [
        (["serve", str(tmp_path / "missing")], "not a bundle directory"),
        (["serve", str(tmp_path), "--workers", "0"], "--workers 0: must be >= 1"),
    ]
    for argv, message in cases:
        done = subprocess.run([sys.executable, "-c", "from flair_rec.cli.main import main; main()",
                               *argv], capture_output=True, text=True, timeout=60)
        assert done.returncode in (1, 2) and message in done.stderr, done.stderr


def test_two_workers_log_every_slate_to_one_folder(tmp_path):
    # --workers 2: both processes append parts to the same decision log; SIGTERM to the
    # supervisor flushes both, and every served slate is there exactly once.
    path, *_ = make_tiny_bundle(tmp_path / "bundle", m=1)
    port, log_dir = free_port(), tmp_path / "log"
    process = subprocess.Popen(
        [sys.executable, "-c", "from flair_rec.cli.main import main; main()", "serve", str(path),
         "--port", str(port), "--log-dir", str(log_dir), "--workers", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(base, process)
        time.sleep(2.0)  # both workers up
        states = random_states(60, seed=12)
        served = []
        for state in states:  # a fresh connection each: uvicorn's workers share the socket
            with httpx.Client(base_url=base, timeout=10.0) as client:
                response = client.post("/v1/recommend", json={"state": state.tolist()})
            assert response.status_code == 200, response.text
            served.append(response.json()["items"])
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) in (0, -signal.SIGTERM)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    table = open_decisions(log_dir).to_table()
    assert table.num_rows == len(states)
    ids = table.column("episode_id").to_pylist()
    assert len(set(ids)) == len(ids)  # request ids unique across the workers
    logged = sorted(zip([tuple(np.round(s, 5)) for s in table.column("state").to_pylist()],
                        table.column("slate_ids").to_pylist(), strict=True))
    want = sorted(zip([tuple(np.round(s, 5)) for s in states.tolist()], served, strict=True))
    assert logged == want
