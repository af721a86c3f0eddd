"""``flair-rec envs list`` and ``flair-rec bench envs``.

The harness of the benchmark is ``benchmarks/bench_envs.py``.
"""

from __future__ import annotations

from typing import Annotated

import typer

from flair_rec.cli.catalog import echo_results
from flair_rec.cli.options import FiguresJson

envs_app = typer.Typer(help="Registered environments.", no_args_is_help=True)


@envs_app.command("list")
def list_envs() -> None:
    """Print every FlairRec env id, its entry point, episode length and availability."""
    import gymnasium as gym

    from flair_rec.envs import ENV_IDS, is_available

    for env_id in ENV_IDS:
        spec = gym.spec(env_id)
        vector = " (native vector env)" if spec.vector_entry_point is not None else ""
        status = "" if is_available(env_id) else "  [module not installed]"
        kwargs = f" {spec.kwargs}" if spec.kwargs else ""
        typer.echo(f"{env_id:30s} {spec.entry_point}{kwargs}  max_episode_steps="
                   f"{spec.max_episode_steps}{vector}{status}")


def bench_envs(
    quick: Annotated[bool, typer.Option("--quick", help="Fewer steps and episodes.")] = False,
    out_json: FiguresJson = None,
) -> None:
    """Steps/s of every env and the returns of random and reference policies."""
    from flair_rec.utils import load_benchmark

    bench = load_benchmark("bench_envs")
    echo_results(bench, bench.run(quick=quick, echo=typer.echo), out_json)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``envs`` and ``bench envs`` to the CLI."""
    app.add_typer(envs_app, name="envs")
    bench_app.command("envs")(bench_envs)
