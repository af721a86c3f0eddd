"""Serving benchmark: in-process ``Recommender.recommend`` latency and HTTP throughput.

Setup: a synthetic catalog of ``items`` uniform [0,1]^D representations (D = 32),
an HNSW index over it (M = 32, efConstruction = 40, efSearch = 32), and an
untrained-but-exportable FLAIR agent (k = 4 cascaded actors with the DeepSet
list encoder, Table 1 sizes, state dim 32) exported to a bundle with
``flair_rec.export.write_bundle``. The bundle is cached in ``work_dir``.

1. Latency: one user per call (batch 1), m = 1, onnxruntime 1 intra-op thread,
   faiss 1 thread; ``requests`` timed calls after a warm-up.
2. HTTP: ``flair-rec serve`` in a subprocess on 127.0.0.1, an asyncio aiohttp
   load client with ``concurrency`` requests in flight for ``duration`` seconds
   (client and server share the machine), then requests/s, latency p50/p99,
   errors and the server's memory (RSS) before and after.

Run: ``flair-rec bench serve`` (defaults above). Writes ``work_dir/results.json``.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from flair_rec.utils import atomic_write_json

STATE_DIM = 32


def build_bundle(work_dir: Path, *, items: int, dim: int, k: int) -> Path:
    """The synthetic 1M-item HNSW bundle (reused when its settings match)."""
    bundle = work_dir / f"bundle-{items}-{dim}-{k}"
    if (bundle / "manifest.json").is_file():
        return bundle
    import faiss
    import torch

    from flair_rec.agents import AgentConfig, EnvSpec, make_agent
    from flair_rec.export import write_bundle

    torch.set_num_threads(2)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    reps = rng.random((items, dim), dtype=np.float32)
    item_ids = np.arange(items, dtype=np.int64)
    faiss.omp_set_num_threads(os.cpu_count() or 1)
    inner = faiss.IndexHNSWFlat(dim, 32)
    inner.hnsw.efConstruction = 40
    inner.hnsw.efSearch = 32
    index = faiss.IndexIDMap2(inner)
    index.add_with_ids(reps, item_ids)
    print(f"HNSW index over {items} x {dim}: {time.perf_counter() - t0:.1f} s", flush=True)
    # The agent only needs the representations for its query bounds: a small sample with
    # the same [0,1] range keeps its own (unused) flat index cheap.
    spec = EnvSpec(obs_shape=(STATE_DIM,), discrete=True, representations=reps[:1000],
                   action_dim=dim)
    agent = make_agent("flair", spec=spec, config=AgentConfig(k=k), seed=0)
    write_bundle(bundle, retrieval=agent.retrieval_module(), selection=agent.selection_module(),
                 state_dim=STATE_DIM, item_ids=item_ids, representations=reps, agent="flair",
                 k=k, m=1, index=index, run="synthetic (bench_serve)", run_id="bench")
    print(f"bundle {bundle}: {time.perf_counter() - t0:.1f} s", flush=True)
    return bundle


def measure_latency(bundle: Path, requests: int) -> dict:
    """In-process ``recommend`` latency of one state (p50/p99/mean ms) and of a 256 batch."""
    from flair_rec.serving import Recommender

    rec = Recommender(bundle, intra_op_threads=1, faiss_threads=1)
    rng = np.random.default_rng(1)
    states = rng.standard_normal((requests, STATE_DIM)).astype(np.float32)
    for state in states[:500]:  # warm-up
        rec.recommend(state[None], 1)
    times = np.empty(requests)
    for i in range(requests):
        start = time.perf_counter_ns()
        rec.recommend(states[i: i + 1], 1)
        times[i] = time.perf_counter_ns() - start
    times /= 1e6  # ms
    batch = states[:256]
    start = time.perf_counter()
    for _ in range(20):
        rec.recommend(batch, 1)
    batch_ms = (time.perf_counter() - start) / 20 * 1e3
    return {"p50_ms": float(np.percentile(times, 50)), "p99_ms": float(np.percentile(times, 99)),
            "mean_ms": float(times.mean()), "calls": requests,
            "batch256_ms": batch_ms, "batch256_states_per_s": 256 / batch_ms * 1e3}


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _rss_mib(pid: int) -> float:
    import psutil

    process = psutil.Process(pid)
    total = process.memory_info().rss
    for child in process.children(recursive=True):
        try:
            total += child.memory_info().rss
        except psutil.NoSuchProcess:
            pass
    return total / 2**20


async def _load(url: str, bodies: list[bytes], duration: float, concurrency: int) -> dict:
    """Closed-loop load: ``concurrency`` workers each send the next request when one returns."""
    import aiohttp

    latencies: list[float] = []
    errors = 0
    statuses: dict[int, int] = {}
    deadline = time.perf_counter() + duration
    connector = aiohttp.TCPConnector(limit=concurrency)
    headers = {"content-type": "application/json"}
    async with aiohttp.ClientSession(connector=connector) as session:

        async def worker(offset: int) -> None:
            nonlocal errors
            i = offset
            while time.perf_counter() < deadline:
                body = bodies[i % len(bodies)]
                i += concurrency
                start = time.perf_counter()
                try:
                    async with session.post(url, data=body, headers=headers) as response:
                        await response.read()
                        statuses[response.status] = statuses.get(response.status, 0) + 1
                        if response.status != 200:
                            errors += 1
                except aiohttp.ClientError:
                    errors += 1
                latencies.append(time.perf_counter() - start)

        start = time.perf_counter()
        await asyncio.gather(*(worker(i) for i in range(concurrency)))
        elapsed = time.perf_counter() - start
    lat = np.asarray(latencies) * 1e3
    return {"requests": len(latencies), "seconds": elapsed,
            "requests_per_s": len(latencies) / elapsed, "errors": errors,
            "statuses": {str(k): v for k, v in statuses.items()},
            "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99))}


def measure_http(bundle: Path, *, duration: float, concurrency: int, workers: int) -> dict:
    """``flair-rec serve`` in a subprocess under ``concurrency`` requests in flight."""
    port = _free_port()
    command = [sys.executable, "-c", "from flair_rec.cli.main import main; main()", "serve",
               str(bundle), "--port", str(port), "--workers", str(workers)]
    server = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        import httpx

        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 120
        while True:
            if server.poll() is not None:
                raise RuntimeError(f"server exited: {server.stderr.read().decode()}")
            try:
                if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("server did not start")
            time.sleep(0.2)
        time.sleep(1.0 if workers == 1 else 3.0)  # let every worker finish loading
        rng = np.random.default_rng(2)
        bodies = [json.dumps({"state": rng.standard_normal(STATE_DIM).round(5).tolist(),
                              "m": 1}).encode() for _ in range(4096)]
        rss_before = _rss_mib(server.pid)
        asyncio.run(_load(f"{base}/v1/recommend", bodies, 3.0, concurrency))  # warm-up
        result = asyncio.run(_load(f"{base}/v1/recommend", bodies, duration, concurrency))
        result.update(rss_before_mib=rss_before, rss_after_mib=_rss_mib(server.pid),
                      concurrency=concurrency, workers=workers)
        return result
    finally:
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()


def main(*, items: int = 1_000_000, dim: int = 32, k: int = 4, requests: int = 20_000,
         duration: float = 60.0, concurrency: int = 32, workers: int = 1,
         work_dir: Path = Path("bench-output/serve")) -> dict:
    """Both measurements, printed and written to ``work_dir/results.json``."""
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    bundle = build_bundle(work_dir, items=items, dim=dim, k=k)
    results: dict = {"setup": {"items": items, "dim": dim, "k": k, "m": 1, "index": "HNSW M=32 "
                               "efConstruction=40 efSearch=32", "agent": "flair (untrained)",
                               "cpus": os.cpu_count()}}
    latency = measure_latency(bundle, requests)
    results["latency"] = latency
    print(f"recommend, 1 user, {items} items HNSW, D={dim}, k={k}, m=1: "
          f"p50 {latency['p50_ms']:.3f} ms, p99 {latency['p99_ms']:.3f} ms, "
          f"mean {latency['mean_ms']:.3f} ms over {requests} calls; batch of 256: "
          f"{latency['batch256_ms']:.2f} ms ({latency['batch256_states_per_s']:.0f} states/s)",
          flush=True)
    if duration > 0:
        http = measure_http(bundle, duration=duration, concurrency=concurrency, workers=workers)
        results["http"] = http
        print(f"HTTP {duration:.0f} s, {concurrency} in flight, {workers} worker(s): "
              f"{http['requests_per_s']:.0f} requests/s, p50 {http['p50_ms']:.2f} ms, "
              f"p99 {http['p99_ms']:.2f} ms, {http['errors']} errors of {http['requests']}; "
              f"server RSS {http['rss_before_mib']:.0f} -> {http['rss_after_mib']:.0f} MiB",
              flush=True)
    atomic_write_json(work_dir / "results.json", results)
    return results


if __name__ == "__main__":  # pragma: no cover
    main()
