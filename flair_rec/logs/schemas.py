"""The decision log's schemas (decisions, feedback, episodes, OBP's long table), its part files'
names and its state file ``_log.json``."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import pyarrow as pa

from flair_rec.errors import LogError
from flair_rec.utils import (
    process_alive,
)

DECISION_SCHEMA = pa.schema(
    [
        pa.field("run_id", pa.string()),
        pa.field("policy_version", pa.string()),
        pa.field("index_version", pa.string()),
        pa.field("episode_id", pa.int64()),
        pa.field("step", pa.int32()),
        pa.field("env_index", pa.int32()),
        pa.field("timestamp", pa.timestamp("us")),
        pa.field("state", pa.list_(pa.float32())),
        pa.field("candidate_ids", pa.list_(pa.int64())),
        pa.field("candidate_scores", pa.list_(pa.float32())),
        pa.field("slate_ids", pa.list_(pa.int64())),
        pa.field("slate_pscore", pa.float64()),
        pa.field("pscore_item_position", pa.list_(pa.float64())),
        pa.field("pscore_cascade", pa.list_(pa.float64())),
        pa.field("clicks", pa.list_(pa.int8())),
        pa.field("reward", pa.float64()),
        pa.field("terminated", pa.bool_()),
        pa.field("truncated", pa.bool_()),
        pa.field("epsilon", pa.float32()),
        pa.field("query_noise", pa.float32()),
        # string-id catalogs: the catalog's own ids of slate_ids / candidate_ids (null else)
        pa.field("slate_keys", pa.list_(pa.string())),
        pa.field("candidate_keys", pa.list_(pa.string())),
        # served decisions: the response's request_id and the client's optional ids
        pa.field("request_id", pa.string()),
        pa.field("user_id", pa.string()),
        pa.field("session_id", pa.string()),
        # the page slot of the slate's first item (item j is at slot position + j); null = 0
        pa.field("position", pa.int32()),
    ]
)


# Columns added after the first logs were written: a part without one reads it as null
# (e.g. ``pscore_cascade``, so an older log still evaluates with every estimator but RIPS).
OPTIONAL_COLUMNS: frozenset[str] = frozenset({"pscore_cascade", "slate_keys", "candidate_keys",
                                              "request_id", "user_id", "session_id",
                                              "position"})


# The feedback log (``flair-rec serve --feedback-dir``): one row per feedback event on a
# served slate, joined to the decision log by request_id (``flair_rec.feedback``); its columns
# are the decision log's of the same names.
FEEDBACK_SCHEMA = pa.schema(
    [DECISION_SCHEMA.field(name) for name in ("request_id", "timestamp", "reward", "clicks")]
)


EPISODE_SCHEMA = pa.schema(
    [
        pa.field("run_id", pa.string()),
        pa.field("agent", pa.string()),
        pa.field("env", pa.string()),
        pa.field("seed", pa.int64()),
        pa.field("global_step", pa.int64()),
        pa.field("episode", pa.int64()),
        pa.field("return", pa.float64()),
        pa.field("length", pa.int64()),
        pa.field("eval", pa.bool_()),
        pa.field("wall_time", pa.float64()),
    ]
)


PART_PATTERN = re.compile(r"^part-(\d{5,})\.parquet$")


TEMP_PATTERN = re.compile(r"^\.part-(\d{5,})\.parquet\.tmp$")


LOG_STATE_FILE = "_log.json"
"""The state of a log folder (module docstring): ``{"state": "writing" | "complete" | "open",
"command", "pid", "host", "started_at", "finished_at", "parts": {name: rows}}``."""


LOG_STATES = ("writing", "complete", "open")


OBP_SCHEMA = pa.schema(
    [
        pa.field("slate_id", pa.int64()),
        pa.field("position", pa.int64()),
        pa.field("action", pa.int64()),
        pa.field("reward", pa.float64()),
        pa.field("pscore", pa.float64()),
        pa.field("pscore_item_position", pa.float64()),
        pa.field("pscore_cascade", pa.float64()),
    ]
)


def part_name(index: int) -> str:
    """File name of part ``index``: ``part-00000.parquet``."""
    return f"part-{index:05d}.parquet"


def _part_index(name: str) -> int:
    return int(PART_PATTERN.match(name).group(1))


def _temp_name(index: int) -> str:
    return f".{part_name(index)}.tmp"


def list_parts(directory: str | os.PathLike) -> list[str]:
    """Visible part file names in ``directory``, in part order (empty if none / missing)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = [
        (int(match.group(1)), name)
        for name in os.listdir(directory)
        if (match := PART_PATTERN.match(name))
    ]
    return [name for _, name in sorted(found)]


def read_log_state(directory: str | os.PathLike) -> dict[str, Any] | None:
    """The folder's ``_log.json`` (None when it has none: a log written before the file
    existed, or by another tool); LogError when it cannot be read."""
    path = Path(directory) / LOG_STATE_FILE
    if not path.exists():
        return None
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise LogError(f"{path}: cannot be read as the log's state "
                       f"({type(exc).__name__})") from None
    if not isinstance(state, dict) or state.get("state") not in LOG_STATES or (
            state["state"] == "complete" and not isinstance(state.get("parts"), dict)):
        raise LogError(f"{path}: not a log state record (field 'state' must be one of "
                       f"{', '.join(LOG_STATES)}; a complete log lists its 'parts')")
    return state


def _check_state(directory: Path, kind: str, parts: list[str],
                 allow_incomplete: bool) -> dict[str, Any] | None:
    """Refuse a log its writer did not finish, or a finished one whose parts changed."""
    state = read_log_state(directory)
    if state is None or state["state"] == "open" or allow_incomplete:
        return state
    if state["state"] == "writing":
        pid = state.get("pid")
        alive = (state.get("host") == os.uname().nodename and isinstance(pid, int)
                 and process_alive(pid))
        what = "is still writing it" if alive else "did not finish it (killed?)"
        raise LogError(f"{directory}: incomplete {kind} log: its writer "
                       f"({str(state.get('command') or '?')[:120]}, process {pid}, started "
                       f"{state.get('started_at')}) {what}; {LOG_STATE_FILE} says 'writing'. "
                       f"Re-run the command into a new folder (a training run's log: "
                       f"flair-rec train --resume finishes it)")
    listed = state["parts"]
    missing = [name for name in listed if name not in parts]
    extra = [name for name in parts if name not in listed]
    if missing or extra:
        name, why = ((missing[0], "is listed in it but missing") if missing
                     else (extra[0], "is not listed in it (added after the log was finished?)"))
        raise LogError(f"{directory}: {kind} log does not match its {LOG_STATE_FILE}: part "
                       f"{name} {why}")
    return state
