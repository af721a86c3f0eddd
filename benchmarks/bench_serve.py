"""Serving benchmark: in-process ``Recommender.recommend`` latency and HTTP throughput.

Setup: a synthetic catalog of ``items`` (``synthesize_catalog``, D = 32, min-max
normalised), an HNSW index over it as in the retrieval benchmark (M = 32,
efConstruction = 80, efSearch = 16), and an untrained-but-exportable FLAIR agent
(k = 4 cascaded actors of ``AgentConfig``'s default width, or ``actor_hidden``,
with the DeepSet list encoder, Table 1 selection sizes, state dim 32) exported to a
bundle with ``flair_rec.export.write_bundle``. The index and the bundles are
cached in ``work_dir``.

1. Latency: one user per call (batch 1), m = 1, onnxruntime 1 intra-op thread,
   faiss at ``Recommender``'s default (1 thread);
   ``requests`` timed calls after a warm-up, and the p50 of each stage (actor,
   search, selection, the rest) run in sequence.
2. HTTP: ``flair-rec serve`` with ``workers`` processes in a subprocess on
   127.0.0.1, a bare asyncio (uvloop) keep-alive HTTP/1.1 load client with
   ``concurrency`` requests in flight (default 16: a closed loop's latency is
   in-flight / throughput, so 32 in flight could not show p99 <= 20 ms below
   1 600 requests/s) for ``duration`` seconds (client and server share the
   machine), then requests/s, latency p50/p99, errors and the server's memory
   (RSS, every process) before and after.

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

from flair_rec.utils import atomic_path, atomic_write_json

STATE_DIM = 32
# HNSW as in the retrieval benchmark; efSearch 16 is where it meets its latency target
# at recall@1 0.99 (benchmarks/RESULTS.md "Retrieval").
HNSW_M, HNSW_EF_CONSTRUCTION, HNSW_EF_SEARCH = 32, 80, 16


def build_bundle(work_dir: Path, *, items: int, dim: int, k: int,
                 actor_hidden: tuple[int, ...] | None = None) -> Path:
    """The synthetic 1M-item HNSW bundle (reused when its settings match).

    The catalog is ``synthesize_catalog`` (a category / sub-category mixture, min-max
    normalised to [0,1]^D, as ``flair-rec catalog synth`` writes it), indexed as the
    retrieval benchmark does (HNSW M 32, efConstruction 80); the index is cached on its
    own, so bundles with other actors reuse it. ``actor_hidden`` defaults to
    ``AgentConfig``'s.
    """
    import faiss

    from flair_rec.agents import AgentConfig

    config = AgentConfig(k=k) if actor_hidden is None else AgentConfig(
        k=k, actor_hidden=tuple(actor_hidden))
    widths = "x".join(str(h) for h in config.actor_hidden)
    bundle = work_dir / f"bundle-synth-{items}-{dim}-{k}-actor{widths}"
    if (bundle / "manifest.json").is_file():
        return bundle
    import torch

    from flair_rec.agents import EnvSpec, make_agent
    from flair_rec.catalog import ItemCatalog, ItemIndex, synthesize_catalog
    from flair_rec.export import write_bundle

    torch.set_num_threads(2)
    t0 = time.perf_counter()
    catalog = ItemCatalog.from_table(synthesize_catalog(items, dim, seed=0))
    reps = catalog.representations
    index_file = work_dir / (f"hnsw-synth-{items}-{dim}-M{HNSW_M}-"
                             f"efc{HNSW_EF_CONSTRUCTION}.faiss")
    if index_file.is_file():
        index = faiss.read_index(str(index_file))
    else:
        index = ItemIndex.build(reps, item_ids=catalog.item_ids, kind="hnsw", M=HNSW_M,
                                efConstruction=HNSW_EF_CONSTRUCTION,
                                efSearch=HNSW_EF_SEARCH).index
        print(f"HNSW index over {items} x {dim}: {time.perf_counter() - t0:.1f} s", flush=True)
        with atomic_path(index_file) as tmp:
            faiss.write_index(index, str(tmp))
    # The agent only needs the representations for its query bounds: a sample with the
    # same [0,1] range keeps its own (unused) flat index cheap.
    spec = EnvSpec(obs_shape=(STATE_DIM,), discrete=True, representations=reps[:1000],
                   action_dim=dim)
    agent = make_agent("flair", spec=spec, config=config, seed=0)
    write_bundle(bundle, retrieval=agent.retrieval_module(), selection=agent.selection_module(),
                 state_dim=STATE_DIM, item_ids=catalog.item_ids, representations=reps,
                 agent="flair", k=k, m=1, index=index, run="synthetic (bench_serve)",
                 run_id="bench", normalization=catalog.normalizer.to_dict())
    print(f"bundle {bundle}: {time.perf_counter() - t0:.1f} s", flush=True)
    return bundle


def measure_latency(bundle: Path, requests: int) -> dict:
    """In-process ``recommend`` latency of one state (p50/p99/mean ms) and of a 256 batch."""
    from flair_rec.serving import Recommender

    rec = Recommender(bundle, intra_op_threads=1)  # faiss: 1 thread, the default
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
    stages = _stage_latency(rec, states[: min(requests, 5000)])
    batch = states[:256]
    start = time.perf_counter()
    for _ in range(20):
        rec.recommend(batch, 1)
    batch_ms = (time.perf_counter() - start) / 20 * 1e3
    return {"p50_ms": float(np.percentile(times, 50)), "p99_ms": float(np.percentile(times, 99)),
            "mean_ms": float(times.mean()), "calls": requests,
            "batch256_ms": batch_ms, "batch256_states_per_s": 256 / batch_ms * 1e3,
            "stages_p50_ms": stages}


def _stage_latency(rec, states: np.ndarray) -> dict:
    """p50 of each stage of ``recommend`` for one user, run in sequence as ``recommend`` does
    (so each stage sees the caches the previous one left): actor graph, faiss search of the
    q queries, selection graph; then a whole ``recommend`` of *another* state (the same
    state would find its search path cached)."""
    times = {"actor": [], "search": [], "selection": [], "whole": []}
    count = len(states)
    for i in range(len(states)):
        state = states[i: i + 1]
        t0 = time.perf_counter_ns()
        queries = rec._actor.run([rec._actor_output], {rec._actor_input: state})[0]
        t1 = time.perf_counter_ns()
        _, ids = rec.index.search(queries.reshape(-1, rec.dim), rec.neighbours_per_query)
        t2 = time.perf_counter_ns()
        items = rec.representations[rec.positions(np.maximum(ids.reshape(1, -1), 0))]
        t3 = time.perf_counter_ns()
        rec._selection.run([rec._sel_output], {rec._sel_state: state, rec._sel_items: items})
        t4 = time.perf_counter_ns()
        other = (i + count // 2) % count
        rec.recommend(states[other: other + 1], 1)
        t5 = time.perf_counter_ns()
        times["actor"].append(t1 - t0)
        times["search"].append(t2 - t1)
        times["selection"].append(t4 - t3)
        times["whole"].append(t5 - t4)
    p50 = {name: float(np.median(values)) / 1e6 for name, values in times.items()}
    p50["rest"] = max(0.0, p50["whole"] - p50["actor"] - p50["search"] - p50["selection"])
    return p50


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_ready(base: str, server: subprocess.Popen, *, timeout: float, path: str = "/readyz",
               request_timeout: float = 1.0, poll: float = 0.2) -> bool:
    """Ask ``base + path`` every ``poll`` seconds until it answers 200 (True), or until
    ``server`` has exited or ``timeout`` seconds have passed (False)."""
    import httpx

    deadline = time.monotonic() + timeout
    while True:
        try:
            if httpx.get(f"{base}{path}", timeout=request_timeout).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        if server.poll() is not None or time.monotonic() > deadline:
            return False
        time.sleep(poll)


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


class _Connection(asyncio.Protocol):
    """One keep-alive HTTP/1.1 connection of the load client: send, await the reply, repeat.

    A bare protocol (prepared request bytes, only the status line and Content-Length are
    parsed) so the client, which shares the machine's cores with the server, costs tens of
    microseconds per request rather than an HTTP library's few hundred.
    """

    def __init__(self, requests: list[bytes], offset: int, stride: int, deadline: float,
                 latencies: list[float], statuses: dict[int, int], done: asyncio.Future) -> None:
        self.requests, self.next, self.stride = requests, offset, stride
        self.deadline, self.latencies, self.statuses, self.done = (deadline, latencies,
                                                                   statuses, done)
        self.buffer = bytearray()
        self.sent_at = 0.0

    def connection_made(self, transport) -> None:
        self.transport = transport
        self._send()

    def _send(self) -> None:
        if time.perf_counter() >= self.deadline:
            self.transport.close()
            return
        self.sent_at = time.perf_counter()
        self.transport.write(self.requests[self.next % len(self.requests)])
        self.next += self.stride

    def data_received(self, data: bytes) -> None:
        self.buffer += data
        end = self.buffer.find(b"\r\n\r\n")
        if end < 0:
            return
        head = bytes(self.buffer[:end]).lower()
        at = head.find(b"content-length:")
        length = int(head[at + 15: head.find(b"\r\n", at) if head.find(b"\r\n", at) > 0
                          else len(head)]) if at >= 0 else 0
        if len(self.buffer) < end + 4 + length:
            return
        status = int(head[9:12])
        self.statuses[status] = self.statuses.get(status, 0) + 1
        self.latencies.append(time.perf_counter() - self.sent_at)
        del self.buffer[: end + 4 + length]
        self._send()

    def connection_lost(self, exc) -> None:
        if not self.done.done():
            self.done.set_result(exc)


async def _load(host: str, port: int, path: str, bodies: list[bytes], duration: float,
                concurrency: int) -> dict:
    """Closed-loop load: ``concurrency`` connections, each sends its next request when the
    previous one is answered, for ``duration`` seconds."""
    loop = asyncio.get_running_loop()
    requests = [(f"POST {path} HTTP/1.1\r\nHost: {host}:{port}\r\n"
                 f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n"
                 ).encode() + body for body in bodies]
    latencies: list[float] = []
    statuses: dict[int, int] = {}
    start = time.perf_counter()
    deadline = start + duration
    waits = []
    for i in range(concurrency):
        done = loop.create_future()
        await loop.create_connection(
            lambda i=i, done=done: _Connection(requests, i, concurrency, deadline, latencies,
                                               statuses, done), host, port)
        waits.append(done)
    lost = await asyncio.gather(*waits)
    elapsed = time.perf_counter() - start
    errors = sum(count for status, count in statuses.items() if status != 200)
    errors += sum(exc is not None for exc in lost)  # connections that broke
    lat = np.asarray(latencies) * 1e3
    return {"requests": len(latencies), "seconds": elapsed,
            "requests_per_s": len(latencies) / elapsed, "errors": errors,
            "statuses": {str(k): v for k, v in statuses.items()},
            "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99))}


def _run_load(*args) -> dict:
    try:
        import uvloop

        return uvloop.run(_load(*args))
    except ImportError:  # pragma: no cover - uvloop comes with uvicorn[standard]
        return asyncio.run(_load(*args))


def measure_http(bundle: Path, *, duration: float, concurrency: int, workers: int) -> dict:
    """``flair-rec serve`` in a subprocess under ``concurrency`` requests in flight."""
    port = _free_port()
    command = [sys.executable, "-c", "from flair_rec.cli.main import main; main()", "serve",
               str(bundle), "--port", str(port), "--workers", str(workers)]
    server = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        if not wait_ready(f"http://127.0.0.1:{port}", server, timeout=120, path="/healthz"):
            if server.poll() is not None:
                raise RuntimeError(f"server exited: {server.stderr.read().decode()}")
            raise RuntimeError("server did not start")
        time.sleep(1.0 if workers == 1 else 3.0)  # let every worker finish loading
        rng = np.random.default_rng(2)
        bodies = [json.dumps({"state": rng.standard_normal(STATE_DIM).round(5).tolist(),
                              "m": 1}).encode() for _ in range(4096)]
        rss_before = _rss_mib(server.pid)
        _run_load("127.0.0.1", port, "/v1/recommend", bodies, 3.0, concurrency)  # warm-up
        result = _run_load("127.0.0.1", port, "/v1/recommend", bodies, duration, concurrency)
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
         duration: float = 60.0, concurrency: int = 16, workers: int = 2,
         actor_hidden: tuple[int, ...] | None = None,
         work_dir: Path = Path("bench-output/serve")) -> dict:
    """Both measurements, printed and written to ``work_dir/results.json``."""
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    bundle = build_bundle(work_dir, items=items, dim=dim, k=k, actor_hidden=actor_hidden)
    results: dict = {"setup": {"items": items, "dim": dim, "k": k, "m": 1,
                               "latency_faiss_threads": 1,
                               "bundle": bundle.name,
                               "catalog": "synthesize_catalog (minmax)",
                               "index": f"HNSW M={HNSW_M} efConstruction={HNSW_EF_CONSTRUCTION} "
                                        f"efSearch={HNSW_EF_SEARCH}", "agent": "flair (untrained)",
                               "cpus": os.cpu_count()}}
    latency = measure_latency(bundle, requests)
    results["latency"] = latency
    print(f"recommend, 1 user, {items} items HNSW, D={dim}, k={k}, m=1: "
          f"p50 {latency['p50_ms']:.3f} ms, p99 {latency['p99_ms']:.3f} ms, "
          f"mean {latency['mean_ms']:.3f} ms over {requests} calls; batch of 256: "
          f"{latency['batch256_ms']:.2f} ms ({latency['batch256_states_per_s']:.0f} states/s)",
          flush=True)
    print("stage p50 (ms): " + ", ".join(f"{name} {value:.3f}" for name, value
                                          in latency["stages_p50_ms"].items()), flush=True)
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
