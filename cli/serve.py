"""``flair-rec serve`` (the HTTP app, ``flair_rec.serving.app``) and ``flair-rec bench
serve``. Thin: parse, call ``flair_rec.serving``; never imports torch.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated

import typer

from flair_rec.cli.options import BundleDir
from flair_rec.cli.recommend import parse_ints
from flair_rec.errors import FlairError, UsageError
from flair_rec.serving.batching import MAX_BATCH_DEFAULT, MAX_WAIT_MS_DEFAULT

SERVE_CONFIG_ENV = "FLAIR_REC_SERVE_CONFIG"

# of serve and bench serve (whose defaults differ)
Workers = Annotated[int, typer.Option("--workers", help="Server processes.")]


def serve_command(
    bundle: BundleDir,
    host: Annotated[str, typer.Option("--host", help="Address to bind.")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", help="TCP port.")] = 8000,
    log_dir: Annotated[Path | None, typer.Option(
        "--log-dir", help="Decision log directory: every served slate becomes a row.")] = None,
    workers: Workers = 1,
    epsilon: Annotated[float, typer.Option(
        "--epsilon", help="ε-mixing exploration; exact propensities are logged.")] = 0.0,
    explore_pool: Annotated[str, typer.Option(
        "--explore-pool", help="Pool of exploration draws: catalog | candidates.")] = "catalog",
    seed: Annotated[int | None, typer.Option("--seed", help="Seed of the exploration RNG.")
                    ] = None,
    access_log: Annotated[bool, typer.Option(
        "--access-log/--no-access-log", help="uvicorn's per-request access log.")] = False,
    header_timeout: Annotated[float, typer.Option(
        "--header-timeout", help="Seconds a connection may take to send its request headers "
                                 "(idle and slow-trickle connections are closed).")] = 10.0,
    body_timeout: Annotated[float, typer.Option(
        "--body-timeout", help="Seconds a request may take to send its body (else 408).")
    ] = 10.0,
    log_flush_seconds: Annotated[float, typer.Option(
        "--log-flush-seconds", help="The decision log closes a part this often (a crash "
                                    "loses at most this interval).")] = 1.0,
    feedback_dir: Annotated[Path | None, typer.Option(
        "--feedback-dir", help="Feedback log directory: every POST /v1/feedback event "
                               "becomes a row (join it with flair-rec logs join).")] = None,
    admin_token: Annotated[str | None, typer.Option(
        "--admin-token", envvar="FLAIR_REC_ADMIN_TOKEN",
        help="Bearer token of POST /v1/admin/reload (without one, only loopback clients may "
             "call it). Prefer the environment variable FLAIR_REC_ADMIN_TOKEN.")] = None,
    reload_watch: Annotated[float | None, typer.Option(
        "--reload-watch", help="Every this many seconds, reload the bundle if its "
                               "manifest.json changed (every worker does; for --workers N).")
    ] = None,
    faiss_threads: Annotated[int, typer.Option(
        "--faiss-threads", help="OpenMP threads of each faiss search, per worker (1: a "
                                "request's few queries cost less than waking a pool).")] = 1,
    ort_threads: Annotated[int, typer.Option(
        "--ort-threads", help="onnxruntime intra-op threads of each graph, per worker.")] = 1,
    max_batch: Annotated[int, typer.Option(
        "--max-batch", help="Most states one micro-batch of recommend requests gathers "
                            "(1: each request on its own).")] = MAX_BATCH_DEFAULT,
    max_wait_ms: Annotated[float, typer.Option(
        "--max-wait-ms", help="How long (0..1 ms) a request waits for others to share its "
                              "call (0: only those already waiting).")] = MAX_WAIT_MS_DEFAULT,
    strict_exclude: Annotated[bool, typer.Option(
        "--strict-exclude", help="Refuse (422) exclude ids the catalog does not hold, "
                                 "instead of ignoring and counting them.")] = False,
) -> None:
    """Serve a bundle over HTTP: POST /v1/recommend, POST /v1/feedback, GET /healthz,
    GET /readyz, GET /metrics, GET /v1/metadata, POST /v1/admin/reload."""
    settings = {"bundle_dir": str(bundle), "log_dir": None if log_dir is None else str(log_dir),
                "epsilon": epsilon, "explore_pool": explore_pool, "seed": seed,
                "faiss_threads": faiss_threads, "ort_threads": ort_threads,
                "max_batch": max_batch, "max_wait_ms": max_wait_ms,
                "strict_exclude": strict_exclude,
                "body_timeout": body_timeout, "log_flush_seconds": log_flush_seconds,
                "feedback_dir": None if feedback_dir is None else str(feedback_dir),
                "admin_token": admin_token, "reload_watch_seconds": reload_watch}
    _start(settings, host=host, port=port, workers=workers, access_log=access_log,
           header_timeout=header_timeout)


def _start(settings: dict, *, host: str, port: int, workers: int, access_log: bool,
           header_timeout: float) -> None:
    """Check the server options, then serve with a folder for every worker's metrics."""
    import math
    import shutil
    import tempfile

    from flair_rec.serving.metrics import MULTIPROC_ENV, SUPERVISOR_ENV

    if workers < 1:
        raise UsageError(f"--workers {workers}: must be >= 1")
    if not 1 <= port <= 65535:
        raise UsageError(f"--port {port}: must be in 1..65535")
    if not (math.isfinite(header_timeout) and header_timeout > 0):
        raise UsageError(f"--header-timeout {header_timeout}: must be a positive number of "
                         "seconds")
    # GET /metrics totals every worker: prometheus_client's multiprocess mode, whose folder
    # must be named before prometheus_client is imported (by create_app)
    metrics_dir = tempfile.mkdtemp(prefix="flair-rec-metrics-")
    os.environ[MULTIPROC_ENV] = metrics_dir
    try:
        _serve(settings, host=host, port=port, workers=workers, access_log=access_log,
               header_timeout=header_timeout)
    finally:
        shutil.rmtree(metrics_dir, ignore_errors=True)
        os.environ.pop(MULTIPROC_ENV, None)
        os.environ.pop(SUPERVISOR_ENV, None)


def _serve(settings: dict, *, host: str, port: int, workers: int, access_log: bool,
           header_timeout: float) -> None:
    """Open the bundle (and the logs), then run uvicorn with ``workers`` processes."""
    import uvicorn

    from flair_rec.serving.app import create_app
    from flair_rec.serving.metrics import SUPERVISOR_ENV
    from flair_rec.serving.timeouts import HEADER_TIMEOUT_ENV

    app = create_app(**settings)  # validates the bundle (and log folder) before binding the port
    _check_bindable(host, port)
    typer.echo(f"serving {settings['bundle_dir']} (model "
               f"{app.state.serving.served.manifest.policy_version}) on http://{host}:{port} with "
               f"{workers} worker(s)", err=True)
    os.environ[HEADER_TIMEOUT_ENV] = str(header_timeout)  # read by each worker's connections
    options = {"host": host, "port": port, "access_log": access_log, "log_level": "warning",
               "timeout_graceful_shutdown": 10,
               "http": "flair_rec.serving.timeouts:HeaderTimeoutProtocol"}
    if workers == 1:
        uvicorn.run(app, **options)
    else:
        os.environ[SERVE_CONFIG_ENV] = json.dumps(settings)
        os.environ[SUPERVISOR_ENV] = str(os.getpid())  # its process metrics are shown too
        uvicorn.run("flair_rec.serving.app:app_from_env", factory=True, workers=workers,
                    **options)


def _check_bindable(host: str, port: int) -> None:
    """FlairError naming the address when it cannot be bound (in use, no permission, bad host).

    uvicorn would log its own ``ERROR:`` line and exit 3 instead of our one-line error.
    """
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        family, kind, proto, _, address = infos[0]
        with socket.socket(family, kind, proto) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does
            probe.bind(address)
    except OSError as exc:
        raise FlairError(f"--host {host} --port {port}: cannot listen there "
                         f"({exc.strerror or exc})") from None


def bench_serve_command(
    items: Annotated[int, typer.Option("--items", help="Catalog size (HNSW index).")
                     ] = 1_000_000,
    dim: Annotated[int, typer.Option("--dim", help="Representation dimension D.")] = 32,
    k: Annotated[int, typer.Option("--k", help="Candidates per decision.")] = 4,
    requests: Annotated[int, typer.Option(
        "--requests", help="In-process recommend calls timed.")] = 20_000,
    duration: Annotated[float, typer.Option(
        "--duration", help="Seconds of HTTP load (0 skips it).")] = 60.0,
    concurrency: Annotated[int, typer.Option(
        "--concurrency", help="Concurrent HTTP requests of the load client.")] = 16,
    workers: Workers = 2,
    actor_hidden: Annotated[str | None, typer.Option(
        "--actor-hidden", help="Actor hidden sizes, e.g. 256,256,256 (default: AgentConfig's)."
    )] = None,
    work_dir: Annotated[Path, typer.Option(
        "--work-dir", help="Where the synthetic bundle is built (reused if present).")
    ] = Path("bench-output/serve"),
) -> None:
    """Recommend latency (p50/p99, 1M-item HNSW) and HTTP throughput of flair-rec serve."""
    from flair_rec.utils import load_benchmark

    bench = load_benchmark("bench_serve")
    hidden = None if actor_hidden is None else tuple(
        parse_ints(actor_hidden, "--actor-hidden", "integers, e.g. 128,128,128"))
    bench.main(items=items, dim=dim, k=k, requests=requests, duration=duration,
               concurrency=concurrency, workers=workers, actor_hidden=hidden, work_dir=work_dir)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``serve`` and ``flair-rec bench serve``."""
    app.command("serve")(serve_command)
    bench_app.command("serve")(bench_serve_command)
