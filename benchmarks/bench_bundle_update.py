"""``flair-rec bundle update`` on a 1M-item HNSW bundle: update time and recall@1.

Setup: ``synthesize_catalog(items * 1.1, dim)`` (a category / sub-category mixture); the
first ``items`` rows are the exported catalog (min-max normaliser fitted on them), the
last 10% are new items of the same mixture. The bundle (an untrained FLAIR actor, k = 4,
exported with ``write_bundle``) gets the export's HNSW index (M 32, efConstruction 80,
efSearch 64), built with ``--threads`` faiss threads. Then, each from the same base bundle:

1. ``add``: ``update_bundle(--add 10% new items)``: HNSW insertion;
2. ``retire``: ``update_bundle(--retire 10% random items)``: HNSW rebuild (faiss's HNSW
   cannot delete nodes).

Each reports the whole command's wall time (bundle verification, index update, writing
and re-verifying the new bundle) and the index step alone, and recall@1 of the bundle's
index against exact search over the updated catalog on ``--queries`` queries
(``sample_queries``: catalog rows plus 10% noise; tie-tolerant), for queries around old
items and, after ``add``, around added items.

    python benchmarks/bench_bundle_update.py [--items 1000000] [--dim 32] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np


def recall(bundle_dir: Path, queries: np.ndarray) -> float:
    """recall@1 of the bundle's index (its manifest efSearch) against exact search."""
    import faiss

    from flair_rec.catalog import recall_of_results
    from flair_rec.serving import load_bundle

    bundle = load_bundle(bundle_dir, verify_hash=False)
    index = bundle.index
    ef = bundle.manifest.index.get("efSearch")
    if ef is not None:
        faiss.ParameterSpace().set_index_parameter(index, "efSearch", int(ef))
    exact = faiss.IndexFlatL2(bundle.manifest.dim)
    exact.add(bundle.representations)
    exact_d, exact_i = exact.search(queries, 1)
    approx_d, approx_i = index.search(queries, 1)
    # exact positions -> item ids, so both sides speak ids
    return recall_of_results(approx_d, approx_i, exact_d, bundle.item_ids[exact_i], queries)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--items", type=int, default=1_000_000)
    parser.add_argument("--dim", type=int, default=32)
    parser.add_argument("--threads", type=int, default=1, help="faiss threads")
    parser.add_argument("--queries", type=int, default=2000)
    parser.add_argument("--work-dir", type=Path, default=Path("bench-output/bundle-update"))
    args = parser.parse_args()

    import faiss
    import torch

    from flair_rec.agents import AgentConfig, EnvSpec, make_agent
    from flair_rec.bundle_update import update_bundle
    from flair_rec.catalog import Normalizer, sample_queries, synthesize_catalog, write_table
    from flair_rec.export import build_index, write_bundle

    faiss.omp_set_num_threads(args.threads)
    torch.set_num_threads(1)
    work = args.work_dir
    work.mkdir(parents=True, exist_ok=True)
    new_count = args.items // 10
    table = synthesize_catalog(args.items + new_count, args.dim, seed=0)
    raw = np.stack(table.column("embedding").to_numpy(zero_copy_only=False)).astype(np.float32)
    ids = table.column("item_id").to_numpy().astype(np.int64)
    normalizer = Normalizer.fit(raw[: args.items], "minmax")
    reps = normalizer.transform(raw[: args.items])
    results: dict = {"items": args.items, "dim": args.dim, "faiss_threads": args.threads,
                     "machine": f"{platform.processor() or platform.machine()}, "
                                f"{os.cpu_count()} cores",
                     "load_average_start": list(os.getloadavg())}

    base = work / f"base-{args.items}-{args.dim}"
    if not (base / "manifest.json").is_file():
        start = time.perf_counter()
        index, _ = build_index(reps, ids[: args.items], kind="hnsw")
        results["base_build_s"] = time.perf_counter() - start
        print(f"base HNSW over {args.items}: {results['base_build_s']:.1f} s", flush=True)
        spec = EnvSpec(obs_shape=(32,), discrete=True, representations=reps[:1000],
                       action_dim=args.dim)
        agent = make_agent("flair", spec=spec, config=AgentConfig(k=4), seed=0)
        write_bundle(base, retrieval=agent.retrieval_module(),
                     selection=agent.selection_module(), state_dim=32,
                     item_ids=ids[: args.items], representations=reps, agent="flair", k=4,
                     index=index, run="synthetic (bench_bundle_update)", run_id="bench",
                     normalization=normalizer.to_dict())
        del index
    old_queries = sample_queries(reps, args.queries, seed=1)
    results["base_recall_at_1"] = recall(base, old_queries)

    added = work / "added.parquet"
    write_table(table.slice(args.items).select(["item_id", "embedding"]), added)
    retired = work / "retired.txt"
    rng = np.random.default_rng(0)
    retired.write_text("".join(f"{i}\n" for i in rng.choice(ids[: args.items], new_count,
                                                            replace=False)))
    new_queries = sample_queries(normalizer.transform(raw[args.items:]), args.queries, seed=2)
    for name, options in (("add", {"add": added}), ("retire", {"retire": retired})):
        out = work / f"after-{name}"
        summary = update_bundle(base, out=out, overwrite=True, **options)
        row = {"total_s": summary.seconds, "index_s": summary.index_seconds,
               "index_method": summary.index_method, "num_items": summary.num_items,
               "recall_at_1_old_item_queries": recall(out, old_queries)}
        if name == "add":
            row["recall_at_1_added_item_queries"] = recall(out, new_queries)
        results[name] = row
        print(name, json.dumps(row), flush=True)
    results["load_average_end"] = list(os.getloadavg())
    (work / "results.json").write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
