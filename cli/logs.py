"""``flair-rec logs ...``: join served decisions with their feedback; export logs to
standard formats. Thin: parse, call ``flair_rec.feedback`` / ``flair_rec.logs``, print."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

logs_app = typer.Typer(help="Decision and feedback logs: join, export.", no_args_is_help=True)


class Missing(StrEnum):
    zero = "zero"
    drop = "drop"


@logs_app.command("join")
def join(
    decisions: Annotated[Path, typer.Option(
        "--decisions", help="The served decision log (flair-rec serve --log-dir).")],
    feedback: Annotated[Path, typer.Option(
        "--feedback", help="The feedback log (flair-rec serve --feedback-dir).")],
    out: Annotated[Path, typer.Option("--out", help="New decision log directory.")],
    missing: Annotated[Missing, typer.Option(
        "--missing", help="A decision without feedback: zero (reward 0, no clicks) or drop."
    )] = Missing.zero,
    wait: Annotated[float, typer.Option(
        "--wait", min=0.0, help="Seconds: decisions without feedback this close to the "
                                "newest decision are pending and left out.")] = 0.0,
) -> None:
    """Join served decisions with their feedback into a decision log flair-rec evaluate
    accepts (rules: docs/feedback.md)."""
    from flair_rec.feedback import join_feedback

    summary = join_feedback(decisions, feedback, out, missing=missing.value, wait_seconds=wait)
    typer.echo(summary.line())


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``logs`` to the CLI."""
    app.add_typer(logs_app, name="logs")
