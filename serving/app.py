"""The HTTP app (FastAPI): ``POST /v1/recommend``, ``POST /v1/feedback``, ``GET /healthz``,
``GET /readyz``, ``GET /metrics`` (Prometheus text, ``flair_rec.serving.metrics``) and
``GET /v1/metadata``.

``create_app(bundle_dir, log_dir=None)`` opens one :class:`Recommender` per
process. Requests are validated before they reach it -- wrong state
dimension, NaN/inf, JSON values of the wrong type (``true`` or ``"2"`` are not numbers),
missing fields, ``m`` outside ``1..k``, bodies over ``max_body_bytes`` (413) -- and every
error is a 4xx with a one-line ``detail``. The event loop only parses and validates:
recommend requests are answered in one compute thread per process, micro-batched
(``flair_rec.serving.batching``), together with their log rows and their JSON, so
``/healthz`` and ``/readyz`` answer at once whatever the recommend load.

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
import itertools
import json
import math
import os
import re
import secrets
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
from flair_rec.serving.batching import (
    MAX_BATCH_DEFAULT,
    MAX_WAIT_LIMIT_S,
    MAX_WAIT_MS_DEFAULT,
    Job,
    MicroBatcher,
)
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

MAX_PATH_BYTES = 4096
"""Longest bundle path ``POST /v1/admin/reload`` takes (Linux's PATH_MAX)."""

MAX_FEEDBACK = 1024
"""Most feedback events in one ``POST /v1/feedback``."""
MAX_ID_LENGTH = 256
"""Longest ``user_id`` / ``session_id`` / ``request_id`` / string item id accepted."""

# strict: JSON numbers only (``true`` or ``"2"`` are refused, not read as 1.0 / 2)
FiniteFloat = Annotated[float, Field(allow_inf_nan=False, strict=True)]
# exact int64 ids: strict (no floats, which hold ids exactly only up to 2^53); a string-id
# catalog's ids are strings
ItemId = Annotated[int, Field(strict=True, ge=-(2**63), le=2**63 - 1)]
ItemKey = Annotated[str, Field(min_length=1, max_length=MAX_ID_LENGTH)]
ExcludeList = Annotated[list[ItemId | ItemKey], Field(max_length=MAX_EXCLUDE)]
ClientId = Annotated[str, Field(min_length=1, max_length=MAX_ID_LENGTH)]


class RecommendRequest(BaseModel):
    """One state (``state``) or a batch (``states``); ``exclude`` are item ids never to show."""

    model_config = ConfigDict(extra="forbid")

    state: list[FiniteFloat] | None = Field(
        default=None, description="The user's state, a list of state_dim finite numbers.")
    states: list[list[FiniteFloat]] | None = Field(
        default=None, description="A batch of states (instead of `state`).",
        max_length=MAX_BATCH)
    m: Annotated[int, Field(strict=True, ge=1)] | None = Field(
        default=None, description="Slate size, a JSON integer (1..k; default: the bundle's m).")
    exclude: ExcludeList | list[ExcludeList] | None = Field(
        default=None, description="Item ids not to recommend (integers, or strings for a "
                                  "catalog with string ids): one list for `state`, or one "
                                  "list per row of `states` (or one list for every row); at "
                                  f"most {MAX_EXCLUDE} per list.")
    user_id: ClientId | None = Field(default=None, description="The client's user id; logged "
                                                               "with the decision.")
    session_id: ClientId | None = Field(default=None, description="The client's session id; "
                                                                  "logged with the decision.")


class RecommendResponse(BaseModel):
    """The slate(s); lists of lists when the request had ``states``."""

    request_id: str | list[str]
    """The id of each slate, to send its feedback with (``POST /v1/feedback``)."""
    items: list[int | str] | list[list[int | str]]
    """The catalog's item ids (strings for a catalog with string ids)."""
    scores: list[float | None] | list[list[float | None]]
    """Selection Q of each slate item; null where the network gave no finite score."""
    candidates: list[int | str] | list[list[int | str]]
    candidate_scores: list[float | None] | list[list[float | None]]
    slate_pscore: float | list[float]
    pscore_item_position: list[float] | list[list[float]]
    excluded_unknown: int | list[int]
    """How many ``exclude`` ids the served catalog does not hold (ignored; e.g. retired)."""
    model_version: str
    index_version: str


class Feedback(BaseModel):
    """The user's response to one served slate."""

    model_config = ConfigDict(extra="forbid")

    request_id: ClientId = Field(description="The slate's `request_id` from /v1/recommend.")
    clicks: list[Annotated[int, Field(strict=True, ge=0, le=1)]] | None = Field(
        default=None, description="0/1 per slate position, in slate order.", max_length=1024)
    reward: FiniteFloat | None = Field(default=None, description="The decision's reward "
                                                                 "(default: the number of "
                                                                 "clicks).")


class FeedbackRequest(BaseModel):
    """One feedback event (the fields of :class:`Feedback`) or a batch (``feedback``)."""

    model_config = ConfigDict(extra="forbid")

    request_id: ClientId | None = None
    clicks: list[Annotated[int, Field(strict=True, ge=0, le=1)]] | None = Field(
        default=None, max_length=1024)
    reward: FiniteFloat | None = None
    feedback: list[Feedback] | None = Field(default=None, max_length=MAX_FEEDBACK,
                                            description="A batch of feedback events.")


class _DecisionLog:
    """Buffers served decisions; a thread writes them every ``flush_seconds`` (sooner at
    ``part_rows`` rows) and closes the part, so a crash loses at most one interval.

    ``add`` never raises: rows that cannot be written are dropped and counted.
    """

    kind = "decision"

    def __init__(self, directory: Path, *, epsilon: float = 0.0,
                 flush_seconds: float = LOG_FLUSH_SECONDS,
                 part_rows: int = LOG_PART_ROWS, counters: tuple | None = None) -> None:
        from flair_rec.logs import FEEDBACK_SCHEMA, DecisionLogWriter

        # shared: with --workers N every worker process appends parts to the same folder
        self.directory = directory
        self.writer = DecisionLogWriter(
            directory, shared=True, rows_per_part=part_rows, row_group_size=part_rows,
            schema=FEEDBACK_SCHEMA if self.kind == "feedback" else None)
        # request ids unique across workers: process id x 2^32 + request number in the process
        self.request_base = os.getpid() << 32
        self.epsilon = epsilon
        self.flush_seconds = float(flush_seconds)
        self.part_rows = int(part_rows)
        self.rows: list[tuple] = []
        self.requests = 0
        self.rows_logged = 0  # rows in closed (visible) parts
        self.rows_dropped = 0
        self.last_error: str | None = None
        self._last_report = -math.inf
        # (logged, dropped, pending) callbacks of GET /metrics (ServerMetrics.log_counter)
        self._logged, self._dropped, self._pending = counters or (_ignore, _ignore, _ignore)
        self.lock = threading.Lock()  # self.rows
        self.write_lock = threading.Lock()  # the writer
        self._wake = threading.Event()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="decision-log", daemon=True)
        self._thread.start()

    def add(self, states: np.ndarray, rec: Recommendation, request_ids: list[str],
            user_id: str | None = None, session_id: str | None = None, *,
            served: _Served) -> None:
        """Buffer the rows of one answered request; ``served`` is the bundle version that
        answered it (its run id, policy and index versions go into every row). Slates and
        candidates are kept as bundle positions (their ids are looked up at flush time)."""
        now = time.time()  # seconds since the epoch (the log converts to timestamp[us])
        try:
            with self.lock:
                self.requests += 1
                request_number = self.request_base + self.requests
                for b in range(len(rec)):
                    candidates = rec.candidate_positions[b]
                    valid = candidates >= 0
                    self.rows.append((now, request_number, b, states[b], candidates[valid],
                                      _nullable(rec.candidate_scores[b][valid]),
                                      rec.item_positions[b],
                                      float(rec.slate_pscore[b]), rec.pscore_item_position[b],
                                      None if rec.pscore_cascade is None
                                      else rec.pscore_cascade[b],
                                      request_ids[b], user_id, session_id, served))
                pending = len(self.rows)
                if pending >= self.part_rows:
                    self._wake.set()
            self._pending(pending)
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
                finally:
                    self._pending(len(self.rows))
                self.rows_logged += len(chunk)
                self._logged(len(chunk))

    def _failed(self, exc: BaseException, dropped: int) -> None:
        self.rows_dropped += dropped
        self._dropped(dropped)
        message = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
        self.last_error = message
        now = time.monotonic()
        if now - self._last_report >= self.flush_seconds:  # once per interval
            self._last_report = now
            print(f"flair-rec serve: {self.kind} log {self.directory}: {message}; dropped "
                  f"{self.rows_dropped} rows so far (serving goes on)", file=sys.stderr,
                  flush=True)

    def _columns(self, rows: list[tuple]) -> dict[str, Any]:
        from flair_rec.logs import decision_rows

        columns = list(zip(*rows, strict=True))
        versions = columns[13]  # the _Served of each row: a reload changes it mid-part
        keys = {}
        if versions[0].recommender.item_keys is not None:  # string ids next to the int64 ones
            keys = {"slate_keys": _key_lists(versions, columns[6]),
                    "candidate_keys": _key_lists(versions, columns[4])}
        # bundle positions -> the int64 ids of each row's own version
        slates = [v.recommender.item_ids[p] for v, p in zip(versions, columns[6], strict=True)]
        candidates = [v.recommender.item_ids[p]
                      for v, p in zip(versions, columns[4], strict=True)]
        return decision_rows(
            **keys,
            request_id=list(columns[10]), user_id=list(columns[11]),
            session_id=list(columns[12]),
            run_id=[v.manifest.run_id for v in versions],
            policy_version=[v.manifest.policy_version for v in versions],
            index_version=[v.manifest.index_version for v in versions],
            timestamp=np.asarray(columns[0], dtype=np.float64),
            episode_id=np.asarray(columns[1], dtype=np.int64),  # request id
            step=0,
            env_index=np.asarray(columns[2]),  # row in the request
            state=columns[3],  # (n, S)
            candidates=candidates, candidate_scores=list(columns[5]),
            slate=slates,
            slate_pscore=np.asarray(columns[7], dtype=np.float64),
            pscore_item_position=list(columns[8]),
            pscore_cascade=list(columns[9]),  # P(slate[:j+1]), for RIPS
            epsilon=self.epsilon, query_noise=0.0)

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


class _FeedbackLog(_DecisionLog):
    """The feedback log (``--feedback-dir``): the same buffering, parts and counters."""

    kind = "feedback"

    def add_feedback(self, events: list[Feedback]) -> None:
        now = time.time()
        try:
            with self.lock:
                for event in events:
                    self.rows.append((now, event.request_id, event.reward, event.clicks))
                pending = len(self.rows)
                if pending >= self.part_rows:
                    self._wake.set()
            self._pending(pending)
        except Exception as exc:  # noqa: BLE001 - logging never fails a request
            self._failed(exc, len(events))

    def _columns(self, rows: list[tuple]) -> dict[str, Any]:
        columns = list(zip(*rows, strict=True))
        return {"timestamp": np.asarray(columns[0], dtype=np.float64),
                "request_id": list(columns[1]), "reward": list(columns[2]),
                "clicks": list(columns[3])}


class _Served:
    """One loaded bundle version: what a request is answered from, start to end.

    Immutable once built; a reload builds a new one (the bundle fully opened and checked)
    and swaps the app's reference in one assignment, so a request that picked the old one
    finishes on it and is logged with its versions.
    """

    __slots__ = ("manifest", "recommender")

    def __init__(self, recommender: Recommender) -> None:
        self.recommender = recommender
        self.manifest = recommender.manifest


def _key_lists(versions: tuple[_Served, ...], rows: tuple) -> Any:
    """The ``slate_keys`` / ``candidate_keys`` column of rows that may come from several
    bundle versions (each row's positions map to keys through its own version's table)."""
    import pyarrow as pa

    parts, start = [], 0
    for end in range(1, len(versions) + 1):
        if end == len(versions) or versions[end] is not versions[start]:
            parts.append(versions[start].recommender.key_lists(list(rows[start:end])))
            start = end
    return parts[0] if len(parts) == 1 else pa.concat_arrays(parts)


def _ignore(_: float) -> None:
    """A metrics callback that counts nothing (a log made without ``counters``)."""


def _nullable(scores: np.ndarray) -> list:
    """Scores as a list, None for the non-finite ones (null in JSON and in the log)."""
    values = scores.tolist()
    if np.isfinite(scores).all():
        return values
    return [v if math.isfinite(v) else None for v in values]


class _RequestMetrics:
    """ASGI middleware: count every answered request and time it, per route and status."""

    def __init__(self, app: Any, metrics: Any) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = {"code": 500}

        async def counting_send(message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, counting_send)
        finally:
            self.metrics.observe_request(scope.get("path", ""), status["code"],
                                         time.perf_counter() - start)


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
               max_body_bytes: int = MAX_BODY_BYTES, faiss_threads: int = 1,
               ort_threads: int = 1, max_batch: int = MAX_BATCH_DEFAULT,
               max_wait_ms: float = MAX_WAIT_MS_DEFAULT, strict_exclude: bool = False,
               body_timeout: float = BODY_TIMEOUT_S,
               log_flush_seconds: float = LOG_FLUSH_SECONDS,
               feedback_dir: str | Path | None = None, admin_token: str | None = None,
               reload_watch_seconds: float | None = None) -> FastAPI:
    """The FastAPI app serving ``bundle_dir``; decisions logged to ``log_dir`` if given,
    feedback (``POST /v1/feedback``) to ``feedback_dir`` if given.

    ``epsilon`` > 0 serves ε-mixing slates (pool ``explore_pool``) drawn from an
    RNG seeded by ``seed``; their exact propensities are returned and logged.

    Recommend requests are answered in a compute thread (``flair_rec.serving.batching``),
    micro-batched: up to ``max_batch`` states of requests that wait at once, gathered for
    at most ``max_wait_ms`` (<= 1 ms); ``max_batch=1`` answers each on its own. faiss and
    onnxruntime get ``faiss_threads`` / ``ort_threads`` threads; ``strict_exclude`` refuses
    ``exclude`` ids the catalog does not hold (else they are ignored and counted).

    A new version of the bundle is picked up by ``POST /v1/admin/reload`` (allowed from
    loopback clients only, or with ``Authorization: Bearer <admin_token>`` when a token is
    set) or, with ``reload_watch_seconds``, when ``bundle_dir/manifest.json`` changes.
    """
    if not 0.0 <= epsilon <= 1.0:
        raise UsageError(f"--epsilon must be in [0, 1], got {epsilon}")
    for name, value in (("--body-timeout", body_timeout),
                        ("--log-flush-seconds", log_flush_seconds)):
        if not (math.isfinite(value) and value > 0):
            raise UsageError(f"{name} {value}: must be a positive number of seconds")
    for name, value in (("--reload-watch", reload_watch_seconds),):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise UsageError(f"{name} {value}: must be a positive number of seconds")
    for name, value, top in (("--faiss-threads", faiss_threads, 256),
                             ("--ort-threads", ort_threads, 256),
                             ("--max-batch", max_batch, MAX_BATCH)):
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= top:
            raise UsageError(f"{name} {value}: must be an integer in 1..{top}")
    if not (math.isfinite(max_wait_ms) and 0 <= max_wait_ms <= MAX_WAIT_LIMIT_S * 1e3):
        raise UsageError(f"--max-wait-ms {max_wait_ms}: must be in 0..{MAX_WAIT_LIMIT_S * 1e3:g}")
    if admin_token is not None and len(admin_token) < 16:
        raise UsageError("--admin-token: use at least 16 characters")

    def open_bundle(path: str | Path) -> _Served:
        return _Served(Recommender(path, explore_pool=explore_pool, faiss_threads=faiss_threads,
                                   intra_op_threads=ort_threads, strict_exclude=strict_exclude))

    first = open_bundle(bundle_dir)
    recommender = first.recommender
    if log_dir is not None and feedback_dir is not None and (
            Path(log_dir).resolve() == Path(feedback_dir).resolve()):
        raise UsageError(f"--feedback-dir {feedback_dir}: must not be the --log-dir (a log "
                         f"folder holds one log)")
    from flair_rec.logs import FEEDBACK_SCHEMA, DecisionLogWriter

    # Fail here, before the server binds its port, not in the lifespan start-up (where
    # uvicorn would print a traceback): opening a writer creates and checks the folder, and
    # a file is written there (a read-only folder would otherwise drop every row).
    if log_dir is not None:
        DecisionLogWriter(log_dir).close()
        _check_writable(Path(log_dir), "--log-dir")
    if feedback_dir is not None:
        DecisionLogWriter(feedback_dir, schema=FEEDBACK_SCHEMA).close()
        _check_writable(Path(feedback_dir), "--feedback-dir")
    rng = np.random.default_rng(seed)
    state: dict[str, Any] = {"log": None, "feedback": None, "ready": False}
    # request ids: a random token per worker process + the slate's number in the process
    token = secrets.token_hex(8)
    counter = itertools.count(1)
    from flair_rec.serving.metrics import ServerMetrics

    metrics = ServerMetrics()

    def answer(jobs: list[Job]) -> None:
        """The compute thread: answer a micro-batch of recommend jobs (each job's payload is
        ``(served, request, states, batched)``); jobs of one bundle version share one call."""
        start = 0
        while start < len(jobs):  # a reload mid-batch: one call per version
            served = jobs[start].payload[0]
            end = start + 1
            while end < len(jobs) and jobs[end].payload[0] is served:
                end += 1
            answer_version(served, jobs[start:end])
            start = end

    def answer_version(served: _Served, jobs: list[Job]) -> None:
        recommender = served.recommender
        checked, asked = [], []
        for job in jobs:  # each request is checked on its own: a bad one fails alone
            _, request, states, _ = job.payload
            m = served.manifest.m if request.m is None else request.m
            try:
                checked.append(recommender.request(states, m, request.exclude,
                                                   epsilon=epsilon, rng=rng))
                asked.append(job)
            except FlairError as exc:
                job.fail(exc)
        if not asked:
            return
        recs = recommender.recommend_many(checked)
        metrics.observe_recommend(len(asked), sum(len(rec) for rec in recs),
                                  int(sum(int(rec.excluded_unknown.sum()) for rec in recs)),
                                  recommender.last_timings)
        for job, rec in zip(asked, recs, strict=True):
            _, request, states, batched = job.payload
            request_ids = [f"{token}-{next(counter)}" for _ in range(len(rec))]
            if state["log"] is not None:
                state["log"].add(states, rec, request_ids, request.user_id,
                                 request.session_id, served=served)
            # Serialised here (pydantic-core's JSON encoder), off the event loop: FastAPI
            # would otherwise re-validate the body against RecommendResponse, which
            # documents it in the OpenAPI schema.
            job.finish(to_json(_response(rec, batched, request_ids,
                                         served.manifest.policy_version,
                                         served.manifest.index_version)))

    batcher = MicroBatcher(answer, max_batch=max_batch, max_wait=max_wait_ms / 1e3)
    settings = {"epsilon": epsilon, "logging": log_dir is not None, "max_batch": max_batch,
                "max_wait_ms": max_wait_ms}

    @asynccontextmanager
    async def lifespan(_: FastAPI):
        if log_dir is not None:
            state["log"] = _DecisionLog(Path(log_dir), epsilon=epsilon,
                                        flush_seconds=log_flush_seconds,
                                        counters=metrics.log_counter("decision"))
        if feedback_dir is not None:
            state["feedback"] = _FeedbackLog(Path(feedback_dir), flush_seconds=log_flush_seconds,
                                             counters=metrics.log_counter("feedback"))
        served = app.state.served.manifest
        metrics.set_model(model_version=served.policy_version,
                          index_version=served.index_version, agent=served.agent)
        state["ready"] = True
        watcher = None
        if reload_watch_seconds is not None:
            watcher = asyncio.create_task(_watch_bundle(reload_watch_seconds))
        try:
            yield
        finally:
            state["ready"] = False
            if watcher is not None:
                watcher.cancel()
            await asyncio.to_thread(batcher.close)  # answers what is queued, then stops
            for name in ("log", "feedback"):
                if state[name] is not None:
                    state[name].close()
                    state[name] = None
            metrics.stop()

    app = FastAPI(title="flair-rec", version=__version__, lifespan=lifespan,
                  description="FLAIR slates from a model bundle (retrieval actor + ANN index + "
                              "selection Q).")
    # The version requests are answered from: one reference, replaced by reload().
    app.state.served = first
    app.state.recommender = recommender
    app.state.metrics = metrics
    reload_lock = asyncio.Lock()
    watched = {"bundle": Path(bundle_dir), "stamp": _manifest_stamp(Path(bundle_dir))}

    async def reload(path: Path) -> dict[str, Any]:
        """Open ``path`` fully off the event loop (requests go on meanwhile on the old
        version), then swap it in; FlairError if it cannot be served (old one stays)."""
        async with reload_lock:
            old = app.state.served
            start = time.perf_counter()
            stamp = _manifest_stamp(path)
            try:
                new = await asyncio.to_thread(open_bundle, path)
                _check_compatible(old.manifest, new.manifest, path)
            except FlairError:
                metrics.observe_reload(ok=False)
                raise
            except Exception as exc:  # noqa: BLE001 - whatever a broken bundle raises
                metrics.observe_reload(ok=False)
                raise FlairError(f"{str(path)[:300]}: cannot be served ({type(exc).__name__}: "
                                 f"{str(exc).splitlines()[0] if str(exc) else ''})"[:600]
                                 ) from None
            app.state.served = new  # the swap: one reference assignment
            app.state.recommender = new.recommender
            watched.update(bundle=path, stamp=stamp)
            metrics.set_model(model_version=new.manifest.policy_version,
                              index_version=new.manifest.index_version,
                              agent=new.manifest.agent)
            metrics.observe_reload(ok=True)
            return {"status": "reloaded", "bundle": str(path),
                    "model_version": new.manifest.policy_version,
                    "index_version": new.manifest.index_version,
                    "num_items": new.manifest.num_items,
                    "previous_model_version": old.manifest.policy_version,
                    "previous_index_version": old.manifest.index_version,
                    "seconds": round(time.perf_counter() - start, 3)}

    async def _watch_bundle(period: float) -> None:
        """Reload when the watched bundle's manifest.json changes (a `bundle update` in
        place renames a new folder over it). A bundle that fails to open is reported once
        per change and the old version goes on serving."""
        while True:
            await asyncio.sleep(period)
            stamp = _manifest_stamp(watched["bundle"])
            if stamp is None or stamp == watched["stamp"]:
                continue
            try:
                await reload(watched["bundle"])
            except FlairError as exc:
                watched["stamp"] = stamp
                print(f"flair-rec serve: reload of {watched['bundle']} failed, still serving "
                      f"index {app.state.served.manifest.index_version}: {exc}",
                      file=sys.stderr, flush=True)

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
        served = app.state.served
        body: dict[str, Any] = {"status": "ok", "model_version": served.manifest.policy_version,
                                "index_version": served.manifest.index_version}
        if state["log"] is not None:
            body["decision_log"] = state["log"].stats()
        if state["feedback"] is not None:
            body["feedback_log"] = state["feedback"].stats()
        return body

    @app.get("/readyz")
    async def readyz() -> Response:
        """Readiness: 200 once this worker serves (bundle opened, its ONNX sessions and index
        loaded, its logs open) and until it shuts down; 503 otherwise. Liveness is
        ``/healthz``: a worker can be alive and not (or no longer) ready."""
        logs_open = all(state[name] is not None for name, wanted in
                        (("log", log_dir), ("feedback", feedback_dir)) if wanted is not None)
        if state["ready"] and logs_open:
            return JSONResponse({"status": "ready",
                                 "model_version": app.state.served.manifest.policy_version})
        return JSONResponse(status_code=503, content={"status": "not ready"})

    @app.get("/metrics")
    async def prometheus() -> Response:
        """Every worker's counters, totalled, in the Prometheus text format (docs/bundle.md)."""
        from prometheus_client.exposition import CONTENT_TYPE_PLAIN_0_0_4

        return Response(await asyncio.to_thread(metrics.render),
                        media_type=CONTENT_TYPE_PLAIN_0_0_4)

    @app.get("/v1/metadata")
    async def metadata() -> dict[str, Any]:
        """The bundle manifest and serving settings."""
        info = app.state.served.recommender.metadata()
        info.update(settings)
        return info

    @app.post("/v1/recommend", response_model=RecommendResponse)
    async def recommend(request: RecommendRequest) -> Response:
        """Slate(s) for one state or a batch of states."""
        served = app.state.served  # this request is answered and logged from this version
        recommender, manifest = served.recommender, served.manifest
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
        _check_id_kinds(exclude, string_ids=recommender.item_keys is not None)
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
        body = await batcher.submit(Job(len(rows), (served, request, states, batched)))
        return Response(body, media_type="application/json")

    @app.post("/v1/feedback")
    async def feedback(request: FeedbackRequest) -> dict[str, Any]:
        """The user's response to served slates: ``{request_id, clicks | reward}``, or a batch
        ``{"feedback": [...]}``; appended to the feedback log (``--feedback-dir``)."""
        single = request.request_id is not None or request.clicks is not None or (
            request.reward is not None)
        if single == (request.feedback is not None):
            raise UsageError("give either one event (request_id with clicks and/or reward) "
                             "or 'feedback', a list of events")
        if single:
            if request.request_id is None:
                raise UsageError("request_id: Field required")
            events = [Feedback(request_id=request.request_id, clicks=request.clicks,
                               reward=request.reward)]
        else:
            events = request.feedback
            if not events:
                raise UsageError("'feedback' is empty")
        for i, event in enumerate(events):
            where = "" if single else f"feedback.{i}."
            if event.clicks is None and event.reward is None:
                raise UsageError(f"{where}request_id {event.request_id!r}: give clicks or "
                                 f"reward"[:300])
            k = app.state.served.manifest.k
            if event.clicks is not None and not 1 <= len(event.clicks) <= k:
                raise UsageError(f"{where}clicks: {len(event.clicks)} values; a slate has "
                                 f"1..{k} positions")
            if not _REQUEST_ID.fullmatch(event.request_id):
                raise UsageError(f"{where}request_id {event.request_id!r} is not a request id "
                                 f"of this server (they look like "
                                 f"'{token}-1')"[:300])
        if state["feedback"] is None:
            return JSONResponse(status_code=404, content={
                "detail": "this server does not log feedback (start it with --feedback-dir "
                          "DIR)"})
        state["feedback"].add_feedback(events)
        return {"accepted": len(events)}

    @app.post("/v1/admin/reload")
    async def admin_reload(http: Request) -> JSONResponse:
        """Load the bundle again (after ``flair-rec bundle update``), or the bundle at
        ``{"bundle": PATH}``, and serve it from the next request on; requests in flight
        finish on the version they started with. Loopback clients only, or with the
        server's ``--admin-token``."""
        denied = _admin_denied(http, admin_token)
        if denied is not None:
            return denied
        body = await http.body()
        path = watched["bundle"]
        if body.strip():
            try:
                data = json.loads(body)
            except (ValueError, RecursionError):  # RecursionError: nested too deep
                raise UsageError("body: expected JSON, e.g. {\"bundle\": \"/path/to/bundle\"}"
                                 ) from None
            if not isinstance(data, dict) or set(data) - {"bundle"} or not isinstance(
                    data.get("bundle", ""), str):
                raise UsageError("body: the only field is 'bundle', a path (string)")
            given = data.get("bundle") or ""
            if "\0" in given:
                raise UsageError("bundle: a path cannot hold a NUL character")
            if len(os.fsencode(given)) > MAX_PATH_BYTES:
                raise UsageError(f"bundle: a path of {len(given)} characters; at most "
                                 f"{MAX_PATH_BYTES} bytes")
            path = Path(given or path)
        try:
            return JSONResponse(await reload(path))
        except FlairError as exc:
            return JSONResponse(status_code=409, content={
                "detail": f"reload failed, still serving index "
                          f"{app.state.served.manifest.index_version}: {exc}"[:1000]})

    app.add_middleware(_BodyLimit, max_bytes=max_body_bytes, timeout=body_timeout)
    app.add_middleware(_RequestMetrics, metrics=metrics)  # outermost: counts 413 / 408 too
    return app


_REQUEST_ID = re.compile(r"[0-9a-f]{16}-[1-9][0-9]{0,18}")
_LOOPBACK = ("127.0.0.1", "::1", "localhost")


def _admin_denied(request: Request, token: str | None) -> JSONResponse | None:
    """None when the admin request may go on: with a token, the right bearer token;
    without one, a loopback client. Otherwise the 401 / 403 answer."""
    if token is not None:
        given = request.headers.get("authorization", "")
        if secrets.compare_digest(given.encode(), f"Bearer {token}".encode()):
            return None
        return JSONResponse(status_code=401, content={
            "detail": "admin endpoints need 'Authorization: Bearer <--admin-token>'"})
    host = request.client.host if request.client is not None else ""
    if host in _LOOPBACK:
        return None
    return JSONResponse(status_code=403, content={
        "detail": "admin endpoints answer loopback clients only (start the server with "
                  "--admin-token to allow others)"})


def _manifest_stamp(bundle_dir: Path) -> tuple[int, int, int] | None:
    """What changes when a bundle is replaced: its manifest's inode, size and mtime."""
    try:
        info = (bundle_dir / "manifest.json").stat()
    except OSError:
        return None
    return (info.st_ino, info.st_size, info.st_mtime_ns)


def _check_compatible(old: Any, new: Any, path: Path) -> None:
    """Clients keep sending what the old version took: the same state size and id kind."""
    for name in ("state_dim", "id_type"):
        if getattr(old, name) != getattr(new, name):
            raise FlairError(f"{path}: manifest {name} is {getattr(new, name)!r}, the served "
                             f"bundle's is {getattr(old, name)!r}; restart the server to "
                             f"serve it")


def _check_id_kinds(exclude: Any, *, string_ids: bool) -> None:
    """422 for ``exclude`` ids of the other kind than the catalog's (ints vs strings)."""
    if not exclude:
        return
    nested = isinstance(exclude[0], list)
    for i, row in enumerate(exclude if nested else [exclude]):
        for item in row:
            if isinstance(item, str) != string_ids:
                where = f"exclude.{i}" if nested else "exclude"
                kind = "strings" if string_ids else "integers"
                raise UsageError(f"{where}: {item!r} is not an item id of this catalog (its "
                                 f"ids are {kind})"[:300])


def _response(rec: Recommendation, batched: bool, request_ids: list[str],
              model_version: str, index_version: str) -> dict[str, Any]:
    """The JSON answer of one request: the catalog's own ids, candidates without padding."""
    valid = rec.candidate_positions >= 0
    padded = not valid.all()
    candidates = ([row[ok].tolist() for row, ok in zip(rec.candidate_ids, valid, strict=True)]
                  if padded else rec.candidate_ids.tolist())
    candidate_scores = [_nullable(row[ok].astype(np.float64))
                        for row, ok in zip(rec.candidate_scores, valid, strict=True)]
    out = {
        "request_id": request_ids,
        "items": rec.item_ids.tolist(),
        "scores": [_nullable(row) for row in rec.scores.astype(np.float64)],
        "candidates": candidates,
        "candidate_scores": candidate_scores,
        "slate_pscore": rec.slate_pscore.tolist(),
        "pscore_item_position": rec.pscore_item_position.tolist(),
        "excluded_unknown": rec.excluded_unknown.tolist(),
        "model_version": model_version,
        "index_version": index_version,
    }
    if not batched:
        for key in ("request_id", "items", "scores", "candidates", "candidate_scores",
                    "slate_pscore", "pscore_item_position", "excluded_unknown"):
            out[key] = out[key][0]
    return out


def _check_writable(directory: Path, option: str) -> None:
    """UsageError naming ``option`` when no file can be written in ``directory`` (a read-only
    mount, no permission): the server would start and then drop every log row."""
    import tempfile

    try:
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".flair-rec-write-check-"):
            pass
    except OSError as exc:
        import errno

        name = errno.errorcode.get(exc.errno or 0, "")
        raise UsageError(f"{option} {directory}: cannot write there ({exc.strerror}"
                         f"{f' ({name})' if name else ''}); every log row would be lost"
                         ) from None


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
