"""``flair-rec bundle update``: add and retire items of a model bundle without retraining.

Thin: parse, call :func:`flair_rec.bundle_update.update_bundle`, print. Never imports torch.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from flair_rec.cli.catalog import EmbeddingCols, IdCol, split_cols
from flair_rec.cli.options import BundleDir

bundle_app = typer.Typer(help="Change a model bundle after export (live catalogs).",
                         no_args_is_help=True)


@bundle_app.command("update")
def update_command(
    bundle: BundleDir,
    add: Annotated[Path | None, typer.Option(
        "--add", help="items.parquet of the items to add (read like the training catalog, "
                      "normalised with the bundle's normaliser).")] = None,
    retire: Annotated[Path | None, typer.Option(
        "--retire", help="Text file of item ids to retire, one per line ('#' comments).")
    ] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Write the updated bundle here (default: replace BUNDLE atomically).")
    ] = None,
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="Replace an existing bundle at --out.")] = False,
    rebuild: Annotated[bool, typer.Option(
        "--rebuild", help="Rebuild the index from all representations (IVF: retrain its "
                          "centroids) instead of adding / removing in place.")] = False,
    embedding_cols: EmbeddingCols = None,
    id_col: IdCol = None,
) -> None:
    """Add items to and retire items from a bundle's index and item table (new index_version)."""
    from flair_rec.bundle_update import update_bundle

    summary = update_bundle(bundle, add=add, retire=retire, out=out, overwrite=overwrite,
                            rebuild=rebuild, embedding_cols=split_cols(embedding_cols),
                            id_col=id_col)
    typer.echo(f"bundle {summary.bundle}: +{summary.added} / -{summary.retired} items -> "
               f"{summary.num_items}; {summary.index_kind} index {summary.index_method} in "
               f"{summary.index_seconds:.2f} s; index_version {summary.previous_index_version} "
               f"-> {summary.index_version} ({summary.seconds:.1f} s)")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``bundle update``."""
    app.add_typer(bundle_app, name="bundle")
