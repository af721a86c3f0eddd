"""Open Bandit Pipeline logs into flair-rec: ``flair-rec logs import --format obp FILE.npz``.

OBP's ``bandit_feedback`` dict (``OpenBanditDataset.obtain_batch_bandit_feedback()``,
``SyntheticBanditDataset``, ``SyntheticSlateBanditDataset`` or ``flair-rec logs export``)
saved with ``np.savez(FILE, **bandit_feedback)`` becomes a decision log (docs/logs.md) and
its catalog:

* **single-item form** (no ``slate_id``): round ``i`` is decision ``i``: ``state`` =
  ``context[i]``, ``slate_ids = [action[i]]``, ``position = position[i]`` (the slot it was
  shown in; 0 without the key), ``reward = reward[i]``, the three propensity columns =
  ``pscore[i]`` (for one item they are one probability), ``clicks = [reward[i]]`` when the
  rewards are 0/1;
* **slate form** (``slate_id``): the rounds of one ``slate_id`` are one decision, its items in
  ``position`` order (consecutive slots; the first is the decision's ``position``):
  ``clicks``/``reward`` from the per-position rewards (the decision's reward is their sum),
  ``slate_pscore = pscore`` (OBP's whole-slate propensity), ``pscore_item_position`` and
  ``pscore_cascade`` from the keys of those names; ``context`` has one row per slate (or
  per round: the slate's first).

The catalog (``items.parquet``) has ``item_id`` = the action index ``0..n_actions-1`` (or the
dict's ``item_ids`` / string ``item_keys``, as ``logs export`` writes them) and
``embedding`` = ``action_context`` (``one-hot`` without it, or when asked).

Pickles are refused (nothing is unpickled, README "Reliability"): a ``.pkl`` of a
``bandit_feedback`` dict could run any code when loaded. ``np.savez`` of the same dict loads
with ``allow_pickle=False``. Everything is checked before anything is written, and the log
folder appears whole (written beside it and renamed) or not at all.
"""

from __future__ import annotations

import os
import shutil
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from flair_rec.errors import LogError, UsageError
from flair_rec.logs import DecisionLogWriter, list_parts
from flair_rec.utils import atomic_write_json

FORMATS = ("obp",)
ACTION_CONTEXTS = ("given", "one-hot")
ITEMS_FILE = "_items.parquet"  # the catalog, beside the parts (readers skip "_" files)
SUMMARY_FILE = "_import.json"


@dataclass(frozen=True)
class ImportSummary:
    """What ``logs import`` wrote."""

    source: str
    out: str
    items: str
    form: str  # "single" or "slate"
    decisions: int
    rounds: int
    num_items: int
    slate_sizes: list[int]
    positions: int
    mean_reward: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def line(self) -> str:
        sizes = "/".join(str(m) for m in self.slate_sizes)
        return (f"imported {self.rounds} rounds of {self.source} ({self.form} form) as "
                f"{self.decisions} decisions (m = {sizes}, {self.positions} positions, "
                f"{self.num_items} items, mean reward {self.mean_reward:.4f}) into "
                f"{self.out}; catalog {self.items}")


def read_bandit_feedback(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` bandit_feedback (scalars as 0-d arrays); UsageError for a
    pickle or anything that is not a pickle-free ``.npz``."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{path}: file not found")
    with open(path, "rb") as handle:
        head = handle.read(4)
    if not head.startswith(b"PK"):
        kind = "a pickle" if head[:1] == b"\x80" or path.suffix in (".pkl", ".pickle") else \
            "not an .npz file"
        raise UsageError(f"{path}: {kind}; pickles are not read (nothing is unpickled): save "
                         f"the dict with numpy.savez('bandit_feedback.npz', **bandit_feedback)")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {key: data[key] for key in data.files}
    except ValueError as exc:
        if "pickle" in str(exc):
            raise UsageError(f"{path}: holds object arrays, which need pickle (not read); "
                             f"save numbers and strings only") from None
        raise UsageError(f"{path}: not a readable .npz ({exc})") from None
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise UsageError(f"{path}: not a readable .npz ({exc})") from None


class _Fields:
    """Typed access to the dict's arrays with one-line errors naming file and key."""

    def __init__(self, path: Path, data: dict[str, np.ndarray]):
        self.path, self.data = path, data

    def error(self, message: str) -> LogError:
        return LogError(f"{self.path}: {message}")

    def get(self, key: str, *, ndim: int = 1, required: bool = True,
            length: int | None = None) -> np.ndarray | None:
        if key not in self.data:
            if required:
                raise self.error(f"field '{key}' is missing (keys: {', '.join(self.data)})")
            return None
        value = np.asarray(self.data[key])
        if value.ndim != ndim:
            raise self.error(f"field '{key}' has shape {value.shape}, expected {ndim} "
                             f"dimension{'s' if ndim > 1 else ''}")
        if length is not None and value.shape[0] != length:
            raise self.error(f"field '{key}' has {value.shape[0]} rows, expected {length}")
        if value.dtype.kind not in "biuf" and key not in ("item_keys",):
            raise self.error(f"field '{key}' has dtype {value.dtype}, expected numbers")
        return value

    def integers(self, key: str, length: int, *, required: bool = True) -> np.ndarray | None:
        value = self.get(key, length=length, required=required)
        if value is None:
            return None
        if value.dtype.kind == "f":
            bad = np.flatnonzero(value != np.round(value))
            if bad.size:
                raise self.error(f"field '{key}' row {bad[0]} is {value[bad[0]]}, expected an "
                                 "integer")
        return value.astype(np.int64)

    def finite(self, key: str, value: np.ndarray) -> np.ndarray:
        flat = value.reshape(len(value), -1)
        bad = np.flatnonzero(~np.isfinite(flat).all(axis=1))
        if bad.size:
            raise self.error(f"field '{key}' row {bad[0]} has NaN or infinite values")
        return value

    def probabilities(self, key: str, value: np.ndarray) -> np.ndarray:
        value = np.asarray(value, dtype=np.float64)
        bad = np.flatnonzero(~((value > 0) & (value <= 1.0 + 1e-9)))
        if bad.size:
            raise self.error(f"field '{key}' row {bad[0]} is {float(value[bad[0]])!r}; a "
                             "logging propensity is in (0, 1]")
        return value


def _scalar(data: dict[str, np.ndarray], *keys: str) -> int | None:
    for key in keys:
        if key in data and np.asarray(data[key]).ndim == 0:
            return int(np.asarray(data[key]))
    return None


def _catalog(fields: _Fields, num_items: int, action_context: str) -> tuple[np.ndarray,
                                                                             np.ndarray,
                                                                             np.ndarray | None]:
    """(item_ids (N,), embeddings (N, D), item_keys (N,) or None)."""
    data = fields.data
    ids = fields.integers("item_ids", num_items, required=False)
    if ids is None:
        ids = np.arange(num_items, dtype=np.int64)
    keys = None
    if "item_keys" in data:
        keys = np.asarray(data["item_keys"])
        if keys.shape != (num_items,) or keys.dtype.kind not in "US":
            raise fields.error(f"field 'item_keys' must be {num_items} strings, got shape "
                               f"{keys.shape} dtype {keys.dtype}")
        keys = keys.astype(str)
        if len(set(keys.tolist())) != num_items:
            raise fields.error("field 'item_keys' holds duplicate keys")
    given = fields.get("action_context", ndim=2, required=False)
    if given is not None and given.shape[0] != num_items:
        raise fields.error(f"field 'action_context' has {given.shape[0]} rows but there are "
                           f"{num_items} actions")
    if action_context == "one-hot" or given is None:
        embeddings = np.eye(num_items, dtype=np.float32)
    else:
        embeddings = fields.finite("action_context", given.astype(np.float32))
    return ids, embeddings, keys


def _write_catalog(path: Path, ids: np.ndarray, embeddings: np.ndarray,
                   keys: np.ndarray | None) -> None:
    from flair_rec.catalog.items import fixed_size_list, write_table

    item_id = pa.array(keys.tolist(), type=pa.string()) if keys is not None else pa.array(ids)
    write_table(pa.table({"item_id": item_id, "embedding": fixed_size_list(embeddings)}), path)


def _clicks(reward: np.ndarray) -> np.ndarray | None:
    """0/1 rewards as int8 clicks, else None (the position estimators need clicks)."""
    return reward.astype(np.int8) if np.isin(reward, (0.0, 1.0)).all() else None


def _single_rows(fields: _Fields, n: int, num_items: int) -> dict[str, Any]:
    action = fields.integers("action", n)
    reward = fields.finite("reward", fields.get("reward", length=n).astype(np.float64))
    pscore = fields.probabilities("pscore", fields.get("pscore", length=n))
    context = fields.get("context", ndim=2, length=n)
    position = fields.integers("position", n, required=False)
    position = np.zeros(n, dtype=np.int64) if position is None else position
    _check_range(fields, "action", action, num_items)
    _check_range(fields, "position", position, np.iinfo(np.int32).max)
    clicks = _clicks(reward)
    slate = action[:, None]
    propensity = pscore[:, None]
    return {"state": fields.finite("context", context.astype(np.float32)), "slate_ids": slate,
            "position": position.astype(np.int32), "reward": reward,
            "clicks": None if clicks is None else clicks[:, None], "slate_pscore": pscore,
            "pscore_item_position": propensity, "pscore_cascade": propensity}


def _check_range(fields: _Fields, key: str, value: np.ndarray, upper: int) -> None:
    bad = np.flatnonzero((value < 0) | (value >= upper))
    if bad.size:
        raise fields.error(f"field '{key}' row {bad[0]} is {value[bad[0]]}, expected 0.."
                           f"{upper - 1}")


def _slate_rows(fields: _Fields, rounds: int, num_items: int) -> dict[str, Any]:
    slate_id = fields.integers("slate_id", rounds)
    position = fields.integers("position", rounds)
    action = fields.integers("action", rounds)
    _check_range(fields, "action", action, num_items)
    reward = fields.finite("reward", fields.get("reward", length=rounds).astype(np.float64))
    pscore = fields.probabilities("pscore", fields.get("pscore", length=rounds))
    order = np.lexsort((position, slate_id))
    slate_id, position, action, reward, pscore = (x[order] for x in (slate_id, position, action,
                                                                      reward, pscore))
    starts = np.flatnonzero(np.concatenate([[True], slate_id[1:] != slate_id[:-1]]))
    lengths = np.diff(np.append(starts, rounds))
    decision = np.repeat(np.arange(len(starts)), lengths)
    place = np.arange(rounds) - starts[decision]
    gap = np.flatnonzero(position - position[starts][decision] != place)
    if gap.size:
        row = int(order[gap[0]])
        raise fields.error(f"field 'position' row {row}: slate {int(slate_id[gap[0]])} does "
                           "not fill consecutive positions (or repeats one)")
    first = pscore[starts][decision]
    differs = np.flatnonzero(np.abs(pscore - first) > 1e-12 * first)
    if differs.size:
        row = int(order[differs[0]])
        raise fields.error(f"field 'pscore' row {row}: the slate propensity differs within "
                           f"slate {int(slate_id[differs[0]])} (the slate form repeats it)")
    context = fields.get("context", ndim=2)
    if context.shape[0] == rounds and context.shape[0] != len(starts):
        context = context[order][starts]
    elif context.shape[0] != len(starts):
        raise fields.error(f"field 'context' has {context.shape[0]} rows; expected one per "
                           f"slate ({len(starts)}) or per round ({rounds})")

    def ragged(values: np.ndarray) -> list[np.ndarray]:
        return np.split(values, starts[1:])

    out: dict[str, Any] = {
        "state": fields.finite("context", context.astype(np.float32)),
        "slate_ids": ragged(action), "position": position[starts].astype(np.int32),
        "reward": np.add.reduceat(reward, starts), "slate_pscore": pscore[starts]}
    clicks = _clicks(reward)
    out["clicks"] = None if clicks is None else ragged(clicks)
    for key in ("pscore_item_position", "pscore_cascade"):
        value = fields.get(key, length=rounds, required=False)
        out[key] = (None if value is None
                    else ragged(fields.probabilities(key, value)[order]))
    if lengths.min() == lengths.max():  # one slate size: 2-D arrays, the fast path
        width = int(lengths[0])
        for key in ("slate_ids", "clicks", "pscore_item_position", "pscore_cascade"):
            if out[key] is not None:
                out[key] = np.stack(out[key]).reshape(-1, width)
    return out


def import_bandit_feedback(source: str | os.PathLike, out: str | os.PathLike, *,
                           items: str | os.PathLike | None = None,
                           action_context: str = "given",
                           rows_per_part: int = 100_000) -> ImportSummary:
    """Write the ``bandit_feedback`` ``.npz`` at ``source`` as the decision log folder ``out``
    and its catalog ``items`` (default ``out/_items.parquet``); see the module docstring."""
    if action_context not in ACTION_CONTEXTS:
        raise UsageError(f"--action-context must be one of {', '.join(ACTION_CONTEXTS)}, got "
                         f"{action_context!r}")
    source, out = Path(source), Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UsageError(f"--out {out}: exists and is not an empty folder; refusing to write "
                         "into it")
    fields = _Fields(source, read_bandit_feedback(source))
    action = fields.get("action")
    rounds = len(action)
    if rounds == 0:
        raise fields.error("field 'action' is empty: no rounds to import")
    declared = _scalar(fields.data, "n_rounds")
    if declared is not None and declared not in (rounds,) and "slate_id" not in fields.data:
        raise fields.error(f"field 'n_rounds' is {declared} but 'action' has {rounds} rounds")
    num_items = _scalar(fields.data, "n_actions", "n_unique_action")
    if num_items is None:
        context = fields.data.get("action_context")
        num_items = (int(np.asarray(context).shape[0]) if context is not None
                     else int(np.max(action)) + 1)
    ids, embeddings, keys = _catalog(fields, num_items, action_context)
    slate = "slate_id" in fields.data
    columns = (_slate_rows if slate else _single_rows)(fields, rounds, num_items)
    decisions = len(columns["reward"])
    slate_positions = columns["slate_ids"]  # catalog positions (action indices)
    if isinstance(slate_positions, np.ndarray):
        sizes = [int(slate_positions.shape[1])]
        columns["slate_ids"] = ids[slate_positions]
        if keys is not None:
            columns["slate_keys"] = [list(row) for row in keys[slate_positions]]
    else:
        sizes = sorted({len(row) for row in slate_positions})
        columns["slate_ids"] = [ids[row] for row in slate_positions]
        if keys is not None:
            columns["slate_keys"] = [keys[row].tolist() for row in slate_positions]
    columns.update(run_id=f"obp:{source.name}", episode_id=np.arange(decisions, dtype=np.int64),
                   step=0, env_index=0, terminated=True, truncated=False, epsilon=None)
    columns = {key: value for key, value in columns.items() if value is not None}

    items_path = Path(items) if items is not None else out / ITEMS_FILE
    temp = out.parent / f".{out.name}.import-tmp"
    if temp.exists():
        shutil.rmtree(temp)
    try:
        with DecisionLogWriter(temp, rows_per_part=rows_per_part, start_part=0) as writer:
            writer.write(columns)
        inside = items is None or items_path.resolve().parent == out.resolve()
        _write_catalog(temp / items_path.name if inside else items_path, ids, embeddings, keys)
        summary = ImportSummary(
            source=str(source), out=str(out), items=str(items_path),
            form="slate" if slate else "single", decisions=decisions, rounds=rounds,
            num_items=num_items, slate_sizes=sizes,
            positions=int(np.max(columns["position"]) + (max(sizes) if slate else 1)),
            mean_reward=float(np.mean(columns["reward"])))
        atomic_write_json(temp / SUMMARY_FILE, summary.to_dict())
        if out.exists():
            out.rmdir()  # empty (checked above)
        os.replace(temp, out)
    finally:
        if temp.exists():
            shutil.rmtree(temp)
    assert list_parts(out), "the import wrote at least one part"
    return summary
