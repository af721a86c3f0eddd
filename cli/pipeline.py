"""``flair-rec pipeline`` and ``flair-rec experiment``: offline pipelines, experiment grids,
their reports and pictures of retrieval."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Annotated

import typer

from flair_rec.errors import UsageError
from flair_rec.pipelines.experiment import (
    EXECUTORS,
    estimate_cost,
    expand_grid,
    load_experiment_config,
    run_experiment,
)
from flair_rec.pipelines.offline import STEPS, load_pipeline_config, run_pipeline
from flair_rec.pipelines.report import write_report

pipeline_app = typer.Typer(
    help="Offline pipeline: catalog → index → train → export → evaluate.", no_args_is_help=True
)
experiment_app = typer.Typer(
    help="Experiment grids (agents × envs × seeds), their reports and pictures of retrieval.",
    no_args_is_help=True
)

ConfigPath = Annotated[Path, typer.Argument(help="Config TOML.", exists=True, dir_okay=False)]


@pipeline_app.command("run")
def pipeline_run(
    config: ConfigPath,
    out: Annotated[
        Path | None, typer.Option(help="Run folder (default runs/<config name>).")
    ] = None,
    from_step: Annotated[
        str | None, typer.Option("--from", help=f"Re-run from this step: {', '.join(STEPS)}.")
    ] = None,
) -> None:
    """Run the pipeline; unchanged steps are skipped, a changed one re-runs from there on."""
    settings = load_pipeline_config(config)
    out = out or Path("runs") / config.stem
    result = run_pipeline(settings, out, from_step=from_step, echo=typer.echo)
    ran = [o.name for o in result.outcomes if o.status == "ran"]
    typer.echo(
        f"pipeline done in {out}: ran {', '.join(ran) or 'nothing'}; "
        f"skipped {len(result.outcomes) - len(ran)} unchanged step(s)"
    )
    report = out / "evaluate" / "report.json"
    if report.exists():
        typer.echo(f"offline evaluation report: {report}")


def shipped_configs() -> dict[str, Path]:
    """The configs installed with the package (``flair_rec/pipelines/configs/*.toml``)."""
    import importlib.resources

    folder = Path(str(importlib.resources.files("flair_rec.pipelines") / "configs"))
    return {path.stem: path for path in sorted(folder.glob("*.toml"))}


@pipeline_app.command("configs")
def pipeline_configs(
    copy: Annotated[str | None, typer.Option(
        "--copy", help="Copy this shipped config (a name from the list) ...")] = None,
    to: Annotated[Path | None, typer.Option(
        "--to", help="... to this file or folder (default: ./<name>.toml).")] = None,
) -> None:
    """List the pipeline and experiment configs shipped with flair-rec, or copy one to edit."""
    configs = shipped_configs()
    if copy is None:
        if to is not None:
            raise UsageError("--to needs --copy NAME")
        for name, path in configs.items():
            text = path.read_text(encoding="utf-8")
            kind = "pipeline" if "[pipeline]" in text else "experiment"
            first = next((line.lstrip("# ").strip() for line in text.splitlines()
                          if line.startswith("#")), "")
            typer.echo(f"{name:<10} {kind:<10} {first}")
        typer.echo(f"(installed in {next(iter(configs.values())).parent}; copy one with "
                   f"flair-rec pipeline configs --copy NAME)")
        return
    if copy not in configs:
        raise UsageError(f"--copy {copy!r}: no such shipped config; valid: "
                         f"{', '.join(configs)}")
    target = to or Path(f"{copy}.toml")
    if target.is_dir():
        target = target / f"{copy}.toml"
    if target.exists():
        raise UsageError(f"--to {target}: already exists; choose another path")
    shutil.copyfile(configs[copy], target)
    kind = "pipeline run" if "[pipeline]" in configs[copy].read_text() else "experiment run"
    typer.echo(f"wrote {target}; run it with flair-rec {kind} {target}")


@experiment_app.command("run")
def experiment_run(
    config: ConfigPath,
    seeds: Annotated[
        int | None, typer.Option(min=1, max=10_000,
                                 help="Seeds per (env, agent); default from config.")
    ] = None,
    executor: Annotated[str, typer.Option(help=f"One of {', '.join(EXECUTORS)}.")] = "local",
    address: Annotated[str | None, typer.Option(help="Ray cluster address (ray executor).")] = None,
    budget: Annotated[float, typer.Option(help="Scale factor on every run's step budget.")] = 1.0,
    workers: Annotated[int | None, typer.Option(
        min=1, max=4096, help="Parallel runs (local executor; default: one per core).")] = None,
    out: Annotated[
        Path | None, typer.Option(help="Experiment folder (default runs/<name>).")
    ] = None,
    dry_run: Annotated[bool, typer.Option(help="List the runs and exit.")] = False,
) -> None:
    """Run every unfinished run of the grid; finished runs are skipped, interrupted ones resumed."""
    if executor not in EXECUTORS:
        raise UsageError(f"--executor {executor!r}: unknown; valid: {', '.join(EXECUTORS)}")
    settings = load_experiment_config(config)
    name = settings["experiment"].get("name", config.stem)
    out = out or Path("runs") / name
    runs = expand_grid(settings, seeds=seeds, budget=budget)
    if dry_run:
        for run in runs:
            typer.echo(f"{run.key}: {run.steps} steps")
    parallel = 1 if executor == "ray" else (workers or max(1, os.cpu_count() or 1))
    for line in estimate_cost(runs, out, workers=parallel).lines():
        typer.echo(line)
    if dry_run:
        return
    outcomes = run_experiment(
        settings,
        out,
        seeds=seeds,
        budget=budget,
        executor=executor,
        workers=workers,
        address=address,
        echo=typer.echo,
    )
    failed = [o for o in outcomes if o.status == "failed"]
    typer.echo(
        f"experiment {name}: {len(outcomes) - len(failed)}/{len(outcomes)} runs finished in {out}"
    )
    if failed:
        for outcome in failed:
            typer.echo(f"  failed {outcome.key}: {outcome.message}", err=True)
        raise typer.Exit(1)


@experiment_app.command("report")
def experiment_report(
    exp_dir: Annotated[
        Path, typer.Argument(help="Experiment folder.", exists=True, file_okay=False)
    ],
    out: Annotated[Path | None, typer.Option(help="Where to write PNGs and report.md.")] = None,
) -> None:
    """Learning curves (mean ± std over seeds) per env and a Markdown results table."""
    for path in write_report(exp_dir, out):
        typer.echo(f"wrote {path}")


@experiment_app.command("picture")
def experiment_picture(
    sources: Annotated[list[Path], typer.Argument(
        help="Run folders (their latest checkpoint.pt) or checkpoint files of runs "
        "(RUN/checkpoint-<step>.pt, kept with --set keep_checkpoints=true); one panel each.",
        show_default=False)],
    out: Annotated[Path, typer.Option("--out", help="The PNG to write.")],
    seed: Annotated[int, typer.Option(
        "--seed", min=0, help="The state: the first state of each run's env reset with this "
        "seed (one user for every run of one env config).")] = 0,
    label: Annotated[list[str] | None, typer.Option(
        "--label", help="Panel title, once per source in order (default: agent @ steps).")
    ] = None,
    top: Annotated[int, typer.Option("--top", min=1, help="Best items to mark.")] = 10,
    columns: Annotated[int | None, typer.Option(
        "--columns", min=1, help="Panels per row (default: 2 for 4 panels, else up to 3).")
    ] = None,
    title: Annotated[str | None, typer.Option("--title", help="Title over the panels.")] = None,
) -> None:
    """Draw a 2-D picture (PCA of the item representations) of each agent's retrieval for one
    state: its queries, the items they retrieve, the selection Q's pick and the top items by
    the env's exact expected reward (RecSim runs)."""
    if label and len(label) != len(sources):
        raise UsageError(f"--label given {len(label)} times for {len(sources)} sources; give "
                         "one per source or none")
    from flair_rec.picture import draw, snapshot
    from flair_rec.threads import configure_threads

    configure_threads(torch_threads=1, faiss_threads=1)
    snapshots = [snapshot(source, seed=seed, top=top) for source in sources]
    for snap in snapshots:
        typer.echo(snap.summary())
    draw(snapshots, out, labels=label, columns=columns, title=title)
    typer.echo(f"wrote {out}")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add the ``pipeline`` and ``experiment`` sub-apps to the CLI."""
    app.add_typer(pipeline_app, name="pipeline")
    app.add_typer(experiment_app, name="experiment")
