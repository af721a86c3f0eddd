"""Printing an :class:`~flair_rec.evaluation.streaming.EvaluationReport` as a rich table."""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.table import Table

from flair_rec.evaluation.estimators import ESTIMATOR_CLASSES, LOGGED, LoggedValue


def _label(name: str) -> str:
    if name == LOGGED:
        return LoggedValue.label
    cls = ESTIMATOR_CLASSES.get(name)
    return cls.label if cls is not None else name


def _share(value: float | None) -> str:
    return "-" if value is None else f"{value:.1%}"


def _weight(value: float | None) -> str:
    return "-" if value is None else f"{value:,.4g}"


def estimates_table(report: Any, *, on_policy: float | None = None) -> Table:
    """Estimator rows (value, stderr, 95% CI, ESS, zero-weight share, max weight) plus the
    logged value (and the on-policy value when given)."""
    sizes = getattr(report, "slate_sizes", None) or [report.slate_size]
    title = (f"{report.policy.get('name', 'target')} on {report.logs}: "
             f"{report.num_decisions} decisions, m={'/'.join(str(m) for m in sizes)}"
             + (f", {report.num_skipped} skipped" if report.num_skipped else ""))
    table = Table(title=title)
    for column in ("estimator", "value", "stderr", "95% CI", "ESS", "w = 0", "max w"):
        table.add_column(column, justify="left" if column == "estimator" else "right")
    for name, est in report.estimates.items():
        if name == LOGGED:
            continue
        mark = "" if est.reliable else " unreliable"
        table.add_row(_label(name), f"{est.value:.4f}", f"{est.stderr:.4f}",
                      f"[{est.ci_low:.4f}, {est.ci_high:.4f}]{mark}", f"{est.ess:,.0f}",
                      _share(est.zero_weight_share), _weight(est.max_weight),
                      style=None if est.reliable else "yellow")
    logged = report.estimates[LOGGED]
    table.add_row(_label(LOGGED), f"{logged.value:.4f}", f"{logged.stderr:.4f}",
                  f"[{logged.ci_low:.4f}, {logged.ci_high:.4f}]", "-", "-", "-", style="dim")
    if on_policy is not None:
        table.add_row("target on-policy (simulator)", f"{on_policy:.4f}", "", "", "", "", "",
                      style="bold")
    return table


def metrics_table(report: Any) -> Table:
    table = Table(title="ranking metrics on the logged clicks")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for name, value in report.metrics.items():
        if value is None:
            text = "-"
        elif isinstance(value, float):
            text = f"{value:.4f}"
        else:
            text = f"{value:,}"
        table.add_row(name, text)
    return table


def print_report(report: Any, console: Console | None = None, *,
                 on_policy: float | None = None) -> None:
    console = console or Console()
    console.print(estimates_table(report, on_policy=on_policy))
    console.print(metrics_table(report))
    for line in getattr(report, "warnings", []):
        console.print(f"warning: {line}", style="yellow", soft_wrap=True)
    dm = report.estimates.get("dm")
    if dm is not None and dm.note:
        console.print(f"note: the DM interval is {dm.note}", soft_wrap=True)
    timings = report.timings
    if timings:
        parts = ", ".join(f"{key} {value:.2f}s" for key, value in timings.items()
                          if key not in ("total", "wall"))
        executor = getattr(report, "executor", {}) or {}
        where = (f" on ray ({executor.get('tasks')} tasks)" if executor.get("kind") == "ray"
                 else "")
        console.print(f"time {timings.get('wall', timings.get('total', 0.0)):.2f}s{where} "
                      f"(summed stages: {parts})")
