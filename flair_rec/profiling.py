"""Per-stage CPU and wall time of the training loop, off unless asked for.

The loop and the agents mark their stages (``with stage("update/critic/backward"):``);
``flair-rec bench train`` turns the clock on and prints where the time of a vector step
goes. Off (the default) a stage costs one attribute check, so the marks stay in the hot
path for good. CPU time is the calling thread's (``time.thread_time``): torch and faiss
run on that thread when they have one thread each, as in training, and it does not count
what other processes take from a shared machine.

Stage names are paths: ``update`` holds ``update/critic/forward`` and its siblings, so the
table shows each stage's share of its parent. Torch-free.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass

_NULL = contextlib.nullcontext()


@dataclass
class StageTime:
    """Accumulated time of one stage."""

    calls: int = 0
    cpu_s: float = 0.0
    wall_s: float = 0.0


class StageClock:
    """Accumulates ``StageTime`` per stage name while enabled."""

    def __init__(self) -> None:
        self.enabled = False
        self.stages: dict[str, StageTime] = {}

    def stage(self, name: str) -> contextlib.AbstractContextManager:
        """A context that adds its body's time to ``name`` (a no-op while disabled)."""
        return self._timed(name) if self.enabled else _NULL

    @contextlib.contextmanager
    def _timed(self, name: str) -> Iterator[None]:
        cpu, wall = time.thread_time(), time.perf_counter()
        try:
            yield
        finally:
            entry = self.stages.get(name)
            if entry is None:
                entry = self.stages[name] = StageTime()
            entry.calls += 1
            entry.cpu_s += time.thread_time() - cpu
            entry.wall_s += time.perf_counter() - wall

    @contextlib.contextmanager
    def recording(self) -> Iterator[dict[str, StageTime]]:
        """Enable the clock from a clean slate for the body; yields the stage table."""
        self.stages = {}
        self.enabled = True
        try:
            yield self.stages
        finally:
            self.enabled = False


clock = StageClock()
stage = clock.stage


def _with_parents(stages: dict[str, StageTime]) -> dict[str, StageTime]:
    """``stages`` plus the parents of its paths that are no stage of their own (e.g.
    ``update/critic`` of ``update/critic/forward``), each the sum of its children, and for
    each stage with sub-stages a ``(rest)`` child: its time outside them."""
    merged = dict(stages)
    parents = {"/".join(name.split("/")[:depth]) for name in stages
               for depth in range(1, name.count("/") + 1)}
    for parent in sorted(parents - set(stages), key=lambda n: -n.count("/")):  # deepest first
        children = [entry for name, entry in merged.items()
                    if name.rpartition("/")[0] == parent]
        merged[parent] = StageTime(calls=max(child.calls for child in children),
                                   cpu_s=sum(child.cpu_s for child in children),
                                   wall_s=sum(child.wall_s for child in children))
    for name in stages:  # a stage's own time outside its sub-stages, as one more child
        children = [entry for child, entry in merged.items() if child.rpartition("/")[0] == name]
        if children:
            merged[f"{name}/(rest)"] = StageTime(
                calls=stages[name].calls,
                cpu_s=max(0.0, stages[name].cpu_s - sum(c.cpu_s for c in children)),
                wall_s=max(0.0, stages[name].wall_s - sum(c.wall_s for c in children)))
    return merged


def stage_table(stages: dict[str, StageTime], *, per: int, unit: str = "vector step",
                total: str | None = None) -> str:
    """A Markdown table of ``stages``: ms of CPU and wall time per ``per`` occurrences (e.g.
    vector steps), calls per occurrence, and each stage's CPU share of its parent stage
    (of ``total`` for top-level stages when given)."""
    lines = [f"| stage | calls / {unit} | CPU ms / {unit} | wall ms / {unit} | share of parent |",
             "|---|---:|---:|---:|---:|"]
    stages = _with_parents(stages)
    for name in sorted(stages, key=lambda n: [part.replace("(rest)", "\uffff")
                                              for part in n.split("/")]):  # (rest) last
        entry = stages[name]
        parent = name.rpartition("/")[0] or total
        base = stages.get(parent) if parent else None
        share = f"{100 * entry.cpu_s / base.cpu_s:.0f}%" if base and base.cpu_s > 0 else ""
        depth = name.count("/")
        label = ("&nbsp;&nbsp;" * depth) + name.rpartition("/")[2]
        lines.append(f"| {label} | {entry.calls / per:.2f} | {1e3 * entry.cpu_s / per:.2f} | "
                     f"{1e3 * entry.wall_s / per:.2f} | {share} |")
    return "\n".join(lines)
