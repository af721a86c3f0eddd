"""Micro-batching: one compute thread per worker process answers the recommend requests.

The event loop only parses requests and hands them to :class:`MicroBatcher`; the thread
takes the first waiting request, gathers the ones that wait behind it (up to
``max_batch`` states, for at most ``max_wait`` seconds) and answers them with one call
(``Recommender.recommend_many``: one actor and one selection run, each request's own
``m``, ``exclude`` and ε, every answer the one it would get alone). So the loop stays free
for ``/healthz`` and ``/readyz`` whatever the recommend load (onnxruntime and faiss release
the GIL while they compute), and under load the per-call costs are shared.

``max_batch = 1`` answers every request on its own (still off the loop).
"""

from __future__ import annotations

import asyncio
import collections
import threading
import time
from collections.abc import Callable
from typing import Any

MAX_WAIT_LIMIT_S = 0.001
"""The longest ``max_wait`` accepted: a request never waits more than 1 ms for company."""
MAX_BATCH_DEFAULT = 64
"""Most states one micro-batch gathers (``flair-rec serve --max-batch``)."""
MAX_WAIT_MS_DEFAULT = 0.0
"""How long the first request of a micro-batch waits for others (``--max-wait-ms``): by
default only the requests already waiting join it."""


class Job:
    """One request waiting for the compute thread: ``rows`` states; ``payload`` is whatever
    ``process`` needs. ``process`` calls :meth:`finish` or :meth:`fail` exactly once."""

    __slots__ = ("rows", "payload", "_future", "_loop")

    def __init__(self, rows: int, payload: Any) -> None:
        self.rows = int(rows)
        self.payload = payload
        self._future: asyncio.Future | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    def finish(self, result: Any) -> None:
        self._loop.call_soon_threadsafe(_settle, self._future, result, None)

    def fail(self, error: BaseException) -> None:
        self._loop.call_soon_threadsafe(_settle, self._future, None, error)


def _settle(future: asyncio.Future, result: Any, error: BaseException | None) -> None:
    if future.cancelled():  # the client went away
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(result)


class MicroBatcher:
    """Gathers jobs for ``process(list[Job])``, run in one thread (started on first use)."""

    def __init__(self, process: Callable[[list[Job]], None], *, max_batch: int,
                 max_wait: float) -> None:
        self.process = process
        self.max_batch = int(max_batch)
        self.max_wait = float(max_wait)
        self._jobs: collections.deque[Job] = collections.deque()
        self._ready = threading.Condition()
        self._thread: threading.Thread | None = None
        self._stop = False

    async def submit(self, job: Job) -> Any:
        """Queue ``job`` and wait for its answer (or its exception)."""
        job._loop = asyncio.get_running_loop()
        job._future = job._loop.create_future()
        with self._ready:
            if self._thread is None:
                self._stop = False
                self._thread = threading.Thread(target=self._run, name="recommend",
                                                daemon=True)
                self._thread.start()
            self._jobs.append(job)
            self._ready.notify()
        return await job._future

    def close(self) -> None:
        """Stop the thread once the jobs queued now are answered."""
        with self._ready:
            self._stop = True
            self._ready.notify()
            thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=30)

    def _run(self) -> None:
        while True:
            batch = self._gather()
            if batch is None:
                return
            try:
                self.process(batch)
            except BaseException as exc:  # noqa: BLE001 - never lose the thread
                for job in batch:
                    job.fail(exc)

    def _gather(self) -> list[Job] | None:
        """The next batch: the first waiting job plus those behind it (``max_batch`` states,
        ``max_wait`` seconds at most); None once closed and drained."""
        with self._ready:
            while not self._jobs:
                if self._stop:
                    return None
                self._ready.wait()
            batch = [self._jobs.popleft()]
            rows = batch[0].rows
            deadline = time.monotonic() + self.max_wait
            while rows < self.max_batch:
                if not self._jobs:
                    left = deadline - time.monotonic()
                    if left <= 0 or self._stop:
                        break
                    self._ready.wait(left)
                    continue
                if rows + self._jobs[0].rows > self.max_batch:
                    break
                job = self._jobs.popleft()
                batch.append(job)
                rows += job.rows
            return batch
