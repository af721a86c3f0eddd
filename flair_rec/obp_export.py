"""Decision logs in Open Bandit Pipeline's formats (``flair-rec logs export``; docs/logs.md).

* ``obp``: OBP's ``bandit_feedback`` dict (``OpenBanditDataset.obtain_batch_bandit_feedback``):
  one round per (decision, slate position): ``n_rounds``, ``n_actions``, ``action``
  (catalog position 0..N-1 of the item), ``position`` (slot), ``reward`` (the click at the
  slot; for one-item slates without clicks, the decision's reward), ``pscore`` (the
  logging policy's probability of that item at that slot, ``pscore_item_position``; for
  one-item slates the slate propensity), ``context`` (the state), ``action_context`` (the
  catalog's representations, ``(n_actions, D)``), plus ``item_ids`` (the catalog id of each
  action index) and, for string-id catalogs, ``item_keys``.
* ``obp-slate``: OBP's slate ``bandit_feedback`` (``SyntheticSlateBanditDataset``):
  ``n_rounds`` (decisions), ``n_unique_action``, ``len_list``, ``slate_id``, ``position``,
  ``action``, ``reward``, ``pscore`` (whole slate), ``pscore_item_position``,
  ``pscore_cascade`` flattened over (decision, position); ``context`` ``(n_rounds, S)``;
  ``action_context``; ``item_ids`` (/ ``item_keys``).

Both are written as one ``.npz`` file (``np.load`` without pickle); ``long`` writes the
long Parquet table of :func:`flair_rec.logs.to_obp_long`. The log is read into memory.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from flair_rec.errors import LogError, UsageError
from flair_rec.logs import open_decisions, to_obp_long
from flair_rec.utils import atomic_path

FORMATS = ("obp", "obp-slate", "long")


def _matrix(table: pa.Table, name: str, dtype, width: int) -> np.ndarray:
    column = table.column(name).combine_chunks()
    if column.null_count:
        row = int(np.flatnonzero(column.is_null().to_numpy(zero_copy_only=False))[0])
        raise LogError(f"column {name!r} row {row} is null")
    lengths = pc.list_value_length(column).to_numpy(zero_copy_only=False)
    if (lengths != width).any():
        row = int(np.argmax(lengths != width))
        raise LogError(f"column {name!r} row {row} has {lengths[row]} values, expected {width}")
    flat = pc.list_flatten(column)
    if flat.null_count:
        row = int(np.flatnonzero(flat.is_null().to_numpy(zero_copy_only=False))[0]) // width
        raise LogError(f"column {name!r} row {row} has a null value")
    values = np.asarray(flat.to_numpy(zero_copy_only=False), dtype=dtype).reshape(-1, width)
    _check_finite(name, values)
    return values


def _check_finite(name: str, values: np.ndarray) -> None:
    """OBP and ``flair-rec evaluate`` refuse NaN and infinite rewards, propensities and
    states: never write one."""
    if not np.issubdtype(values.dtype, np.floating) or values.size == 0:
        return
    rows_of = values.reshape(len(values), -1)  # (rows, values per row)
    bad = ~np.isfinite(rows_of)
    rows = np.flatnonzero(bad.any(axis=1))
    if len(rows):
        row = int(rows[0])
        raise LogError(f"column {name!r} row {row} is {rows_of[row][bad[row]][0]} ({len(rows)} "
                       f"rows hold NaN or infinity, which OBP and flair-rec evaluate refuse)")


def _vector(table: pa.Table, name: str) -> np.ndarray:
    column = table.column(name).combine_chunks()
    if column.null_count:
        raise LogError(f"column {name!r} has {column.null_count} null rows (of "
                       f"{len(column)}); "
                       + ("join the served log with its feedback first (flair-rec logs join)"
                          if name == "reward" else "these decisions have no propensity"))
    values = np.asarray(column.to_numpy(zero_copy_only=False), dtype=np.float64)
    _check_finite(name, values)
    return values


def _slate_width(table: pa.Table) -> int:
    slates = table.column("slate_ids").combine_chunks()
    return int(pc.max(pc.list_value_length(slates)).as_py() or 0)


def _position_rewards(table: pa.Table, width: int) -> np.ndarray:
    """``(n, width)`` the reward of each slate position: its click, or for one-item slates
    without clicks the decision's reward; LogError for a null or non-finite reward and for
    slates without clicks."""
    reward = _vector(table, "reward")
    clicks = table.column("clicks").combine_chunks()
    if clicks.null_count == 0:
        return _matrix(table, "clicks", np.float64, width)
    if width == 1:
        return reward[:, None]
    raise LogError(f"column 'clicks' has {clicks.null_count} null rows: per-position "
                   f"rewards of slates (m = {width}) need clicks")


def _finite_or_null(table: pa.Table, name: str) -> None:
    """A propensity column of the long table may be null (never approximated), never NaN."""
    column = table.column(name).combine_chunks()
    if pa.types.is_list(column.type):
        column = pc.list_flatten(column)
    _check_finite(name, np.asarray(pc.fill_null(column, 0.0).to_numpy(zero_copy_only=False),
                                   dtype=np.float64))


def bandit_feedback(table: pa.Table, *, item_ids: np.ndarray, representations: np.ndarray,
                    item_keys: np.ndarray | None = None, slate: bool = False
                    ) -> dict[str, np.ndarray]:
    """The OBP ``bandit_feedback`` arrays of a decision table (see the module docstring)."""
    if table.num_rows == 0:
        raise LogError("the decision log is empty")
    width = _slate_width(table)
    ids = _matrix(table, "slate_ids", np.int64, width)  # (n, m)
    order = np.argsort(item_ids, kind="stable")
    where = np.minimum(np.searchsorted(item_ids[order], ids), len(item_ids) - 1)
    actions = order[where]
    unknown = item_ids[actions] != ids
    if unknown.any():
        row = int(np.argmax(unknown.any(axis=1)))
        raise LogError(f"column 'slate_ids' row {row}: item id {int(ids[unknown][0])} is not in "
                       f"the catalog")
    states = _matrix(table, "state", np.float32,
                     int(pc.list_value_length(table.column("state").combine_chunks())[0].as_py()))
    position_reward = _position_rewards(table, width)
    slate_pscore = _vector(table, "slate_pscore")
    n = table.num_rows
    out: dict[str, np.ndarray] = {
        "action": actions.reshape(-1),
        "position": np.tile(np.arange(width, dtype=np.int64), n),
        "reward": position_reward.reshape(-1),
        "action_context": np.asarray(representations, dtype=np.float32),
        "item_ids": np.asarray(item_ids, dtype=np.int64),
    }
    if item_keys is not None:
        out["item_keys"] = np.asarray(item_keys, dtype=np.str_)
    if slate:
        cascade = table.column("pscore_cascade").combine_chunks()
        out.update(
            n_rounds=np.asarray(n), n_unique_action=np.asarray(len(item_ids)),
            len_list=np.asarray(width),
            slate_id=np.repeat(np.arange(n, dtype=np.int64), width),
            context=states,
            pscore=np.repeat(slate_pscore, width),
            pscore_item_position=_matrix(table, "pscore_item_position", np.float64,
                                         width).reshape(-1))
        if cascade.null_count == 0:
            out["pscore_cascade"] = _matrix(table, "pscore_cascade", np.float64,
                                            width).reshape(-1)
        return out
    if width == 1:
        pscore = slate_pscore
    else:
        pscore = _matrix(table, "pscore_item_position", np.float64, width).reshape(-1)
    out.update(n_rounds=np.asarray(n * width), n_actions=np.asarray(len(item_ids)),
               context=np.repeat(states, width, axis=0), pscore=pscore)
    return out


def export_log(log_dir: str | Path, out: str | Path, *, fmt: str,
               item_ids: np.ndarray | None = None, representations: np.ndarray | None = None,
               item_keys: np.ndarray | None = None) -> dict[str, int]:
    """Write the decision log ``log_dir`` in format ``fmt`` to the file ``out``."""

    if fmt not in FORMATS:
        raise UsageError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    log_dir, out = Path(log_dir), Path(out)
    if log_dir.resolve() in out.resolve().parents or out.resolve() == log_dir.resolve():
        raise UsageError(f"--out {out}: is inside the log folder {log_dir}; write the export "
                         f"elsewhere (it would become or replace a part of its own input)")
    table = open_decisions(log_dir).to_table()
    if fmt == "long":
        try:  # null propensities stay null (never approximated); rewards must be there
            _position_rewards(table, _slate_width(table))
            for name in ("slate_pscore", "pscore_item_position", "pscore_cascade"):
                _finite_or_null(table, name)
        except LogError as exc:
            raise LogError(f"{log_dir}: {exc}") from None
        long = to_obp_long(table)
        with atomic_path(out) as tmp:
            pq.write_table(long, tmp)
        return {"decisions": table.num_rows, "rows": long.num_rows}
    if item_ids is None or representations is None:
        raise UsageError(f"--format {fmt}: needs the catalog's items (action_context): give "
                         f"--policy BUNDLE or --catalog items.parquet")
    try:
        feedback = bandit_feedback(table, item_ids=item_ids, representations=representations,
                                   item_keys=item_keys, slate=fmt == "obp-slate")
    except LogError as exc:
        raise LogError(f"{log_dir}: {exc}") from None
    with atomic_path(out) as tmp:
        with open(tmp, "wb") as handle:
            np.savez(handle, **feedback)
    return {"decisions": table.num_rows, "rows": int(len(feedback["action"]))}
