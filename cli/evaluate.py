"""``flair-rec evaluate`` (off-policy estimates of a logged slate log) and ``flair-rec bench
evaluate`` (the harness is ``benchmarks/bench_evaluate.py``); ``collect`` is in
``flair_rec.cli.collect``."""

from __future__ import annotations

import json
import math
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from flair_rec.cli.catalog import MAX_COUNT, EmbeddingCols, IdCol, split_cols
from flair_rec.cli.options import choice_enum
from flair_rec.config import MAX_SEED
from flair_rec.errors import UsageError
from flair_rec.evaluation.executors import EXECUTORS


class Pool(StrEnum):
    catalog = "catalog"
    candidates = "candidates"


Executor = choice_enum("Executor", EXECUTORS)


# the longer options of `evaluate`, named
TargetProbs = Annotated[Path | None, typer.Option(
    "--target-probs", help="A stochastic target instead of --policy: Parquet with columns "
    "'decision' (the decision's row in the log) and 'probs' (per item: N values; per slate "
    "position: N lists of P values, OBP's action_dist[i]); needs --catalog.")]
PolicyVersions = Annotated[list[Path] | None, typer.Option(
    "--policy-versions", help="Other catalog versions of the --policy bundle (flair-rec "
    "bundle update): each decision is evaluated against the version whose index_version "
    "it was logged with. Repeatable.")]
Estimators = Annotated[str, typer.Option(
    "--estimators", help="Comma-separated: ips, snips, dm, dr, sndr, switch-dr, dros, iips, "
    "rips, cascade-dr (sips = ips, cdr = cascade-dr).")]
EstimatorParam = Annotated[list[str] | None, typer.Option(
    "--estimator-param", help="A tuning parameter: NAME.PARAM=VALUE, e.g. switch-dr.lambda=10,"
    " dros.lambda=100 (default inf: DR). Repeatable.")]


def evaluate(
    logs: Annotated[Path, typer.Option("--logs", help="Decision log directory (part-*.parquet).")],
    policy: Annotated[Path | None, typer.Option(
        "--policy", help="Model bundle or training run folder (or --target-probs).")] = None,
    target_probs: TargetProbs = None,
    catalog: Annotated[Path | None, typer.Option(
        "--catalog", help="items.parquet the --target-probs items are over (row p = item p).")
    ] = None,
    embedding_cols: EmbeddingCols = None,
    id_col: IdCol = None,
    normalization: Annotated[str, typer.Option(
        "--normalization", help="Normaliser of --catalog's embeddings (the reward model's item "
        "features): minmax, zscore, l2, none.")] = "minmax",
    policy_versions: PolicyVersions = None,
    estimators: Estimators = "ips,snips,dm,dr",
    estimator_param: EstimatorParam = None,
    bootstrap: Annotated[int, typer.Option(
        "--bootstrap", min=0, max=MAX_COUNT,
            help="Poisson bootstrap replicates for the 95% CIs (0: normal).")
    ] = 0,
    target_epsilon: Annotated[float, typer.Option(
        "--target-epsilon", min=0.0, max=1.0, help="Evaluate the epsilon-greedy target.")
    ] = 0.0,
    target_pool: Annotated[Pool, typer.Option(
        "--target-pool", help="Exploration pool of the epsilon-greedy target.")
    ] = Pool.catalog,
    skip_missing_pscore: Annotated[bool, typer.Option(
        "--skip-missing-pscore", help="Skip rows without propensities instead of refusing.")
    ] = False,
    batch_size: Annotated[int, typer.Option(
        "--batch-size", min=1, max=MAX_COUNT, help="Decisions per record batch.")] = 65_536,
    reservoir: Annotated[int, typer.Option(
        "--reservoir", min=1, max=MAX_COUNT,
            help="Decisions sampled to fit the DM reward model.")] = 50_000,
    seed: Annotated[int, typer.Option("--seed", min=0, max=MAX_SEED,
        help="Seed of bootstrap / reservoir.")] = 0,
    on_policy: Annotated[float | None, typer.Option(
        "--on-policy", help="The target's on-policy value, printed next to the estimates.")
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Write the JSON report here.")] = None,
    executor: Annotated[Executor, typer.Option(
        "--executor", help="local: this process; ray: the log's row groups split over Ray "
        "tasks (same numbers).")] = Executor.local,
    ray_address: Annotated[str | None, typer.Option(
        "--ray-address", help="Ray cluster to join (default: start a local one).")] = None,
    ray_tasks: Annotated[int, typer.Option(
        "--ray-tasks", min=0, help="Ray tasks the log is split into (0: one per cluster CPU).")
    ] = 0,
) -> None:
    """Estimate a target policy's value from a logged decision log (IPS, SNIPS, DM, DR, ...).

    POLICY kinds: a model bundle folder (manifest.json + actor.onnx) or a training run folder
    (config.toml + checkpoint.pt); or a stochastic target: --target-probs FILE --catalog
    items.parquet."""
    from flair_rec.evaluation.estimators import parse_estimator_params, parse_estimators
    from flair_rec.evaluation.report import print_report
    from flair_rec.evaluation.streaming import EvaluationConfig, evaluate_log
    from flair_rec.threads import configure_threads
    from flair_rec.utils import atomic_write_json

    configure_threads(torch_threads=1, faiss_threads=1)
    config = EvaluationConfig(
        estimators=tuple(parse_estimators(estimators)), bootstrap=bootstrap,
        estimator_params=parse_estimator_params(estimator_param),
        skip_missing_pscore=skip_missing_pscore, batch_size=batch_size,
        reservoir_size=reservoir, seed=seed)
    target = _target(policy, target_probs, catalog, embedding_cols, id_col, normalization,
                     epsilon=target_epsilon, pool=target_pool.value, versions=policy_versions)
    report = evaluate_log(logs, target, config, executor=executor.value,
                          ray_address=ray_address, ray_tasks=ray_tasks, progress=_progress())
    print_report(report, on_policy=on_policy)
    if out is not None:
        data = report.to_dict()
        if on_policy is not None:
            data["on_policy"] = on_policy if math.isfinite(on_policy) else None
        atomic_write_json(out, data)
        typer.echo(f"wrote {out}")


def _progress():
    """``progress(pass, rows done, total)`` for ``evaluate_log``: a progress line per pass."""
    from flair_rec.progress import ProgressLines

    lines: dict[str, ProgressLines] = {}

    def progress(name: str, done: int, total: int) -> None:
        if name not in lines:
            lines[name] = ProgressLines(f"evaluate ({name} pass)", total, "decisions")
        lines[name].update(done)
        if done >= total:
            lines[name].finish()

    return progress


def _target(policy: Path | None, target_probs: Path | None, catalog: Path | None,
            embedding_cols: str | None, id_col: str | None, normalization: str, *,
            epsilon: float, pool: str, versions: list[Path] | None):
    """The target of ``evaluate``: ``--policy`` or ``--target-probs`` with ``--catalog``."""
    from flair_rec.evaluation.targets import load_target

    if (policy is None) == (target_probs is None):
        raise UsageError("give one of --policy (a bundle or run folder) and --target-probs "
                         "(with --catalog)")
    if policy is not None:
        if catalog is not None:
            raise UsageError("--catalog goes with --target-probs (a --policy has its own)")
        return load_target(policy, epsilon=epsilon, pool=pool, versions=versions)
    if catalog is None:
        raise UsageError("--target-probs needs --catalog items.parquet: the items its "
                         "probabilities are over (row p of the catalog = item p)")
    if epsilon or versions:
        raise UsageError("--target-epsilon and --policy-versions go with --policy")
    if not catalog.is_file():
        raise UsageError(f"--catalog {catalog}: file not found")
    from flair_rec.catalog import ItemCatalog
    from flair_rec.evaluation.stochastic import TargetProbsFile, catalog_target

    items = ItemCatalog.read(catalog, embedding_cols=split_cols(embedding_cols), id_col=id_col,
                             normalization=normalization)
    return catalog_target(TargetProbsFile(target_probs), items,
                          name=f"probs:{target_probs}")


def bench_evaluate(
    decisions: Annotated[int, typer.Option("--decisions", min=1000, max=MAX_COUNT,
        help="Logged decisions.")
                         ] = 10_000_000,
    items: Annotated[int, typer.Option("--items", min=10, max=MAX_COUNT,
        help="Catalog size.")] = 10_000,
    workdir: Annotated[Path, typer.Option(
        "--workdir", help="Where the generated log and bundle go (reused if present).")
    ] = Path("bench-output/evaluate"),
    batch_size: Annotated[int, typer.Option("--batch-size", min=1024)] = 65_536,
    index: Annotated[str, typer.Option(
        "--index", help="Bundle index for the end-to-end run: ivf (approximate, recall "
        "reported against exact) or flat (exact).")] = "ivf",
    nlist: Annotated[int, typer.Option("--nlist", min=1, help="IVF lists.")] = 200,
    nprobe: Annotated[int, typer.Option("--nprobe", min=1, help="IVF lists probed.")] = 4,
    faiss_threads: Annotated[int, typer.Option(
        "--faiss-threads", min=1, help="faiss OpenMP threads for the batched searches.")] = 1,
    compare_decisions: Annotated[int, typer.Option(
        "--compare-decisions", min=0,
        help="Evaluate both bundles (flat, ivf) on this prefix of the log (0: skip).")
    ] = 200_000,
    executor: Annotated[str, typer.Option(
        "--executor", help="local, ray (a local Ray of --ray-cpus CPUs) or both, one after "
        "the other on the same log.")] = "local",
    ray_tasks: Annotated[int, typer.Option("--ray-tasks", min=0,
                                           help="Ray tasks (0: one per CPU).")] = 0,
    ray_cpus: Annotated[int, typer.Option("--ray-cpus", min=0,
                                          help="CPUs of the local Ray (0: all).")] = 0,
    ray_address: Annotated[str | None, typer.Option(
        "--ray-address", help="Join this Ray cluster instead of starting one.")] = None,
    out_json: Annotated[Path | None, typer.Option("--out", help="Also write JSON here.")] = None,
) -> None:
    """Throughput and peak memory of offline evaluation on a generated log (--decisions)."""
    from flair_rec.utils import load_benchmark

    bench = load_benchmark("bench_evaluate")
    results = bench.run(num_decisions=decisions, num_items=items, workdir=workdir,
                        batch_size=batch_size, index=index, nlist=nlist, nprobe=nprobe,
                        faiss_threads=faiss_threads, compare_decisions=compare_decisions,
                        executor=executor, ray_tasks=ray_tasks, ray_cpus=ray_cpus,
                        ray_address=ray_address, echo=typer.echo)
    typer.echo(bench.format_results(results))
    if out_json is not None:
        from flair_rec.utils import atomic_write_json

        atomic_write_json(out_json, results)
    else:
        typer.echo(json.dumps(results, indent=2, default=str))


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``evaluate`` and ``bench evaluate`` to the CLI."""
    app.command("evaluate")(evaluate)
    bench_app.command("evaluate")(bench_evaluate)
