"""What one server process holds: :class:`ServingState` (the served bundle version, its two
logs, the compute thread, the metrics, reload) and :class:`ServeOptions`, the settings
``create_app`` checks before anything is opened. The routes (``flair_rec.serving.routes``)
read it as ``app.state.serving``; this module knows nothing of HTTP.
"""

from __future__ import annotations

import asyncio
import functools
import itertools
import math
import os
import secrets
import sys
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic_core import to_json

from flair_rec.errors import FlairError, UsageError
from flair_rec.serving.batching import (
    MAX_BATCH_DEFAULT,
    MAX_WAIT_LIMIT_S,
    MAX_WAIT_MS_DEFAULT,
    Job,
    MicroBatcher,
)
from flair_rec.serving.middleware import BODY_TIMEOUT_S
from flair_rec.serving.recommender import Recommendation, Recommender
from flair_rec.serving.schemas import MAX_BATCH
from flair_rec.serving.served_log import (
    LOG_FLUSH_SECONDS,
    LogWriter,
    decision_log,
    feedback_log,
    feedback_rows,
    nullable,
    served_rows,
)

MAX_BODY_BYTES = 1 << 20  # 1 MiB


@dataclass(frozen=True, kw_only=True)
class ServeOptions:
    """The settings of one server (the keyword arguments of ``create_app``)."""

    log_dir: str | Path | None = None
    epsilon: float = 0.0
    explore_pool: str = "catalog"
    seed: int | None = None
    max_body_bytes: int = MAX_BODY_BYTES
    faiss_threads: int = 1
    ort_threads: int = 1
    max_batch: int = MAX_BATCH_DEFAULT
    max_wait_ms: float = MAX_WAIT_MS_DEFAULT
    strict_exclude: bool = False
    body_timeout: float = BODY_TIMEOUT_S
    log_flush_seconds: float = LOG_FLUSH_SECONDS
    feedback_dir: str | Path | None = None
    admin_token: str | None = None
    reload_watch_seconds: float | None = None

    def check(self) -> None:
        """UsageError naming the command-line option of the first bad setting."""
        if not 0.0 <= self.epsilon <= 1.0:
            raise UsageError(f"--epsilon must be in [0, 1], got {self.epsilon}")
        for name, value in (("--body-timeout", self.body_timeout),
                            ("--log-flush-seconds", self.log_flush_seconds)):
            if not (math.isfinite(value) and value > 0):
                raise UsageError(f"{name} {value}: must be a positive number of seconds")
        value = self.reload_watch_seconds
        if value is not None and not (math.isfinite(value) and value > 0):
            raise UsageError(f"--reload-watch {value}: must be a positive number of seconds")
        for name, value, top in (("--faiss-threads", self.faiss_threads, 256),
                                 ("--ort-threads", self.ort_threads, 256),
                                 ("--max-batch", self.max_batch, MAX_BATCH)):
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= top:
                raise UsageError(f"{name} {value}: must be an integer in 1..{top}")
        if not (math.isfinite(self.max_wait_ms)
                and 0 <= self.max_wait_ms <= MAX_WAIT_LIMIT_S * 1e3):
            raise UsageError(f"--max-wait-ms {self.max_wait_ms}: must be in "
                             f"0..{MAX_WAIT_LIMIT_S * 1e3:g}")
        if self.admin_token is not None and len(self.admin_token) < 16:
            raise UsageError("--admin-token: use at least 16 characters")

    def settings(self) -> dict[str, Any]:
        """The serving settings ``GET /v1/metadata`` shows."""
        return {"epsilon": self.epsilon, "logging": self.log_dir is not None,
                "max_batch": self.max_batch, "max_wait_ms": self.max_wait_ms}


class Served:
    """One loaded bundle version: what a request is answered from, start to end.

    Immutable once built; a reload builds a new one (the bundle fully opened and checked)
    and swaps the state's reference in one assignment, so a request that picked the old
    one finishes on it and is logged with its versions.
    """

    __slots__ = ("manifest", "recommender")

    def __init__(self, recommender: Recommender) -> None:
        self.recommender = recommender
        self.manifest = recommender.manifest


class ServingState:
    """One server process: the version it serves, its logs, compute thread and metrics."""

    def __init__(self, bundle_dir: str | Path, options: ServeOptions) -> None:
        from flair_rec.serving.metrics import ServerMetrics

        options.check()
        self.options = options
        self.served = self.open_bundle(bundle_dir)  # replaced by reload(): one reference
        _check_log_dirs(options.log_dir, options.feedback_dir)
        self.rng = np.random.default_rng(options.seed)
        self.decisions: LogWriter | None = None  # opened by the lifespan
        self.feedback: LogWriter | None = None
        self.ready = False
        # request ids: a random token per worker process + the slate's number in the process
        self.token = secrets.token_hex(8)
        self._slates = itertools.count(1)
        # decision log episode ids, unique across workers: process id x 2^32 + request number
        self._request_base = os.getpid() << 32
        self._requests = itertools.count(1)
        self.metrics = ServerMetrics()
        self.batcher = MicroBatcher(self.answer, max_batch=options.max_batch,
                                    max_wait=options.max_wait_ms / 1e3)
        self._reload_lock = asyncio.Lock()
        self.watched = {"bundle": Path(bundle_dir), "stamp": manifest_stamp(Path(bundle_dir))}

    def open_bundle(self, path: str | Path) -> Served:
        o = self.options
        return Served(Recommender(path, explore_pool=o.explore_pool,
                                  faiss_threads=o.faiss_threads, intra_op_threads=o.ort_threads,
                                  strict_exclude=o.strict_exclude))

    def logs_open(self) -> bool:
        """Whether every log the server was started with is open."""
        return all(log is not None for log, wanted in
                   ((self.decisions, self.options.log_dir),
                    (self.feedback, self.options.feedback_dir)) if wanted is not None)

    # ------------------------------------------------------------------- answers
    def answer(self, jobs: list[Job]) -> None:
        """The compute thread: answer a micro-batch of recommend jobs (each job's payload is
        ``(served, request, states, batched)``); jobs of one bundle version share one call."""
        start = 0
        while start < len(jobs):  # a reload mid-batch: one call per version
            served = jobs[start].payload[0]
            end = start + 1
            while end < len(jobs) and jobs[end].payload[0] is served:
                end += 1
            self._answer_version(served, jobs[start:end])
            start = end

    def _answer_version(self, served: Served, jobs: list[Job]) -> None:
        recommender = served.recommender
        checked, asked = [], []
        for job in jobs:  # each request is checked on its own: a bad one fails alone
            _, request, states, _ = job.payload
            m = served.manifest.m if request.m is None else request.m
            try:
                checked.append(recommender.request(states, m, request.exclude,
                                                   epsilon=self.options.epsilon, rng=self.rng))
                asked.append(job)
            except FlairError as exc:
                job.fail(exc)
        if not asked:
            return
        recs = recommender.recommend_many(checked)
        self.metrics.observe_recommend(len(asked), sum(len(rec) for rec in recs),
                                       int(sum(int(rec.excluded_unknown.sum()) for rec in recs)),
                                       recommender.last_timings)
        for job, rec in zip(asked, recs, strict=True):
            _, request, states, batched = job.payload
            request_ids = [f"{self.token}-{next(self._slates)}" for _ in range(len(rec))]
            if self.decisions is not None:
                number = self._request_base + next(self._requests)
                self.decisions.add(functools.partial(
                    served_rows, states=states, rec=rec, request_ids=request_ids,
                    user_id=request.user_id, session_id=request.session_id, served=served,
                    request_number=number), len(rec))
            # Serialised here (pydantic-core's JSON encoder), off the event loop: FastAPI
            # would otherwise re-validate the body against RecommendResponse, which
            # documents it in the OpenAPI schema.
            job.finish(to_json(response(rec, batched, request_ids,
                                        served.manifest.policy_version,
                                        served.manifest.index_version)))

    def log_feedback(self, events: list) -> None:
        self.feedback.add(functools.partial(feedback_rows, events=events), len(events))

    # ------------------------------------------------------------------ lifespan
    @asynccontextmanager
    async def lifespan(self, _: Any):
        """Open the logs, serve, then answer what is queued and close the logs."""
        o = self.options
        if o.log_dir is not None:
            self.decisions = decision_log(Path(o.log_dir), epsilon=o.epsilon,
                                          flush_seconds=o.log_flush_seconds,
                                          counters=self.metrics.log_counter("decision"))
        if o.feedback_dir is not None:
            self.feedback = feedback_log(Path(o.feedback_dir), flush_seconds=o.log_flush_seconds,
                                         counters=self.metrics.log_counter("feedback"))
        manifest = self.served.manifest
        self.metrics.set_model(model_version=manifest.policy_version,
                               index_version=manifest.index_version, agent=manifest.agent)
        self.ready = True
        watcher = None
        if o.reload_watch_seconds is not None:
            watcher = asyncio.create_task(self.watch(o.reload_watch_seconds))
        try:
            yield
        finally:
            self.ready = False
            if watcher is not None:
                watcher.cancel()
            await asyncio.to_thread(self.batcher.close)  # answers what is queued, then stops
            for name in ("decisions", "feedback"):
                if getattr(self, name) is not None:
                    getattr(self, name).close()
                    setattr(self, name, None)
            self.metrics.stop()

    # -------------------------------------------------------------------- reload
    async def reload(self, path: Path) -> dict[str, Any]:
        """Open ``path`` fully off the event loop (requests go on meanwhile on the old
        version), then swap it in; FlairError if it cannot be served (old one stays)."""
        async with self._reload_lock:
            old = self.served
            start = time.perf_counter()
            stamp = manifest_stamp(path)
            try:
                new = await asyncio.to_thread(self.open_bundle, path)
                _check_compatible(old.manifest, new.manifest, path)
            except FlairError:
                self.metrics.observe_reload(ok=False)
                raise
            except Exception as exc:  # noqa: BLE001 - whatever a broken bundle raises
                self.metrics.observe_reload(ok=False)
                raise FlairError(f"{str(path)[:300]}: cannot be served ({type(exc).__name__}: "
                                 f"{str(exc).splitlines()[0] if str(exc) else ''})"[:600]
                                 ) from None
            self.served = new  # the swap: one reference assignment
            self.watched.update(bundle=path, stamp=stamp)
            self.metrics.set_model(model_version=new.manifest.policy_version,
                                   index_version=new.manifest.index_version,
                                   agent=new.manifest.agent)
            self.metrics.observe_reload(ok=True)
            return {"status": "reloaded", "bundle": str(path),
                    "model_version": new.manifest.policy_version,
                    "index_version": new.manifest.index_version,
                    "num_items": new.manifest.num_items,
                    "previous_model_version": old.manifest.policy_version,
                    "previous_index_version": old.manifest.index_version,
                    "seconds": round(time.perf_counter() - start, 3)}

    async def watch(self, period: float) -> None:
        """Reload when the watched bundle's manifest.json changes (a `bundle update` in
        place renames a new folder over it). A bundle that fails to open is reported once
        per change and the old version goes on serving."""
        while True:
            await asyncio.sleep(period)
            stamp = manifest_stamp(self.watched["bundle"])
            if stamp is None or stamp == self.watched["stamp"]:
                continue
            try:
                await self.reload(self.watched["bundle"])
            except FlairError as exc:
                self.watched["stamp"] = stamp
                print(f"flair-rec serve: reload of {self.watched['bundle']} failed, still "
                      f"serving index {self.served.manifest.index_version}: {exc}",
                      file=sys.stderr, flush=True)


def response(rec: Recommendation, batched: bool, request_ids: list[str],
             model_version: str, index_version: str) -> dict[str, Any]:
    """The JSON answer of one request: the catalog's own ids, candidates without padding."""
    valid = rec.candidate_positions >= 0
    padded = not valid.all()
    candidates = ([row[ok].tolist() for row, ok in zip(rec.candidate_ids, valid, strict=True)]
                  if padded else rec.candidate_ids.tolist())
    candidate_scores = [nullable(row[ok].astype(np.float64))
                        for row, ok in zip(rec.candidate_scores, valid, strict=True)]
    out = {
        "request_id": request_ids,
        "items": rec.item_ids.tolist(),
        "scores": [nullable(row) for row in rec.scores.astype(np.float64)],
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


def manifest_stamp(bundle_dir: Path) -> tuple[int, int, int] | None:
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


def _check_log_dirs(log_dir: str | Path | None, feedback_dir: str | Path | None) -> None:
    """Fail here, before the server binds its port, not in the lifespan start-up (where
    uvicorn would print a traceback): opening a writer creates and checks the folder, and
    a file is written there (a read-only folder would otherwise drop every row)."""
    from flair_rec.logs import FEEDBACK_SCHEMA, DecisionLogWriter

    if log_dir is not None and feedback_dir is not None and (
            Path(log_dir).resolve() == Path(feedback_dir).resolve()):
        raise UsageError(f"--feedback-dir {feedback_dir}: must not be the --log-dir (a log "
                         f"folder holds one log)")
    if log_dir is not None:
        DecisionLogWriter(log_dir).close()
        _check_writable(Path(log_dir), "--log-dir")
    if feedback_dir is not None:
        DecisionLogWriter(feedback_dir, schema=FEEDBACK_SCHEMA).close()
        _check_writable(Path(feedback_dir), "--feedback-dir")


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
