"""Serving a live catalog: a bundle updated and reloaded under load, on 127.0.0.1.

A real ``flair-rec serve`` process answers a stream of requests from several client
threads while the bundle is updated in place (``bundle update``) and reloaded
(``POST /v1/admin/reload``). No request may fail, every answer must be exactly what its
stated ``index_version`` serves (never a mix of two versions), retired items are never
served once the new version answers, and the decision log carries the version of each row.
"""

from __future__ import annotations

import json
import shutil
import threading
import time

import httpx
import numpy as np
import pytest

pytest.importorskip("torch")

from support.bundles import make_tiny_bundle, random_states  # noqa: E402
from support.catalogs import write_ids, write_items  # noqa: E402
from support.server import free_port, start_server, wait_healthy  # noqa: E402

from flair_rec.bundle_update import update_bundle  # noqa: E402
from flair_rec.logs import open_decisions  # noqa: E402
from flair_rec.serving import Recommender, create_app, read_manifest  # noqa: E402


def test_reload_under_load(tmp_path):
    bundle, _, _, ids, _ = make_tiny_bundle(tmp_path / "bundle", num_items=300, m=2)
    shutil.copytree(bundle, tmp_path / "v1")  # the old version, to check answers against
    v1 = read_manifest(bundle).index_version
    retired = ids[:60]
    new_ids = np.arange(5000, 5060)
    # new items right where the actor looks (copies of served items, slightly moved)
    new_reps = Recommender(bundle).representations[60:120] + np.float32(1e-3)
    port, log_dir = free_port(), tmp_path / "log"
    process = start_server(bundle, "--port", port, "--log-dir", log_dir,
                           "--log-flush-seconds", 0.2)
    base = f"http://127.0.0.1:{port}"
    answers: list[tuple[float, list[float], dict]] = []  # (sent at, state, body)
    failures: list[str] = []
    stop = threading.Event()

    def load(seed: int) -> None:
        states = random_states(200, seed=seed)
        with httpx.Client(base_url=base, timeout=30.0) as client:
            i = 0
            while not stop.is_set():
                state = states[i % len(states)].tolist()
                sent = time.monotonic()
                try:
                    response = client.post("/v1/recommend", json={"state": state})
                except httpx.HTTPError as exc:
                    failures.append(repr(exc))
                    continue
                if response.status_code != 200:
                    failures.append(f"{response.status_code} {response.text}")
                else:
                    answers.append((sent, state, response.json()))
                i += 1

    try:
        wait_healthy(base, process)
        threads = [threading.Thread(target=load, args=(seed,)) for seed in range(4)]
        for thread in threads:
            thread.start()
        time.sleep(1.0)
        update_bundle(bundle, add=write_items(tmp_path / "new.parquet", new_ids, new_reps),
                      retire=write_ids(tmp_path / "retire.txt", retired))
        v2 = read_manifest(bundle).index_version
        assert v2 != v1
        time.sleep(0.5)  # still v1: the server has not been told
        reply = httpx.post(f"{base}/v1/admin/reload", timeout=60.0)
        reloaded_at = time.monotonic()
        assert reply.status_code == 200, reply.text
        assert reply.json()["index_version"] == v2
        assert reply.json()["previous_index_version"] == v1
        time.sleep(1.5)
        # a bundle that cannot be served is refused; the current version goes on
        broken = tmp_path / "broken"
        shutil.copytree(bundle, broken)
        (broken / "item_ids.npy").write_bytes(b"garbage")
        refused = httpx.post(f"{base}/v1/admin/reload", json={"bundle": str(broken)},
                             timeout=60.0)
        assert refused.status_code == 409 and "still serving index " + v2 in refused.text
        time.sleep(0.5)
        stop.set()
        for thread in threads:
            thread.join()
        metrics = httpx.get(f"{base}/metrics").text
        info = {line.split('index_version="')[1][:16]: line.rsplit(" ", 1)[1]
                for line in metrics.splitlines() if line.startswith("flair_rec_model_info{")}
        assert info == {v2: "1.0", v1: "0.0"}  # served now / before the reload
        assert 'flair_rec_bundle_reloads_total{outcome="ok"} 1.0' in metrics
        assert 'flair_rec_bundle_reloads_total{outcome="failed"} 1.0' in metrics
        assert httpx.get(f"{base}/healthz").json()["index_version"] == v2
    finally:
        stop.set()
        process.terminate()
        process.wait(timeout=30)

    assert not failures, failures[:3]
    assert len(answers) >= 50
    versions = {body["index_version"] for _, _, body in answers}
    assert versions == {v1, v2}
    # every answer is exactly what its version serves: never half of each
    recommenders = {v1: Recommender(tmp_path / "v1"), v2: Recommender(bundle)}
    for version, rec in recommenders.items():
        rows = [(state, body) for _, state, body in answers if body["index_version"] == version]
        want = rec.recommend(np.asarray([s for s, _ in rows], dtype=np.float32), m=2)
        np.testing.assert_array_equal(np.asarray([b["items"] for _, b in rows]), want.item_ids)
        shown = {i for _, b in rows for i in b["items"] + b["candidates"]}
        assert shown <= set(rec.item_ids.tolist())
        if version == v2:
            assert not shown & set(retired.tolist())
            assert shown & set(new_ids.tolist())  # the added items are recommended
    # requests sent after the reload answered are all on the new version
    assert all(body["index_version"] == v2 for sent, _, body in answers if sent > reloaded_at)
    # the decision log: one row per answer, each with the version that answered it
    table = open_decisions(log_dir).to_table(columns=["request_id", "index_version"])
    logged = dict(zip(table.column("request_id").to_pylist(),
                      table.column("index_version").to_pylist(), strict=True))
    assert len(logged) == len(answers)
    assert all(logged[body["request_id"]] == body["index_version"] for _, _, body in answers)


def test_admin_reload_needs_loopback_or_token_and_watch_reloads(tmp_path):
    from fastapi.testclient import TestClient

    bundle, _, _, ids, _ = make_tiny_bundle(tmp_path / "bundle", num_items=100)
    # TestClient's client address is "testclient": not loopback
    with TestClient(create_app(bundle)) as client:
        denied = client.post("/v1/admin/reload")
        assert denied.status_code == 403 and "loopback" in denied.json()["detail"]
    token = "s3cret-token-of-sixteen"
    with TestClient(create_app(bundle, admin_token=token)) as client:
        assert client.post("/v1/admin/reload").status_code == 401
        wrong = client.post("/v1/admin/reload", headers={"Authorization": "Bearer nope"})
        assert wrong.status_code == 401
        ok = client.post("/v1/admin/reload", headers={"Authorization": f"Bearer {token}"})
        assert ok.status_code == 200 and ok.json()["num_items"] == 100
        bad = client.post("/v1/admin/reload", headers={"Authorization": f"Bearer {token}"},
                          json={"bundle": 3})
        assert bad.status_code == 422
    # --reload-watch: a bundle updated in place is picked up without being told
    with TestClient(create_app(bundle, reload_watch_seconds=0.1)) as client:
        before = client.get("/healthz").json()["index_version"]
        update_bundle(bundle, retire=write_ids(tmp_path / "r.txt", ids[:10]))
        after = read_manifest(bundle).index_version
        deadline = time.monotonic() + 20
        while client.get("/healthz").json()["index_version"] != after:
            assert time.monotonic() < deadline, "the watcher did not reload"
            time.sleep(0.1)
        assert before != after
        assert client.get("/v1/metadata").json()["num_items"] == 90



def test_hostile_reload_bodies_get_one_line_4xx(tmp_path):
    from fastapi.testclient import TestClient
    from support.bundles import ShortSelection, TinyActor

    from flair_rec.export import write_bundle

    bundle, *_ = make_tiny_bundle(tmp_path / "bundle", num_items=60)
    empty = tmp_path / "empty-ids"
    shutil.copytree(bundle, empty)
    (empty / "item_ids.npy").write_bytes(b"")
    short = write_bundle(tmp_path / "short", retrieval=TinyActor(6, 4, 5).eval(),
                         selection=ShortSelection(6, 5).eval(), state_dim=6,
                         item_ids=np.arange(60), representations=np.random.default_rng(0)
                         .random((60, 5), dtype=np.float32), agent="tiny", k=4)
    token = "s3cret-token-of-sixteen"
    auth = {"Authorization": f"Bearer {token}", "content-type": "application/json"}
    cases = [
        (b'{"bundle": ' * 50_000 + b"1" + b"}" * 50_000, 422, "body: expected JSON"),
        ('{"bundle": "%s"}' % ("x" * 10_000), 422, "bundle: a path of 10000 characters"),
        (json.dumps({"bundle": str(bundle) + "\0x"}), 422, "cannot hold a NUL character"),
        (json.dumps({"bundle": str(empty)}), 409, "item_ids.npy: cannot be read as a .npy"),
        (json.dumps({"bundle": str(short)}), 409, "selection.onnx: returns float32 (2, 1)"),
        (json.dumps({"bundle": "/" + "y" * 300}), 409, "cannot be opened (File name too long)"),
    ]
    with TestClient(create_app(bundle, admin_token=token), raise_server_exceptions=False
                    ) as client:
        for body, status, fragment in cases:
            answer = client.post("/v1/admin/reload", content=body, headers=auth)
            detail = answer.json()["detail"]
            assert answer.status_code == status and fragment in detail, (status, detail[:300])
            assert "\n" not in detail and len(detail) <= 1000
        # the served version never changed, and still answers
        assert client.post("/v1/recommend", json={"state": [0.1] * 6}).status_code == 200
        assert 'flair_rec_bundle_reloads_total{outcome="failed"} 3.0' in client.get(
            "/metrics").text
