"""Streaming off-policy evaluation of a decision log (docs/evaluation.md).

The log is cut into *slices* -- consecutive row groups of one part file, at most
``batch_size`` rows (:func:`plan_slices`) -- and read slice by slice. Everything is
accumulated as sufficient statistics, so memory stays flat whatever the log's size:

1. **Scan pass** (cheap columns): checks every propensity and reward -- a probability above
   1 or below 0, a prefix probability that grows along the slate or does not end in
   ``slate_pscore``, a non-finite reward are refused with one line naming column and row --
   counts rows whose propensities are missing or zero (refused with their count unless
   ``skip_missing_pscore``), and, when a model-based estimator is asked for, keeps a bounded
   uniform sample of decisions (the ``reservoir_size`` with the smallest seeded keys) on which
   the reward models (:mod:`flair_rec.evaluation.reward_model`) are fitted.
2. **Estimation pass**: per batch, the target policy runs once on all states (a large batch:
   actor, index look-ups, selection), its probabilities of the logged slates and prefixes are
   computed exactly (:mod:`flair_rec.evaluation.targets`), and the estimator suite and ranking
   metrics are updated.

Both passes are functions of a stream of ``(first_row, batch)`` pairs (:func:`scan_shard`,
:func:`estimate_shard`) whose results merge, and whose random draws (reservoir keys,
bootstrap weights) depend only on each decision's row number in the log. So a log split
into shards -- evaluated here one after the other, or on Ray workers
(:mod:`flair_rec.evaluation.distributed`) -- gives the numbers of the whole log, up to the
order of floating-point sums.

Rows in messages are numbered from 0 over the whole log (parts in order), with the part file
and the row inside it. Time spent in each stage is reported (``timings``).

This module is the driver (:func:`run_evaluation`, :func:`evaluate_log`) and the report; the
jobs live beside it: the slices and their stream in :mod:`~flair_rec.evaluation.slices`,
column decoding in :mod:`~flair_rec.evaluation.log_columns`, the scan pass in
:mod:`~flair_rec.evaluation.scan`, the estimation pass in
:mod:`~flair_rec.evaluation.estimate`, the executors in :mod:`~flair_rec.evaluation.executors`
(and :mod:`~flair_rec.evaluation.distributed` for Ray), the settings in
:mod:`~flair_rec.evaluation.config`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from flair_rec.errors import LogError, UsageError
from flair_rec.evaluation.config import EvaluationConfig
from flair_rec.evaluation.estimate import EstimatePlan, EstimateState
from flair_rec.evaluation.estimators import (
    CASCADE_ESTIMATORS,
    FEW_DECISIONS_SHARE,
    LOGGED,
    MIN_RELIABLE_ESS,
    SELF_NORMALISED_MAX_ROWS,
    SELF_NORMALISED_REPLICATES,
    Estimate,
    make_estimators,
    parse_estimators,
)
from flair_rec.evaluation.executors import EXECUTORS, LocalExecutor
from flair_rec.evaluation.reward_model import CascadeRewardModel, RidgeRewardModel
from flair_rec.evaluation.scan import Needs, ScanPlan, ScanState
from flair_rec.evaluation.slices import (
    BatchSource,
    log_slices,
    numbered,
    slice_stream,
    with_progress,
)
from flair_rec.evaluation.targets import TargetPolicy
from flair_rec.logs import conform


@dataclass
class EvaluationReport:
    """What ``flair-rec evaluate`` prints and writes as JSON."""

    estimates: dict[str, Estimate]
    metrics: dict[str, Any]
    num_decisions: int
    num_skipped: int
    slate_size: int
    """The largest slate size of the log (``slate_sizes``: every size in it)."""
    policy: dict[str, Any]
    logs: str
    config: dict[str, Any]
    timings: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    """One line each: e.g. an estimate that rests on few decisions (ESS < 1% of n)."""
    executor: dict[str, Any] = field(default_factory=lambda: {"kind": "local"})
    slate_sizes: list[int] = field(default_factory=list)
    reward_model: dict[str, Any] = field(default_factory=dict)
    """How DM / DR predictions were made: ``clip`` (the range they were clipped to, or None)
    and ``clipped_share`` (the share of predictions that were outside it)."""
    models: dict[str, Any] = field(default_factory=dict, repr=False)
    """The fitted reward models (``reward``: the ridge model of DM / DR, ``cascade``); not in
    the JSON report."""

    @property
    def logged_value(self) -> float:
        return self.estimates[LOGGED].value

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: non-finite numbers become null, so the report is always valid JSON."""
        return _json_safe({
            "logs": self.logs,
            "policy": self.policy,
            "num_decisions": self.num_decisions,
            "num_skipped": self.num_skipped,
            "slate_size": self.slate_size,
            "slate_sizes": list(self.slate_sizes),
            "reward_model": self.reward_model,
            "logged_value": self.estimates[LOGGED].to_dict(),
            "estimates": {name: est.to_dict() for name, est in self.estimates.items()
                          if name != LOGGED},
            "warnings": list(self.warnings),
            "metrics": self.metrics,
            "config": self.config,
            "executor": self.executor,
            "timings": self.timings,
        })


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {key: _json_safe(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(item) for item in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _raise_problem(problem: tuple[int, str] | None, where: str,
                   locate: Callable[[int], str]) -> None:
    if problem is not None:
        row, template = problem
        raise LogError(f"{where}: {template.replace('{row}', locate(row))}")


def run_evaluation(executor, target: TargetPolicy, config: EvaluationConfig, *,
                   where: str, locate: Callable[[int], str] = str) -> EvaluationReport:
    """Both passes through ``executor`` (local or Ray), the models fitted here in between."""
    if config.bootstrap < 0:
        raise UsageError(f"--bootstrap must be >= 0, got {config.bootstrap}")
    names = tuple(parse_estimators(config.estimators))
    make_estimators(names, config.estimator_params)  # a bad parameter fails before the scan
    unused = sorted(set(config.estimator_params) - set(names))
    if unused:
        raise UsageError(f"--estimator-param: {unused[0]} is not among the chosen estimators "
                         f"({', '.join(names)})")
    needs = Needs(names)
    start = time.perf_counter()

    # ---- pass 1: checks, counts, reservoir
    scan = executor.scan(ScanPlan(needs, config))
    _raise_problem(scan.problem, where, locate)
    _check_scan(scan, needs, config, where)
    total, missing = scan.total, scan.missing
    slate_size = int(scan.slate_size)
    # DM on rewards in [0, 1]: a prediction outside can only be further from any truth
    clip = (0.0, 1.0) if 0.0 <= scan.reward_min and scan.reward_max <= 1.0 else None

    model = cascade_model = None
    fit_seconds = 0.0
    if scan.reservoir is not None and scan.reservoir.states is not None:
        fit_start = time.perf_counter()
        model, cascade_model = _fit_models(scan, target, needs, config, where)
        fit_seconds = time.perf_counter() - fit_start

    # ---- pass 2: estimation
    used = total - missing
    plan = EstimatePlan(needs, config, slate_size, skip_missing=bool(missing), model=model,
                        cascade_model=cascade_model, self_normalised_replicates=(
                            SELF_NORMALISED_REPLICATES if used <= SELF_NORMALISED_MAX_ROWS
                            else 0),
                        clip=clip if model is not None or cascade_model is not None else None)
    estimated = executor.estimate(plan, target)
    _raise_problem(estimated.problem, where, locate)
    timings = {"scan": scan.seconds, **estimated.timings}
    timings["reward_model"] = timings.get("reward_model", 0.0) + fit_seconds
    timings["total"] = sum(timings.values())
    timings["wall"] = time.perf_counter() - start
    estimates = estimated.suite.results()
    reward_model = {}
    if model is not None or cascade_model is not None:
        reward_model = _reward_model_summary(estimates, estimated, clip)
    return EvaluationReport(
        estimates=estimates,
        metrics=estimated.metrics.result(),
        num_decisions=estimated.used,
        num_skipped=missing,
        slate_size=slate_size,
        policy={"name": target.name, "epsilon": target.epsilon, "pool": target.pool,
                **getattr(target, "manifest", {})},
        logs=where,
        config={**asdict(config), "estimators": list(names)},
        timings=timings,
        warnings=_warnings(estimates, estimated.used),
        executor=executor.describe(),
        slate_sizes=sorted(scan.slate_sizes),
        reward_model=reward_model,
        models={"reward": model, "cascade": cascade_model},
    )


def _check_scan(scan: ScanState, needs: Needs, config: EvaluationConfig, where: str) -> None:
    """LogError for a log the estimation pass cannot use: empty, without the prefix
    propensities a cascade estimator needs, or with rows that lack propensities."""
    total, missing = scan.total, scan.missing
    if total == 0:
        raise LogError(f"{where}: the decision log is empty (0 decisions)")
    if needs.cascade and scan.cascade_rows == 0:
        cascade_names = [n for n in needs.names if n in CASCADE_ESTIMATORS]
        verb = "needs" if len(cascade_names) == 1 else "need"
        raise LogError(f"{where}: {' and '.join(cascade_names)} {verb} the logged prefix "
                       "propensities "
                       "'pscore_cascade', which this log does not have (it predates them); "
                       "use ips or iips, or re-collect the log")
    if missing and not config.skip_missing_pscore:
        what = " / ".join(needs.propensity_columns())
        raise LogError(f"{where}: {missing} of {total} decisions have missing or zero "
                       f"propensities ({what}); pass --skip-missing-pscore to skip them")
    if missing == total:
        raise LogError(f"{where}: all {total} decisions lack propensities; nothing to evaluate")


def _reward_model_summary(estimates: dict[str, Estimate], estimated: EstimateState,
                          clip: tuple[float, float] | None) -> dict[str, Any]:
    """The report's ``reward_model`` (how DM / DR predictions were clipped); the DM
    estimate gets its note, and its interval the clip range, in ``estimates``."""
    share = estimated.clipped / estimated.predictions if estimated.predictions else 0.0
    clipped_all = clip is not None and estimated.unclipped < estimated.used
    summary = {"clip": list(clip) if clipped_all else None, "clipped_share": share,
               "unclipped_decisions": estimated.unclipped if clip else 0}
    note = "the spread of the model's predictions over the logged states, not its error"
    if clipped_all:
        note += f"; predictions clipped to [{clip[0]:g}, {clip[1]:g}]"
        if estimated.unclipped:
            note += (f" except for {estimated.unclipped:,} decisions of an epsilon-mixing "
                     "target")
    if "dm" in estimates:
        dm = estimates["dm"]
        if clipped_all:  # a value known to lie in the range: so does its interval
            dm = dataclasses.replace(dm, ci_low=max(dm.ci_low, clip[0]),
                                     ci_high=min(dm.ci_high, clip[1]))
        estimates["dm"] = dataclasses.replace(dm, note=note)
    return summary


def _fit_models(scan: ScanState, target: TargetPolicy, needs: Needs, config: EvaluationConfig,
                where: str) -> tuple[RidgeRewardModel | None, CascadeRewardModel | None]:
    """The reward models, fitted on the scan's reservoir (one group per slate size)."""
    states, slate_ids, targets, slots, lengths = scan.reservoir.arrays()
    if target.state_dim and states.shape[1] != target.state_dim:
        raise LogError(f"{where}: column 'state' has {states.shape[1]} values per decision "
                       f"but the policy ({target.name}) expects {target.state_dim}")
    padded = slate_ids < 0
    positions, known = target.positions(np.where(padded, target.item_ids[0], slate_ids))
    if not (known | padded).all():
        unknown = slate_ids[~(known | padded)]
        raise LogError(f"{where}: {unknown.size} logged slate items are not in the "
                       f"policy's catalog (first: item id {int(unknown[0])})")
    items = target.representations[positions]  # (n, M, D), padding rows unused
    model = cascade_model = None
    dims = dict(state_dim=states.shape[1], item_dim=items.shape[2], l2=config.ridge_l2,
                seed=config.seed)
    if needs.model:
        model = RidgeRewardModel(slate_size=max(scan.slots, 1), **dims)
        for m in np.unique(lengths):
            rows = np.flatnonzero(lengths == m)
            model.partial_fit(states[rows], items[rows, :m], targets[rows, :m],
                              slots[rows, :m])
        model.solve()
    if needs.cascade_model:
        cascade_model = CascadeRewardModel(slate_size=int(lengths.max()), **dims).fit(
            states, items, targets, lengths if lengths.min() != lengths.max() else None)
    return model, cascade_model


def _warnings(estimates: dict[str, Estimate], used: int) -> list[str]:
    """One line when estimates are unreliable: ESS below MIN_RELIABLE_ESS or 1% of n."""
    few = [(name, est) for name, est in estimates.items()
           if name != LOGGED and not est.reliable and math.isfinite(est.ess)]
    if not few:
        return []
    worst = min(est.ess for _, est in few)
    share = max((est.max_weight_share or 0.0) for _, est in few)
    carried = f"; the largest weight carries {share:.0%} of the total" if share >= 0.1 else ""
    return [f"{', '.join(name for name, _ in few)} rest on few decisions: effective sample "
            f"size {worst:,.1f} of {used:,} decisions (reliable needs >= "
            f"{MIN_RELIABLE_ESS:g} and >= {FEW_DECISIONS_SHARE:.0%}){carried}; their "
            "intervals are unreliable, widened to the reward range's bound"]


def evaluate_log(log_dir: str | Path, target: TargetPolicy,
                 config: EvaluationConfig | None = None, *, executor: str = "local",
                 ray_address: str | None = None, ray_tasks: int = 0,
                 progress: Callable[[str, int, int], None] | None = None) -> EvaluationReport:
    """Evaluate ``target`` on the decision log directory ``log_dir`` (streamed).

    ``executor="ray"`` splits the log's slices over Ray tasks (``ray_tasks``, default: one
    per CPU of the cluster), on the cluster at ``ray_address`` or a local one
    (:mod:`flair_rec.evaluation.distributed`); the numbers are those of the local run.
    ``progress(pass, rows, total)`` (local executor) is called as the passes read the log.
    """
    config = config or EvaluationConfig()
    if executor not in EXECUTORS:
        raise UsageError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if config.batch_size < 1:
        raise UsageError(f"--batch-size must be >= 1, got {config.batch_size}")
    slices, locate = log_slices(log_dir, config.batch_size)
    if executor == "ray":
        from flair_rec.evaluation.distributed import RayExecutor

        runner = RayExecutor(slices, config.batch_size, target, address=ray_address,
                             tasks=ray_tasks)
    else:
        stream = slice_stream(slices, config.batch_size)
        if progress is not None:
            stream = with_progress(stream, sum(part.num_rows for part in slices), progress)
        runner = LocalExecutor(stream)
    try:
        return run_evaluation(runner, target, config, where=str(log_dir), locate=locate)
    finally:
        runner.close()


def evaluate_batches(source: BatchSource, target: TargetPolicy, config: EvaluationConfig,
                     *, where: str = "decision log") -> EvaluationReport:
    """Evaluate ``target`` on the decisions that ``source(columns)`` streams (rows numbered
    from 0 in the order they come)."""
    return run_evaluation(LocalExecutor(numbered(source)), target, config, where=where)


def evaluate_table(table: pa.Table, target: TargetPolicy,
                   config: EvaluationConfig | None = None) -> EvaluationReport:
    """In-memory evaluation of a decision table (one batch per ``config.batch_size`` rows)."""

    config = config or EvaluationConfig()

    def source(columns: Sequence[str]) -> Iterator[pa.RecordBatch]:
        return iter(conform(table, columns).to_batches(max_chunksize=config.batch_size))

    return evaluate_batches(source, target, config, where="decision table")
