"""``flair-rec catalog ...``: synthesise, validate, index and search item catalogs.

Also registers ``flair-rec bench retrieval`` (the harness is ``benchmarks/bench_retrieval.py``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from flair_rec.catalog.constants import INDEX_KINDS, METRICS, NORMALIZATIONS
from flair_rec.cli.options import FiguresJson, choice_enum
from flair_rec.config import MAX_SEED
from flair_rec.errors import UsageError

catalog_app = typer.Typer(help="Item catalogs: synthesise, validate, index, search.",
                          no_args_is_help=True)


Kind = choice_enum("Kind", INDEX_KINDS)
Metric = choice_enum("Metric", METRICS)
Normalization = choice_enum("Normalization", NORMALIZATIONS)


EmbeddingCols = Annotated[
    str | None,
    typer.Option(
        "--embedding-cols",
        help="Numeric columns that form the embedding (instead of 'embedding'): "
             "comma-separated names and globs, e.g. emb_0,emb_1 or 'emb_*' (file order).",
    ),
]
IdCol = Annotated[
    str | None,
    typer.Option("--id-col", help="The id column (int64 or string ids; default item_id)."),
]


MAX_COUNT = 2**31 - 1
"""Largest count an option takes (items, dimensions, episodes, ...): numpy and faiss index
with 32-bit ints in places; a 23-digit ``--items`` is refused by Typer, naming the option."""


def split_cols(value: str | None) -> list[str] | None:
    """``--embedding-cols`` as a list of names and globs (None when not given)."""
    if value is None:
        return None
    cols = [c.strip() for c in value.split(",") if c.strip()]
    if not cols:
        raise UsageError(f"--embedding-cols {value!r} names no columns")
    return cols


_split_cols = split_cols


def echo_results(bench, results: dict, out_json: Path | None) -> None:
    """Print a benchmark harness's table of ``results`` and, with ``--out-json``, write them
    there as JSON too."""
    from flair_rec.utils import atomic_write_json

    typer.echo(bench.format_table(results))
    if out_json is not None:
        atomic_write_json(out_json, results)


def _parse_floats(option: str, value: str) -> np.ndarray:
    try:
        return np.asarray([float(v) for v in value.split(",")], dtype=np.float32)
    except ValueError:
        raise UsageError(f"{option} {value!r} is not a comma-separated list of numbers") from None


def _parse_ints(option: str, value: str | None) -> list[int] | None:
    if value is None:
        return None
    try:
        values = [int(v) for v in value.split(",")]
    except ValueError:
        raise UsageError(f"{option} {value!r} is not a comma-separated list of integers") from None
    if min(values) < 1:
        raise UsageError(f"{option} {value!r}: values must be >= 1")
    return values


@catalog_app.command("synth")
def synth(
    items: Annotated[int, typer.Option("--items", min=1, max=MAX_COUNT, help="Number of items N.")],
    dim: Annotated[int, typer.Option("--dim", min=1, max=MAX_COUNT, help="Embedding dimension D.")],
    out: Annotated[Path, typer.Option("--out", help="Output items.parquet.")],
    seed: Annotated[int, typer.Option("--seed", min=0, max=MAX_SEED,
        help="Random seed (same seed, same file).")] = 0,
    categories: Annotated[
        int, typer.Option("--categories", min=1, max=MAX_COUNT,
            help="Number of top-level categories.")
    ] = 20,
    subcategories: Annotated[
        int, typer.Option("--subcategories", min=1, max=MAX_COUNT,
            help="Sub-categories per category.")
    ] = 5,
    feature_dim: Annotated[
        int | None, typer.Option("--feature-dim", min=1, max=MAX_COUNT,
            help="Dimension of 'features' (D).")
    ] = None,
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="Replace an existing Parquet file at --out.")] = False,
) -> None:
    """Generate a catalog: a category / sub-category mixture of embeddings plus features."""
    from flair_rec.catalog import check_parquet_target, synthesize_catalog, write_table

    check_parquet_target(out, overwrite=overwrite)
    start = time.perf_counter()
    table = synthesize_catalog(items, dim, seed=seed, num_categories=categories,
                               num_subcategories=subcategories, feature_dim=feature_dim)
    write_table(table, out)
    typer.echo(f"wrote {out}: {items} items x {dim} dims, {categories}x{subcategories} "
               f"(sub)categories, seed {seed} ({time.perf_counter() - start:.2f} s)")


@catalog_app.command("validate")
def validate(
    path: Annotated[Path, typer.Argument(help="items.parquet to check.")],
    embedding_cols: EmbeddingCols = None,
    id_col: IdCol = None,
    normalization: Annotated[
        Normalization, typer.Option("--normalization", help="Normaliser to fit.")
    ] = Normalization.minmax,
) -> None:
    """Check a catalog file and print a one-line summary."""
    from flair_rec.catalog import ItemCatalog

    catalog = ItemCatalog.read(path, embedding_cols=_split_cols(embedding_cols),
                               normalization=normalization.value, id_col=id_col)
    typer.echo(f"ok {path}: {catalog.summary()}")


@catalog_app.command("index")
def index(
    path: Annotated[Path, typer.Argument(help="items.parquet to index.")],
    out: Annotated[Path, typer.Option("--out", help="Index directory (index.faiss, manifest).")],
    kind: Annotated[Kind, typer.Option("--kind", help="auto: flat below 50k items, else hnsw.")
                    ] = Kind.auto,
    metric: Annotated[Metric, typer.Option("--metric", help="l2 or inner product.")] = Metric.l2,
    normalization: Annotated[
        Normalization, typer.Option("--normalization", help="Normalisation of representations.")
    ] = Normalization.minmax,
    embedding_cols: EmbeddingCols = None,
    id_col: IdCol = None,
    recall_queries: Annotated[
        int, typer.Option("--recall-queries", min=1, max=MAX_COUNT,
            help="Sample size for the recall check.")
    ] = 1000,
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="Replace an existing index folder at --out (never another folder, "
                            "such as a model bundle).")] = False,
) -> None:
    """Build a faiss index over the catalog's normalised representations."""
    from flair_rec.catalog import ItemCatalog, check_index_target, recall_at, sample_queries
    from flair_rec.progress import ProgressLines

    check_index_target(out, overwrite=overwrite)  # before the build, not after it
    progress = ProgressLines("catalog index")
    catalog = ItemCatalog.read(path, embedding_cols=_split_cols(embedding_cols),
                               normalization=normalization.value, id_col=id_col)
    progress.stage(f"read {catalog.num_items} items; building the {kind.value} index")
    built = catalog.build_index(kind.value, metric=metric.value)
    progress.stage(f"{built.kind} index built in {built.build_seconds:.1f} s")
    built.save(out, overwrite=overwrite)
    line = (f"indexed {catalog.num_items} items x {catalog.dim} dims: kind={built.kind} "
            f"metric={built.metric} params={json.dumps(built.params)} "
            f"build {built.build_seconds:.2f} s -> {out}")
    if built.kind != "flat":
        progress.stage(f"measuring recall@1 on {recall_queries} queries against exact search")
        exact = catalog.build_index("flat", metric=metric.value)
        queries = sample_queries(catalog.representations, recall_queries, seed=1)
        line += f"; recall@1 {recall_at(built, exact, queries, 1):.4f} on {recall_queries} queries"
    typer.echo(line)


@catalog_app.command("search")
def search(
    index_dir: Annotated[Path, typer.Argument(help="Index directory written by 'catalog index'.")],
    catalog_path: Annotated[Path, typer.Option("--catalog", help="The indexed items.parquet.")],
    query: Annotated[
        str | None,
        typer.Option("--query", help="One raw embedding 'v1,v2,...' (normalised like the items)."),
    ] = None,
    random_queries: Annotated[
        int | None,
        typer.Option("--random-queries", min=1, max=MAX_COUNT,
            help="Search N perturbed catalog items instead."),
    ] = None,
    n: Annotated[int, typer.Option("--n", min=1, max=MAX_COUNT, help="Neighbours per query.")] = 5,
    seed: Annotated[int, typer.Option("--seed", min=0, max=MAX_SEED,
        help="Seed of --random-queries.")] = 0,
    embedding_cols: EmbeddingCols = None,
    id_col: IdCol = None,
) -> None:
    """Print the nearest items (ids and distances) of queries."""
    from flair_rec.catalog import ItemCatalog, ItemIndex, sample_queries
    from flair_rec.threads import configure_threads

    configure_threads(faiss_threads=1)  # a handful of queries: thread wake-ups cost more
    if (query is None) == (random_queries is None):
        raise UsageError("give exactly one of --query or --random-queries")
    loaded = ItemIndex.load(index_dir)
    catalog = ItemCatalog.read(catalog_path, embedding_cols=_split_cols(embedding_cols),
                               normalization=loaded.normalizer.kind, id_col=id_col)
    loaded.check_catalog(catalog, index_dir)
    if query is not None:
        raw = _parse_floats("--query", query)
        if raw.shape[0] != catalog.dim:
            raise UsageError(f"--query has {raw.shape[0]} values, expected {catalog.dim}")
        queries = catalog.normalizer.transform(raw[None, :])  # (1, D)
    else:
        queries = sample_queries(catalog.representations, random_queries, seed=seed)
    distances, positions = loaded.search_positions(queries, n)  # (Q, n) each
    label = "squared L2" if loaded.metric == "l2" else "inner product"
    for q in range(len(queries)):
        ids = catalog.display_ids(positions[q])
        pairs = "  ".join(f"{i}:{d:.4f}" for i, d in zip(ids, distances[q], strict=True)
                          if i is not None)
        typer.echo(f"query {q}: {pairs}")
    typer.echo(f"({loaded.kind} index, id:{label} distance)")


def bench_retrieval(
    items: Annotated[int, typer.Option("--items", min=100, max=MAX_COUNT,
        help="Catalog size N.")] = 1_000_000,
    dim: Annotated[int, typer.Option("--dim", min=1, max=MAX_COUNT, help="Dimension D.")] = 32,
    queries: Annotated[
        int, typer.Option("--queries", min=4, max=MAX_COUNT,
            help="Queries (requests of 4 for latency).")
    ] = 2000,
    kinds: Annotated[str, typer.Option("--kinds", help="Comma-separated index kinds.")
                     ] = "flat,hnsw,ivf",
    seed: Annotated[int, typer.Option("--seed", min=0, max=MAX_SEED,
        help="Catalog / query seed.")] = 0,
    noise: Annotated[
        float, typer.Option("--noise", min=0.0, help="Query noise, x per-dimension std.")
    ] = 0.1,
    ef_search: Annotated[
        str | None, typer.Option("--ef-search", help="Also measure these HNSW efSearch, 'a,b'.")
    ] = None,
    nprobe: Annotated[
        str | None, typer.Option("--nprobe", help="Also measure these IVF nprobe, 'a,b'.")
    ] = None,
    out_json: FiguresJson = None,
) -> None:
    """Build time, memory, recall@1, per-request latency and batched QPS per index kind."""
    from flair_rec.utils import load_benchmark

    bench = load_benchmark("bench_retrieval")
    kind_list = [k.strip() for k in kinds.split(",") if k.strip()]
    for k in kind_list:
        if k not in ("flat", "hnsw", "ivf"):
            raise UsageError(f"--kinds: {k!r} is not one of flat, hnsw, ivf")
    results = bench.run(
        num_items=items, dim=dim, num_queries=queries, kinds=kind_list, seed=seed, noise=noise,
        ef_search_sweep=_parse_ints("--ef-search", ef_search),
        nprobe_sweep=_parse_ints("--nprobe", nprobe), echo=typer.echo,
    )
    echo_results(bench, results, out_json)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``catalog`` and ``bench retrieval`` to the CLI."""
    app.add_typer(catalog_app, name="catalog")
    bench_app.command("retrieval")(bench_retrieval)
