"""``flair-rec train`` and ``flair-rec bench train``.

Thin: parse the options, resolve the config (preset <- --config <- --set <-
explicit options), call ``flair_rec.training``, print the learning summary.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from flair_rec.cli.catalog import EmbeddingCols, IdCol, split_cols
from flair_rec.config import TrainConfig
from flair_rec.errors import UsageError
from flair_rec.preset_files import ENV_PRESETS, RECSIM_PRESETS
from flair_rec.registry import AGENT_NAMES


def format_summary(summary: dict[str, Any]) -> str:
    """The learning summary as a few human lines."""

    def num(value: Any, fmt: str = ".3f") -> str:
        return "-" if value is None else format(value, fmt)

    lines = [
        f"run {summary['run_id']}: {summary['agent']} on {summary['env']} "
        f"(seed {summary['seed']}), {summary['global_step']} env steps, "
        f"{summary['episodes']} episodes, {summary['updates']} updates",
        f"  final eval return   {num(summary['final_eval_return'])}",
        f"  best eval return    {num(summary.get('best_eval_return'))} "
        f"(at step {summary.get('best_eval_step')})",
        f"  random policy       {num(summary['random_return'])}",
        f"  reference ({summary.get('reference') or 'none'})"
        f"{' ' * max(1, 9 - len(summary.get('reference') or 'none'))}"
        f"{num(summary['reference_return'])}",
    ]
    if summary.get("gap_closed_percent") is not None:
        lines.append(f"  closed {summary['gap_closed_percent']:.1f}% of the random -> "
                     "reference gap")
    final, same_users = summary.get("final_eval_return"), summary.get("final_eval_reference_return")
    if final is not None and same_users:
        lines.append(f"  final eval's users: reference {same_users:.3f}, the run "
                     f"{100 * final / same_users:.0f}% of it")
    if summary.get("retrieval_recall_at_1") is not None:
        lines.append(f"  training index recall@1 {summary['retrieval_recall_at_1']:.3f} "
                     "(approximate search against exact, on the final eval's queries)")
    history = summary.get("eval_history") or []
    if len(history) > 1:
        curve = ", ".join(f"{h['global_step']}: {h['return']:.2f}" for h in history[-8:])
        lines.append(f"  eval curve (step: return) {curve}")
    if summary.get("wall_time_s") is not None:
        lines.append(f"  wall time {summary['wall_time_s']:.1f} s, "
                     f"{summary['steps_per_second']:.0f} env steps/s")
    return "\n".join(lines)


FIRST_RUN_STEPS = 60_000
"""``train --catalog`` without ``--steps``: a budget that shows learning within minutes (the
RecSim preset's Table 1 budget, 640 000 steps, is ``--steps 640000``)."""


def _time_estimate(env: str, agent: str, steps: int) -> str:
    """``"about N min at ~S env steps/s; "`` from the speed measured for ``agent`` on ``env``
    (flair_rec/training/speeds.py), or nothing where none was measured."""
    from flair_rec.training.speeds import reference_speed

    speed = reference_speed(env, agent)
    if speed is None:
        return ""
    minutes = steps / speed / 60
    duration = f"about {minutes:.0f} min" if minutes >= 1 else "under a minute"
    return f"{duration} at ~{speed:.0f} env steps/s, as measured for {agent} on {env}; "


def _steps_left_default(steps: int | None, config: Path | None, sets: list[str] | None) -> bool:
    """True when no ``--steps``, ``--config`` or ``--set steps=`` chose the budget."""
    chosen = any(item.split("=", 1)[0].strip() in ("steps", "run.steps") for item in sets or [])
    return steps is None and config is None and not chosen


def train_command(
    env: Annotated[str | None, typer.Option(
        "--env", help=f"Environment preset: {', '.join(ENV_PRESETS)} (default recsim).")] = None,
    agent: Annotated[str | None, typer.Option(
        "--agent", help=f"Agent: {', '.join(AGENT_NAMES)} (default flair).")] = None,
    catalog: Annotated[Path | None, typer.Option(
        "--catalog", help="items.parquet: train on RecSim over this catalog.")] = None,
    embedding_cols: EmbeddingCols = None,
    id_col: IdCol = None,
    steps: Annotated[int | None, typer.Option("--steps", help="Total env steps.")] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Random seed.")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Run folder (default runs/<env>-<agent>-seed<S>).")] = None,
    config: Annotated[Path | None, typer.Option(
        "--config", help="TOML file with run, env and agent tables (the preset layout).")] = None,
    set_: Annotated[list[str] | None, typer.Option(
        "--set", help="Override: key=value (TOML literal), e.g. agent.k=3, env.num_items=500, "
                      "steps=1000. Repeatable.")] = None,
    resume: Annotated[bool, typer.Option(
        "--resume", help="Continue the killed run in --out (same options, or --out alone to "
                    "reuse its config.toml).")] = False,
    no_progress: Annotated[bool, typer.Option(
        "--no-progress", help="No progress bar (for logs and CI).")] = False,
    logs: Annotated[Path | None, typer.Option(
        "--logs", help="Decision log folder: train from its logged decisions, no simulator "
                       "(needs --catalog; --steps counts gradient updates).")] = None,
    holdout: Annotated[float, typer.Option(
        "--holdout", help="With --logs: leave this share of the log's episodes out of "
                          "training and estimate the learnt policy on them at the end "
                          "(IPS, SNIPS, DR next to the logging policy's value).")] = 0.0,
) -> None:
    """Train an agent: replay, warm-up, evaluation, checkpoints, Parquet logs."""
    if logs is not None:
        return _train_from_logs(logs, env=env, agent=agent, catalog=catalog,
                                embedding_cols=embedding_cols, id_col=id_col, steps=steps,
                                seed=seed, out=out, config=config, sets=set_ or [],
                                resume=resume, holdout=holdout, progress=not no_progress)
    if holdout:
        raise UsageError("--holdout goes with --logs (a simulator run is measured by its "
                         "evaluation episodes)")
    env = _checked_env(env, catalog, steps, embedding_cols, id_col)
    resolved = _resolved_config(env, agent=agent, catalog=catalog, embedding_cols=embedding_cols,
                                id_col=id_col, steps=steps, seed=seed, out=out, config=config,
                                sets=set_, resume=resume)
    if out is None:
        out = Path("runs") / f"{resolved.env}-{resolved.agent}-seed{resolved.seed}"
    if catalog is not None and not resume and _steps_left_default(steps, config, set_):
        # a user's first run on their own catalog: minutes, not the Table 1 half hour
        resolved = dataclasses.replace(resolved, steps=FIRST_RUN_STEPS)
    if not resume:
        typer.echo(f"training {resolved.agent} on {resolved.env} for {resolved.steps} env steps "
                   f"({_time_estimate(resolved.env, resolved.agent, resolved.steps)}--steps to "
                   f"change)")
    summary = _run_trainer(resolved, out, resume=resume, no_progress=no_progress)
    typer.echo(format_summary(summary))
    typer.echo(f"run folder: {out}")


def _checked_env(env: str | None, catalog: Path | None, steps: int | None,
                 embedding_cols: str | None, id_col: str | None) -> str | None:
    """The simulator run's env after the checks of its options (UsageError)."""
    if catalog is not None:
        if env is not None and env not in RECSIM_PRESETS:
            raise UsageError(f"--catalog is a RecSim catalog; it cannot be used with --env {env}")
        env = env or "recsim"
        if not catalog.is_file():
            raise UsageError(f"--catalog {catalog}: file not found")
    if env is not None and env not in ENV_PRESETS:
        raise UsageError(f"--env {env!r}: unknown; valid: {', '.join(ENV_PRESETS)}")
    if steps is not None and steps <= 0:
        raise UsageError(f"--steps {steps}: must be > 0")
    if catalog is None and (embedding_cols is not None or id_col is not None):
        option = "--embedding-cols" if embedding_cols is not None else "--id-col"
        raise UsageError(f"{option} describes the --catalog file; give --catalog too")
    return env


def _resolved_config(env: str | None, *, agent: str | None, catalog: Path | None,
                     embedding_cols: str | None, id_col: str | None, steps: int | None,
                     seed: int | None, out: Path | None, config: Path | None,
                     sets: list[str] | None, resume: bool) -> TrainConfig:
    """The run's config: the presets with the options, or with ``--resume --out RUN`` alone
    the run's own ``config.toml``."""
    from flair_rec.config import config_from_dict, resolve_config
    from flair_rec.toml_io import read_toml

    shaping = (env, agent, catalog, steps, seed, config, sets or None, embedding_cols, id_col)
    if resume and out is not None and all(v is None for v in shaping) \
            and (out / "config.toml").is_file():
        # `train --out RUN --resume` alone: continue with the run's own config.toml
        return config_from_dict(read_toml(out / "config.toml"), str(out / "config.toml"))
    return resolve_config(env, agent=agent, config_file=config, sets=sets or [], steps=steps,
                          seed=seed, catalog=str(catalog) if catalog is not None else None,
                          embedding_cols=split_cols(embedding_cols), id_col=id_col)


def _run_trainer(resolved: TrainConfig, out: Path, *, resume: bool, no_progress: bool
                 ) -> dict[str, Any]:
    """Train (or resume) the run in ``out``; its summary."""
    import sys

    from flair_rec.training import Trainer

    # a progress bar needs a terminal; elsewhere (CI logs, pipes) periodic lines on stderr
    bar = not no_progress and sys.stdout.isatty()
    trainer = Trainer(resolved, out, resume=resume, progress=bar)
    try:
        with _progress_lines(trainer, enabled=not no_progress and not bar):
            return trainer.run()
    finally:
        trainer.close()


OFFLINE_UPDATES = 5_000
"""``train --logs`` without ``--steps``: gradient updates on the logged transitions."""


def _train_from_logs(logs: Path, *, env: str | None, agent: str | None, catalog: Path | None,
                     embedding_cols: str | None, id_col: str | None, steps: int | None,
                     seed: int | None, out: Path | None, config: Path | None, sets: list[str],
                     resume: bool, holdout: float = 0.0, progress: bool = True) -> None:
    """``train --logs DIR --catalog items.parquet``: ``flair_rec.offline``."""
    from flair_rec.config import resolve_config

    if catalog is None:
        raise UsageError("--logs needs --catalog items.parquet: the catalog the logged item "
                         "ids come from")
    if not catalog.is_file():
        raise UsageError(f"--catalog {catalog}: file not found")
    if resume:
        raise UsageError("--resume is not offered with --logs: an offline run is short; "
                         "start it again with another --out")
    if env is not None and env not in RECSIM_PRESETS:
        raise UsageError(f"--logs trains over a catalog; --env {env} is not a catalog preset "
                         f"({', '.join(RECSIM_PRESETS)} give the agent settings)")
    if steps is not None and steps <= 0:
        raise UsageError(f"--steps {steps}: must be > 0")
    resolved = resolve_config(env or "recsim", agent=agent, config_file=config, sets=sets,
                              steps=steps, seed=seed, catalog=str(catalog),
                              embedding_cols=split_cols(embedding_cols), id_col=id_col)
    if _steps_left_default(steps, config, sets):
        resolved = dataclasses.replace(resolved, steps=OFFLINE_UPDATES)
    if out is None:
        out = Path("runs") / f"offline-{resolved.agent}-seed{resolved.seed}"
    from flair_rec.offline import OfflineTrainer

    trainer = OfflineTrainer(resolved, out, logs, holdout=holdout)
    stats = trainer.transitions.stats
    if stats["held_out"]:
        typer.echo(f"holding out {stats['held_out']} of {stats['decisions']} decisions "
                   f"({holdout:.0%} of the episodes, seed {resolved.seed}) for the "
                   "estimate at the end")
    typer.echo(f"training {resolved.agent} from {logs}: {stats['decisions']} decisions -> "
               f"{stats['transitions']} transitions ({stats['sequential']} with a next state, "
               f"{stats['terminal']} terminal, {stats['bandit']} single-decision), "
               f"{stats['dropped']} without a logged next state dropped; "
               f"{resolved.steps} updates, safeguard "
               f"{trainer.agent_config.offline_safeguard}")
    with _progress_lines(trainer, enabled=progress, label=f"train {resolved.agent} from logs",
                         unit="updates"):
        summary = trainer.run()
    losses = summary.get("losses") or {}
    shown = ", ".join(f"{key.split('/')[-1]} {value:.4f}" for key, value in losses.items()
                      if key.startswith("losses/") and not key[-1].isdigit())
    typer.echo(f"run {summary['run_id']}: {summary['updates']} updates in "
               f"{summary['wall_time_s']:.1f} s ({summary['steps_per_second']:.0f} updates/s); "
               f"final {shown}")
    report = trainer.evaluate_held_out()
    if report is None:
        typer.echo("measure it with flair-rec evaluate --logs HELD_OUT --policy RUN "
                   "(off-policy; or train with --holdout 0.2) or flair-rec collect RUN "
                   "--epsilon 0 (in the simulator)")
    else:
        typer.echo(_held_out_line(report, out))
        for line in report.warnings:
            typer.echo(f"warning: {line}")
    typer.echo(f"run folder: {out}")


def _held_out_line(report: Any, out: Path) -> str:
    """``held-out OPE on N decisions: IPS v [lo, hi] ESS e; ...; logging policy v [lo, hi]``."""
    from flair_rec.evaluation.estimators import LOGGED

    def show(est: Any) -> str:
        mark = "" if est.reliable else " unreliable"
        return f"{est.value:.4f} [{est.ci_low:.4f}, {est.ci_high:.4f}]{mark}"

    parts = [f"{name.upper()} {show(est)} ESS {est.ess:,.0f}"
             for name, est in report.estimates.items() if name != LOGGED]
    skipped = f", {report.num_skipped} without propensities skipped" if report.num_skipped \
        else ""
    return (f"held-out OPE on {report.num_decisions} decisions ({out}/holdout{skipped}): "
            f"{'; '.join(parts)}; logging policy {show(report.estimates[LOGGED])}")


class _progress_lines:
    """While a run trains: a line on stderr every ``FLAIR_REC_PROGRESS_SECONDS`` (env steps,
    recent return, last evaluation, steps/s, ETA), read from the trainer by a thread."""

    def __init__(self, trainer: Any, *, enabled: bool, label: str | None = None,
                 unit: str = "env steps") -> None:
        import threading

        self.trainer, self.enabled = trainer, enabled
        self.label, self.unit = label, unit
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="train-progress", daemon=True)

    def __enter__(self) -> _progress_lines:
        if self.enabled:
            from flair_rec.progress import ProgressLines

            label = self.label or (f"train {self.trainer.config.agent} on "
                                   f"{self.trainer.config.env}")
            self.lines = ProgressLines(label, self.trainer.config.steps, self.unit)
            self.first_step = self.trainer.global_step
            self.thread.start()
        return self

    def _extra(self) -> str:
        t = self.trainer
        try:
            recent = list(t.recent_returns)
            history = list(t.eval_history)
        except RuntimeError:  # mutated while copied: next time
            recent, history = [], []
        elapsed = max(time.monotonic() - self.lines.start, 1e-9)
        unit = "steps" if self.unit == "env steps" else self.unit
        parts = [f"{(t.global_step - self.first_step) / elapsed:.0f} {unit}/s"]
        if self.unit == "updates":  # offline: no returns, the critics' loss says it learns
            losses = [v for k, v in dict(getattr(t, "last_metrics", None) or {}).items()
                      if k.startswith("losses/critic")]
            if losses:
                parts.append(f"critic loss {sum(losses) / len(losses):.4f}")
        if recent:
            parts.append(f"return {sum(recent) / len(recent):.2f}")
        if history:
            parts.append(f"eval {history[-1]['return']:.2f}")
            if history[-1].get("retrieval_recall_at_1") is not None:
                parts.append(f"index recall@1 {history[-1]['retrieval_recall_at_1']:.3f}")
        return ", ".join(parts)

    def _run(self) -> None:
        while not self.stop.wait(max(self.lines.interval, 0.2)):
            self.lines.update(min(self.trainer.global_step, self.trainer.config.steps),
                              self._extra())

    def __exit__(self, *exc_info: object) -> None:
        if self.enabled:
            self.stop.set()
            self.thread.join(timeout=5)
            if exc_info[0] is None:
                self.lines.finish(self._extra())


def bench_train_command(
    steps: Annotated[int, typer.Option("--steps", help="Measured env steps per agent.")] = 1600,
    agents: Annotated[str, typer.Option(
        "--agents", help="Comma-separated agents.")] = "flair,ddpg-knn,dqn-oracle",
    threads: Annotated[int, typer.Option("--threads", help="torch threads.")] = 1,
    profile: Annotated[bool, typer.Option(
        "--profile/--no-profile", help="Also cProfile the FLAIR run and print the top "
        "functions.")] = False,
    sets: Annotated[list[str] | None, typer.Option(
        "--set", help="A setting for every agent's run, as in train (repeatable), e.g. "
        "--set agent.index_kind=ivf.")] = None,
) -> None:
    """CPU time per env step of each agent on the RecSim Table 1 preset, with the table of
    where a vector step's time goes (act, env step, log, replay, and inside the update
    each forward, backward and optimiser step); extrapolates the full budget."""
    from flair_rec.utils import load_benchmark

    module = load_benchmark("bench_train")
    start = time.perf_counter()
    module.main(steps=steps, agents=agents.split(","), threads=threads, profile=profile,
                sets=sets or [])
    typer.echo(f"(benchmark wall time {time.perf_counter() - start:.0f} s)")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``train`` to the app and ``train`` to ``flair-rec bench``."""
    app.command("train")(train_command)
    bench_app.command("train")(bench_train_command)
