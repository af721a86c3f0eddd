"""``flair-rec export``: a trained run -> a model bundle (``flair_rec.export``)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from flair_rec.cli.catalog import EmbeddingCols, IdCol, split_cols


def export_command(
    run_dir: Annotated[Path, typer.Argument(help="Trained run folder (has checkpoint.pt).")],
    out: Annotated[Path, typer.Option("--out", help="Bundle directory to write.")],
    index: Annotated[str, typer.Option(
        "--index", help="faiss index of the bundle: auto | flat | hnsw | ivf.")] = "auto",
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="Replace an existing bundle directory.")] = False,
    catalog: Annotated[Path | None, typer.Option(
        "--catalog", help="The run's training catalog, if it moved since training (checked "
                          "against the run's content hash).")] = None,
    embedding_cols: EmbeddingCols = None,
    id_col: IdCol = None,
) -> None:
    """Export a trained run to a model bundle (actor.onnx, selection.onnx, index, manifest)."""
    from flair_rec.export import export_bundle
    from flair_rec.progress import ProgressLines
    from flair_rec.serving.bundle import read_manifest

    start = time.perf_counter()
    progress = ProgressLines("export")
    bundle = export_bundle(run_dir, out, overwrite=overwrite, index_kind=index, catalog=catalog,
                           embedding_cols=split_cols(embedding_cols), id_col=id_col,
                           progress=progress)
    manifest = read_manifest(bundle)
    typer.echo(f"bundle {bundle}: agent {manifest.agent}, {manifest.num_items} items "
               f"(D={manifest.dim}, {manifest.index.get('kind')} index), state_dim "
               f"{manifest.state_dim}, k={manifest.k}, m={manifest.m}, policy "
               f"{manifest.policy_version}; onnxruntime vs torch max |diff| "
               f"{manifest.parity_max_abs_diff:.2g} ({time.perf_counter() - start:.1f} s)")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``export``."""
    app.command("export")(export_command)
