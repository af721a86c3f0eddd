"""``flair-rec evaluate --executor ray``: a decision log's slices evaluated by Ray tasks.

The driver (this process) cuts the log into slices from the Parquet metadata alone
(:func:`~flair_rec.evaluation.slices.plan_slices`), gives each of T tasks a contiguous run
of slices holding about 1/T of the rows, and merges what the tasks return -- the same
streaming accumulators as a local run (:func:`~flair_rec.evaluation.scan.scan_shard`,
:func:`~flair_rec.evaluation.estimate.estimate_shard`):

* scan pass: counts, the first impossible value (smallest row wins) and a reservoir of at
  most ``reservoir_size`` decisions per task, merged by keeping the smallest keys;
* between the passes the driver fits the reward models on the merged reservoir and sends
  them, with the plan, to every task through the object store (once);
* estimation pass: per task an estimator suite (six sums per estimator plus two per
  bootstrap replicate), the ranking metrics (one flag per catalog item) and timings.

So the driver holds the slice list, one reservoir and one task's result at a time -- never
decisions beyond the reservoir -- and its memory does not grow with the log. Reservoir keys
and bootstrap weights are functions of a decision's row number in the log, so the numbers
equal the local run's up to the order of floating-point sums.

Every task reads its own slices and builds its own target policy (``target.factory()``:
the bundle or run folder is loaded again in the worker), so on a cluster the log and the
policy must be at the same path on every node (a shared or synced file system).
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from flair_rec.errors import FlairError, UsageError
from flair_rec.evaluation.estimate import EstimatePlan, EstimateState, estimate_shard
from flair_rec.evaluation.scan import ScanPlan, ScanState, scan_shard
from flair_rec.evaluation.slices import LogSlice, slice_stream
from flair_rec.evaluation.targets import TargetPolicy


def split_slices(slices: Sequence[LogSlice], shards: int) -> list[list[LogSlice]]:
    """At most ``shards`` contiguous runs of slices with about equal numbers of rows."""
    if not slices:
        return []
    rows = np.cumsum([part.num_rows for part in slices])  # rows up to and including slice i
    total = int(rows[-1])
    groups: list[list[LogSlice]] = []
    start = 0
    for index in range(1, shards + 1):
        stop = len(slices) if index == shards else int(
            np.searchsorted(rows, total * index / shards, side="left")) + 1
        stop = min(max(stop, start + 1), len(slices))
        if start < stop:
            groups.append(list(slices[start:stop]))
        start = stop
        if start >= len(slices):
            break
    return groups


def _scan_task(slices: list[LogSlice], batch_size: int, plan: ScanPlan) -> ScanState:
    return scan_shard(slice_stream(slices, batch_size), plan)


def _estimate_task(slices: list[LogSlice], batch_size: int, plan: EstimatePlan,
                   factory) -> EstimateState:
    from flair_rec.threads import configure_threads

    configure_threads(torch_threads=1, faiss_threads=1)
    return estimate_shard(slice_stream(slices, batch_size), factory(), plan)


class RayExecutor:
    """Runs both passes as Ray tasks over shards of the log (see the module docstring)."""

    kind = "ray"

    def __init__(self, slices: Sequence[LogSlice], batch_size: int, target: TargetPolicy, *,
                 address: str | None = None, tasks: int = 0):
        if address and address.split(":")[0] in ("127.0.0.1", "localhost") \
                and "ray" not in sys.modules:
            # A cluster started with --node-ip-address=127.0.0.1: Ray must not look for this
            # driver's node under the machine's network address (it would wait for it).
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        try:
            import ray  # optional dependency (flair-rec[ray])
        except ImportError:
            raise UsageError("--executor ray needs Ray: pip install 'flair-rec[ray]'") from None
        if tasks < 0:
            raise UsageError(f"--ray-tasks must be >= 0, got {tasks}")
        try:
            self.factory = target.factory()
        except NotImplementedError as exc:
            raise UsageError(f"--executor ray: {exc}") from None
        self.ray = ray
        self.started_here = not ray.is_initialized()
        if self.started_here:
            # WARNING: Ray's "connecting to / started a cluster" lines would break the CLI's
            # one-line errors
            if address:
                ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
            else:  # a local cluster: workers at this process's priority (Ray's default
                # niceness 15 starved them on a loaded machine); the user's setting wins
                os.environ.setdefault("RAY_worker_niceness", "0")
                ray.init(num_cpus=os.cpu_count() or 1, include_dashboard=False,
                         log_to_driver=False, logging_level=logging.WARNING)
        self.address = address or "local"
        self.cpus = int(ray.cluster_resources().get("CPU", 1))
        self.shards = split_slices(slices, tasks or self.cpus)
        self.batch_size = int(batch_size)
        self._scan = ray.remote(num_cpus=1)(_scan_task)
        self._estimate = ray.remote(num_cpus=1)(_estimate_task)

    def _gather(self, refs: list) -> list:
        """Results as they finish; a library error in a task is raised here as itself."""
        ray = self.ray
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                yield ray.get(done[0])
            except ray.exceptions.RayTaskError as exc:
                cause = getattr(exc, "cause", None)
                if isinstance(cause, FlairError):
                    raise cause from None
                raise

    def scan(self, plan: ScanPlan) -> ScanState:
        plan_ref = self.ray.put(plan)
        merged: ScanState | None = None
        for state in self._gather([self._scan.remote(shard, self.batch_size, plan_ref)
                                   for shard in self.shards]):
            if merged is None:
                merged = state
            else:
                merged.merge(state)
        return merged if merged is not None else ScanState()

    def estimate(self, plan: EstimatePlan, target: TargetPolicy) -> EstimateState:
        plan_ref, factory_ref = self.ray.put(plan), self.ray.put(self.factory)
        merged: EstimateState | None = None
        for state in self._gather([
                self._estimate.remote(shard, self.batch_size, plan_ref, factory_ref)
                for shard in self.shards]):
            if merged is None:
                merged = state
            else:
                merged.merge(state)
        assert merged is not None, "a log with decisions has at least one shard"
        return merged

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "address": self.address, "tasks": len(self.shards),
                "cluster_cpus": self.cpus}

    def close(self) -> None:
        if self.started_here and self.ray.is_initialized():
            self.ray.shutdown()
