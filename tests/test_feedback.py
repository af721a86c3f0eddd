"""The production loop closed: serve with exploration on 127.0.0.1 -> requests -> feedback
from a simulated user -> ``flair-rec logs join`` -> ``flair-rec evaluate`` recovers the
simulator's on-policy value of the greedy bundle (docs/feedback.md)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from support.bundles import AffinitySelection, InterestActor  # noqa: E402
from support.cli import cli  # noqa: E402
from support.server import free_port, wait_healthy  # noqa: E402

from flair_rec.envs.recsim import RecSimVectorEnv  # noqa: E402
from flair_rec.export import write_bundle  # noqa: E402
from flair_rec.feedback import join_feedback  # noqa: E402
from flair_rec.logs import FEEDBACK_SCHEMA, DecisionLogWriter, open_decisions  # noqa: E402
from flair_rec.serving import Recommender  # noqa: E402

NUM_ITEMS, DIM, M = 200, 8, 2
DECISIONS, BATCH = 3000, 100




@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A RecSim user model with frozen interests (identity features: the user responds to
    the representations) and a bundle over its items that retrieves and ranks by affinity."""
    root = tmp_path_factory.mktemp("loop")
    env = RecSimVectorEnv(num_envs=1, num_items=NUM_ITEMS, dim=DIM, slate_size=M,
                          freeze_interests=True, complexity="identity", score_scale=3.0,
                          no_click_mass=1.0)
    state_dim = int(env.single_observation_space.shape[0])
    torch.manual_seed(0)
    bundle = write_bundle(root / "bundle", retrieval=InterestActor(DIM, 8),
                          selection=AffinitySelection(), state_dim=state_dim,
                          item_ids=np.asarray(env.item_ids),
                          representations=np.asarray(env.action_representations),
                          agent="tiny", k=8, m=M, index_kind="flat", run_id="loop")
    return {"root": root, "env": env, "bundle": bundle, "state_dim": state_dim}


def test_serve_feedback_join_evaluate_recovers_the_on_policy_value(world):
    root, env, bundle = world["root"], world["env"], world["bundle"]
    model = env.model
    served, feedback_dir = root / "served", root / "feedback"
    port = free_port()
    process = subprocess.Popen(
        [sys.executable, "-m", "flair_rec.cli.main", "serve", str(bundle), "--port", str(port),
         "--log-dir", str(served), "--feedback-dir", str(feedback_dir), "--epsilon", "0.3",
         "--seed", "7"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    rng = np.random.default_rng(3)
    states = rng.uniform(-1, 1, (DECISIONS, world["state_dim"])).astype(np.float32)
    sent = 0
    try:
        wait_healthy(base, process)
        assert httpx.get(f"{base}/readyz").status_code == 200
        client = httpx.Client(base_url=base, timeout=30.0)
        for start in range(0, DECISIONS, BATCH):
            rows = states[start:start + BATCH]
            out = client.post("/v1/recommend", json={"states": rows.tolist(), "m": M,
                                                     "session_id": f"s{start}"}).json()
            slates = np.asarray(out["items"], dtype=np.int64)  # ids are positions here
            probs, _ = model.choice_probabilities(rows, slates)  # (B, M) click probabilities
            u = rng.random(len(rows))
            clicked = (u[:, None] < np.cumsum(probs, axis=1)).argmax(axis=1)
            any_click = u < probs.sum(axis=1)
            events = []
            for b, request_id in enumerate(out["request_id"]):
                clicks = [0] * M
                if any_click[b]:
                    clicks[clicked[b]] = 1
                # a client that reports every click but only some of the non-clicks: the
                # join's "no feedback = no click" rule fills the rest
                if any_click[b] or rng.random() < 0.5:
                    events.append({"request_id": request_id, "clicks": clicks})
            response = client.post("/v1/feedback", json={"feedback": events})
            assert response.status_code == 200, response.text
            sent += len(events)
        # feedback is validated, in one line
        for body, fragment in (
                ({"request_id": "nope", "clicks": [1, 0]}, "is not a request id"),
                ({"request_id": out["request_id"][0], "clicks": [2, 0]}, "less than or equal"),
                ({"request_id": out["request_id"][0]}, "give clicks or reward"),
                ({"request_id": out["request_id"][0], "reward": 1.0, "feedback": []},
                 "either one event")):
            bad = client.post("/v1/feedback", json=body)
            assert bad.status_code == 422 and fragment in bad.json()["detail"], bad.text
    finally:
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=30)

    decisions = open_decisions(served).to_table()
    assert decisions.num_rows == DECISIONS
    assert decisions.column("reward").null_count == DECISIONS  # the server sees no response
    feedback = open_decisions(feedback_dir, schema=FEEDBACK_SCHEMA).to_table()
    assert feedback.num_rows == sent

    joined = root / "joined"
    done = cli("logs", "join", "--decisions", served, "--feedback", feedback_dir, "--out",
               joined)
    assert done.returncode == 0, done.stderr
    summary = json.loads((joined / "_join.json").read_text())
    assert summary["written"] == DECISIONS and summary["with_feedback"] == sent
    assert summary["orphan_feedback"] == 0 and summary["invalid_feedback"] == 0

    done = cli("evaluate", "--logs", joined, "--policy", bundle, "--estimators", "ips,snips",
               "--out", root / "report.json")
    assert done.returncode == 0, done.stderr
    report = json.loads((root / "report.json").read_text())
    # the truth: the greedy bundle's exact expected reward on the served states
    greedy = Recommender(bundle).recommend(states, M).item_ids
    truth = float(model.expected_reward(states, greedy).mean())
    for name in ("ips", "snips"):
        estimate = report["estimates"][name]
        assert estimate["ci_low"] <= truth <= estimate["ci_high"], (name, estimate, truth)
    # the exploring logger earns clearly less than the greedy target (0.93 vs 0.97): the
    # estimates are not the mean logged reward in disguise
    assert truth - report["logged_value"]["value"] > 0.02


def write_log(directory: Path, rows: list[dict], schema=None) -> None:
    with DecisionLogWriter(directory, schema=schema) as writer:
        keys = dict.fromkeys(key for row in rows for key in row)
        columns = {key: [row.get(key) for row in rows] for key in keys}
        writer.write(columns)


def test_join_rules(tmp_path):
    served, feedback = tmp_path / "served", tmp_path / "fb"
    now = 1.7e9
    write_log(served, [
        {"request_id": f"r{i}", "slate_ids": [i, i + 1], "slate_pscore": 0.5,
         "state": [0.0], "timestamp": now + i} for i in range(6)])
    write_log(feedback, [
        {"request_id": "r0", "clicks": [0, 1], "timestamp": now},
        {"request_id": "r1", "reward": 2.5, "timestamp": now},
        {"request_id": "r2", "clicks": [1, 0], "timestamp": now + 1},
        {"request_id": "r2", "clicks": [0, 0], "timestamp": now + 9},   # the later one wins
        {"request_id": "r3", "clicks": [1, 0, 0], "timestamp": now},   # wrong length: invalid
        {"request_id": "zz", "clicks": [1, 0], "timestamp": now},      # no such decision
        {"request_id": None, "reward": 1.0, "timestamp": now},         # invalid
    ], schema=FEEDBACK_SCHEMA)
    summary = join_feedback(served, feedback, tmp_path / "zero", wait_seconds=1.5)
    table = open_decisions(tmp_path / "zero").to_table()
    got = dict(zip(table.column("request_id").to_pylist(), table.column("reward").to_pylist(),
                   strict=True))
    # r4, r5 are pending (within 1.5 s of the newest decision, no feedback): left out
    assert got == {"r0": 1.0, "r1": 2.5, "r2": 0.0, "r3": 0.0}
    clicks = dict(zip(table.column("request_id").to_pylist(),
                      table.column("clicks").to_pylist(), strict=True))
    assert clicks == {"r0": [0, 1], "r1": None, "r2": [0, 0], "r3": [0, 0]}
    assert (summary.pending, summary.duplicate_feedback, summary.orphan_feedback,
            summary.invalid_feedback) == (2, 1, 1, 2)
    dropped = join_feedback(served, feedback, tmp_path / "drop", missing="drop")
    assert set(open_decisions(tmp_path / "drop").to_table().column("request_id").to_pylist()
               ) == {"r0", "r1", "r2"}
    assert dropped.without_feedback == 3
    # pyarrow / pandas read the joined folder as a plain dataset: _join.json is ignored
    import pyarrow.dataset as ds

    assert ds.dataset(tmp_path / "zero", format="parquet").to_table().num_rows == 4
    # served decisions only: a log without request ids is refused in one line
    write_log(tmp_path / "training", [{"slate_ids": [1], "state": [0.0]}])
    done = cli("logs", "join", "--decisions", tmp_path / "training", "--feedback", feedback,
               "--out", tmp_path / "x")
    assert done.returncode == 1 and done.stderr.count("\n") == 1
    assert "decision row 0 has no request_id" in done.stderr


def test_join_refuses_repeated_request_ids_and_mixed_slate_sizes(tmp_path):
    """Before anything is written: a served log holding a copied part (each decision twice)
    was joined into doubled decisions; a log of two slate sizes broke every later reader."""
    import shutil

    now = 1.7e9
    served, feedback = tmp_path / "served", tmp_path / "fb"
    rows = [{"request_id": f"r{i}", "slate_ids": [i, i + 1], "slate_pscore": 0.5,
             "state": [0.0], "timestamp": now + i} for i in range(4)]
    write_log(served, rows)
    write_log(feedback, [{"request_id": "r0", "reward": 1.0, "timestamp": now}],
              schema=FEEDBACK_SCHEMA)
    (served / "_log.json").unlink()  # as a log of an older server: no state file
    shutil.copy(served / "part-00000.parquet", served / "part-00001.parquet")
    done = cli("logs", "join", "--decisions", served, "--feedback", feedback, "--out",
               tmp_path / "out")
    assert done.returncode == 1 and done.stderr.count("\n") == 1, done.stderr
    assert "request_id 'r0' is logged at decision rows 0 and 4" in done.stderr
    assert not (tmp_path / "out").exists()

    mixed = tmp_path / "mixed"
    write_log(mixed, [*rows[:2], {**rows[2], "slate_ids": [7, 8, 9]}])
    done = cli("logs", "join", "--decisions", mixed, "--feedback", feedback, "--out",
               tmp_path / "out")
    assert done.returncode == 1 and done.stderr.count("\n") == 1, done.stderr
    assert "decision row 2 has a slate of 3 items, row 0 one of 2" in done.stderr
    assert not (tmp_path / "out").exists()
