"""Serving for production: the figures of benchmarks/RESULTS.md "Serving for production".

On the bundles of ``bench_serve`` (synthetic catalog, untrained FLAIR, k = 4, D = 32; HNSW
for 1M items, flat below 50 000), every ratio from one run:

1. ``inprocess``: ``Recommender.recommend`` of one state against a minimal onnxruntime +
   faiss pipeline over the same bundle (actor run, one search of the k queries, selection
   run, argmax), calls interleaved; and ``faiss_threads`` 1 against 2, interleaved.
2. ``profile``: one HTTP request's stages, run in sequence in-process as the server runs
   them (body parsing and validation, the request checks and id mapping, the recommend
   stages, the answer's JSON, the decision-log buffer), p50 of each.
3. ``http``: ``flair-rec serve --workers 2`` under wrk (16 connections, 2 wrk threads, all
   on the same cores): ``/healthz`` and ``/v1/recommend`` of the same server, one after
   the other, for each ``--max-batch`` asked (1 = no micro-batching).

Run: ``python benchmarks/bench_serve_production.py --items 3000`` (needs ``wrk`` on PATH
for part 3). Prints one JSON object.
"""

from __future__ import annotations

import functools
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_serve  # noqa: E402
from script_options import options_parser  # noqa: E402

STATE_DIM = bench_serve.STATE_DIM


def inprocess(bundle: Path, calls: int) -> dict:
    """p50 of ``Recommender.recommend`` (batch 1) and of the minimal pipeline, interleaved."""
    import faiss
    import onnxruntime as ort

    from flair_rec.serving import Recommender
    from flair_rec.threads import onnx_session_options

    rec = Recommender(bundle)  # the defaults: 1 faiss thread, 1 onnxruntime thread
    rec2 = Recommender(bundle, faiss_threads=2)
    options = onnx_session_options(1)
    actor = ort.InferenceSession(str(bundle / "actor.onnx"), options,
                                 providers=["CPUExecutionProvider"])
    selection = ort.InferenceSession(str(bundle / "selection.onnx"), options,
                                     providers=["CPUExecutionProvider"])
    index, reps = rec.index, rec.representations

    def minimal(state: np.ndarray) -> int:
        faiss.omp_set_num_threads(1)
        queries = actor.run(None, {"state": state})[0]
        _, ids = index.search(queries.reshape(-1, queries.shape[-1]), 1)
        items = reps[ids.reshape(1, -1)]  # ids are 0..N-1 here: positions
        scores = selection.run(None, {"state": state, "items": items})[0]
        return int(ids.reshape(-1)[int(np.argmax(scores[0]))])

    states = np.random.default_rng(1).standard_normal((calls, 1, STATE_DIM)).astype(np.float32)
    for state in states[:300]:  # warm-up
        rec.recommend(state, 1)
        rec2.recommend(state, 1)
        minimal(state)
    # Two interleaved loops, not one: after a 2-thread search faiss's OpenMP thread keeps
    # spinning for a while and takes the core from whatever call comes next, so a 2-thread
    # call in the first loop would slow the next 1-thread call and inflate the ratio.
    same = []
    times = dict(zip(("recommender", "minimal"), _interleaved(
        states, lambda state: same.append(int(rec.recommend(state, 1).item_ids[0, 0])),
        lambda state: same.append(minimal(state))), strict=True))
    agree = sum(a == b for a, b in zip(same[::2], same[1::2], strict=True))  # a state's two
    times.update(zip(("recommender_faiss1", "recommender_faiss2"), _interleaved(
        states, lambda state: rec.recommend(state, 1), lambda state: rec2.recommend(state, 1)),
        strict=True))
    p50 = {name: float(np.median(v)) / 1e6 for name, v in times.items()}
    p99 = {name: float(np.percentile(v, 99)) / 1e6 for name, v in times.items()}
    return {"calls": calls, "p50_ms": p50, "p99_ms": p99, "same_item": agree / calls,
            "ratio_p50": p50["recommender"] / p50["minimal"],
            "faiss2_over_faiss1_p50": p50["recommender_faiss2"] / p50["recommender_faiss1"]}


def _interleaved(states: np.ndarray, first, second) -> tuple[list[int], list[int]]:
    """Nanoseconds of ``first(state)`` and ``second(state)`` over ``states``, the two calls
    of a state back to back and who goes first alternating: the second search of the same
    queries finds the index's graph in the cache (at 1M items 177 against 283 us for the
    same search when the minimal pipeline always went second)."""
    clock = time.perf_counter_ns
    times: tuple[list[int], list[int]] = ([], [])
    for i, state in enumerate(states):
        order = (0, 1) if i % 2 == 0 else (1, 0)
        for which in order:
            start = clock()
            (first, second)[which](state)
            times[which].append(clock() - start)
    return times


def profile(bundle: Path, calls: int) -> dict:
    """p50 per stage of one request's path through the server, in-process and in sequence."""
    from pydantic_core import to_json

    from flair_rec.serving.recommender import Recommender
    from flair_rec.serving.schemas import RecommendRequest
    from flair_rec.serving.served_log import decision_log, served_rows
    from flair_rec.serving.state import Served, response

    rec = Recommender(bundle)
    served = Served(rec)
    rng = np.random.default_rng(2)
    bodies = [json.dumps({"state": rng.standard_normal(STATE_DIM).round(5).tolist(),
                          "m": 1, "exclude": [int(i) for i in rng.integers(0, 3000, 4)]}
                         ).encode() for _ in range(calls)]
    stages: dict[str, list[int]] = {name: [] for name in (
        "parse+validate", "checks+id mapping", "actor", "search", "candidates", "selection",
        "slate+ids", "answer JSON", "log buffer")}
    clock = time.perf_counter_ns
    with tempfile.TemporaryDirectory() as log_dir:
        log = decision_log(Path(log_dir), flush_seconds=3600)
        try:
            for i, body in enumerate(bodies):
                t0 = clock()
                request = RecommendRequest.model_validate_json(body)
                states = np.asarray([request.state], dtype=np.float32)
                t1 = clock()
                checked = rec.request(states, request.m, request.exclude)
                t2 = clock()
                out = rec.recommend_many([checked])[0]
                t3 = clock()
                answer = to_json(response(out, False, [f"0123456789abcdef-{i + 1}"], "p", "i"))
                t4 = clock()
                log.add(functools.partial(
                    served_rows, states=states, rec=out,
                    request_ids=[f"0123456789abcdef-{i + 1}"], user_id=None, session_id=None,
                    served=served, request_number=i + 1), 1)
                t5 = clock()
                assert answer
                stages["parse+validate"].append(t1 - t0)
                stages["checks+id mapping"].append(t2 - t1)
                for name, seconds in rec.last_timings.items():
                    stages["slate+ids" if name == "slate" else name].append(int(seconds * 1e9))
                stages["answer JSON"].append(t4 - t3)
                stages["log buffer"].append(t5 - t4)
                if i % 1000 == 999:
                    log.rows.clear()  # what a flush takes off the request path
        finally:
            log.rows.clear()
            log.close()
    p50 = {name: float(np.median(v[200:])) / 1e3 for name, v in stages.items()}  # µs
    return {"calls": calls, "p50_us": p50, "sum_us": sum(p50.values())}


WRK_SCRIPT = """
wrk.method = "POST"
wrk.headers["Content-Type"] = "application/json"
bodies = {}
counter = 0
function init(args)
  for line in io.lines(args[1]) do bodies[#bodies + 1] = line end
end
function request()
  counter = counter + 1
  return wrk.format(nil, nil, nil, bodies[(counter % #bodies) + 1])
end
"""


def _tree_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` and its living descendants."""
    import psutil

    root = psutil.Process(pid)
    total = 0.0
    for proc in (root, *root.children(recursive=True)):
        try:
            times = proc.cpu_times()
        except psutil.NoSuchProcess:
            continue
        total += times.user + times.system
    return total


def _wrk(url: str, seconds: float, connections: int, script: Path | None = None,
         bodies: Path | None = None, server_pid: int | None = None) -> dict:
    """wrk's rate and latency; with ``server_pid``, also the server's CPU time per answer
    (all its processes), a figure the other jobs on the machine do not inflate."""
    before = _tree_cpu_s(server_pid) if server_pid is not None else 0.0
    command = ["wrk", "-t2", f"-c{connections}", f"-d{seconds:g}s", "--latency", url]
    if script is not None:
        command[1:1] = ["-s", str(script)]
        command += ["--", str(bodies)]
    out = subprocess.run(command, capture_output=True, text=True, timeout=seconds + 60).stdout
    rate = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))

    def ms(label: str) -> float:
        value, unit = re.search(rf"{label}\s+([\d.]+)(us|ms|s)", out).groups()
        return float(value) * {"us": 1e-3, "ms": 1.0, "s": 1e3}[unit]

    errors = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    result = {"requests_per_s": rate, "p50_ms": ms("50%"), "p99_ms": ms("99%"),
              "non_2xx": int(errors.group(1)) if errors else 0, "command": " ".join(command)}
    if server_pid is not None:
        answered = int(re.search(r"(\d+) requests in", out).group(1))
        result["server_cpu_us_per_request"] = (
            (_tree_cpu_s(server_pid) - before) / max(answered, 1) * 1e6)
    return result


def http(bundle: Path, *, seconds: float, connections: int, workers: int,
         max_batches: list[int]) -> list[dict]:
    """Per ``--max-batch``: a fresh server, wrk on /healthz then /v1/recommend."""
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        script, bodies = Path(tmp) / "post.lua", Path(tmp) / "bodies.txt"
        script.write_text(WRK_SCRIPT)
        rng = np.random.default_rng(2)
        bodies.write_text("\n".join(json.dumps({"state": rng.standard_normal(STATE_DIM).round(
            5).tolist(), "m": 1}) for _ in range(4096)) + "\n")
        for max_batch in max_batches:
            port = bench_serve._free_port()
            command = [sys.executable, "-m", "flair_rec.cli.main", "serve", str(bundle),
                       "--port", str(port), "--workers", str(workers), "--max-batch",
                       str(max_batch)]
            server = subprocess.Popen(command, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.PIPE)
            base = f"http://127.0.0.1:{port}"
            try:
                if not bench_serve.wait_ready(base, server, timeout=180, poll=0.3):
                    raise RuntimeError(f"server did not start: {server.stderr.read()}")
                time.sleep(3.0 if workers > 1 else 1.0)  # every worker loaded
                _wrk(f"{base}/v1/recommend", 3, connections, script, bodies)  # warm-up
                health = _wrk(f"{base}/healthz", seconds, connections, server_pid=server.pid)
                recommend = _wrk(f"{base}/v1/recommend", seconds, connections, script, bodies,
                                 server_pid=server.pid)
                results.append({"max_batch": max_batch, "healthz": health,
                                "recommend": recommend, "load_before": os.getloadavg()[0],
                                "share_of_healthz": recommend["requests_per_s"]
                                / health["requests_per_s"],
                                "cpu_share_of_healthz": health["server_cpu_us_per_request"]
                                / recommend["server_cpu_us_per_request"]})
            finally:
                server.terminate()
                server.wait(timeout=60)
    return results


def main() -> None:
    parser = options_parser(__doc__, items=3000, calls=5000, seconds=15.0, connections=16,
                            workers=2)
    parser.add_argument("--max-batch", default="64,1", help="comma-separated")
    parser.add_argument("--parts", default="inprocess,profile,http")
    parser.add_argument("--work-dir", type=Path, default=Path("bench-output/serve"))
    args = parser.parse_args()
    bundle = bench_serve.build_bundle(args.work_dir, items=args.items, dim=32, k=4)
    parts = args.parts.split(",")
    out: dict = {"items": args.items, "bundle": bundle.name, "cpus": os.cpu_count(),
                 "load_at_start": os.getloadavg()}
    if "inprocess" in parts:
        out["inprocess"] = inprocess(bundle, args.calls)
    if "profile" in parts:
        out["profile"] = profile(bundle, args.calls)
    if "http" in parts:
        out["http"] = http(bundle, seconds=args.seconds, connections=args.connections,
                           workers=args.workers,
                           max_batches=[int(v) for v in args.max_batch.split(",")])
    out["load_at_end"] = os.getloadavg()
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
