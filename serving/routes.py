"""The HTTP routes: each checks its request and hands it to the process's
:class:`~flair_rec.serving.state.ServingState` (``app.state.serving``).

Every refusal is a ``UsageError`` (422, one-line ``detail``) raised before the request
reaches the compute thread, or a JSON answer with its own status (401 / 403 / 404 / 409).
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import secrets
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from flair_rec.errors import FlairError, UsageError
from flair_rec.serving.batching import Job
from flair_rec.serving.schemas import (
    MAX_NEIGHBOURS,
    MAX_PATH_BYTES,
    Feedback,
    FeedbackRequest,
    RecommendRequest,
    RecommendResponse,
)
from flair_rec.serving.state import ServingState

router = APIRouter()

REQUEST_ID = re.compile(r"[0-9a-f]{16}-[1-9][0-9]{0,18}")
_LOOPBACK = ("127.0.0.1", "::1", "localhost")


def _serving(http: Request) -> ServingState:
    return http.app.state.serving


@router.get("/healthz")
async def healthz(http: Request) -> dict[str, Any]:
    """Liveness: the bundle is loaded; with a decision log, this worker's log counters
    (rows logged, rows dropped because they could not be written, last error)."""
    state = _serving(http)
    served = state.served
    body: dict[str, Any] = {"status": "ok", "model_version": served.manifest.policy_version,
                            "index_version": served.manifest.index_version}
    if state.decisions is not None:
        body["decision_log"] = state.decisions.stats()
    if state.feedback is not None:
        body["feedback_log"] = state.feedback.stats()
    return body


@router.get("/readyz")
async def readyz(http: Request) -> Response:
    """Readiness: 200 once this worker serves (bundle opened, its ONNX sessions and index
    loaded, its logs open) and until it shuts down; 503 otherwise. Liveness is
    ``/healthz``: a worker can be alive and not (or no longer) ready."""
    state = _serving(http)
    if state.ready and state.logs_open():
        return JSONResponse({"status": "ready",
                             "model_version": state.served.manifest.policy_version})
    return JSONResponse(status_code=503, content={"status": "not ready"})


@router.get("/metrics")
async def prometheus(http: Request) -> Response:
    """Every worker's counters, totalled, in the Prometheus text format (docs/bundle.md)."""
    from prometheus_client.exposition import CONTENT_TYPE_PLAIN_0_0_4

    return Response(await asyncio.to_thread(_serving(http).metrics.render),
                    media_type=CONTENT_TYPE_PLAIN_0_0_4)


@router.get("/v1/metadata")
async def metadata(http: Request) -> dict[str, Any]:
    """The bundle manifest and serving settings."""
    state = _serving(http)
    info = state.served.recommender.metadata()
    info.update(state.options.settings())
    return info


@router.post("/v1/recommend", response_model=RecommendResponse)
async def recommend(request: RecommendRequest, http: Request) -> Response:
    """Slate(s) for one state or a batch of states."""
    state = _serving(http)
    served = state.served  # this request is answered and logged from this version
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
    _check_exclude(exclude, batched=batched, string_ids=recommender.item_keys is not None)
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
    body = await state.batcher.submit(Job(len(rows), (served, request, states, batched)))
    return Response(body, media_type="application/json")


@router.post("/v1/feedback")
async def feedback(request: FeedbackRequest, http: Request) -> dict[str, Any]:
    """The user's response to served slates: ``{request_id, clicks | reward}``, or a batch
    ``{"feedback": [...]}``; appended to the feedback log (``--feedback-dir``)."""
    state = _serving(http)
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
        _check_event(event, "" if single else f"feedback.{i}.", k=state.served.manifest.k,
                     token=state.token)
    if state.feedback is None:
        return JSONResponse(status_code=404, content={
            "detail": "this server does not log feedback (start it with --feedback-dir "
                      "DIR)"})
    state.log_feedback(events)
    return {"accepted": len(events)}


@router.post("/v1/admin/reload")
async def admin_reload(http: Request) -> JSONResponse:
    """Load the bundle again (after ``flair-rec bundle update``), or the bundle at
    ``{"bundle": PATH}``, and serve it from the next request on; requests in flight
    finish on the version they started with. Loopback clients only, or with the
    server's ``--admin-token``."""
    state = _serving(http)
    denied = _admin_denied(http, state.options.admin_token)
    if denied is not None:
        return denied
    path = _reload_path(await http.body(), state.watched["bundle"])
    try:
        return JSONResponse(await state.reload(path))
    except FlairError as exc:
        return JSONResponse(status_code=409, content={
            "detail": f"reload failed, still serving index "
                      f"{state.served.manifest.index_version}: {exc}"[:1000]})


def _reload_path(body: bytes, watched: Path) -> Path:
    """The bundle a reload request names (``{"bundle": PATH}``), or the watched one."""
    if not body.strip():
        return watched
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
    return Path(given or watched)


def _check_event(event: Feedback, where: str, *, k: int, token: str) -> None:
    """422 for a feedback event without clicks or reward, of a slate size the bundle
    cannot serve, or with a request id this server never gives out."""
    if event.clicks is None and event.reward is None:
        raise UsageError(f"{where}request_id {event.request_id!r}: give clicks or "
                         f"reward"[:300])
    if event.clicks is not None and not 1 <= len(event.clicks) <= k:
        raise UsageError(f"{where}clicks: {len(event.clicks)} values; a slate has "
                         f"1..{k} positions")
    if not REQUEST_ID.fullmatch(event.request_id):
        raise UsageError(f"{where}request_id {event.request_id!r} is not a request id "
                         f"of this server (they look like '{token}-1')"[:300])


def _check_exclude(exclude: Any, *, batched: bool, string_ids: bool) -> None:
    """422 for ``exclude`` ids of the other kind than the catalog's (ints vs strings), and
    for more than one list with one ``state``."""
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
    if nested and not batched and len(exclude) != 1:
        raise UsageError("'exclude' for one 'state' must be one list of item ids")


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
