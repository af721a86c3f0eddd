"""Parquet decision logs (one row per decision) and the episode log.

A decision log is a directory of part files ``part-00000.parquet``,
``part-00001.parquet``, ... with :data:`DECISION_SCHEMA` (docs/logs.md). A part is
written as ``.part-NNNNN.parquet.tmp`` and renamed when it is closed, so a
crashed writer leaves only complete, readable visible parts (plus a hidden
temp file that readers ignore and :func:`prune_parts` removes).

Whether the folder is whole is recorded in ``_log.json`` (:data:`LOG_STATE_FILE`): a
writer marks it ``writing`` before its first part and ``complete`` (with every part and its
row count) when it closes after success; the shared writers of a server mark it ``open``
(an append-only log: each visible part is whole, more may come). Readers
(:func:`open_decisions`) refuse a log marked ``writing`` (its writer was killed or is still
at work) and a ``complete`` log whose parts are not the listed ones.

The episode log ``episodes.parquet`` holds one row per finished episode
(:data:`EPISODE_SCHEMA`) and is rewritten atomically on every flush.

Importing this package does not import torch (serving writes decision logs). Its modules:
``schemas`` (the schemas and part names), ``rows`` (columns -> batches, ``decision_rows``),
``writer`` (``DecisionLogWriter``, ``_log.json``), ``readers`` (``open_decisions`` and the
other readers) and ``episodes`` (``EpisodeLog``); every name is imported here.
"""


from __future__ import annotations

from flair_rec.logs.episodes import (
    EpisodeLog,
)
from flair_rec.logs.readers import (
    iter_decision_batches,
    open_decisions,
    read_row_groups,
    slot_offsets,
    to_obp_long,
)
from flair_rec.logs.rows import (
    conform,
    decision_batch,
    decision_rows,
)
from flair_rec.logs.schemas import (
    DECISION_SCHEMA,
    EPISODE_SCHEMA,
    FEEDBACK_SCHEMA,
    LOG_STATE_FILE,
    LOG_STATES,
    OBP_SCHEMA,
    OPTIONAL_COLUMNS,
    PART_PATTERN,
    TEMP_PATTERN,
    list_parts,
    part_name,
    read_log_state,
)
from flair_rec.logs.writer import (
    DecisionLogWriter,
    prune_parts,
)

__all__ = [
    "DECISION_SCHEMA",
    "DecisionLogWriter",
    "EPISODE_SCHEMA",
    "EpisodeLog",
    "FEEDBACK_SCHEMA",
    "LOG_STATES",
    "LOG_STATE_FILE",
    "OBP_SCHEMA",
    "OPTIONAL_COLUMNS",
    "PART_PATTERN",
    "TEMP_PATTERN",
    "conform",
    "decision_batch",
    "decision_rows",
    "iter_decision_batches",
    "list_parts",
    "open_decisions",
    "part_name",
    "prune_parts",
    "read_log_state",
    "read_row_groups",
    "slot_offsets",
    "to_obp_long",
]
