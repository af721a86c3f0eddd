"""Operations: /metrics (Prometheus text), /readyz, ONNX graph metadata, progress lines
when stdout is not a terminal, and pipelines streaming their children's output."""

from __future__ import annotations

import datetime
import json
import re
import signal
import subprocess
import sys
import time

import httpx
import pytest

pytest.importorskip("torch")

from support.bundles import STATE_DIM, make_tiny_bundle, random_states  # noqa: E402
from support.cli import cli  # noqa: E402
from support.server import free_port, wait_healthy  # noqa: E402

from flair_rec.catalog import synthesize_catalog, write_table  # noqa: E402


def metric(text: str, name: str, **labels: str) -> float:
    """The value of one sample of the exposition ``text`` (labels in any order)."""
    for line in text.splitlines():
        found = re.fullmatch(r"([a-z_]+)(?:\{(.*)\})? (\S+)", line)
        if found and found.group(1) == name and dict(
                re.findall(r'([a-z_]+)="([^"]*)"', found.group(2) or "")) == labels:
            return float(found.group(3))
    raise AssertionError(f"no sample {name}{labels} in\n{text}")


def test_metrics_and_readiness(tmp_path):
    bundle, *_ = make_tiny_bundle(tmp_path / "bundle", m=2)
    port = free_port()
    process = subprocess.Popen(
        [sys.executable, "-m", "flair_rec.cli.main", "serve", str(bundle), "--port", str(port),
         "--log-dir", str(tmp_path / "log"), "--log-flush-seconds", "0.2", "--epsilon", "0.2",
         "--seed", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(base, process)
        ready = httpx.get(f"{base}/readyz")
        assert ready.status_code == 200 and ready.json()["status"] == "ready"
        states = random_states(3, seed=4)
        for state in states:
            assert httpx.post(f"{base}/v1/recommend", json={"state": state.tolist()}
                              ).status_code == 200
        assert httpx.post(f"{base}/v1/recommend", json={"state": [1.0]}).status_code == 422
        httpx.post(f"{base}/v1/recommend", json={"states": states.tolist()})
        time.sleep(0.8)  # a log flush
        response = httpx.get(f"{base}/metrics")
        assert response.headers["content-type"].startswith("text/plain; version=0.0.4")
        text = response.text
    finally:
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=30)
    assert metric(text, "flair_rec_http_requests_total", route="/v1/recommend",
                  status="200") == 4
    assert metric(text, "flair_rec_http_requests_total", route="/v1/recommend",
                  status="422") == 1
    assert metric(text, "flair_rec_http_request_duration_seconds_count",
                  route="/v1/recommend") == 5
    assert metric(text, "flair_rec_http_request_duration_seconds_bucket",
                  route="/v1/recommend", le="+Inf") == 5
    for stage in ("actor", "search", "candidates", "selection", "slate"):
        assert metric(text, "flair_rec_recommend_stage_seconds_count", stage=stage) == 4
    assert metric(text, "flair_rec_recommended_slates_total") == 6
    assert metric(text, "flair_rec_log_rows_total", log="decision", outcome="logged") == 6
    assert metric(text, "flair_rec_log_rows_total", log="decision", outcome="dropped") == 0
    manifest = httpx.Response(200, content=(bundle / "manifest.json").read_bytes()).json()
    assert f'model_version="{manifest["policy_version"]}"' in text
    # every sample line is NAME{labels} VALUE or NAME VALUE; HELP/TYPE comments otherwise
    for line in text.splitlines():
        assert line.startswith("# ") or re.fullmatch(r"[a-z_]+(\{[^}]*\})? \S+", line), line


def test_onnx_graphs_carry_their_metadata(tmp_path):
    import onnxruntime as ort

    bundle, *_ = make_tiny_bundle(tmp_path / "bundle", m=2, k=4)
    for name, graph in (("actor.onnx", "actor"), ("selection.onnx", "selection")):
        meta = ort.InferenceSession(str(bundle / name),
                                    providers=["CPUExecutionProvider"]).get_modelmeta()
        props = meta.custom_metadata_map
        assert meta.producer_name == "flair-rec" and "flair-rec" in meta.description
        assert props["flair_rec.graph"] == graph and props["flair_rec.k"] == "4"
        assert meta.graph_name == f"flair_rec_{graph}"
        exported = datetime.datetime.fromisoformat(props["flair_rec.exported_at"])
        assert meta.version == int(exported.timestamp()) > 0  # ONNX model_version
        assert props["flair_rec.state_dim"] == str(STATE_DIM) and props["flair_rec.m"] == "2"
        assert props["flair_rec.run_id"] == "test-run"
        assert json.loads(props["flair_rec.normalization"]) == {}  # tiny bundles: none


@pytest.mark.parametrize("logged", [1], indirect=True)
def test_progress_lines_when_stdout_is_not_a_terminal(tmp_path, logged):
    root, bundle = logged["root"], logged["bundle"]
    fast = {"FLAIR_REC_PROGRESS_SECONDS": "0"}
    done = cli("evaluate", "--logs", root / "log", "--policy", bundle, "--estimators", "ips",
               "--batch-size", "64", env=fast)
    assert done.returncode == 0, done.stderr
    assert re.search(r"evaluate \(scan pass\): \d+/\d+ decisions \(100%\)", done.stderr)
    assert re.search(r"evaluate \(estimate pass\): \d+/\d+ decisions", done.stderr)
    catalog = tmp_path / "items.parquet"
    write_table(synthesize_catalog(120, 6, seed=0), catalog)
    done = cli("train", "--catalog", catalog, "--steps", "160", "--out", tmp_path / "run",
               "--set", "num_envs=4", "--set", "warmup_steps=64", "--set", "eval_every=0",
               "--set", "eval_episodes=4", "--set", "eval_envs=4", "--set",
               "reference_episodes=4", "--set", "buffer_size=2000", "--set",
               "agent.batch_size=32", "--set", "diagnostics=false", env=fast)
    assert done.returncode == 0, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.startswith("train flair")]
    assert lines and "160/160 env steps (100%)" in lines[-1], done.stderr
    assert "steps/s" in lines[-1]
    done = cli("export", tmp_path / "run", "--out", tmp_path / "b", env=fast)
    assert done.returncode == 0 and "export: onnxruntime vs torch parity" in done.stderr
    done = cli("collect", tmp_path / "b", "--catalog", catalog, "--episodes", "6", "--num-envs",
               "2", "--out", tmp_path / "c", env=fast)
    assert done.returncode == 0 and "collect: 6/6 episodes (100%)" in done.stderr, done.stderr
    done = cli("catalog", "index", catalog, "--out", tmp_path / "index", env=fast)
    assert done.returncode == 0 and "catalog index: flat index built" in done.stderr


def test_pipeline_streams_its_children(tmp_path):
    from flair_rec.pipelines.commands import run_flair_rec

    seen: list[str] = []
    result = run_flair_rec(["catalog", "synth", "--items", "50", "--dim", "4", "--out",
                            str(tmp_path / "items.parquet")], stream=seen.append,
                           log_file=tmp_path / "command.log")
    assert result.returncode == 0 and any(line.startswith("wrote ") for line in seen)
    assert seen[0] in (tmp_path / "command.log").read_text()
