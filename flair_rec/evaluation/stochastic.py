"""Stochastic targets given by their probabilities: ``flair-rec evaluate --target-probs FILE``.

A team's production policy, a Thompson-sampling policy or OBP's ``action_dist`` is a
distribution over the catalog per decision, not a bundle. :class:`ProbabilityTarget` takes
it in one of three forms, all with the same layout as OBP's ``action_dist``:

* an array ``(n, N)`` -- *per item*: decision ``r``'s distribution over the N catalog items --
  or ``(n, N, P)`` -- *per slate position*: one distribution per page slot (OBP's
  ``(n_rounds, n_actions, len_list)``); row ``r`` is the log's decision ``r``;
* a callable ``probs(rows, states) -> (B, N)`` or ``(B, N, P)`` for the decisions ``rows``
  (their row numbers in the log) with states ``states`` (B, S);
* a Parquet file (:class:`TargetProbsFile`) keyed by the decision id: column ``decision``
  (int64, the decision's row number in the log: parts in order, from 0 -- the numbering of
  every error message and of ``logs export``'s rounds) and ``probs`` (``list<double>`` of N
  values, or ``list<list<double>>`` of N lists of P values, as ``action_dist[r].tolist()``).

A decision at page slot ``o`` (the log's ``position``) with m items uses the distributions of
slots ``o .. o + m - 1`` (a per-item distribution holds at every slot). For one-item
decisions that gives the target's probability of the logged item, hence every estimator.
For slates (m > 1) position marginals give IIPS and DM; IPS, SNIPS, the DR family and RIPS
need the target's probability of the whole logged slate and its prefixes, which marginals do
not determine: give them as ``slate_probs`` ``(n,)`` / ``prefix_probs`` ``(n, m)`` (Parquet
columns ``slate_prob``, ``prefix_probs``), or the estimators refuse with one line.

Every distribution must hold probabilities that sum to 1 over the items (to 1e-6).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from flair_rec.errors import UsageError
from flair_rec.evaluation.targets import (
    LogBoundTarget,
    TargetCandidates,
    TargetPolicy,
    TargetProbabilities,
)

SUM_TOLERANCE = 1e-6  # a distribution's probabilities sum to 1 within this
METRIC_CANDIDATES = 10  # the most probable items, the "candidates" of the ranking metrics


class TargetProbsFile:
    """The Parquet form (see the module docstring): read per batch by decision id, so a log of
    any size streams (keep the file sorted by ``decision`` for fast reads)."""

    def __init__(self, path: str | Path):
        import pyarrow.parquet as pq

        self.path = Path(path)
        if not self.path.is_file():
            raise UsageError(f"--target-probs {self.path}: file not found")
        try:
            schema = pq.read_schema(self.path)
        except (pa.ArrowInvalid, OSError) as exc:
            raise UsageError(f"--target-probs {self.path}: not a readable Parquet file "
                             f"({str(exc).splitlines()[0]})") from None
        for name in ("decision", "probs"):
            if schema.get_field_index(name) < 0:
                raise UsageError(f"--target-probs {self.path}: column {name!r} is missing "
                                 f"(columns: {', '.join(schema.names)})")
        if not pa.types.is_integer(schema.field("decision").type):
            raise UsageError(f"--target-probs {self.path}: column 'decision' has type "
                             f"{schema.field('decision').type}, expected integers")
        probs = schema.field("probs").type
        nested = pa.types.is_list(probs) and pa.types.is_list(probs.value_type)
        leaf = probs.value_type.value_type if nested else getattr(probs, "value_type", probs)
        if not (pa.types.is_list(probs) and pa.types.is_floating(leaf)):
            raise UsageError(f"--target-probs {self.path}: column 'probs' has type {probs}, "
                             "expected list<double> (per item) or list<list<double>> (per "
                             "slate position)")
        self.per_position = nested
        self.extra = [name for name in ("slate_prob", "prefix_probs")
                      if schema.get_field_index(name) >= 0]

    def __call__(self, rows: np.ndarray, states: np.ndarray | None = None) -> dict[str, Any]:
        import pyarrow.dataset as ds

        rows = np.asarray(rows, dtype=np.int64)
        lo, hi = int(rows.min()), int(rows.max())
        table = ds.dataset(self.path, format="parquet").to_table(
            columns=["decision", "probs", *self.extra],
            filter=(ds.field("decision") >= lo) & (ds.field("decision") <= hi))
        keys = pc.fill_null(table.column("decision"), -1).to_numpy().astype(np.int64)
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        where = np.minimum(np.searchsorted(keys, rows), max(len(keys) - 1, 0))
        found = (keys[where] == rows) if len(keys) else np.zeros(len(rows), dtype=bool)
        if not found.all():
            missing = int(rows[np.argmax(~found)])
            raise UsageError(f"--target-probs {self.path}: no row for decision {missing} (the "
                             "file needs one row per decision of the log)")
        if (np.diff(keys) == 0).any():
            twice = int(keys[np.argmax(np.diff(keys) == 0)])
            raise UsageError(f"--target-probs {self.path}: decision {twice} has several rows")
        take = pa.array(order[where])
        column = table.column("probs").take(take).combine_chunks()
        out: dict[str, Any] = {"probs": _dense(column, self.path, rows, self.per_position)}
        if "slate_prob" in self.extra:
            out["slate_probs"] = pc.fill_null(table.column("slate_prob").take(take).cast(
                pa.float64()), np.nan).to_numpy(zero_copy_only=False)
        if "prefix_probs" in self.extra:
            out["prefix_probs"] = table.column("prefix_probs").take(take).combine_chunks()
        return out


def _dense(column: pa.Array, path: Path, rows: np.ndarray, per_position: bool) -> np.ndarray:
    """``probs`` lists -> (B, N, P) float64; UsageError on nulls or ragged rows."""
    inner = pc.list_flatten(column) if per_position else None
    lengths = pc.fill_null(pc.list_value_length(column), -1).to_numpy(zero_copy_only=False)
    bad = np.flatnonzero(lengths != lengths[0])
    if lengths[0] < 1 or bad.size:
        row = int(bad[0]) if bad.size else 0
        raise UsageError(f"--target-probs {path}: decision {int(rows[row])} has "
                         f"{max(int(lengths[row]), 0)} item probabilities, decision "
                         f"{int(rows[0])} {int(lengths[0])}")
    n_items = int(lengths[0])
    if per_position:
        widths = pc.fill_null(pc.list_value_length(inner), -1).to_numpy(zero_copy_only=False)
        if (widths != widths[0]).any() or widths[0] < 1:
            row = int(np.argmax(widths != widths[0])) // n_items
            raise UsageError(f"--target-probs {path}: decision {int(rows[row])} has lists of "
                             "different lengths (one per slate position expected)")
        values, slots = pc.list_flatten(inner), int(widths[0])
    else:
        values, slots = pc.list_flatten(column), 1
    if values.null_count:
        raise UsageError(f"--target-probs {path}: column 'probs' holds null values")
    return values.to_numpy(zero_copy_only=False).astype(np.float64).reshape(
        len(rows), n_items, slots)


class ProbabilityTarget(LogBoundTarget):
    """A stochastic target given by its probabilities (see the module docstring).

    ``probs``: an array ``(n, N)`` / ``(n, N, P)``, a callable ``(rows, states) -> array``, or
    a :class:`TargetProbsFile` / path. ``representations`` (N, D) and ``item_ids`` (N,) are
    the catalog the probabilities are over (row ``p`` = item ``item_ids[p]``).
    """

    without_log = "a target given by probabilities needs each decision's row in the log"

    def __init__(self, probs: np.ndarray | Callable | TargetProbsFile | str | Path, *,
                 representations: np.ndarray, item_ids: np.ndarray | None = None,
                 item_keys: Any = None, slate_probs: np.ndarray | None = None,
                 prefix_probs: np.ndarray | None = None, name: str = "probabilities"):
        self.representations = np.asarray(representations, dtype=np.float32)
        n_items = len(self.representations)
        self.item_ids = (np.arange(n_items, dtype=np.int64) if item_ids is None
                         else np.asarray(item_ids, dtype=np.int64))
        self.item_keys = item_keys
        self.state_dim = 0  # any state: the probabilities say everything
        self.epsilon, self.pool, self.name = 0.0, "catalog", name
        if isinstance(probs, str | Path):
            probs = TargetProbsFile(probs)
            self.name = f"probs:{probs.path}"
        self.source = probs
        self.slate_probs = None if slate_probs is None else np.asarray(slate_probs, np.float64)
        self.prefix_probs = None if prefix_probs is None else np.asarray(prefix_probs,
                                                                         np.float64)
        if isinstance(probs, np.ndarray) and probs.ndim not in (2, 3):
            raise UsageError(f"target probabilities: expected an (n, N) or (n, N, P) array, "
                             f"got shape {probs.shape}")
        self.manifest = {"target": self.name}

    def factory(self) -> Callable[[], TargetPolicy]:
        source = self.source.path if isinstance(self.source, TargetProbsFile) else self.source
        return functools.partial(ProbabilityTarget, source,
                                 representations=self.representations, item_ids=self.item_ids,
                                 item_keys=self.item_keys, slate_probs=self.slate_probs,
                                 prefix_probs=self.prefix_probs, name=self.name)

    # ------------------------------------------------------------------ reading
    def _read(self, rows: np.ndarray, states: np.ndarray) -> dict[str, Any]:
        if isinstance(self.source, np.ndarray):
            if rows.max() >= len(self.source):
                raise UsageError(f"target probabilities: {len(self.source)} rows, but the log "
                                 f"has decision {int(rows.max())}")
            out: dict[str, Any] = {"probs": self.source[rows]}
        else:
            got = self.source(rows, states)
            out = dict(got) if isinstance(got, dict) else {"probs": got}
        probs = np.asarray(out["probs"], dtype=np.float64)
        if probs.ndim == 2:
            probs = probs[:, :, None]
        if probs.shape[:2] != (len(rows), self.num_items):
            raise UsageError(f"target probabilities: got shape {probs.shape} for {len(rows)} "
                             f"decisions; expected ({len(rows)}, {self.num_items}[, P]) over "
                             f"the catalog's {self.num_items} items")
        out["probs"] = probs
        for key, given in (("slate_probs", self.slate_probs), ("prefix_probs",
                                                                self.prefix_probs)):
            if given is not None:
                out[key] = given[rows]
        return out

    def candidates_for_log(self, states: np.ndarray, m: int, batch: Any, *,
                           rows: np.ndarray | None = None,
                           slots: np.ndarray | None = None) -> TargetCandidates:
        if rows is None:
            raise UsageError("a target given by probabilities needs the decisions' rows")
        read = self._read(np.asarray(rows, dtype=np.int64), states)
        probs = read["probs"]  # (B, N, P)
        width = probs.shape[2]
        slots = np.zeros((len(rows), m), dtype=np.int64) if slots is None else slots
        if width == 1:
            index = np.zeros_like(slots)
        else:
            index = slots
            if slots.max() >= width:
                row = int(np.argmax(slots.max(axis=1) >= width))
                raise UsageError(f"target probabilities: decision {int(rows[row])} is at page "
                                 f"slot {int(slots[row].max())}, but the probabilities have "
                                 f"{width} slate positions")
        distribution = np.take_along_axis(probs, index[:, None, :], axis=2)  # (B, N, m)
        distribution = np.moveaxis(distribution, 2, 1)  # (B, m, N)
        _check_distribution(distribution, rows, slots)
        k = min(max(METRIC_CANDIDATES, m), self.num_items)
        first = distribution[:, 0, :]
        top = np.argsort(-first, axis=1, kind="stable")[:, :k]
        prefix = read.get("prefix_probs")
        if isinstance(prefix, pa.Array):
            prefix = _prefix_matrix(prefix, rows, m)
        return TargetCandidates(top.astype(np.int64), np.take_along_axis(first, top, axis=1),
                                distribution.argmax(axis=2).astype(np.int64),
                                distribution=distribution, slate_probs=read.get("slate_probs"),
                                prefix_probs=prefix)

    # ------------------------------------------------------------ probabilities
    def probabilities(self, cands: TargetCandidates, logged: np.ndarray, *,
                      positions: bool = True) -> TargetProbabilities:
        dist = cands.distribution  # (B, m, N)
        batch, m = logged.shape
        marginal = np.take_along_axis(dist, logged[:, :, None], axis=2)[:, :, 0]  # (B, m)
        if m == 1:
            return TargetProbabilities(marginal[:, 0].copy(), marginal, marginal)
        slate = cands.slate_probs
        prefix = cands.prefix_probs
        if prefix is None and slate is not None:
            prefix = np.full((batch, m), np.nan)
            prefix[:, -1] = slate
        if slate is None and prefix is not None:
            slate = prefix[:, -1]
        if slate is None:  # unknown: the estimators that need it refuse (Needs.slate_weights)
            slate = np.full(batch, np.nan)
            prefix = np.full((batch, m), np.nan)
        return TargetProbabilities(np.asarray(slate, np.float64), marginal,
                                   np.asarray(prefix, np.float64))

    def expected_representations(self, cands: TargetCandidates, m: int) -> np.ndarray:
        return np.einsum("bmn,nd->bmd", cands.distribution, self.representations.astype(
            np.float64))

    def conditional_representations(self, cands: TargetCandidates,
                                    logged: np.ndarray) -> np.ndarray:
        if logged.shape[1] > 1:
            raise UsageError("cascade-dr with a target given by probabilities needs its "
                             "conditional distributions given the logged prefix; use iips, "
                             "rips with prefix_probs, or a one-item log")
        return self.expected_representations(cands, 1)

    def item_distribution(self, cands: TargetCandidates, m: int) -> np.ndarray:
        return cands.distribution


def _check_distribution(distribution: np.ndarray, rows: np.ndarray, slots: np.ndarray) -> None:
    """Probabilities in [0, 1] that sum to 1 per decision and slot; UsageError naming one
    (its page slot). distribution (B, m, N), slots (B, m)."""
    bad = ~np.isfinite(distribution) | (distribution < 0) | (distribution > 1 + 1e-9)
    if bad.any():
        b, j, a = np.argwhere(bad)[0]
        raise UsageError(f"target probabilities: decision {int(rows[b])} slot "
                         f"{int(slots[b, j])} item "
                         f"{int(a)} is {float(distribution[b, j, a])!r}; a probability is "
                         "between 0 and 1")
    sums = distribution.sum(axis=2)
    off = np.abs(sums - 1.0) > SUM_TOLERANCE
    if off.any():
        b, j = np.argwhere(off)[0]
        raise UsageError(f"target probabilities: decision {int(rows[b])} slot "
                         f"{int(slots[b, j])} sums "
                         f"to {float(sums[b, j]):.6g}, expected 1")


def _prefix_matrix(column: pa.Array, rows: np.ndarray, m: int) -> np.ndarray:
    lengths = pc.fill_null(pc.list_value_length(column), -1).to_numpy(zero_copy_only=False)
    if (lengths != m).any():
        row = int(np.argmax(lengths != m))
        raise UsageError(f"--target-probs: column 'prefix_probs' of decision {int(rows[row])} "
                         f"has {int(lengths[row])} values, the slate {m}")
    return pc.list_flatten(column).to_numpy(zero_copy_only=False).astype(np.float64).reshape(
        -1, m)


def catalog_target(probs: Any, catalog: Any, **kwargs: Any) -> ProbabilityTarget:
    """A :class:`ProbabilityTarget` over an ``ItemCatalog``'s items and representations."""
    keys = None
    if catalog.item_keys is not None:
        from flair_rec.item_keys import KeyMap

        keys = KeyMap(catalog.item_keys)
    return ProbabilityTarget(probs, representations=catalog.representations,
                             item_ids=catalog.item_ids, item_keys=keys, **kwargs)
