"""``flair-rec serve`` end to end: a real server process on 127.0.0.1, real HTTP."""

from __future__ import annotations

import math
import re
import signal
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

pytest.importorskip("torch")

from support.bundles import STATE_DIM, make_tiny_bundle, random_states  # noqa: E402
from support.server import free_port, start_server, wait_healthy  # noqa: E402

from flair_rec.logs import open_decisions  # noqa: E402
from flair_rec.serving import Recommender  # noqa: E402


def stop_gracefully(process: subprocess.Popen) -> None:
    """SIGTERM, as a service manager stops the server: uvicorn shuts down gracefully (the
    logs are flushed), then re-raises SIGTERM (exit -15), as servers should."""
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=30) in (0, -signal.SIGTERM)


def kill_if_running(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.kill()
        process.wait()


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("http")
    path, *_ = make_tiny_bundle(root / "bundle", m=1)
    port = free_port()
    log_dir = root / "log"
    process = start_server(path, "--port", port, "--log-dir", log_dir, "--epsilon", 0.1,
                           "--seed", 0)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(base, process)
        yield {"base": base, "process": process, "bundle": path, "log_dir": log_dir,
               "served": []}
    finally:
        kill_if_running(process)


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
    stop_gracefully(served["process"])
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
    process = start_server(path, "--port", port, "--log-dir", log_dir, "--workers", 2)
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
        metrics = httpx.get(f"{base}/metrics").text  # one scrape: both workers' totals
        stop_gracefully(process)
    finally:
        kill_if_running(process)
    table = open_decisions(log_dir).to_table()
    assert table.num_rows == len(states)
    ids = table.column("episode_id").to_pylist()
    assert len(set(ids)) == len(ids)  # request ids unique across the workers
    workers = {request >> 32 for request in ids}  # the process id of the worker that answered
    assert len(workers) == 2, "one worker answered every request"
    assert "flair_rec_recommended_slates_total 60.0" in metrics
    assert 'flair_rec_http_requests_total{route="/v1/recommend",status="200"} 60.0' in metrics
    rss = set(re.findall(r'process_resident_memory_bytes\{pid="(\d+)"\}', metrics))
    assert {str(pid) for pid in workers} | {str(process.pid)} == rss  # workers + supervisor
    assert "flair_rec_workers 2" in metrics
    logged = sorted(zip([tuple(np.round(s, 5)) for s in table.column("state").to_pylist()],
                        table.column("slate_ids").to_pylist(), strict=True))
    want = sorted(zip([tuple(np.round(s, 5)) for s in states.tolist()], served, strict=True))
    assert logged == want


def test_json_types_are_strict_and_unknown_exclude_ids_are_counted(tmp_path):
    from fastapi.testclient import TestClient

    from flair_rec.serving import create_app

    path, *_ = make_tiny_bundle(tmp_path / "bundle", m=1)
    state = [0.1] * STATE_DIM
    with TestClient(create_app(path)) as client:
        for body, where in (({"state": [True] + state[1:]}, "body.state.0"),
                            ({"state": ["0.5"] + state[1:]}, "body.state.0"),
                            ({"state": state, "m": "2"}, "body.m"),
                            ({"state": state, "m": True}, "body.m"),
                            ({"state": state, "m": 2.0}, "body.m")):
            answer = client.post("/v1/recommend", json=body)
            assert answer.status_code == 422 and answer.json()["detail"].startswith(where), (
                body, answer.text)
        out = client.post("/v1/recommend", json={"state": state, "m": 2,
                                                 "exclude": [3, 10_000, 10_001]}).json()
        assert out["excluded_unknown"] == 2 and 3 not in out["items"]
        rows = client.post("/v1/recommend", json={"states": [state, state], "m": 2,
                                                  "exclude": [[10_000], []]}).json()
        assert rows["excluded_unknown"] == [1, 0]
        meta = client.get("/v1/metadata").json()
        assert (meta["faiss_threads"], meta["ort_threads"], meta["strict_exclude"]) == (
            1, 1, False)
        assert meta["max_batch"] >= 1 and 0 <= meta["max_wait_ms"] <= 1
        text = client.get("/metrics").text
        assert "flair_rec_exclude_unknown_ids_total 3.0" in text
    with TestClient(create_app(path, strict_exclude=True)) as client:
        answer = client.post("/v1/recommend", json={"state": state, "exclude": [10_000]})
        assert answer.status_code == 422
        assert answer.json()["detail"] == ("exclude row 0: 10000 is not an item id of this "
                                           "catalog")


def test_micro_batches_answer_as_alone_and_probes_stay_fast(tmp_path):
    # Concurrent clients with their own m and exclude: the server gathers them into shared
    # calls, and every answer (and its log row) is what the bundle gives the request alone.
    import threading

    path, *_ = make_tiny_bundle(tmp_path / "bundle", num_items=300, m=1)
    port, log_dir = free_port(), tmp_path / "log"
    process = start_server(path, "--port", port, "--log-dir", log_dir, "--max-batch", 64,
                           "--max-wait-ms", 1)
    base = f"http://127.0.0.1:{port}"
    asked: list[tuple[dict, dict]] = []
    try:
        wait_healthy(base, process)

        def client_thread(seed: int) -> None:
            rng = np.random.default_rng(seed)
            with httpx.Client(base_url=base, timeout=30.0) as client:
                for i in range(12):
                    body = {"state": rng.standard_normal(STATE_DIM).tolist(),
                            "m": int(1 + (seed + i) % 4)}
                    if i % 3:
                        body["exclude"] = rng.integers(0, 320, 1 + i % 5).tolist()
                    answer = client.post("/v1/recommend", json=body)
                    assert answer.status_code == 200, answer.text
                    asked.append((body, answer.json()))

        threads = [threading.Thread(target=client_thread, args=(seed,)) for seed in range(8)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert len(asked) == 96
        metrics = httpx.get(f"{base}/metrics").text
        alone = float(re.search(r'flair_rec_recommend_batch_requests_bucket\{le="1.0"\} (\S+)',
                                metrics).group(1))
        calls = float(re.search(r"flair_rec_recommend_batch_requests_count (\S+)",
                                metrics).group(1))
        assert alone < calls <= 96  # some calls answered several requests

        # Probes under load: 4 clients send maximum-size requests (1024 states, 262 144
        # neighbours each); /healthz answers while they are computed.
        stop = threading.Event()
        heavy = {"states": np.abs(random_states(1024, seed=3)).tolist(), "m": 4,
                 "exclude": list(range(1000, 1060))}
        heavy_times: list[float] = []

        def heavy_client() -> None:
            with httpx.Client(base_url=base, timeout=60.0) as client:
                while not stop.is_set():
                    start = time.perf_counter()
                    assert client.post("/v1/recommend", json=heavy).status_code == 200
                    heavy_times.append(time.perf_counter() - start)

        loaders = [threading.Thread(target=heavy_client) for _ in range(4)]
        for thread in loaders:
            thread.start()
        probe_times = []
        with httpx.Client(base_url=base, timeout=60.0) as client:
            time.sleep(0.5)
            while len(heavy_times) < 12 or len(probe_times) < 20:
                start = time.perf_counter()
                assert client.get("/healthz").status_code == 200
                probe_times.append(time.perf_counter() - start)
                time.sleep(0.02)
        stop.set()
        for thread in loaders:
            thread.join()
        # recommend work is off the event loop: a probe never waits for a whole recommend
        assert np.median(probe_times) < np.median(heavy_times) / 4, (
            np.median(probe_times), np.median(heavy_times))
        stop_gracefully(process)
    finally:
        kill_if_running(process)
    rec = Recommender(path)
    for body, out in asked:
        want = rec.recommend(np.asarray(body["state"], dtype=np.float32), body["m"],
                             body.get("exclude"))
        assert out["items"] == want.item_ids[0].tolist()
        assert out["candidates"] == want.candidate_ids[0][want.candidate_positions[0] >= 0
                                                          ].tolist()
        assert out["candidate_scores"] == want.candidate_scores[0][
            want.candidate_positions[0] >= 0].astype(np.float64).tolist()
        assert out["excluded_unknown"] == int(want.excluded_unknown[0])
    table = open_decisions(log_dir).to_table(columns=["request_id", "slate_ids",
                                                      "candidate_ids", "candidate_scores"])
    logged = {r["request_id"]: r for r in table.to_pylist()}
    for _, out in asked:
        row = logged[out["request_id"]]
        assert (row["slate_ids"], row["candidate_ids"]) == (out["items"], out["candidates"])
        np.testing.assert_array_equal(np.float32(row["candidate_scores"]),
                                      np.float32(out["candidate_scores"]))
