"""Where the two passes of an evaluation run: :class:`LocalExecutor` (this process, one
stream of the whole log) or ``RayExecutor`` (:mod:`flair_rec.evaluation.distributed`)."""

from __future__ import annotations

from typing import Any

from flair_rec.evaluation.estimate import EstimatePlan, EstimateState, estimate_shard
from flair_rec.evaluation.scan import ScanPlan, ScanState, scan_shard
from flair_rec.evaluation.slices import Stream
from flair_rec.evaluation.targets import TargetPolicy

EXECUTORS = ("local", "ray")


class LocalExecutor:
    """Runs both passes in this process, over one stream of the whole log."""

    kind = "local"

    def __init__(self, stream: Stream):
        self.stream = stream

    def scan(self, plan: ScanPlan) -> ScanState:
        return scan_shard(self.stream, plan)

    def estimate(self, plan: EstimatePlan, target: TargetPolicy) -> EstimateState:
        return estimate_shard(self.stream, target, plan)

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind}

    def close(self) -> None:
        pass
