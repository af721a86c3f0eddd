"""Joining served decisions with their feedback: ``flair-rec logs join`` (docs/feedback.md).

The server logs each served slate (``--log-dir``, a decision log with a ``request_id``
per row) and each feedback event (``--feedback-dir``, a feedback log:
:data:`flair_rec.logs.FEEDBACK_SCHEMA`). :func:`join_feedback` writes a decision log whose
``reward`` and ``clicks`` come from the feedback, so ``flair-rec evaluate`` accepts it.

The rules, in order:

* feedback events without a request id, with a non-finite reward, or with neither reward
  nor clicks are *invalid* and ignored; so is an event whose ``clicks`` do not have one
  value per slate position of its decision;
* several events for one request id: the last one (by timestamp, then log order) counts;
* a decision's ``reward`` is its event's ``reward``, or the number of its clicks when the
  event has clicks only; ``clicks`` are the event's (null when it sent a reward only);
* a decision without (valid) feedback whose timestamp is within ``wait_seconds`` of the
  newest decision of the log is *pending* (its feedback may still come): left out;
* any other decision without feedback follows ``missing``: ``"zero"`` (the default: no
  feedback means no click -- reward 0 and clicks all 0) or ``"drop"`` (left out);
* feedback whose request id is in no decision (*orphans*) is counted and ignored.

Refused before anything is written: a decision without a request id, a request id logged
twice (a copied part: the join would double those decisions) and decisions of different
slate sizes (one size per log for now; ``_check_slate_size``).

The feedback log is read into memory (one row per event); the decision log streams, after
one pass over its ``request_id``, ``slate_ids`` and ``timestamp`` columns for the checks
(the request ids are held in memory for it).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from flair_rec.errors import LogError, UsageError

MISSING_RULES = ("zero", "drop")
SUMMARY_FILE = "_join.json"  # '_': ignored by pyarrow.dataset / pandas readers of the folder


@dataclass
class JoinSummary:
    """What a join wrote and why rows were left out."""

    out: str
    decisions: int
    """Decisions read."""
    written: int
    """Decisions written (with feedback, plus those without when ``missing="zero"``)."""
    with_feedback: int
    without_feedback: int
    """Decisions without valid feedback that were written with reward 0 or dropped."""
    pending: int
    """Decisions without feedback younger than ``wait_seconds``: left out."""
    feedback_events: int
    invalid_feedback: int
    duplicate_feedback: int
    """Events superseded by a later event for the same request id."""
    orphan_feedback: int
    """Valid events for request ids that no decision has."""
    missing: str
    wait_seconds: float
    parts: list[str]
    seconds: float

    def to_dict(self) -> dict:
        return asdict(self)

    def line(self) -> str:
        return (f"joined {self.decisions} decisions with {self.feedback_events} feedback "
                f"events -> {self.written} decisions in {self.out} ({self.with_feedback} with "
                f"feedback, {self.without_feedback} without: "
                f"{'reward 0' if self.missing == 'zero' else 'dropped'}; {self.pending} "
                f"pending; feedback: {self.invalid_feedback} invalid, "
                f"{self.duplicate_feedback} superseded, {self.orphan_feedback} for no "
                f"decision)")


@dataclass
class _Feedback:
    """The valid, de-duplicated feedback events, aligned arrays."""

    ids: pa.Array  # string, unique
    reward: np.ndarray  # (n,) float64, NaN where the event sent clicks only
    clicks: list  # per event: list of 0/1 or None
    events: int
    invalid: int
    duplicates: int


def _read_feedback(directory: Path) -> _Feedback:
    from flair_rec.logs import FEEDBACK_SCHEMA, open_decisions

    table = open_decisions(directory, schema=FEEDBACK_SCHEMA).to_table()
    events = table.num_rows
    ids = np.asarray(table.column("request_id").to_pylist(), dtype=object)
    reward = pc.fill_null(table.column("reward"), np.nan).to_numpy(zero_copy_only=False)
    reward = np.asarray(reward, dtype=np.float64)
    had_reward = table.column("reward").is_valid().to_numpy(zero_copy_only=False)
    clicks = table.column("clicks").to_pylist()
    has_clicks = np.asarray([c is not None for c in clicks], dtype=bool)
    valid = (np.asarray([i is not None for i in ids], dtype=bool)
             & (has_clicks | np.asarray(had_reward, dtype=bool))
             & (np.isfinite(reward) | ~np.asarray(had_reward, dtype=bool)))
    valid &= np.asarray([c is None or all(v in (0, 1) for v in c) for c in clicks], dtype=bool)
    times = table.column("timestamp").cast(pa.int64())
    times = np.asarray(pc.fill_null(times, np.iinfo(np.int64).min).to_numpy(), np.int64)
    rows = np.flatnonzero(valid)
    # last event per request id: stable sort by time, then keep each id's last occurrence
    rows = rows[np.argsort(times[rows], kind="stable")]
    reversed_rows = rows[::-1]
    _, first = np.unique(ids[reversed_rows].astype(str), return_index=True)
    keep = np.sort(reversed_rows[first])
    return _Feedback(ids=pa.array(ids[keep].tolist(), type=pa.string()), reward=reward[keep],
                     clicks=[clicks[i] for i in keep], events=events,
                     invalid=int((~valid).sum()), duplicates=int(len(rows) - len(keep)))


def join_feedback(decisions: str | Path, feedback: str | Path, out: str | Path, *,
                  missing: str = "zero", wait_seconds: float = 0.0,
                  rows_per_part: int = 100_000, batch_size: int = 65_536) -> JoinSummary:
    """Join the served decision log ``decisions`` with the feedback log ``feedback`` into a
    new decision log ``out`` (the rules are in the module docstring)."""
    from flair_rec.logs import DecisionLogWriter, list_parts, open_decisions

    if missing not in MISSING_RULES:
        raise UsageError(f"--missing {missing!r}: expected one of {', '.join(MISSING_RULES)}")
    if not (math.isfinite(wait_seconds) and wait_seconds >= 0):
        raise UsageError(f"--wait {wait_seconds}: must be a number of seconds >= 0")
    decisions, feedback, out = Path(decisions), Path(feedback), Path(out)
    if out.resolve() in (decisions.resolve(), feedback.resolve()):
        raise UsageError(f"--out {out}: must be a new folder, not an input log")
    if out.exists() and list_parts(out):
        raise UsageError(f"--out {out}: already holds a log; choose a new folder")
    start = time.perf_counter()
    dataset = open_decisions(decisions)
    newest = _check_decisions(dataset, decisions)  # before anything is written
    fb = _read_feedback(feedback)
    pending_after = None
    if wait_seconds > 0 and newest is not None:
        pending_after = newest - int(round(wait_seconds * 1e6))

    used = np.zeros(len(fb.ids), dtype=bool)
    counts = dict(decisions=0, written=0, with_feedback=0, without_feedback=0, pending=0,
                  invalid=0)
    with DecisionLogWriter(out, rows_per_part=rows_per_part) as writer:
        for batch in dataset.to_batches(batch_size=batch_size):
            if batch.num_rows == 0:
                continue
            table = pa.Table.from_batches([batch])
            joined, stats = _join_batch(table, fb, used, missing, pending_after)
            for key, value in stats.items():
                counts[key] += value
            counts["decisions"] += table.num_rows
            if joined.num_rows:
                writer.write(joined)
                counts["written"] += joined.num_rows
    summary = JoinSummary(
        out=str(out), decisions=counts["decisions"], written=counts["written"],
        with_feedback=counts["with_feedback"], without_feedback=counts["without_feedback"],
        pending=counts["pending"], feedback_events=fb.events,
        invalid_feedback=fb.invalid + counts["invalid"], duplicate_feedback=fb.duplicates,
        orphan_feedback=int((~used).sum()), missing=missing,
        wait_seconds=float(wait_seconds), parts=writer.parts,
        seconds=time.perf_counter() - start)
    if summary.written == 0:
        raise LogError(f"{decisions}: no decision was written to {out} (of "
                       f"{summary.decisions}: {summary.pending} pending, "
                       f"{summary.without_feedback} without feedback dropped)")
    from flair_rec.utils import atomic_write_json

    atomic_write_json(out / SUMMARY_FILE, summary.to_dict())
    return summary


def _check_decisions(dataset, where: Path, batch_size: int = 262_144) -> int | None:
    """One pass over the served log's ``request_id``, ``slate_ids`` and ``timestamp``: refuse
    a row without a request id, a request id logged twice (a part copied, two logs merged:
    joining would double those decisions) and :func:`_check_slate_size`. Returns the newest
    timestamp (microseconds; None if none)."""
    from flair_rec.logs import list_parts

    ids: list[pa.Array] = []
    newest = None
    first_size: tuple[int, int] | None = None  # (row, slate size) of the first decision
    row = 0
    for batch in dataset.to_batches(columns=["request_id", "slate_ids", "timestamp"],
                                    batch_size=batch_size):
        request = batch.column("request_id")
        if request.null_count:
            bad = row + int(np.flatnonzero(request.is_null().to_numpy(zero_copy_only=False))[0])
            raise LogError(f"{where}: decision row {bad} has no request_id; logs join joins "
                           f"served decisions (flair-rec serve --log-dir)")
        ids.append(request)
        sizes = pc.fill_null(pc.list_value_length(batch.column("slate_ids")), 0)
        sizes = np.asarray(sizes.to_numpy(zero_copy_only=False), dtype=np.int64)
        if len(sizes):
            first_size = first_size or (row, int(sizes[0]))
            _check_slate_size(where, sizes, row, first_size)
        stamp = pc.max(batch.column("timestamp").cast(pa.int64())).as_py()
        if stamp is not None:
            newest = stamp if newest is None else max(newest, stamp)
        row += batch.num_rows
    if not ids:
        return newest
    codes = pa.chunked_array(ids, type=pa.string()).combine_chunks().dictionary_encode()
    indices = codes.indices.to_numpy(zero_copy_only=False)
    counts = np.bincount(indices, minlength=len(codes.dictionary))
    if counts.max(initial=0) > 1:
        again = np.flatnonzero(counts[indices] > 1)
        first, second = int(again[0]), int(again[indices[again] == indices[again[0]]][1])
        parts = list_parts(where)
        raise LogError(f"{where}: request_id {codes.dictionary[indices[first]].as_py()!r} is "
                       f"logged at decision rows {first} and {second} ({int(counts.max())} "
                       f"times at most; {int((counts > 1).sum())} request ids repeat): a served "
                       f"slate is logged once, so the log holds a copy (parts: "
                       f"{', '.join(parts[:4])}{' ...' if len(parts) > 4 else ''}); remove "
                       f"it before joining"[:400])
    return newest


def _check_slate_size(where: Path, sizes: np.ndarray, first_row: int,
                      first: tuple[int, int]) -> None:
    """Every decision of the log shows as many items as the first one: the estimators and
    ``train --logs`` take one slate size per log (mixed sizes: a later extension; this
    check is the one place that refuses them)."""
    other = np.flatnonzero(sizes != first[1])
    if len(other):
        row = first_row + int(other[0])
        raise LogError(f"{where}: decision row {row} has a slate of {int(sizes[other[0]])} "
                       f"items, row {first[0]} one of {first[1]}: logs join takes a log of one "
                       f"slate size (serve each size to its own --log-dir)")


def _join_batch(table: pa.Table, fb: _Feedback, used: np.ndarray, missing: str,
                pending_after: int | None
                ) -> tuple[pa.Table, dict[str, int]]:
    """One batch of decisions with their rewards and clicks; the rows kept."""
    request = table.column("request_id").combine_chunks()  # no nulls: _check_decisions
    n = table.num_rows
    match = pc.index_in(request, value_set=fb.ids)
    index = np.asarray(pc.fill_null(match, -1).to_numpy(zero_copy_only=False), np.int64)
    lengths = pc.fill_null(pc.list_value_length(table.column("slate_ids")), 0)
    lengths = np.asarray(lengths.to_numpy(), dtype=np.int64)
    reward = np.zeros(n)
    clicks: list = [None] * n
    has = index >= 0
    invalid = 0
    for r in np.flatnonzero(has):
        event = index[r]
        event_clicks = fb.clicks[event]
        if event_clicks is not None and len(event_clicks) != lengths[r]:
            has[r] = False  # clicks for another slate size: invalid feedback
            invalid += 1
            used[event] = True  # it named this decision: not an orphan
            continue
        used[event] = True
        clicks[r] = event_clicks
        reward[r] = fb.reward[event] if not np.isnan(fb.reward[event]) else float(
            sum(event_clicks))
    keep = has.copy()
    pending = np.zeros(n, dtype=bool)
    if pending_after is not None:
        stamps = np.asarray(pc.fill_null(table.column("timestamp").cast(pa.int64()),
                                         np.iinfo(np.int64).min).to_numpy(), np.int64)
        pending = ~has & (stamps > pending_after)
    without = ~has & ~pending
    if missing == "zero":
        keep |= without
        for r in np.flatnonzero(without):
            clicks[r] = [0] * int(lengths[r])
    stats = {"with_feedback": int(has.sum()), "without_feedback": int(without.sum()),
             "pending": int(pending.sum()), "invalid": invalid}
    table = table.set_column(table.schema.get_field_index("reward"), "reward",
                             pa.array(reward, type=pa.float64()))
    table = table.set_column(table.schema.get_field_index("clicks"), "clicks",
                             pa.array(clicks, type=pa.list_(pa.int8())))
    return table.filter(pa.array(keep)), stats


def read_summary(out: str | Path) -> dict:
    """The ``_join.json`` a join wrote into ``out``."""
    return json.loads((Path(out) / SUMMARY_FILE).read_text())
