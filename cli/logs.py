"""``flair-rec logs ...``: join served decisions with their feedback; export logs to
standard formats. Thin: parse, call ``flair_rec.feedback`` / ``flair_rec.logs``, print."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from flair_rec.cli.catalog import EmbeddingCols, IdCol, split_cols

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


class Format(StrEnum):
    obp = "obp"
    obp_slate = "obp-slate"
    long = "long"


@logs_app.command("export")
def export(
    logs: Annotated[Path, typer.Option("--logs", help="Decision log directory.")],
    out: Annotated[Path, typer.Option("--out", help="File to write (.npz; .parquet for long).")],
    fmt: Annotated[Format, typer.Option(
        "--format", help="obp: OBP bandit_feedback (one round per slate position); obp-slate: "
                         "OBP's slate bandit_feedback; long: OBP long table (Parquet).")
    ] = Format.obp,
    policy: Annotated[Path | None, typer.Option(
        "--policy", help="A bundle whose catalog gives action_context (or --catalog).")] = None,
    catalog: Annotated[Path | None, typer.Option(
        "--catalog", help="items.parquet giving action_context (normalised as --normalization)."
    )] = None,
    embedding_cols: EmbeddingCols = None,
    id_col: IdCol = None,
    normalization: Annotated[str, typer.Option(
        "--normalization", help="Normaliser of --catalog's embeddings: minmax, zscore, l2, none."
    )] = "minmax",
) -> None:
    """Write a decision log in Open Bandit Pipeline's formats (docs/logs.md)."""
    from flair_rec.errors import UsageError
    from flair_rec.obp_export import export_log

    if policy is not None and catalog is not None:
        raise UsageError("give at most one of --policy and --catalog")
    ids = reps = keys = None
    if policy is not None:
        from flair_rec.serving.bundle import load_bundle

        bundle = load_bundle(policy)
        ids, reps = bundle.item_ids, bundle.representations
        keys = None if bundle.item_keys is None else bundle.item_keys.keys
    elif catalog is not None:
        from flair_rec.catalog import ItemCatalog

        items = ItemCatalog.read(catalog, embedding_cols=split_cols(embedding_cols),
                                 id_col=id_col, normalization=normalization)
        ids, reps, keys = items.item_ids, items.representations, items.item_keys
    counts = export_log(logs, out, fmt=fmt.value, item_ids=ids, representations=reps,
                        item_keys=keys)
    typer.echo(f"wrote {out}: {counts['decisions']} decisions, {counts['rows']} rows "
               f"({fmt.value})")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``logs`` to the CLI."""
    app.add_typer(logs_app, name="logs")
