"""The server's two logs, as two uses of one writer: served decisions (``--log-dir``) and
feedback (``--feedback-dir``).

:class:`LogWriter` buffers rows; a thread writes them every ``flush_seconds`` (sooner at
``part_rows`` rows) and closes the part, so a crash (kill -9) loses at most one interval.
Adding rows never raises: rows that cannot be written (a full disk) are dropped and
counted (``GET /healthz``), and the error is printed at most once per interval. What
differs between the two logs is a row dataclass and the function that turns rows into
the columns of their schema: :func:`decision_log` (:class:`ServedRow`, ``DECISION_SCHEMA``)
and :func:`feedback_log` (:class:`FeedbackRow`, ``FEEDBACK_SCHEMA``).
"""

from __future__ import annotations

import functools
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # annotations only
    from flair_rec.serving.recommender import Recommendation

LOG_FLUSH_SECONDS = 1.0
LOG_PART_ROWS = 10_000


@dataclass(frozen=True, slots=True)
class ServedRow:
    """One served slate (one row of a request), as the decision log takes it. Slates and
    candidates are bundle positions: their ids are looked up at flush time, through the
    row's own bundle version."""

    timestamp: float  # seconds since the epoch (the log converts to timestamp[us])
    request_number: int  # episode_id: unique across the server's worker processes
    row: int  # env_index: the row in the request
    state: np.ndarray  # (S,)
    candidates: np.ndarray  # (K',) positions, padding dropped
    candidate_scores: list  # (K',) None for a non-finite score
    slate: np.ndarray  # (m,) positions
    slate_pscore: float
    pscore_item_position: np.ndarray  # (m,)
    pscore_cascade: np.ndarray | None  # (m,) P(slate[:j+1]), for RIPS
    request_id: str
    user_id: str | None
    session_id: str | None
    served: Any  # the flair_rec.serving.state.Served version that answered


@dataclass(frozen=True, slots=True)
class FeedbackRow:
    """One feedback event, as the feedback log takes it."""

    timestamp: float
    request_id: str
    reward: float | None
    clicks: list[int] | None


class LogWriter:
    """Buffered rows -> parts of a ``DecisionLogWriter`` folder, written by a thread.

    ``columns(rows)`` turns a list of rows into the writer's columns. ``add`` never raises.
    """

    def __init__(self, directory: Path, columns: Callable[[list], dict[str, Any]], *,
                 kind: str, schema: Any = None, flush_seconds: float = LOG_FLUSH_SECONDS,
                 part_rows: int = LOG_PART_ROWS, counters: tuple | None = None) -> None:
        from flair_rec.logs import DecisionLogWriter

        # shared: with --workers N every worker process appends parts to the same folder
        self.directory = directory
        self.kind = kind
        self.columns = columns
        self.writer = DecisionLogWriter(directory, shared=True, rows_per_part=part_rows,
                                        row_group_size=part_rows, schema=schema)
        self.flush_seconds = float(flush_seconds)
        self.part_rows = int(part_rows)
        self.rows: list = []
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
        self._thread = threading.Thread(target=self._run, name=f"{kind}-log", daemon=True)
        self._thread.start()

    def add(self, make_rows: Callable[[float], list], count: int) -> None:
        """Buffer the rows ``make_rows(now)`` makes (``count`` of them: what is dropped if
        making them fails); ``now`` is the time of the event, seconds since the epoch."""
        now = time.time()
        try:
            rows = make_rows(now)
            with self.lock:
                self.rows.extend(rows)
                pending = len(self.rows)
                if pending >= self.part_rows:
                    self._wake.set()
            self._pending(pending)
        except Exception as exc:  # noqa: BLE001 - logging never fails a request
            self._failed(exc, count)

    def stats(self) -> dict[str, Any]:
        """What ``GET /healthz`` reports about this worker's log."""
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
                    self.writer.write(self.columns(chunk))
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


def decision_log(directory: Path, *, epsilon: float = 0.0, **options: Any) -> LogWriter:
    """The decision log of served slates (:class:`ServedRow` rows); ``epsilon`` is the
    server's, logged with every row. ``options``: those of :class:`LogWriter`."""
    return LogWriter(directory, functools.partial(decision_columns, epsilon=epsilon),
                     kind="decision", **options)


def feedback_log(directory: Path, **options: Any) -> LogWriter:
    """The feedback log (:class:`FeedbackRow` rows). ``options``: those of :class:`LogWriter`."""
    from flair_rec.logs import FEEDBACK_SCHEMA

    return LogWriter(directory, feedback_columns, kind="feedback", schema=FEEDBACK_SCHEMA,
                     **options)


def served_rows(now: float, states: np.ndarray, rec: Recommendation, request_ids: list[str],
                user_id: str | None, session_id: str | None, *, served: Any,
                request_number: int) -> list[ServedRow]:
    """The rows of one answered request; ``served`` is the bundle version that answered it
    (its run id, policy and index versions go into every row)."""
    rows = []
    for b in range(len(rec)):
        candidates = rec.candidate_positions[b]
        valid = candidates >= 0
        rows.append(ServedRow(
            timestamp=now, request_number=request_number, row=b, state=states[b],
            candidates=candidates[valid],
            candidate_scores=nullable(rec.candidate_scores[b][valid]),
            slate=rec.item_positions[b], slate_pscore=float(rec.slate_pscore[b]),
            pscore_item_position=rec.pscore_item_position[b],
            pscore_cascade=None if rec.pscore_cascade is None else rec.pscore_cascade[b],
            request_id=request_ids[b], user_id=user_id, session_id=session_id, served=served))
    return rows


def decision_columns(rows: list[ServedRow], *, epsilon: float) -> dict[str, Any]:
    """Served rows -> the columns of the decision log (``flair_rec.logs.decision_rows``)."""
    from flair_rec.logs import decision_rows

    versions = [row.served for row in rows]  # a reload changes it mid-part
    keys = {}
    if versions[0].recommender.item_keys is not None:  # string ids next to the int64 ones
        keys = {"slate_keys": _key_lists(versions, [row.slate for row in rows]),
                "candidate_keys": _key_lists(versions, [row.candidates for row in rows])}
    # bundle positions -> the int64 ids of each row's own version
    return decision_rows(
        **keys,
        request_id=[row.request_id for row in rows], user_id=[row.user_id for row in rows],
        session_id=[row.session_id for row in rows],
        run_id=[v.manifest.run_id for v in versions],
        policy_version=[v.manifest.policy_version for v in versions],
        index_version=[v.manifest.index_version for v in versions],
        timestamp=np.asarray([row.timestamp for row in rows], dtype=np.float64),
        episode_id=np.asarray([row.request_number for row in rows], dtype=np.int64),
        step=0,
        env_index=np.asarray([row.row for row in rows]),
        state=tuple(row.state for row in rows),  # (n, S)
        candidates=[row.served.recommender.item_ids[row.candidates] for row in rows],
        candidate_scores=[row.candidate_scores for row in rows],
        slate=[row.served.recommender.item_ids[row.slate] for row in rows],
        slate_pscore=np.asarray([row.slate_pscore for row in rows], dtype=np.float64),
        pscore_item_position=[row.pscore_item_position for row in rows],
        pscore_cascade=[row.pscore_cascade for row in rows],
        epsilon=epsilon, query_noise=0.0)


def feedback_rows(now: float, events: list) -> list[FeedbackRow]:
    """The rows of one ``POST /v1/feedback`` (its ``Feedback`` events)."""
    return [FeedbackRow(timestamp=now, request_id=event.request_id, reward=event.reward,
                        clicks=event.clicks) for event in events]


def feedback_columns(rows: list[FeedbackRow]) -> dict[str, Any]:
    """Feedback rows -> the columns of ``FEEDBACK_SCHEMA``."""
    return {"timestamp": np.asarray([row.timestamp for row in rows], dtype=np.float64),
            "request_id": [row.request_id for row in rows],
            "reward": [row.reward for row in rows], "clicks": [row.clicks for row in rows]}


def _key_lists(versions: list, rows: list) -> Any:
    """The ``slate_keys`` / ``candidate_keys`` column of rows that may come from several
    bundle versions (each row's positions map to keys through its own version's table)."""
    import pyarrow as pa

    parts, start = [], 0
    for end in range(1, len(versions) + 1):
        if end == len(versions) or versions[end] is not versions[start]:
            parts.append(versions[start].recommender.key_lists(list(rows[start:end])))
            start = end
    return parts[0] if len(parts) == 1 else pa.concat_arrays(parts)


def nullable(scores: np.ndarray) -> list:
    """Scores as a list, None for the non-finite ones (null in JSON and in the log)."""
    values = scores.tolist()
    if np.isfinite(scores).all():
        return values
    return [v if math.isfinite(v) else None for v in values]


def _ignore(_: float) -> None:
    """A metrics callback that counts nothing (a log made without ``counters``)."""
