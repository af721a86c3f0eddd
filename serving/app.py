"""The HTTP app (FastAPI): ``POST /v1/recommend``, ``GET /healthz``, ``GET /v1/metadata``.

``create_app(bundle_dir, log_dir=None)`` opens one :class:`Recommender` per
process. Requests are validated before they reach it -- wrong state
dimension, NaN/inf, missing fields, ``m`` outside ``1..k``, bodies over
``max_body_bytes`` (413) -- and every error is a 4xx with a one-line
``detail``.

Limits per request (422 beyond them): at most :data:`MAX_BATCH` states, at most
:data:`MAX_EXCLUDE` ids in one ``exclude`` list, and at most
:data:`MAX_NEIGHBOURS` neighbours fetched from the index, counted as
``states x queries x (max(neighbours_per_query, m) + len(exclude))``. A body not
received within ``body_timeout`` seconds is answered 408; request headers have
their own deadline in the server (``flair_rec.serving.timeouts``).

With ``log_dir`` every served slate is a row of the decision log
(``flair_rec.logs.DecisionLogWriter``) with its propensities. A background
thread writes the buffered rows and closes the part every ``log_flush_seconds``
(1 s), and a part is closed at :data:`LOG_PART_ROWS` rows, so a crash (kill -9)
loses at most the rows of the last interval; the lifespan shutdown (SIGTERM
under uvicorn) writes the rest. Logging never fails a request: rows that cannot
be written (a full disk) are dropped and counted in ``GET /healthz``
(``decision_log.rows_dropped``, per worker process), and the error is printed
at most once per interval. Non-finite scores are written as null, in the
response and in the log.
"""

from __future__ import annotations

import asyncio
import math
import os
import sys
import threading
import time
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field
from pydantic_core import to_json

from flair_rec import __version__
from flair_rec.errors import FlairError, UsageError
from flair_rec.serving.recommender import Recommendation, Recommender

MAX_BODY_BYTES = 1 << 20  # 1 MiB
MAX_BATCH = 1024
MAX_EXCLUDE = 1024
"""Most item ids in one ``exclude`` list."""
MAX_NEIGHBOURS = 1 << 18
"""Most neighbours one request may fetch from the index (states x queries x fetched)."""
BODY_TIMEOUT_S = 10.0
LOG_FLUSH_SECONDS = 1.0
LOG_PART_ROWS = 10_000

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
# exact int64 ids: strict (no floats, which hold ids exactly only up to 2^53)
ItemId = Annotated[int, Field(strict=True, ge=-(2**63), le=2**63 - 1)]
ExcludeList = Annotated[list[ItemId], Field(max_length=MAX_EXCLUDE)]


class RecommendRequest(BaseModel):
    """One state (``state``) or a batch (``states``); ``exclude`` are item ids never to show."""

    model_config = ConfigDict(extra="forbid")

    state: list[FiniteFloat] | None = Field(
        default=None, description="The user's state, a list of state_dim finite numbers.")
    states: list[list[FiniteFloat]] | None = Field(
        default=None, description="A batch of states (instead of `state`).",
        max_length=MAX_BATCH)
    m: int | None = Field(default=None, ge=1, description="Slate size (1..k; default: the "
                                                         "bundle's m).")
    exclude: ExcludeList | list[ExcludeList] | None = Field(
        default=None, description="Item ids (integers) not to recommend: one list for "
                                  "`state`, or one list per row of `states` (or one list for "
                                  f"every row); at most {MAX_EXCLUDE} per list.")


class RecommendResponse(BaseModel):
    """The slate(s); lists of lists when the request had ``states``."""

    items: list[int] | list[list[int]]
    scores: list[float | None] | list[list[float | None]]
    """Selection Q of each slate item; null where the network gave no finite score."""
    candidates: list[int] | list[list[int]]
    candidate_scores: list[float | None] | list[list[float | None]]
    slate_pscore: float | list[float]
    pscore_item_position: list[float] | list[list[float]]
    model_version: str
    index_version: str


class _DecisionLog:
    """Buffers served decisions; a thread writes them every ``flush_seconds`` (sooner at
    ``part_rows`` rows) and closes the part, so a crash loses at most one interval.

    ``add`` never raises: rows that cannot be written are dropped and counted.
    """

    def __init__(self, directory: Path, *, run_id: str, policy_version: str, index_version: str,
                 epsilon: float, flush_seconds: float = LOG_FLUSH_SECONDS,
                 part_rows: int = LOG_PART_ROWS) -> None:
        from flair_rec.logs import DecisionLogWriter

        # shared: with --workers N every worker process appends parts to the same folder
        self.directory = directory
        self.writer = DecisionLogWriter(directory, shared=True, rows_per_part=part_rows,
                                        row_group_size=part_rows)
        # request ids unique across workers: process id x 2^32 + request number in the process
        self.request_base = os.getpid() << 32
        self.provenance = (run_id, policy_version, index_version)
        self.epsilon = epsilon
        self.flush_seconds = float(flush_seconds)
        self.part_rows = int(part_rows)
        self.rows: list[tuple] = []
        self.requests = 0
        self.rows_logged = 0  # rows in closed (visible) parts
        self.rows_dropped = 0
        self.last_error: str | None = None
        self._last_report = -math.inf
        self.lock = threading.Lock()  # self.rows
        self.write_lock = threading.Lock()  # the writer
        self._wake = threading.Event()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="decision-log", daemon=True)
        self._thread.start()

    def add(self, states: np.ndarray, rec: Recommendation) -> None:
        now = time.time()  # seconds since the epoch (the log converts to timestamp[us])
        try:
            with self.lock:
                self.requests += 1
                request_id = self.request_base + self.requests
                for b in range(len(rec)):
                    valid = rec.candidate_ids[b] >= 0
                    self.rows.append((now, request_id, b, states[b],
                                      rec.candidate_ids[b][valid],
                                      _nullable(rec.candidate_scores[b][valid]), rec.item_ids[b],
                                      float(rec.slate_pscore[b]), rec.pscore_item_position[b],
                                      None if rec.pscore_cascade is None
                                      else rec.pscore_cascade[b]))
                if len(self.rows) >= self.part_rows:
                    self._wake.set()
        except Exception as exc:  # noqa: BLE001 - logging never fails a request
            self._failed(exc, len(rec))

    def stats(self) -> dict[str, Any]:
        """What ``GET /healthz`` reports about this worker's decision log."""
        return {"rows_logged": self.rows_logged, "rows_dropped": self.rows_dropped,
                "rows_pending": len(self.rows), "last_error": self.last_error,
                "flush_seconds": self.flush_seconds}

    def _run(self) -> None:
        while not self._stop:
            self._wake.wait(self.flush_seconds)
            self._wake.clear()
            if not self._stop:
                self.flush()

    def flush(self) -> None:
        """Write the buffered rows and close the part (a visible part-*.parquet)."""
        with self.lock:
            rows, self.rows = self.rows, []
        with self.write_lock:
            for start in range(0, len(rows), self.part_rows):
                chunk = rows[start: start + self.part_rows]
                try:
                    self.writer.write(self._columns(chunk))
                    self.writer.close_part()
                except Exception as exc:  # noqa: BLE001 - e.g. ENOSPC: drop, count, go on
                    self.writer.abort_part()
                    self._failed(exc, len(rows) - start)
                    return
                self.rows_logged += len(chunk)

    def _failed(self, exc: BaseException, dropped: int) -> None:
        self.rows_dropped += dropped
        message = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
        self.last_error = message
        now = time.monotonic()
        if now - self._last_report >= self.flush_seconds:  # once per interval
            self._last_report = now
            print(f"flair-rec serve: decision log {self.directory}: {message}; dropped "
                  f"{self.rows_dropped} rows so far (serving goes on)", file=sys.stderr,
                  flush=True)

    def _columns(self, rows: list[tuple]) -> dict[str, Any]:
        n = len(rows)
        run_id, policy_version, index_version = self.provenance
        columns = list(zip(*rows, strict=True))
        return {
            "run_id": [run_id] * n,
            "policy_version": [policy_version] * n,
            "index_version": [index_version] * n,
            "timestamp": np.asarray(columns[0], dtype=np.float64),
            "episode_id": np.asarray(columns[1], dtype=np.int64),  # request id
            "step": np.zeros(n, dtype=np.int32),
            "env_index": np.asarray(columns[2], dtype=np.int32),  # row in the request
            "state": np.stack(columns[3]).astype(np.float32),  # (n, S)
            "candidate_ids": list(columns[4]),
            "candidate_scores": list(columns[5]),
            "slate_ids": list(columns[6]),
            "slate_pscore": np.asarray(columns[7], dtype=np.float64),
            "pscore_item_position": list(columns[8]),
            "pscore_cascade": list(columns[9]),  # P(slate[:j+1]), for RIPS
            "epsilon": np.full(n, self.epsilon, dtype=np.float32),
            "query_noise": np.zeros(n, dtype=np.float32),
        }

    def close(self) -> None:
        self._stop = True
        self._wake.set()
        self._thread.join(timeout=30)
        self.flush()
        with self.write_lock:
            try:
                self.writer.close()
            except Exception as exc:  # noqa: BLE001 - shutting down: report, do not raise
                self._failed(exc, self.writer.abort_part())


def _nullable(scores: np.ndarray) -> list:
    """Scores as a list, None for the non-finite ones (null in JSON and in the log)."""
    values = scores.tolist()
    if np.isfinite(scores).all():
        return values
    return [v if math.isfinite(v) else None for v in values]


class _BodyLimit:
    """ASGI middleware: 413 for bodies over ``max_bytes`` (by header, or while streaming),
    408 for a body not received within ``timeout`` seconds (slow trickle)."""

    def __init__(self, app: Any, max_bytes: int, timeout: float = BODY_TIMEOUT_S) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.timeout = timeout

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope["headers"]:
            if name == b"content-length":
                try:
                    too_large = int(value) > self.max_bytes
                except ValueError:
                    too_large = False
                if too_large:
                    await _too_large(send, self.max_bytes)
                    return
                break
        if scope.get("method") in ("POST", "PUT", "PATCH"):
            # read it all here: bounded by max_bytes (chunked bodies too) and by the deadline
            try:
                body = await asyncio.wait_for(self._read_limited(receive), self.timeout)
            except TimeoutError:
                await _reply(send, 408, f"request body not received within {self.timeout:g} s")
                return
            if body is None:
                await _too_large(send, self.max_bytes)
                return
            await self.app(scope, _replay(body, receive), send)
            return
        await self.app(scope, receive, send)

    async def _read_limited(self, receive) -> bytes | None:
        """The whole request body, or None once it exceeds ``max_bytes``."""
        body = bytearray()
        more = True
        while more:
            message = await receive()
            if message["type"] != "http.request":
                return bytes(body)
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > self.max_bytes:
                return None
        return bytes(body)


def _replay(body: bytes, receive):
    """An ASGI ``receive`` that first hands out the already-read ``body``."""
    sent = False

    async def replay():
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay


async def _too_large(send, max_bytes: int) -> None:
    await _reply(send, 413, f"request body is larger than {max_bytes} bytes")


async def _reply(send, status: int, detail: str) -> None:
    body = to_json({"detail": detail})
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


def create_app(bundle_dir: str | Path, log_dir: str | Path | None = None, *,
               epsilon: float = 0.0, explore_pool: str = "catalog", seed: int | None = None,
               max_body_bytes: int = MAX_BODY_BYTES, faiss_threads: int | None = None,
               body_timeout: float = BODY_TIMEOUT_S,
               log_flush_seconds: float = LOG_FLUSH_SECONDS) -> FastAPI:
    """The FastAPI app serving ``bundle_dir``; decisions logged to ``log_dir`` if given.

    ``epsilon`` > 0 serves ε-mixing slates (pool ``explore_pool``) drawn from an
    RNG seeded by ``seed``; their exact propensities are returned and logged.
    """
    if not 0.0 <= epsilon <= 1.0:
        raise UsageError(f"--epsilon must be in [0, 1], got {epsilon}")
    for name, value in (("--body-timeout", body_timeout),
                        ("--log-flush-seconds", log_flush_seconds)):
        if not (math.isfinite(value) and value > 0):
            raise UsageError(f"{name} {value}: must be a positive number of seconds")
    recommender = Recommender(bundle_dir, explore_pool=explore_pool, faiss_threads=faiss_threads)
    manifest = recommender.manifest
    if log_dir is not None:
        # Fail here, before the server binds its port, not in the lifespan start-up (where
        # uvicorn would print a traceback): opening a writer creates and checks the folder.
        from flair_rec.logs import DecisionLogWriter

        DecisionLogWriter(log_dir).close()
    rng = np.random.default_rng(seed)
    state: dict[str, Any] = {"log": None}

    @asynccontextmanager
    async def lifespan(_: FastAPI):
        if log_dir is not None:
            state["log"] = _DecisionLog(Path(log_dir), run_id=manifest.run_id,
                                        policy_version=manifest.policy_version,
                                        index_version=manifest.index_version, epsilon=epsilon,
                                        flush_seconds=log_flush_seconds)
        try:
            yield
        finally:
            if state["log"] is not None:
                state["log"].close()
                state["log"] = None

    app = FastAPI(title="flair-rec", version=__version__, lifespan=lifespan,
                  description="FLAIR slates from a model bundle (retrieval actor + ANN index + "
                              "selection Q).")
    app.state.recommender = recommender

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        first = errors[0] if errors else {}
        where = ".".join(str(p) for p in first.get("loc", ())) or "body"
        return JSONResponse(status_code=422, content={
            "detail": f"{where}: {first.get('msg', 'invalid request')}",
            # loc/msg/type only: the offending input may hold NaN, which JSON cannot carry.
            "errors": jsonable_encoder([{key: e.get(key) for key in ("loc", "msg", "type")}
                                        for e in errors])})

    @app.exception_handler(FlairError)
    async def _user_error(_: Request, exc: FlairError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": str(exc)})

    @app.get("/healthz")
    async def healthz() -> dict[str, Any]:
        """Liveness: the bundle is loaded; with a decision log, this worker's log counters
        (rows logged, rows dropped because they could not be written, last error)."""
        body: dict[str, Any] = {"status": "ok", "model_version": manifest.policy_version}
        if state["log"] is not None:
            body["decision_log"] = state["log"].stats()
        return body

    @app.get("/v1/metadata")
    async def metadata() -> dict[str, Any]:
        """The bundle manifest and serving settings."""
        info = recommender.metadata()
        info.update(epsilon=epsilon, logging=log_dir is not None)
        return info

    @app.post("/v1/recommend", response_model=RecommendResponse)
    async def recommend(request: RecommendRequest) -> Response:
        """Slate(s) for one state or a batch of states."""
        if (request.state is None) == (request.states is None):
            raise UsageError("give exactly one of 'state' or 'states'")
        batched = request.states is not None
        rows = request.states if batched else [request.state]
        if not rows:
            raise UsageError("'states' is empty")
        if any(len(row) != recommender.state_dim for row in rows):
            bad = next(len(row) for row in rows if len(row) != recommender.state_dim)
            raise UsageError(f"state has {bad} values, the bundle expects state_dim="
                             f"{recommender.state_dim}")
        m = manifest.m if request.m is None else request.m
        if m > recommender.k:
            raise UsageError(f"m={m} is larger than the bundle's k={recommender.k}")
        exclude = request.exclude
        if exclude is not None and not batched and exclude and isinstance(exclude[0], list):
            if len(exclude) != 1:
                raise UsageError("'exclude' for one 'state' must be one list of item ids")
        states = np.asarray(rows, dtype=np.float32)
        if not np.isfinite(states).all():  # finite doubles can overflow float32
            raise UsageError("state values must fit in float32")
        nested = bool(exclude) and isinstance(exclude[0], list)
        if nested and batched and len(exclude) != len(rows):
            raise UsageError(f"'exclude' has {len(exclude)} lists for {len(rows)} states")
        most_excluded = max((len(e) for e in exclude), default=0) if nested else len(
            exclude or [])
        work = len(rows) * recommender.num_queries * recommender.fetch_size(m, most_excluded)
        if work > MAX_NEIGHBOURS:
            raise UsageError(f"request fetches {work} neighbours (states {len(rows)} x queries "
                             f"{recommender.num_queries} x (max(neighbours per query, m) + "
                             f"excluded)); the limit is {MAX_NEIGHBOURS}: send fewer states "
                             f"or exclusions per request")
        rec = recommender.recommend(states, m, exclude, epsilon=epsilon, rng=rng)
        if state["log"] is not None:
            state["log"].add(states, rec)
        # Serialised here (pydantic-core's JSON encoder): FastAPI would otherwise re-validate
        # the body against RecommendResponse, which documents it in the OpenAPI schema.
        return Response(to_json(_response(rec, batched, manifest.policy_version,
                                          manifest.index_version)),
                        media_type="application/json")

    app.add_middleware(_BodyLimit, max_bytes=max_body_bytes, timeout=body_timeout)
    return app


def _response(rec: Recommendation, batched: bool, model_version: str,
              index_version: str) -> dict[str, Any]:
    valid = rec.candidate_ids >= 0
    candidates = [row[ok].tolist() for row, ok in zip(rec.candidate_ids, valid, strict=True)]
    candidate_scores = [_nullable(row[ok].astype(np.float64))
                        for row, ok in zip(rec.candidate_scores, valid, strict=True)]
    out = {
        "items": rec.item_ids.tolist(),
        "scores": [_nullable(row) for row in rec.scores.astype(np.float64)],
        "candidates": candidates,
        "candidate_scores": candidate_scores,
        "slate_pscore": rec.slate_pscore.tolist(),
        "pscore_item_position": rec.pscore_item_position.tolist(),
        "model_version": model_version,
        "index_version": index_version,
    }
    if not batched:
        for key in ("items", "scores", "candidates", "candidate_scores", "slate_pscore",
                    "pscore_item_position"):
            out[key] = out[key][0]
    return out


def app_from_env() -> FastAPI:
    """App factory for ``uvicorn --factory`` worker processes (``flair-rec serve --workers N``):
    the settings of :func:`create_app` come as JSON in ``FLAIR_REC_SERVE_CONFIG``."""
    import json
    import os

    raw = os.environ.get("FLAIR_REC_SERVE_CONFIG")
    if not raw:
        raise UsageError("FLAIR_REC_SERVE_CONFIG is not set (start the server with flair-rec "
                         "serve)")
    return create_app(**json.loads(raw))
