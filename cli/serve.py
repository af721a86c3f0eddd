"""``flair-rec export``, ``recommend``, ``serve`` and ``flair-rec bench serve``.

Thin: parse, call ``flair_rec.export`` / ``flair_rec.serving``, print.
``recommend`` and ``serve`` never import torch.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Annotated

import typer

from flair_rec.cli.catalog import EmbeddingCols, IdCol, split_cols
from flair_rec.errors import FlairError, UsageError
from flair_rec.serving.batching import MAX_BATCH_DEFAULT, MAX_WAIT_MS_DEFAULT

SERVE_CONFIG_ENV = "FLAIR_REC_SERVE_CONFIG"


def _parse_floats(text: str, option: str) -> list[float]:
    try:
        return [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise UsageError(f"{option} {text!r}: expected comma-separated numbers") from None


def _parse_ints(text: str, option: str, what: str = "integer item ids") -> list[int]:
    try:
        return [int(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise UsageError(f"{option} {text!r}: expected comma-separated {what}") from None


def export_command(
    run_dir: Annotated[Path, typer.Argument(help="Trained run folder (has checkpoint.pt).")],
    out: Annotated[Path, typer.Option("--out", help="Bundle directory to write.")],
    index: Annotated[str, typer.Option(
        "--index", help="faiss index of the bundle: auto | flat | hnsw | ivf.")] = "auto",
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="Replace an existing bundle directory.")] = False,
    catalog: Annotated[Path | None, typer.Option(
        "--catalog", help="The run's training catalog, if it moved since training (checked "
                          "against the run's content hash).")] = None,
    embedding_cols: EmbeddingCols = None,
    id_col: IdCol = None,
) -> None:
    """Export a trained run to a model bundle (actor.onnx, selection.onnx, index, manifest)."""
    from flair_rec.export import export_bundle
    from flair_rec.progress import ProgressLines
    from flair_rec.serving.bundle import read_manifest

    start = time.perf_counter()
    progress = ProgressLines("export")
    bundle = export_bundle(run_dir, out, overwrite=overwrite, index_kind=index, catalog=catalog,
                           embedding_cols=split_cols(embedding_cols), id_col=id_col,
                           progress=progress)
    manifest = read_manifest(bundle)
    typer.echo(f"bundle {bundle}: agent {manifest.agent}, {manifest.num_items} items "
               f"(D={manifest.dim}, {manifest.index.get('kind')} index), state_dim "
               f"{manifest.state_dim}, k={manifest.k}, m={manifest.m}, policy "
               f"{manifest.policy_version}; onnxruntime vs torch max |diff| "
               f"{manifest.parity_max_abs_diff:.2g} ({time.perf_counter() - start:.1f} s)")


def recommend_command(
    bundle: Annotated[Path, typer.Argument(help="Model bundle directory (flair-rec export).")],
    state: Annotated[str | None, typer.Option(
        "--state", help="One state: comma-separated numbers (state_dim of them).")] = None,
    states: Annotated[Path | None, typer.Option(
        "--states", help="Parquet file with a list<float> column 'state': one slate per row.")
    ] = None,
    m: Annotated[int | None, typer.Option("--m", help="Slate size (default: the bundle's m).")
                 ] = None,
    exclude: Annotated[str | None, typer.Option(
        "--exclude", help="Comma-separated item ids never to recommend.")] = None,
    epsilon: Annotated[float, typer.Option(
        "--epsilon", help="ε-mixing exploration (propensities are printed).")] = 0.0,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the exploration RNG.")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON lines.")] = False,
) -> None:
    """Print the slate for one state (--state) or for each row of a Parquet file (--states)."""
    import numpy as np

    from flair_rec.serving import Recommender

    if (state is None) == (states is None):
        raise UsageError("give exactly one of --state or --states")
    if state is not None:
        array = np.asarray([_parse_floats(state, "--state")], dtype=np.float64)
    else:
        array = _read_states(states)
    recommender = Recommender(bundle)
    if array.shape[1] != recommender.state_dim:
        where = "--state" if state is not None else f"{states}: column 'state'"
        raise UsageError(f"{where} has {array.shape[1]} values, the bundle expects state_dim="
                         f"{recommender.state_dim}")
    excluded = None
    if exclude and recommender.item_keys is not None:  # the catalog's ids are strings
        excluded = [v.strip() for v in exclude.split(",") if v.strip()]
    elif exclude:
        excluded = _parse_ints(exclude, "--exclude")
    rec = recommender.recommend(array, recommender.manifest.m if m is None else m, excluded,
                                epsilon=epsilon, rng=np.random.default_rng(seed))
    for b in range(len(rec)):
        valid = rec.candidate_positions[b] >= 0
        row = {"row": b, "items": rec.item_ids[b].tolist(),
               "scores": [round(float(v), 6) if np.isfinite(v) else None
                          for v in rec.scores[b]],
               "candidates": rec.candidate_ids[b][valid].tolist(),
               "slate_pscore": float(rec.slate_pscore[b]),
               "excluded_unknown": int(rec.excluded_unknown[b])}
        if as_json:
            typer.echo(json.dumps(row))
        else:
            scores = ", ".join("null" if v is None else f"{v:.4f}" for v in row["scores"])
            typer.echo(f"row {b}: items {_ids(row['items'])} scores [{scores}] candidates "
                       f"{_ids(row['candidates'])} pscore {row['slate_pscore']:.4g}")


def _ids(ids: list) -> str:
    """``[1, 2]`` / ``[sku-1, sku-2]``: the ids as a person reads them."""
    return "[" + ", ".join(str(i) for i in ids) + "]"


def _read_states(path: Path):
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise UsageError(f"{path}: file not found")
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise UsageError(f"{path}: not a readable Parquet file ({exc})".splitlines()[0]) from None
    if "state" not in table.column_names:
        raise UsageError(f"{path}: missing column 'state' (list<float>)")
    column = table.column("state").combine_chunks()
    if not (pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type)
            or pa.types.is_large_list(column.type)):
        raise UsageError(f"{path}: column 'state' is {column.type}, expected list<float>")
    if len(column) == 0:
        raise UsageError(f"{path}: column 'state' has no rows")
    if column.null_count:
        raise UsageError(f"{path}: column 'state' row {column.is_null().index(True).as_py()} "
                         f"is null")
    lengths = np.asarray(column.value_lengths() if hasattr(column, "value_lengths")
                         else [len(v) for v in column.to_pylist()])
    if (lengths != lengths[0]).any():
        row = int(np.argmax(lengths != lengths[0]))
        raise UsageError(f"{path}: column 'state' row {row} has {lengths[row]} values, row 0 "
                         f"has {lengths[0]}")
    try:
        values = np.asarray(column.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
    except (TypeError, ValueError, pa.ArrowInvalid):
        raise UsageError(f"{path}: column 'state' is not numeric") from None
    return values.reshape(len(column), int(lengths[0]))


def serve_command(
    bundle: Annotated[Path, typer.Argument(help="Model bundle directory (flair-rec export).")],
    host: Annotated[str, typer.Option("--host", help="Address to bind.")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", help="TCP port.")] = 8000,
    log_dir: Annotated[Path | None, typer.Option(
        "--log-dir", help="Decision log directory: every served slate becomes a row.")] = None,
    workers: Annotated[int, typer.Option("--workers", help="Server processes.")] = 1,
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
    settings = {"bundle_dir": str(bundle), "log_dir": None if log_dir is None else str(log_dir),
                "epsilon": epsilon, "explore_pool": explore_pool, "seed": seed,
                "faiss_threads": faiss_threads, "ort_threads": ort_threads,
                "max_batch": max_batch, "max_wait_ms": max_wait_ms,
                "strict_exclude": strict_exclude,
                "body_timeout": body_timeout, "log_flush_seconds": log_flush_seconds,
                "feedback_dir": None if feedback_dir is None else str(feedback_dir),
                "admin_token": admin_token, "reload_watch_seconds": reload_watch}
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
    workers: Annotated[int, typer.Option("--workers", help="Server processes.")] = 2,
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
        _parse_ints(actor_hidden, "--actor-hidden", "integers, e.g. 128,128,128"))
    bench.main(items=items, dim=dim, k=k, requests=requests, duration=duration,
               concurrency=concurrency, workers=workers, actor_hidden=hidden, work_dir=work_dir)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``export``, ``recommend``, ``serve`` and ``flair-rec bench serve``."""
    app.command("export")(export_command)
    app.command("recommend")(recommend_command)
    app.command("serve")(serve_command)
    bench_app.command("serve")(bench_serve_command)
