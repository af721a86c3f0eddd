"""Experiment reports: learning curves (PNG) and a Markdown results table.

Reads every ``EXP/<env>/<agent>/seed-<s>/`` run folder of an experiment grid:
the evaluation rows of its ``episodes.parquet`` (``eval = true``) give one
learning curve per run (mean evaluation return at each ``global_step``), and
its ``summary.json`` gives the random-policy and reference returns of the env.
Per env and agent the curves are averaged over seeds (mean ± std shading, as
in Figure 4 of the paper).

Table columns per (env, agent): final return mean ± std over seeds, area
under the curve (mean return over the evaluation points, i.e. the
step-weighted trapezoid normalised by the step range), and steps to reach 80%
of the reference return (first evaluation at or above it; mean over the seeds
that reached it, with the count). Where the runs measured the reference on their final
evaluation's own users (RecSim's best item: ``final_eval_reference_return`` in
``summary.json``), a last column gives the final return as a share of it, mean ± std over
seeds: one evaluation's user draw moves the return and this reference together. Where
the runs recorded their wall time, a last column gives its range per run in minutes, and
the report names the package versions the runs recorded (``versions`` in ``summary.json``):
a seeded result repeats only on the same ones.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from flair_rec.errors import FlairError, LogError
from flair_rec.utils import atomic_path, atomic_write_text

REFERENCE_FRACTION = 0.8


@dataclass
class Curve:
    """Evaluation returns of one run: ``returns[i]`` at ``steps[i]``."""

    steps: np.ndarray  # (T,) int64 global steps of the evaluations, increasing
    returns: np.ndarray  # (T,) float64 mean evaluation return at each step


@dataclass
class AgentResult:
    """The curves of one agent on one env, one per seed."""

    env: str
    agent: str
    curves: dict[int, Curve] = field(default_factory=dict)  # seed -> curve
    # seed -> final evaluation return / the reference's return on that evaluation's users
    final_shares: dict[int, float] = field(default_factory=dict)
    wall_times: dict[int, float] = field(default_factory=dict)  # seed -> run seconds
    versions: dict[int, dict] = field(default_factory=dict)  # seed -> recorded package versions


@dataclass
class EnvResult:
    """Every agent's results on one env plus the env's anchors (from the runs' summaries)."""

    env: str
    agents: dict[str, AgentResult] = field(default_factory=dict)
    random_return: float | None = None  # mean return of the random policy
    reference_return: float | None = None  # best-item / planner / oracle return


def read_curve(run_dir: Path) -> Curve | None:
    """The evaluation learning curve of one run, or None if it has no evaluations yet."""
    path = Path(run_dir) / "episodes.parquet"
    if not path.exists():
        return None
    try:
        table = pq.read_table(path, columns=["global_step", "return", "eval"])
    except (pa.ArrowException, OSError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise LogError(f"{path}: not a readable episode log ({reason})") from None
    table = table.filter(pc.equal(table["eval"], True))
    if table.num_rows == 0:
        return None
    steps = table["global_step"].to_numpy()
    returns = table["return"].to_numpy().astype(np.float64)
    unique_steps, inverse = np.unique(steps, return_inverse=True)
    means = np.bincount(inverse, weights=returns) / np.bincount(inverse)
    return Curve(unique_steps.astype(np.int64), means)


def _summary_value(summary: dict, *names: str) -> float | None:
    for name in names:
        value = summary.get(name)
        if isinstance(value, (int, float)) and math.isfinite(value):
            return float(value)
    return None


def collect_results(exp_dir: Path) -> dict[str, EnvResult]:
    """Walk ``EXP/<env>/<agent>/seed-*/`` and read every run's curve and anchors."""
    exp_dir = Path(exp_dir)
    if not exp_dir.is_dir():
        raise FlairError(f"{exp_dir}: no such experiment folder")
    results: dict[str, EnvResult] = {}
    anchors: dict[tuple[str, str], list[float]] = {}
    for run_dir in sorted(exp_dir.glob("*/*/seed-*")):
        env, agent = run_dir.parent.parent.name, run_dir.parent.name
        try:
            seed = int(run_dir.name.removeprefix("seed-"))
        except ValueError:
            continue
        curve = read_curve(run_dir)
        if curve is None:
            continue
        env_result = results.setdefault(env, EnvResult(env))
        agent_result = env_result.agents.setdefault(agent, AgentResult(env, agent))
        agent_result.curves[seed] = curve
        summary_path = run_dir / "summary.json"
        if summary_path.exists():
            try:
                summary = json.loads(summary_path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise FlairError(f"{summary_path}: not valid JSON ({exc})") from None
            for name, values in (
                ("random_return", anchors.setdefault((env, "random"), [])),
                ("reference_return", anchors.setdefault((env, "reference"), [])),
            ):
                value = _summary_value(summary, name)
                if value is not None:
                    values.append(value)
            final = _summary_value(summary, "final_eval_return")
            same_users = _summary_value(summary, "final_eval_reference_return")
            if final is not None and same_users is not None and same_users > 0:
                agent_result.final_shares[seed] = final / same_users
            wall = _summary_value(summary, "wall_time_s")
            if wall is not None:
                agent_result.wall_times[seed] = wall
            if isinstance(summary.get("versions"), dict):
                agent_result.versions[seed] = summary["versions"]
    # Each run measures its env's anchors on its own episodes: the report shows their mean.
    for env, env_result in results.items():
        random_values, reference_values = (
            anchors.get((env, "random")),
            anchors.get((env, "reference")),
        )
        env_result.random_return = float(np.mean(random_values)) if random_values else None
        env_result.reference_return = float(np.mean(reference_values)) if reference_values else None
    if not results:
        raise FlairError(
            f"{exp_dir}: no run with evaluation episodes found (EXP/<env>/<agent>/seed-<s>/)"
        )
    return results


def _aligned(curves: dict[int, Curve]) -> tuple[np.ndarray, np.ndarray]:
    """Curves on the steps all seeds share: (steps,), (seeds, steps)."""
    common = None
    for curve in curves.values():
        common = curve.steps if common is None else np.intersect1d(common, curve.steps)
    assert common is not None
    stacked = np.stack([np.interp(common, c.steps, c.returns) for _, c in sorted(curves.items())])
    return common, stacked


def area_under_curve(steps: np.ndarray, returns: np.ndarray) -> float:
    """Mean return over the step range (trapezoid normalised by its width)."""
    if len(steps) == 1:
        return float(returns[0])
    return float(np.trapezoid(returns, steps) / (steps[-1] - steps[0]))


def steps_to_reach(curve: Curve, target: float) -> int | None:
    """First evaluation step whose return is >= ``target``; None if never reached."""
    hits = np.nonzero(curve.returns >= target)[0]
    return int(curve.steps[hits[0]]) if len(hits) else None


def _fmt(value: float | None, digits: int = 3) -> str:
    return "—" if value is None else f"{value:.{digits}g}"


def _minutes_range(seconds: list[float]) -> str:
    """``"1.1-1.2"`` (minutes, one decimal), one number where they round alike, ``—`` if none."""
    if not seconds:
        return "—"
    low, high = f"{min(seconds) / 60:.1f}", f"{max(seconds) / 60:.1f}"
    return low if low == high else f"{low}-{high}"


def recorded_versions(results: dict[str, EnvResult]) -> list[dict[str, str | None]]:
    """The distinct package-version sets the reported runs recorded, most runs first."""
    counts: dict[str, int] = {}
    for env_result in results.values():
        for agent_result in env_result.agents.values():
            for versions in agent_result.versions.values():
                key = json.dumps(versions, sort_keys=True)
                counts[key] = counts.get(key, 0) + 1
    return [json.loads(key) for key in sorted(counts, key=lambda key: -counts[key])]


def _packages(versions: dict[str, str | None]) -> str:
    return ", ".join(f"{name} {version}" for name, version in versions.items()
                     if version is not None)


def _versions_line(results: dict[str, EnvResult]) -> str:
    sets = recorded_versions(results)
    if not sets:
        return "Packages: not recorded by these runs."
    if len(sets) == 1:
        return f"Packages: {_packages(sets[0])}."
    return (f"Packages: the runs recorded {len(sets)} different sets (results across them "
            f"need not match seed for seed): " + "; ".join(map(_packages, sets)) + ".")


def render_table(env_result: EnvResult) -> str:
    """Markdown section of one env: final return, AUC and steps to 80% of the reference."""
    reference = env_result.reference_return
    target = None if reference is None else REFERENCE_FRACTION * reference
    # runs that measured the reference on their final evaluation's own users get a column
    shares = any(result.final_shares for result in env_result.agents.values())
    walls = any(result.wall_times for result in env_result.agents.values())
    lines = [
        f"### {env_result.env}",
        "",
        f"Random policy: {_fmt(env_result.random_return)}; reference: {_fmt(reference)}.",
        "",
        "| agent | seeds | final return (mean ± std) | AUC | steps to 80% of reference |"
        + (" final / reference on the same users |" if shares else "")
        + (" wall time per run (min) |" if walls else ""),
        "|---|---|---|---|---|" + ("---|" if shares else "") + ("---|" if walls else ""),
    ]
    for agent, result in sorted(env_result.agents.items()):
        finals = np.array([c.returns[-1] for c in result.curves.values()])
        aucs = np.array([area_under_curve(c.steps, c.returns) for c in result.curves.values()])
        reach = "—"
        if target is not None:
            hits = [steps_to_reach(c, target) for c in result.curves.values()]
            reached = [h for h in hits if h is not None]
            reach = (
                f"{np.mean(reached):.0f} ({len(reached)}/{len(hits)} seeds)"
                if reached
                else f"not reached (0/{len(hits)})"
            )
        row = (f"| {agent} | {len(result.curves)} | {finals.mean():.3f} ± {finals.std():.3f} "
               f"| {aucs.mean():.3f} | {reach} |")
        if shares:
            values = np.array(list(result.final_shares.values()))
            row += (f" {100 * values.mean():.0f}% ± {100 * values.std():.0f}% "
                    f"({len(values)}/{len(result.curves)} seeds) |" if len(values) else " — |")
        if walls:
            row += f" {_minutes_range(list(result.wall_times.values()))} |"
        lines.append(row)
    return "\n".join(lines) + "\n"


def plot_env(env_result: EnvResult, out_png: Path) -> None:
    """Learning curves (mean ± std over seeds on the shared steps) of every agent, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for agent, result in sorted(env_result.agents.items()):
        steps, stacked = _aligned(result.curves)
        mean, std = stacked.mean(axis=0), stacked.std(axis=0)
        (line,) = ax.plot(steps, mean, label=f"{agent} (n={len(result.curves)})")
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    if env_result.reference_return is not None:
        ax.axhline(env_result.reference_return, color="black", linestyle="--", label="reference")
    if env_result.random_return is not None:
        ax.axhline(env_result.random_return, color="grey", linestyle=":", label="random")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return")
    ax.set_title(env_result.env)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def write_report(exp_dir: Path, out_dir: Path | None = None) -> list[Path]:
    """Write ``<env>.png`` per env and ``report.md``; returns the written paths."""
    exp_dir = Path(exp_dir)
    out_dir = Path(out_dir) if out_dir is not None else exp_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    results = collect_results(exp_dir)
    written = []
    sections = ["# Experiment report", "", f"Source: `{exp_dir}`", "", _versions_line(results),
                ""]
    for env, env_result in sorted(results.items()):
        png = out_dir / f"{env}.png"
        plot_env(env_result, png)
        written.append(png)
        sections += [render_table(env_result), f"![{env}]({png.name})", ""]
    report = out_dir / "report.md"
    atomic_write_text(report, "\n".join(sections))
    written.append(report)
    return written
