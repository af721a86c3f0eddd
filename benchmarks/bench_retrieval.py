"""Retrieval benchmark: flat vs HNSW vs IVF over a synthetic catalog.

Run through the CLI (the numbers in ``benchmarks/RESULTS.md`` come from it)::

    flair-rec bench retrieval --items 1000000 --dim 32 --queries 2000

or ``python benchmarks/bench_retrieval.py --items ...`` (same options).

Per index kind: build time (all cores), memory (serialised index size and the
process RSS delta of the build), recall@1 against exact search, per-request
latency (one request = 4 queries, the k = 4 retrieval queries of one
decision, faiss on 1 thread) p50 / p99, and batched throughput (all queries
in one call, faiss on all cores). Queries are perturbed catalog items
(``flair_rec.catalog.sample_queries``), not uniform noise.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable

import numpy as np
import psutil

from flair_rec.catalog import (
    ItemCatalog,
    ItemIndex,
    faiss_threads,
    recall_of_results,
    sample_queries,
    synthesize_catalog,
)
from flair_rec.threads import configure_threads

QUERIES_PER_REQUEST = 4
MAX_LATENCY_REQUESTS = 500
LATENCY_TIME_BUDGET_S = 20.0  # flat search at 1M is ~tens of ms a request: cap its sample


def _index_bytes(index: ItemIndex) -> int:
    import faiss

    return int(faiss.serialize_index(index.index).size)


def _latency_ms(index: ItemIndex, requests: np.ndarray, n: int) -> dict:
    """Per-request search latency on one faiss thread; requests (R, 4, D)."""
    timings = []
    with faiss_threads(1):
        for request in requests[:10]:  # warm-up: page in the index, wake caches
            index.search(request, n)
        budget_end = time.perf_counter() + LATENCY_TIME_BUDGET_S
        for request in requests:
            start = time.perf_counter_ns()
            index.search(request, n)  # (4, n)
            timings.append(time.perf_counter_ns() - start)
            if time.perf_counter() > budget_end:
                break
    ms = np.asarray(timings, dtype=np.float64) / 1e6
    return {
        "requests": len(ms),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
    }


def _batched_qps(index: ItemIndex, queries: np.ndarray, n: int) -> float:
    """Queries per second with all queries in one call, faiss on all cores (>= 1 s measured)."""
    done, elapsed = 0, 0.0
    with faiss_threads(None):
        while elapsed < 1.0:
            start = time.perf_counter()
            index.search(queries, n)
            elapsed += time.perf_counter() - start
            done += len(queries)
    return done / elapsed


def _search_settings(kind: str, ef_search_sweep: list[int] | None,
                     nprobe_sweep: list[int] | None) -> list[dict]:
    """The default search setting first (labelled by the kind), then any sweep values."""
    if kind == "hnsw":
        return [{}, *({"efSearch": v} for v in ef_search_sweep or [])]
    if kind == "ivf":
        return [{}, *({"nprobe": v} for v in nprobe_sweep or [])]
    return [{}]


def run(
    *,
    num_items: int = 1_000_000,
    dim: int = 32,
    num_queries: int = 2000,
    kinds: list[str] | tuple[str, ...] = ("flat", "hnsw", "ivf"),
    seed: int = 0,
    noise: float = 0.1,
    ef_search_sweep: list[int] | None = None,
    nprobe_sweep: list[int] | None = None,
    echo: Callable[[str], None] = print,
) -> dict:
    """Measure every kind in ``kinds``; returns a JSON-able dict of figures.

    ``ef_search_sweep`` / ``nprobe_sweep`` add rows for other search settings of the same
    built index (build figures repeat).
    """
    import faiss

    process = psutil.Process()
    start = time.perf_counter()
    catalog = ItemCatalog.from_table(synthesize_catalog(num_items, dim, seed=seed))
    echo(f"catalog: {num_items} x {dim} synthesised in {time.perf_counter() - start:.1f} s")
    queries = sample_queries(catalog.representations, num_queries, noise=noise, seed=seed + 1)
    usable = (num_queries // QUERIES_PER_REQUEST) * QUERIES_PER_REQUEST
    requests = queries[:usable].reshape(-1, QUERIES_PER_REQUEST, dim)[:MAX_LATENCY_REQUESTS]

    configure_threads(faiss_threads=1)  # each phase below sets its own count explicitly
    # Exact ground truth (flat, all cores), reused for every kind's recall.
    rss_before = process.memory_info().rss
    exact = catalog.build_index("flat")
    flat_rss_delta = process.memory_info().rss - rss_before
    with faiss_threads(None):
        start = time.perf_counter()
        exact_d, exact_i = exact.search(queries, 1)  # (Q, 1)
        echo(f"exact ground truth for {num_queries} queries: {time.perf_counter() - start:.1f} s")

    results = {
        "items": num_items,
        "dim": dim,
        "queries": num_queries,
        "query_noise": noise,
        "queries_per_request": QUERIES_PER_REQUEST,
        "cores": os.cpu_count(),
        "faiss_version": faiss.__version__,
        "kinds": {},
    }
    for kind in kinds:
        if kind == "flat":
            index = exact  # already built: report its build, do not build twice
            rss_delta = flat_rss_delta
        else:
            rss_before = process.memory_info().rss
            index = catalog.build_index(kind)
            rss_delta = process.memory_info().rss - rss_before
        build = {
            "build_s": index.build_seconds,
            "index_mib": _index_bytes(index) / 2**20,
            "rss_delta_mib": rss_delta / 2**20,
        }
        for setting in _search_settings(kind, ef_search_sweep, nprobe_sweep):
            index.set_search_params(**setting)
            approx_d, approx_i = index.search(queries, 1)
            row = {
                "params": dict(index.params),
                **build,
                "recall_at_1": recall_of_results(approx_d, approx_i, exact_d, exact_i, queries),
                "latency": _latency_ms(index, requests, 1),
                "batched_qps": _batched_qps(index, queries, 1),
            }
            label = kind + "".join(f" ({k}={v})" for k, v in setting.items())
            results["kinds"][label] = row
            echo(f"{label}: {row}")
        if index is not exact:
            del index
    return results


def format_table(results: dict) -> str:
    """A Markdown table of ``run`` results."""
    lines = [
        f"{results['items']} items x {results['dim']} dims, {results['queries']} queries "
        f"(perturbed items, noise {results['query_noise']}), {results['cores']} cores, "
        f"faiss {results['faiss_version']}",
        "",
        "| index | params | build s | index MiB | RSS delta MiB | recall@1 | "
        "p50 ms / request | p99 ms / request | batched QPS |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for kind, row in results["kinds"].items():
        params = ", ".join(f"{k}={v}" for k, v in row["params"].items()) or "-"
        rss = "-" if row["rss_delta_mib"] is None else f"{row['rss_delta_mib']:.0f}"
        lat = row["latency"]
        lines.append(
            f"| {kind} | {params} | {row['build_s']:.1f} | {row['index_mib']:.0f} | {rss} | "
            f"{row['recall_at_1']:.4f} | {lat['p50_ms']:.3f} | {lat['p99_ms']:.3f} | "
            f"{row['batched_qps']:.0f} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    from flair_rec.cli.main import main

    main(["bench", "retrieval", *sys.argv[1:]])
