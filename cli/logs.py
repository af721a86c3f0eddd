"""``flair-rec logs ...``: join served decisions with their feedback; export logs to
standard formats. Thin: parse, call ``flair_rec.feedback`` / ``flair_rec.logs``, print."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from flair_rec.cli.catalog import EmbeddingCols, IdCol, split_cols
from flair_rec.cli.options import NewLogDir, choice_enum
from flair_rec.feedback import MISSING_RULES
from flair_rec.obp_export import FORMATS
from flair_rec.obp_import import ACTION_CONTEXTS
from flair_rec.obp_import import FORMATS as IMPORT_FORMATS

logs_app = typer.Typer(help="Decision and feedback logs: join, import, export.",
                       no_args_is_help=True)


Missing = choice_enum("Missing", MISSING_RULES)


@logs_app.command("join")
def join(
    decisions: Annotated[Path, typer.Option(
        "--decisions", help="The served decision log (flair-rec serve --log-dir).")],
    feedback: Annotated[Path, typer.Option(
        "--feedback", help="The feedback log (flair-rec serve --feedback-dir).")],
    out: NewLogDir,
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


Format = choice_enum("Format", FORMATS)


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
    target: Annotated[Path | None, typer.Option(
        "--target", help="Also write this target's action_dist: a bundle or run folder over "
                         "the same catalog.")] = None,
    target_epsilon: Annotated[float, typer.Option(
        "--target-epsilon", min=0.0, max=1.0, help="The --target's epsilon-mixing.")] = 0.0,
    target_probs: Annotated[Path | None, typer.Option(
        "--target-probs", help="Also write this stochastic target's action_dist (the Parquet "
                               "of flair-rec evaluate --target-probs).")] = None,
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
    if target is not None and target_probs is not None:
        raise UsageError("give at most one of --target and --target-probs")
    chosen = None
    if target is not None:
        from flair_rec.evaluation.targets import load_target

        chosen = load_target(target, epsilon=target_epsilon)
    elif target_probs is not None:
        if reps is None:
            raise UsageError("--target-probs needs the catalog: give --policy or --catalog")
        from flair_rec.evaluation.stochastic import ProbabilityTarget, TargetProbsFile

        chosen = ProbabilityTarget(TargetProbsFile(target_probs), representations=reps,
                                   item_ids=ids)
    import numpy as np

    if chosen is not None and ids is not None and not np.array_equal(chosen.item_ids, ids):
        raise UsageError(f"--target {target}: its catalog is not the export's ({len(ids)} "
                         f"items): action_dist must be over the same actions")
    counts = export_log(logs, out, fmt=fmt.value, item_ids=ids, representations=reps,
                        item_keys=keys, target=chosen)
    typer.echo(f"wrote {out}: {counts['decisions']} decisions, {counts['rows']} rows "
               f"({fmt.value})")


ImportFormat = choice_enum("ImportFormat", IMPORT_FORMATS)
ActionContext = choice_enum("ActionContext", ACTION_CONTEXTS)


@logs_app.command("import")
def import_(
    source: Annotated[Path, typer.Argument(
        help="OBP bandit_feedback saved with numpy.savez (.npz); pickles are refused.")],
    out: NewLogDir,
    fmt: Annotated[ImportFormat, typer.Option(
        "--format", help="obp: OBP's bandit_feedback dict, single-item or slate form "
                         "(slate_id).")] = ImportFormat.obp,
    items: Annotated[Path | None, typer.Option(
        "--items", help="Where the catalog goes (default OUT/_items.parquet).")] = None,
    action_context: Annotated[ActionContext, typer.Option(
        "--action-context", help="Item embeddings: given (the dict's action_context; one-hot "
                                 "without it) or one-hot (one dimension per action).")
    ] = ActionContext.given,
) -> None:
    """Import a bandit log (Open Bandit Pipeline's bandit_feedback) as a decision log plus its
    catalog (docs/logs.md)."""
    from flair_rec.obp_import import import_bandit_feedback

    summary = import_bandit_feedback(source, out, items=items,
                                     action_context=action_context.value)
    typer.echo(summary.line())


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``logs`` to the CLI."""
    app.add_typer(logs_app, name="logs")
