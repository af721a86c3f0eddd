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
from flair_rec.id_map import IdMap
from flair_rec.logs import open_decisions, slot_offsets, to_obp_long
from flair_rec.utils import atomic_path

FORMATS = ("obp", "obp-slate", "long")


def _matrix(table: pa.Table, name: str, dtype, width: int) -> np.ndarray:
    """A list column of ``width`` values per row as (n, width)."""
    lengths = np.full(table.num_rows, width, dtype=np.int64)
    return _flat(table, name, lengths, dtype).reshape(-1, width)


def _vector(table: pa.Table, name: str) -> np.ndarray:
    column = table.column(name).combine_chunks()
    if column.null_count:
        raise LogError(f"column {name!r} has {column.null_count} null rows (of "
                       f"{len(column)}); "
                       + ("join the served log with its feedback first (flair-rec logs join)"
                          if name == "reward" else "these decisions have no propensity"))
    values = np.asarray(column.to_numpy(zero_copy_only=False), dtype=np.float64)
    _check_finite(name, values, np.arange(len(values)))
    return values


def _check_finite(name: str, values: np.ndarray, rows: np.ndarray) -> None:
    """OBP and ``flair-rec evaluate`` refuse NaN and infinite rewards, propensities and
    states: never write one. ``rows``: the decision of each value."""
    if not np.issubdtype(values.dtype, np.floating) or values.size == 0:
        return
    bad = np.flatnonzero(~np.isfinite(values.reshape(len(rows), -1)).all(axis=1))
    if len(bad):
        first = values.reshape(len(rows), -1)[bad[0]]
        raise LogError(f"column {name!r} row {int(rows[bad[0]])} is "
                       f"{first[~np.isfinite(first)][0]} ({len(bad)} values or rows hold NaN "
                       f"or infinity, which OBP and flair-rec evaluate refuse)")


def _position_rewards(table: pa.Table, lengths: np.ndarray) -> np.ndarray:
    """``(rounds,)`` the reward of each slate position: its click, or for one-item slates
    without clicks the decision's reward; LogError for a null or non-finite reward and for
    slates without clicks."""
    reward = _vector(table, "reward")
    clicks = table.column("clicks").combine_chunks()
    if clicks.null_count == 0:
        return _flat(table, "clicks", lengths, np.float64)
    if (lengths == 1).all():
        return reward
    raise LogError(f"column 'clicks' has {clicks.null_count} null rows: per-position "
                   f"rewards of slates (m = {int(lengths.max())}) need clicks")


def _finite_or_null(table: pa.Table, name: str) -> None:
    """A propensity column of the long table may be null (never approximated), never NaN."""
    column = table.column(name).combine_chunks()
    rows = np.arange(len(column))
    if pa.types.is_list(column.type):
        rows = np.asarray(pc.list_parent_indices(column).to_numpy(zero_copy_only=False))
        column = pc.list_flatten(column)
    values = pc.fill_null(column, 0.0).to_numpy(zero_copy_only=False)
    _check_finite(name, np.asarray(values, dtype=np.float64), rows)


def _flat(table: pa.Table, name: str, lengths: np.ndarray, dtype) -> np.ndarray:
    """A list column of one value per slate item, flattened over (decision, position)."""
    column = table.column(name).combine_chunks()
    if column.null_count:
        row = int(np.flatnonzero(column.is_null().to_numpy(zero_copy_only=False))[0])
        raise LogError(f"column {name!r} row {row} is null")
    got = pc.list_value_length(column).to_numpy(zero_copy_only=False)
    if (got != lengths).any():
        row = int(np.argmax(got != lengths))
        raise LogError(f"column {name!r} row {row} has {got[row]} values, expected "
                       f"{lengths[row]}")
    flat = pc.list_flatten(column)
    if flat.null_count:
        raise LogError(f"column {name!r} has a null value")
    values = np.asarray(flat.to_numpy(zero_copy_only=False), dtype=dtype)
    _check_finite(name, values, np.repeat(np.arange(len(lengths)), lengths))
    return values


def bandit_feedback(table: pa.Table, *, item_ids: np.ndarray, representations: np.ndarray,
                    item_keys: np.ndarray | None = None, slate: bool = False,
                    action_dist: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The OBP ``bandit_feedback`` arrays of a decision table (see the module docstring).

    ``action_dist`` (n_rounds, n_actions, len_list): the target's distributions, from
    :func:`target_action_dist`, written as the key of that name."""
    if table.num_rows == 0:
        raise LogError("the decision log is empty")
    slates = table.column("slate_ids").combine_chunks()
    if slates.null_count:
        row = int(np.flatnonzero(slates.is_null().to_numpy(zero_copy_only=False))[0])
        raise LogError(f"column 'slate_ids' row {row} is null")
    lengths = pc.list_value_length(slates).to_numpy(zero_copy_only=False).astype(np.int64)
    ids = _flat(table, "slate_ids", lengths, np.int64)  # (rounds,)
    decision = np.repeat(np.arange(len(lengths)), lengths)  # (rounds,)
    place = np.arange(len(ids)) - (np.cumsum(lengths) - lengths)[decision]
    position = slot_offsets(table.column("position"))[decision] + place
    actions, known = IdMap(item_ids).find(ids)
    unknown = ~known
    if unknown.any():
        row = int(decision[np.argmax(unknown)])
        raise LogError(f"column 'slate_ids' row {row}: item id {int(ids[unknown][0])} is not in "
                       f"the catalog")
    states = _matrix(table, "state", np.float32,
                     int(pc.list_value_length(table.column("state").combine_chunks())[0].as_py()))
    position_reward = _position_rewards(table, lengths)
    slate_pscore = _vector(table, "slate_pscore")
    n = table.num_rows
    out: dict[str, np.ndarray] = {
        "action": actions.astype(np.int64),
        "position": position.astype(np.int64),
        "reward": position_reward,
        "action_context": np.asarray(representations, dtype=np.float32),
        "item_ids": np.asarray(item_ids, dtype=np.int64),
    }
    if item_keys is not None:
        out["item_keys"] = np.asarray(item_keys, dtype=np.str_)
    if action_dist is not None:
        out["action_dist"] = action_dist
    if slate:
        cascade = table.column("pscore_cascade").combine_chunks()
        out.update(
            n_rounds=np.asarray(n), n_unique_action=np.asarray(len(item_ids)),
            len_list=np.asarray(int(lengths.max())),
            slate_id=decision.astype(np.int64),
            context=states,
            pscore=slate_pscore[decision],
            pscore_item_position=_flat(table, "pscore_item_position", lengths, np.float64))
        if cascade.null_count == 0:
            out["pscore_cascade"] = _flat(table, "pscore_cascade", lengths, np.float64)
        return out
    if (lengths == 1).all():
        pscore = slate_pscore
    else:
        pscore = _flat(table, "pscore_item_position", lengths, np.float64)
    out.update(n_rounds=np.asarray(len(ids)), n_actions=np.asarray(len(item_ids)),
               context=states[decision], pscore=pscore)
    return out


def target_action_dist(table: pa.Table, target) -> np.ndarray:
    """OBP's ``action_dist`` (n_rounds, n_actions, len_list) of a target over the rounds of
    ``table`` (one per decision and slate position): round (i, j)'s column at its own page
    slot is the target's distribution at position j of decision i; the other slots' columns
    repeat the nearest position's (OBP reads only ``action_dist[r, :, position[r]]`` and
    checks every column is a distribution)."""
    from flair_rec.evaluation.log_columns import by_slate_size, list_matrix

    batch = table.combine_chunks().to_batches()[0]
    lengths = pc.list_value_length(batch.column("slate_ids")).to_numpy(zero_copy_only=False)
    offsets = slot_offsets(batch.column("position"))
    slots = int((offsets + lengths).max())
    starts = np.cumsum(lengths) - lengths
    out = np.zeros((int(lengths.sum()), target.num_items, slots))
    rows = np.arange(batch.num_rows, dtype=np.int64)
    for m, index, part in by_slate_size(batch, lengths):
        states = list_matrix(part, "state", np.float32, rows[index])
        own = offsets[index][:, None] + np.arange(m)
        cands = target.candidates_for_log(states, m, part, rows=rows[index], slots=own)
        dist = target.item_distribution(cands, m)  # (B, m, N)
        nearest = np.clip(np.arange(slots)[None, :] - offsets[index][:, None], 0, m - 1)
        columns = np.moveaxis(np.take_along_axis(dist, nearest[:, :, None], axis=1), 1, 2)
        for j in range(m):  # (B, N, slots): column s holds position nearest[b, s]'s
            out[starts[index] + j] = columns
    return out


def export_log(log_dir: str | Path, out: str | Path, *, fmt: str,
               item_ids: np.ndarray | None = None, representations: np.ndarray | None = None,
               item_keys: np.ndarray | None = None, target=None) -> dict[str, int]:
    """Write the decision log ``log_dir`` in format ``fmt`` to the file ``out``; with
    ``target`` (a :class:`~flair_rec.evaluation.targets.TargetPolicy` over the same catalog)
    also its ``action_dist``."""

    if fmt not in FORMATS:
        raise UsageError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    log_dir, out = Path(log_dir), Path(out)
    if log_dir.resolve() in out.resolve().parents or out.resolve() == log_dir.resolve():
        raise UsageError(f"--out {out}: is inside the log folder {log_dir}; write the export "
                         f"elsewhere (it would become or replace a part of its own input)")
    table = open_decisions(log_dir).to_table()
    if fmt == "long":
        if target is not None:
            raise UsageError("--format long has no action_dist; a target goes with obp and "
                             "obp-slate")
        try:  # null propensities stay null (never approximated); rewards must be there
            lengths = pc.fill_null(pc.list_value_length(table.column("slate_ids")), 0)
            _position_rewards(table, np.asarray(lengths.to_numpy(zero_copy_only=False),
                                                dtype=np.int64))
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
        dist = None if target is None else target_action_dist(table, target)
        feedback = bandit_feedback(table, item_ids=item_ids, representations=representations,
                                   item_keys=item_keys, slate=fmt == "obp-slate",
                                   action_dist=dist)
    except LogError as exc:
        raise LogError(f"{log_dir}: {exc}") from None
    with atomic_path(out) as tmp:
        with open(tmp, "wb") as handle:
            np.savez(handle, **feedback)
    return {"decisions": table.num_rows, "rows": int(len(feedback["action"]))}
