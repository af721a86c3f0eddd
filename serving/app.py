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

Where the parts live: the request / response models and the limits in
``flair_rec.serving.schemas``; the routes in ``flair_rec.serving.routes``; what a process
holds (the served version, the compute thread, the logs, reload) in
``flair_rec.serving.state``; the two logs (one writer, two row kinds) in
``flair_rec.serving.served_log``; the body limits and request metrics in
``flair_rec.serving.middleware``. This module puts them together.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from flair_rec import __version__
from flair_rec.errors import FlairError, UsageError
from flair_rec.serving.middleware import BodyLimit, RequestMetrics
from flair_rec.serving.routes import router
from flair_rec.serving.state import ServeOptions, ServingState


def create_app(bundle_dir: str | Path, log_dir: str | Path | None = None,
               **options: Any) -> FastAPI:
    """The FastAPI app serving ``bundle_dir``; decisions logged to ``log_dir`` if given,
    feedback (``POST /v1/feedback``) to ``feedback_dir`` if given. ``options`` are the
    fields of :class:`~flair_rec.serving.state.ServeOptions`:

    ``epsilon`` > 0 serves ε-mixing slates (pool ``explore_pool``) drawn from an
    RNG seeded by ``seed``; their exact propensities are returned and logged.

    Recommend requests are answered in a compute thread (``flair_rec.serving.batching``),
    micro-batched: up to ``max_batch`` states of requests that wait at once, gathered for
    at most ``max_wait_ms`` (<= 1 ms); ``max_batch=1`` answers each on its own. faiss and
    onnxruntime get ``faiss_threads`` / ``ort_threads`` threads; ``strict_exclude`` refuses
    ``exclude`` ids the catalog does not hold (else they are ignored and counted).
    ``max_body_bytes``, ``body_timeout`` and ``log_flush_seconds`` are the limits above.

    A new version of the bundle is picked up by ``POST /v1/admin/reload`` (allowed from
    loopback clients only, or with ``Authorization: Bearer <admin_token>`` when a token is
    set) or, with ``reload_watch_seconds``, when ``bundle_dir/manifest.json`` changes.
    """
    settings = ServeOptions(log_dir=log_dir, **options)
    state = ServingState(bundle_dir, settings)
    app = FastAPI(title="flair-rec", version=__version__, lifespan=state.lifespan,
                  description="FLAIR slates from a model bundle (retrieval actor + ANN index + "
                              "selection Q).")
    app.state.serving = state  # what the routes answer from (its .served: the version)
    app.include_router(router)
    app.add_exception_handler(RequestValidationError, _invalid)
    app.add_exception_handler(FlairError, _user_error)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes,
                       timeout=settings.body_timeout)
    app.add_middleware(RequestMetrics, metrics=state.metrics)  # outermost: counts 413 / 408
    return app


async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
    errors = exc.errors()
    first = errors[0] if errors else {}
    where = ".".join(str(p) for p in first.get("loc", ())) or "body"
    return JSONResponse(status_code=422, content={
        "detail": f"{where}: {first.get('msg', 'invalid request')}",
        # loc/msg/type only: the offending input may hold NaN, which JSON cannot carry.
        "errors": jsonable_encoder([{key: e.get(key) for key in ("loc", "msg", "type")}
                                    for e in errors])})


async def _user_error(_: Request, exc: FlairError) -> JSONResponse:
    return JSONResponse(status_code=422, content={"detail": str(exc)})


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
