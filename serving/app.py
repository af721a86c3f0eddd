"""The HTTP app (FastAPI): ``POST /v1/recommend``, ``GET /healthz``, ``GET /v1/metadata``.

``create_app(bundle_dir, log_dir=None)`` opens one :class:`Recommender` per
process. Requests are validated before they reach it -- wrong state
dimension, NaN/inf, missing fields, ``m`` outside ``1..k``, bodies over
``max_body_bytes`` (413) -- and every error is a 4xx with a one-line
``detail``. With ``log_dir`` every served slate is a row of the decision log
(``flair_rec.logs.DecisionLogWriter``) with its propensities; rows are
buffered and written in batches, and the lifespan shutdown (SIGTERM under
uvicorn) writes the rest and closes the part file.
"""

from __future__ import annotations

import os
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
LOG_FLUSH_ROWS = 512

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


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
    exclude: list[int] | list[list[int]] | None = Field(
        default=None, description="Item ids not to recommend: one list for `state`, or one "
                                  "list per row of `states` (or one list for every row).")


class RecommendResponse(BaseModel):
    """The slate(s); lists of lists when the request had ``states``."""

    items: list[int] | list[list[int]]
    scores: list[float] | list[list[float]]
    candidates: list[int] | list[list[int]]
    candidate_scores: list[float] | list[list[float]]
    slate_pscore: float | list[float]
    pscore_item_position: list[float] | list[list[float]]
    model_version: str
    index_version: str


class _DecisionLog:
    """Buffers served decisions and writes them to a DecisionLogWriter in batches."""

    def __init__(self, directory: Path, *, run_id: str, policy_version: str, index_version: str,
                 epsilon: float, flush_rows: int = LOG_FLUSH_ROWS) -> None:
        from flair_rec.logs import DecisionLogWriter

        # shared: with --workers N every worker process appends parts to the same folder
        self.writer = DecisionLogWriter(directory, shared=True)
        # request ids unique across workers: process id x 2^32 + request number in the process
        self.request_base = os.getpid() << 32
        self.provenance = (run_id, policy_version, index_version)
        self.epsilon = epsilon
        self.flush_rows = flush_rows
        self.rows: list[tuple] = []
        self.requests = 0
        self.lock = threading.Lock()

    def add(self, states: np.ndarray, rec: Recommendation) -> None:
        now = time.time()  # seconds since the epoch (the log converts to timestamp[us])
        with self.lock:
            self.requests += 1
            request_id = self.request_base + self.requests
            for b in range(len(rec)):
                valid = rec.candidate_ids[b] >= 0
                self.rows.append((now, request_id, b, states[b], rec.candidate_ids[b][valid],
                                  rec.candidate_scores[b][valid], rec.item_ids[b],
                                  float(rec.slate_pscore[b]), rec.pscore_item_position[b],
                                  None if rec.pscore_cascade is None
                                  else rec.pscore_cascade[b]))
            if len(self.rows) >= self.flush_rows:
                self._flush()

    def _flush(self) -> None:
        if not self.rows:
            return
        rows, self.rows = self.rows, []
        n = len(rows)
        run_id, policy_version, index_version = self.provenance
        columns = list(zip(*rows, strict=True))
        self.writer.write({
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
        })

    def close(self) -> None:
        with self.lock:
            self._flush()
            self.writer.close()


class _BodyLimit:
    """ASGI middleware: 413 for bodies over ``max_bytes`` (by header, or while streaming)."""

    def __init__(self, app: Any, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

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
        else:  # chunked: count while reading; read it all here (bounded by max_bytes)
            if scope.get("method") in ("POST", "PUT", "PATCH"):
                body = await self._read_limited(receive)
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
    body = (b'{"detail":"request body is larger than %d bytes"}' % max_bytes)
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


def create_app(bundle_dir: str | Path, log_dir: str | Path | None = None, *,
               epsilon: float = 0.0, explore_pool: str = "catalog", seed: int | None = None,
               max_body_bytes: int = MAX_BODY_BYTES, faiss_threads: int | None = None
               ) -> FastAPI:
    """The FastAPI app serving ``bundle_dir``; decisions logged to ``log_dir`` if given.

    ``epsilon`` > 0 serves ε-mixing slates (pool ``explore_pool``) drawn from an
    RNG seeded by ``seed``; their exact propensities are returned and logged.
    """
    if not 0.0 <= epsilon <= 1.0:
        raise UsageError(f"--epsilon must be in [0, 1], got {epsilon}")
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
                                        index_version=manifest.index_version, epsilon=epsilon)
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
    async def healthz() -> dict[str, str]:
        """Liveness: the bundle is loaded."""
        return {"status": "ok", "model_version": manifest.policy_version}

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
        rec = recommender.recommend(states, m, exclude, epsilon=epsilon, rng=rng)
        if state["log"] is not None:
            state["log"].add(states, rec)
        # Serialised here (pydantic-core's JSON encoder): FastAPI would otherwise re-validate
        # the body against RecommendResponse, which documents it in the OpenAPI schema.
        return Response(to_json(_response(rec, batched, manifest.policy_version,
                                          manifest.index_version)),
                        media_type="application/json")

    app.add_middleware(_BodyLimit, max_bytes=max_body_bytes)
    return app


def _response(rec: Recommendation, batched: bool, model_version: str,
              index_version: str) -> dict[str, Any]:
    valid = rec.candidate_ids >= 0
    candidates = [row[ok].tolist() for row, ok in zip(rec.candidate_ids, valid, strict=True)]
    candidate_scores = [row[ok].tolist()
                        for row, ok in zip(rec.candidate_scores, valid, strict=True)]
    out = {
        "items": rec.item_ids.tolist(),
        "scores": rec.scores.tolist(),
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
