"""Columns -> Arrow record batches of a log's schema, and :func:`decision_rows`: the one
place where a decision becomes a row (training, ``flair-rec collect`` and the server build
their rows here)."""

from __future__ import annotations

import datetime as _dt
import functools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa

from flair_rec.errors import LogError
from flair_rec.logs.schemas import DECISION_SCHEMA, FEEDBACK_SCHEMA, OPTIONAL_COLUMNS


def _is_scalar(value: Any) -> bool:
    return value is None or isinstance(
        value, str | bytes | int | float | bool | np.generic | _dt.datetime | np.datetime64
    )


def _list_array(name: str, value: Any, field: pa.Field, rows: int) -> pa.Array:
    value_type = field.type.value_type
    if isinstance(value, np.ndarray) and value.ndim == 2 and value.dtype != object:
        # (rows, L): one flat buffer + regular offsets, no per-row python work
        width = value.shape[1]
        flat = pa.array(np.ascontiguousarray(value).reshape(-1), type=value_type)
        offsets = pa.array(np.arange(0, rows * width + 1, width, dtype=np.int32))
        return pa.ListArray.from_arrays(offsets, flat, type=field.type)
    if isinstance(value, np.ndarray) and value.ndim == 1 and value.dtype != object:
        raise LogError(
            f"decision log column {name!r} is a list column: pass a 2-D array (rows, length) "
            f"or a sequence of per-row arrays, got a 1-D array of shape {value.shape}"
        )
    # ragged fallback: a sequence of per-row arrays / lists / None
    items = [None if row is None else np.asarray(row).ravel().tolist() for row in value]
    return pa.array(items, type=field.type)


def _scalar_array(name: str, value: Any, field: pa.Field) -> pa.Array:
    if field.type == pa.timestamp("us"):
        array = np.asarray(value)
        if np.issubdtype(array.dtype, np.number):
            # float / int seconds since the Unix epoch
            micro = np.round(array.astype(np.float64) * 1e6).astype(np.int64)
            return pa.array(micro.astype("datetime64[us]"), type=field.type)
        if np.issubdtype(array.dtype, np.datetime64):
            return pa.array(array.astype("datetime64[us]"), type=field.type)
    if isinstance(value, np.ndarray) and value.ndim != 1:
        raise LogError(
            f"decision log column {name!r} holds one value per row: expected a 1-D array, "
            f"got shape {value.shape}"
        )
    return pa.array(value, type=field.type)


def _to_array(name: str, value: Any, field: pa.Field, rows: int) -> pa.Array:
    try:
        if isinstance(value, pa.ChunkedArray):
            value = value.combine_chunks()
        if isinstance(value, pa.Array):
            array = value if value.type == field.type else value.cast(field.type)
        elif _is_scalar(value):
            array = _broadcast(name, value, field, rows)
        elif pa.types.is_list(field.type):
            array = _list_array(name, value, field, rows)
        else:
            array = _scalar_array(name, value, field)
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError, OverflowError) as exc:
        raise LogError(
            f"decision log column {name!r}: cannot convert to {field.type}: {exc}".splitlines()[0]
        ) from None
    if len(array) != rows:
        raise LogError(f"decision log column {name!r} has {len(array)} rows, expected {rows}")
    return array


def _broadcast(name: str, value: Any, field: pa.Field, rows: int) -> pa.Array:
    if value is None:
        return pa.nulls(rows, type=field.type)
    if pa.types.is_list(field.type):
        raise LogError(f"decision log column {name!r} is a list column; a scalar cannot fill it")
    one = _scalar_array(
        name, np.asarray([value]) if field.type == pa.timestamp("us") else [value], field
    )
    return pa.repeat(one[0], rows) if rows else pa.array([], type=field.type)


def _batch_rows(columns: Mapping[str, Any]) -> int:
    for value in columns.values():
        if not _is_scalar(value):
            return len(value)
    raise LogError("decision log batch has no per-row column (only scalars); cannot tell its size")


def decision_batch(columns: Mapping[str, Any], schema: pa.Schema | None = None
                   ) -> pa.RecordBatch:
    """Convert a columnar batch (column -> array / list / scalar) to a DECISION_SCHEMA batch
    (or one of ``schema``, e.g. :data:`FEEDBACK_SCHEMA`).

    2-D numpy arrays become list columns through one flat buffer; scalars are broadcast;
    columns not given are null; ``timestamp`` accepts datetimes or seconds since the epoch.
    """
    schema = DECISION_SCHEMA if schema is None else schema
    unknown = [name for name in columns if schema.get_field_index(name) < 0]
    if unknown:
        raise LogError(
            f"{_log_kind(schema)} log has no column {unknown[0]!r} "
            f"(columns: {', '.join(schema.names)})"
        )
    rows = _batch_rows(columns)
    arrays = []
    for field in schema:
        if field.name in columns:
            arrays.append(_to_array(field.name, columns[field.name], field, rows))
        else:
            arrays.append(pa.nulls(rows, type=field.type))
    return pa.RecordBatch.from_arrays(arrays, schema=schema)


def _log_kind(schema: pa.Schema) -> str:
    return "feedback" if schema.equals(FEEDBACK_SCHEMA) else "decision"


def decision_rows(
    *, state: Any, run_id: Any, policy_version: Any, index_version: Any, episode_id: Any,
    step: Any, env_index: Any, timestamp: Any, epsilon: Any, query_noise: Any = 0.0,
    slate: Any = None, candidates: Any = None, candidate_scores: Any = None,
    slate_pscore: Any = None, pscore_item_position: Any = None, pscore_cascade: Any = None,
    clicks: Any = None, reward: Any = None, terminated: Any = None, truncated: Any = None,
    item_ids: np.ndarray | None = None, item_keys: Any = None, slate_keys: Any = None,
    candidate_keys: Any = None, request_id: Any = None, user_id: Any = None,
    session_id: Any = None, position: Any = None, rows: np.ndarray | None = None,
) -> dict[str, Any]:
    """The decision-log columns of a batch of B decisions (for :meth:`DecisionLogWriter.write`).

    The one place where a decision becomes a row: training, ``flair-rec collect`` and the
    server all build their rows here (docs/logs.md "Who writes what" says what each fills).

    Per-decision values are arrays over the B decisions (2-D ``(B, L)`` for list columns;
    ``state`` is flattened to ``(B, S)``) or sequences of B per-row values (ragged lists,
    the server's); a scalar (``run_id``, ``step``, ``epsilon``, ``timestamp``, ...) holds
    for every row; None leaves the column null. ``rows`` (indices into the B decisions)
    keeps only those. ``timestamp``: seconds since the epoch or ``datetime64``.

    ``item_ids`` given: ``slate`` and ``candidates`` are catalog positions, logged as
    ``item_ids[p]`` (``-1`` padding stays ``-1``), and ``item_keys`` (a
    :class:`flair_rec.item_keys.KeyMap` of a string-id catalog) gives ``slate_keys`` /
    ``candidate_keys`` from the same positions. Without ``item_ids`` they are item ids
    already and the keys are passed as ``slate_keys`` / ``candidate_keys``.
    """
    state = np.asarray(state, dtype=np.float32)
    state = state.reshape(len(state), -1)  # (B, S), e.g. MineWorld's grid flattened
    count = len(state) if rows is None else len(rows)
    take = functools.partial(_take, rows=rows, count=count)
    if item_ids is None:  # item ids already (the server's), keys as given
        slate, candidates = take(slate), take(candidates)
        slate_keys, candidate_keys = take(slate_keys), take(candidate_keys)
    else:  # catalog positions -> their item ids (and keys, for a string-id catalog)
        if slate_keys is not None or candidate_keys is not None:
            raise ValueError("decision_rows: with item_ids the keys come from item_keys")
        slate, candidates = (None if x is None else take(_positions(x))
                             for x in (slate, candidates))
        if item_keys is not None:
            slate_keys = None if slate is None else item_keys.lists(slate)
            candidate_keys = None if candidates is None else item_keys.lists(candidates)
        ids = np.asarray(item_ids, dtype=np.int64)
        slate, candidates = (None if x is None else np.where(x >= 0, ids[np.maximum(x, 0)], -1)
                             for x in (slate, candidates))
    columns = {
        "run_id": take(run_id),
        "policy_version": take(policy_version),
        "index_version": take(index_version),
        "episode_id": take(episode_id, np.int64),
        "step": take(step, np.int32),
        "env_index": take(env_index, np.int32),
        "timestamp": take(timestamp),
        "state": take(state),
        "candidate_ids": candidates,
        "candidate_scores": take(candidate_scores, np.float32),
        "slate_ids": slate,
        "slate_pscore": take(slate_pscore, np.float64),
        "pscore_item_position": take(pscore_item_position, np.float64),
        "pscore_cascade": take(pscore_cascade, np.float64),
        "clicks": take(clicks, np.int8),
        "reward": take(reward, np.float64),
        "terminated": take(terminated, np.bool_),
        "truncated": take(truncated, np.bool_),
        "epsilon": take(epsilon, np.float32),
        "query_noise": take(query_noise, np.float32),
        "slate_keys": slate_keys,
        "candidate_keys": candidate_keys,
        "request_id": take(request_id),
        "user_id": take(user_id),
        "session_id": take(session_id),
        "position": take(position, np.int32),
    }
    return {name: value for name, value in columns.items() if value is not None}


def _take(value: Any, dtype: Any = None, *, rows: np.ndarray | None, count: int) -> Any:
    """One column's value at ``rows`` (all ``count`` of them): arrays as ``dtype``, numeric
    scalars broadcast, None stays None."""
    if value is None:
        return None
    if _is_scalar(value):
        return value if dtype is None else np.full(count, value, dtype=dtype)
    if isinstance(value, np.ndarray):
        value = value if dtype is None else value.astype(dtype, copy=False)
        return value if rows is None else value[rows]
    if rows is None:
        return value
    if isinstance(value, pa.Array):
        return value.take(pa.array(rows))
    return [value[i] for i in rows]


def _positions(value: Any) -> np.ndarray:
    """Catalog positions as a ``(B, L)`` int64 array."""
    value = np.asarray(value, dtype=np.int64)
    return value.reshape(len(value), -1)


def conform(table: pa.Table, names: Sequence[str] | None = None,
            schema: pa.Schema | None = None) -> pa.Table:
    """``table`` with the columns ``names`` (default: all of DECISION_SCHEMA) in schema order and
    types; an :data:`OPTIONAL_COLUMNS` column it lacks is added as nulls (older parts)."""
    schema = DECISION_SCHEMA if schema is None else schema
    names = list(schema.names if names is None else names)
    arrays, fields = [], []
    for name in names:
        field = schema.field(name)
        if table.schema.get_field_index(name) >= 0:
            column = table.column(name)
            arrays.append(column if column.type == field.type else column.cast(field.type))
        elif name in OPTIONAL_COLUMNS and schema is DECISION_SCHEMA:
            arrays.append(pa.nulls(table.num_rows, type=field.type))
        else:
            raise LogError(f"decision log column {name!r} is missing")
        fields.append(field)
    return pa.Table.from_arrays(arrays, schema=pa.schema(fields))
