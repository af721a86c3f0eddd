"""Offline-evaluation throughput and peak memory (``flair-rec bench evaluate``).

Setup (timed separately, run in a subprocess so its torch import and buffers do not count
towards the evaluation's memory): the 10 000-item RecSim preset's representations, two
model bundles exported from the same fixed linear torch rules (one actor query, k = 10
nearest items) that differ only in their faiss index -- ``bundle`` with the exact
``IndexFlatL2`` and ``bundle-ivf`` with an ``IndexIVFFlat`` (``--nlist`` lists,
``--nprobe`` probed) -- and a generated decision log of N decisions written in chunks
straight to Parquet with ``DecisionLogWriter`` (uniform logging policy over the catalog:
exact propensity 1/N per decision, Bernoulli clicks).

Measured:
(a) end to end ``evaluate_log`` with IPS + SNIPS + DR through a bundle (``--index``;
    ``BundleTarget`` -> ``Recommender``: actor, faiss look-ups, selection per decision),
    with the time split the evaluator reports, the process's CPU time next to the wall
    time and the load average, plus a profile of one batch splitting the bundle's
    inference into actor / index / selection;
(a') for an approximate index: its recall@1 / recall@10 against the exact index on a
    batch of the log's states, and the estimates of both bundles on the log's first
    ``--compare-decisions`` decisions;
(b) the estimators alone given the target's actions (weights + DR terms + accumulation);
(c) ``--executor ray`` (or ``both``): the same end-to-end evaluation split over Ray tasks on
    a local Ray started here (``ray.init(num_cpus=...)``; ``--ray-address`` joins a running
    cluster instead), its cluster start-up timed apart, and its estimates compared with the
    local run's.
Peak memory: each process's RSS high-water mark (psutil sampled every 20 ms) -- this
process (the driver) and, for Ray, every Ray worker process; plus ``ru_maxrss``.
The log's size is ``--decisions`` (the issue's 100 M is ``--decisions 100000000``, ~12 GB).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

K = 10
NLIST, NPROBE = 200, 4  # IVF bundle: recall@10 = 1.0000 vs exact on this benchmark's states


def _setup(workdir: Path, num_decisions: int, num_items: int, seed: int = 0,
           nlist: int = NLIST, nprobe: int = NPROBE) -> dict[str, Any]:
    """Bundles + log (runs in a child process: imports torch for the export only)."""
    import torch

    from flair_rec.catalog import ItemIndex
    from flair_rec.evaluation.collect import CollectConfig, make_env
    from flair_rec.export import write_bundle
    from flair_rec.logs import DecisionLogWriter

    torch.set_num_threads(1)
    sim = make_env(CollectConfig(env_kwargs={"num_items": num_items}), 1)
    reps = np.asarray(sim.action_representations, dtype=np.float32)  # (N, D)
    state_dim = int(sim.single_observation_space.shape[0])
    dim = reps.shape[1]

    class Actor(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.linear = torch.nn.Linear(state_dim, dim)

        def forward(self, state):  # (B, S) -> (B, 1, D)
            return torch.sigmoid(self.linear(state)).unsqueeze(1)

    class Selection(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.linear = torch.nn.Linear(state_dim, dim)

        def forward(self, state, items):  # (B, S), (B, n, D) -> (B, n)
            return (items * self.linear(state).unsqueeze(1)).sum(-1)

    torch.manual_seed(seed)
    actor, selection = Actor().eval(), Selection().eval()
    common = dict(retrieval=actor, selection=selection, state_dim=state_dim,
                  item_ids=np.arange(num_items, dtype=np.int64), representations=reps,
                  agent="bench-rule", k=K, m=1, run_id="bench", overwrite=True)
    start = time.perf_counter()
    bundle = write_bundle(workdir / "bundle", index_kind="flat", **common)
    bundle_seconds = time.perf_counter() - start
    # Same graphs, approximate index (faiss stores nlist and nprobe in the index file).
    ivf = ItemIndex.build(reps, kind="ivf", nlist=nlist, nprobe=nprobe, seed=seed)
    bundle_ivf = write_bundle(workdir / "bundle-ivf", index=ivf.index, **common)

    rng = np.random.default_rng(seed)
    chunk = 250_000
    start = time.perf_counter()
    with DecisionLogWriter(workdir / "log", rows_per_part=1_000_000,
                           row_group_size=65_536) as writer:
        for offset in range(0, num_decisions, chunk):
            size = min(chunk, num_decisions - offset)
            states = rng.uniform(-1, 1, size=(size, state_dim)).astype(np.float32)
            slate = rng.integers(0, num_items, size=(size, 1))
            affinity = (states * reps[slate[:, 0], :state_dim]).sum(axis=1)
            clicks = (rng.random(size) < 1 / (1 + np.exp(2 - affinity))).astype(np.int8)
            writer.write({
                "episode_id": np.arange(offset, offset + size) // 20,
                "step": (np.arange(offset, offset + size) % 20).astype(np.int32),
                "state": states,
                "slate_ids": slate,
                "slate_pscore": np.full(size, 1.0 / num_items),
                "pscore_item_position": np.full((size, 1), 1.0 / num_items),
                "pscore_cascade": np.full((size, 1), 1.0 / num_items),
                "clicks": clicks[:, None],
                "reward": clicks.astype(np.float64),
                "epsilon": np.ones(size, dtype=np.float32),
                "query_noise": np.zeros(size, dtype=np.float32),
            })
    log_seconds = time.perf_counter() - start
    size_bytes = sum(p.stat().st_size for p in (workdir / "log").glob("part-*.parquet"))
    info = {"num_decisions": num_decisions, "num_items": num_items, "state_dim": state_dim,
            "dim": dim, "k": K, "bundle": str(bundle), "bundle_seconds": bundle_seconds,
            "bundle_ivf": str(bundle_ivf), "ivf": {"nlist": nlist, "nprobe": nprobe},
            "log_seconds": log_seconds, "log_bytes": size_bytes, "pscore_cascade": True}
    (workdir / "setup.json").write_text(json.dumps(info, indent=2))
    return info


class _PeakRss:
    """Samples RSS with psutil: ``peak`` is this process's high-water mark in bytes; with
    ``ray_workers`` also each Ray worker process's (``worker_peaks``, by pid)."""

    def __init__(self, interval: float = 0.02, ray_workers: bool = False):
        import psutil

        self.psutil = psutil
        self.process, self.interval, self.peak = psutil.Process(), interval, 0
        self.ray_workers = ray_workers
        self.worker_peaks: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _workers(self):
        for process in self.psutil.process_iter(["name", "cmdline"]):
            try:
                name = process.info["name"] or ""
                cmdline = " ".join(process.info["cmdline"] or [])
            except (self.psutil.Error, TypeError):
                continue
            # task workers (ray::IDLE, ray::_estimate_task, ...), not Ray's own agents
            title = name if name.startswith("ray::") else cmdline
            if (title.startswith("ray::") or "default_worker.py" in cmdline) \
                    and "Agent" not in title:
                yield process

    def _sample(self) -> None:
        self.peak = max(self.peak, self.process.memory_info().rss)
        if self.ray_workers:
            for process in self._workers():
                try:
                    rss = process.memory_info().rss
                except self.psutil.Error:
                    continue
                self.worker_peaks[process.pid] = max(self.worker_peaks.get(process.pid, 0), rss)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._sample()
            self._stop.wait(self.interval)

    def __enter__(self) -> _PeakRss:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()


def _profile_inference(bundle: Path, states: np.ndarray, chunk: int) -> dict[str, float]:
    """One batch through the bundle's graphs and index, stage by stage (seconds).

    In ``chunk``-row pieces, as ``BundleTarget`` runs it.
    """
    import onnxruntime as ort

    from flair_rec.serving.bundle import load_bundle
    from flair_rec.threads import onnx_session_options

    loaded = load_bundle(bundle)
    options = onnx_session_options(1)
    actor = ort.InferenceSession(str(loaded.actor_path), options,
                                 providers=["CPUExecutionProvider"])
    selection = ort.InferenceSession(str(loaded.selection_path), options,
                                     providers=["CPUExecutionProvider"])
    names = [i.name for i in selection.get_inputs()]
    times = dict.fromkeys(("actor", "index", "selection"), 0.0)
    for offset in range(0, len(states), chunk):
        part = states[offset:offset + chunk]
        start = time.perf_counter()
        queries = actor.run(None, {actor.get_inputs()[0].name: part})[0]  # (b, 1, D)
        after_actor = time.perf_counter()
        _, ids = loaded.index.search(np.ascontiguousarray(queries.reshape(len(part), -1)), K)
        after_index = time.perf_counter()
        items = loaded.representations[ids]  # (b, k, D)
        selection.run(None, {names[0]: part, names[1]: items})
        times["actor"] += after_actor - start
        times["index"] += after_index - after_actor
        times["selection"] += time.perf_counter() - after_index
    return {**times, "decisions": len(states)}


def _recall(exact_bundle: Path, approx_bundle: Path, states: np.ndarray) -> dict[str, float]:
    """The approximate bundle's candidates against the exact one's on the same states."""
    from flair_rec.evaluation.targets import BundleTarget

    exact = BundleTarget(exact_bundle).candidates(states, 1)
    approx = BundleTarget(approx_bundle).candidates(states, 1)
    # Candidates are in index order (nearest first) before selection scores them.
    found = (approx.candidate_pos[:, :, None] == exact.candidate_pos[:, None, :]).any(axis=1)
    return {
        "states": len(states),
        "recall_at_1": float((approx.candidate_pos[:, 0] == exact.candidate_pos[:, 0]).mean()),
        "recall_at_10": float(found.mean()),
        "same_greedy_slate": float((approx.greedy == exact.greedy).all(axis=1).mean()),
    }


def _compare_estimates(log_dir: Path, bundles: dict[str, Path], config, num_decisions: int
                       ) -> dict[str, Any]:
    """Estimates of each bundle on the log's first ``num_decisions`` decisions."""
    from flair_rec.evaluation.streaming import evaluate_batches
    from flair_rec.evaluation.targets import BundleTarget
    from flair_rec.logs import iter_decision_batches

    def source(columns):
        left = num_decisions
        for batch in iter_decision_batches(log_dir, columns=list(columns),
                                           batch_size=config.batch_size):
            if left <= 0:
                return
            yield batch.slice(0, left)
            left -= batch.num_rows

    out: dict[str, Any] = {}
    for name, bundle in bundles.items():
        report = evaluate_batches(source, BundleTarget(bundle), config, where=str(log_dir))
        out[name] = {"decisions": report.num_decisions,
                     **{est: {"value": e.value, "stderr": e.stderr}
                        for est, e in report.estimates.items()}}
    return out


def _estimators_alone(num_decisions: int, batch_size: int, seed: int = 0) -> dict[str, Any]:
    """IPS + SNIPS + DR given the target's actions: weights, DR terms, accumulation."""
    from flair_rec.evaluation.accumulators import EstimatorSuite
    from flair_rec.evaluation.estimators import importance_weights

    rng = np.random.default_rng(seed)
    num_items = 10_000
    size = min(batch_size, num_decisions)
    logged = rng.integers(0, num_items, size=(size, 1))
    target = np.where(rng.random((size, 1)) < 0.01, logged, rng.integers(0, num_items, (size, 1)))
    reward = (rng.random(size) < 0.2).astype(np.float64)
    pscore = np.full(size, 1.0 / num_items)
    reward_hat_logged = rng.random(size)
    reward_hat_target = rng.random(size)
    suite = EstimatorSuite(["ips", "snips", "dr"], self_normalised_replicates=0)  # as a log
    # of 10 million decisions is evaluated (no default bootstrap above 200 000 decisions)
    done = 0
    start = time.perf_counter()
    while done < num_decisions:
        take = min(size, num_decisions - done)
        match = (logged[:take] == target[:take]).all(axis=1).astype(np.float64)
        suite.update(reward=reward[:take], weight=importance_weights(match, pscore[:take]),
                     reward_hat_logged=reward_hat_logged[:take],
                     reward_hat_target=reward_hat_target[:take])
        done += take
    seconds = time.perf_counter() - start
    return {"decisions": num_decisions, "seconds": seconds,
            "decisions_per_s": num_decisions / seconds}


def _evaluate_ray(log_dir: Path, bundle: Path, config, *, tasks: int, cpus: int,
                  address: str | None, local_report) -> dict[str, Any]:
    """End to end through ``--executor ray`` on a local Ray of ``cpus`` CPUs (or ``address``)."""
    import logging

    import ray

    from flair_rec.evaluation.streaming import evaluate_log
    from flair_rec.evaluation.targets import BundleTarget

    start = time.perf_counter()
    if address:
        ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    else:
        ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False,
                 logging_level=logging.WARNING,
                 runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    startup = time.perf_counter() - start
    try:
        load_before = os.getloadavg()
        with _PeakRss(ray_workers=True) as rss:
            cpu = time.process_time()
            start = time.perf_counter()
            report = evaluate_log(log_dir, BundleTarget(bundle), config, executor="ray",
                                  ray_tasks=tasks)
            seconds = time.perf_counter() - start
            cpu = time.process_time() - cpu
        load_after = os.getloadavg()
    finally:
        ray.shutdown()
    differences = {
        name: abs(est.value - local_report.estimates[name].value)
        for name, est in report.estimates.items()} if local_report is not None else None
    peaks = sorted(rss.worker_peaks.values(), reverse=True)
    return {
        "decisions": report.num_decisions,
        "startup_seconds": startup,
        "seconds": seconds,
        "decisions_per_s": report.num_decisions / seconds,
        "decisions_per_s_with_startup": report.num_decisions / (seconds + startup),
        "driver_cpu_seconds": cpu,
        "load_average_before_after": [load_before[0], load_after[0]],
        "executor": report.executor,
        "timings_summed_over_tasks": report.timings,
        "driver_peak_rss_mib": rss.peak / 2**20,
        "worker_peak_rss_mib": [peak / 2**20 for peak in peaks],
        "max_abs_difference_vs_local": differences,
        "estimates": {name: est.to_dict() for name, est in report.estimates.items()},
    }


def _ensure_setup(workdir: Path, num_decisions: int, num_items: int, *, nlist: int,
                  nprobe: int, echo=print) -> dict[str, Any]:
    """The set-up's record (``setup.json``): the one on disk when it has these sizes, else a
    fresh one (bundles and log) built in a child process (its torch import and buffers must
    not count towards the evaluation's memory)."""
    setup_file = workdir / "setup.json"
    info = json.loads(setup_file.read_text()) if setup_file.exists() else {}
    if (info.get("num_decisions") != num_decisions or info.get("num_items") != num_items
            or info.get("ivf") != {"nlist": nlist, "nprobe": nprobe}
            or not info.get("pscore_cascade")):
        echo(f"setup: bundles + {num_decisions:,}-decision log in {workdir} (subprocess)")
        workdir.mkdir(parents=True, exist_ok=True)
        for old in (workdir / "log").glob("part-*.parquet"):
            old.unlink()
        code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
                f"import bench_evaluate as b; from pathlib import Path; "
                f"b._setup(Path({str(workdir)!r}), {num_decisions}, {num_items}, "
                f"nlist={nlist}, nprobe={nprobe})")
        subprocess.run([sys.executable, "-c", code], check=True)
        info = json.loads(setup_file.read_text())
    echo(f"setup: bundle {info['bundle_seconds']:.1f}s, log {info['log_seconds']:.1f}s "
         f"({info['num_decisions'] / info['log_seconds']:,.0f} decisions/s written, "
         f"{info['log_bytes'] / 2**20:,.0f} MiB)")
    return info


def _evaluate_local(log: Path, bundle: Path, config, *, faiss_threads: int, echo=print):
    """The end-to-end evaluation in this process: its report and the measured figures."""
    from flair_rec.evaluation.streaming import evaluate_log
    from flair_rec.evaluation.targets import BundleTarget

    target = BundleTarget(bundle, faiss_threads=faiss_threads)
    load_before = os.getloadavg()
    with _PeakRss() as rss:
        cpu = time.process_time()
        start = time.perf_counter()
        report = evaluate_log(log, target, config)
        seconds = time.perf_counter() - start
        cpu = time.process_time() - cpu
    # Process high-water mark so far (bundle loading included; the checks below come after).
    ru_maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    load_after = os.getloadavg()
    echo(f"end to end: {report.num_decisions:,} decisions in {seconds:.1f}s "
         f"(load {load_before[0]:.1f} -> {load_after[0]:.1f})")
    return report, {
        "decisions": report.num_decisions,
        "seconds": seconds,
        "cpu_seconds": cpu,
        "decisions_per_s": report.num_decisions / seconds,
        "load_average_before_after": [load_before[0], load_after[0]],
        "timings": report.timings,
        "peak_rss_mib": rss.peak / 2**20,
        "ru_maxrss_mib": ru_maxrss,
        "estimates": {name: est.to_dict() for name, est in report.estimates.items()},
    }


def run(*, num_decisions: int = 10_000_000, num_items: int = 10_000,
        workdir: Path = Path("bench-output/evaluate"), batch_size: int = 65_536,
        index: str = "ivf", nlist: int = NLIST, nprobe: int = NPROBE, faiss_threads: int = 1,
        compare_decisions: int = 200_000, executor: str = "local", ray_tasks: int = 0,
        ray_cpus: int = 0, ray_address: str | None = None, echo=print) -> dict[str, Any]:
    """Set up (if needed) and run the measurements; returns the figures.

    ``index``: which bundle the end-to-end run uses (``ivf`` or the exact ``flat``);
    ``compare_decisions``: prefix of the log both bundles are evaluated on (0: skip);
    ``executor``: ``local``, ``ray`` or ``both`` (local first, then Ray on the same log:
    ``ray_cpus`` CPUs, default all, split into ``ray_tasks`` tasks, default one per CPU).
    """
    from flair_rec.errors import UsageError
    from flair_rec.evaluation.streaming import EvaluationConfig
    from flair_rec.evaluation.targets import CHUNK_ROWS
    from flair_rec.logs import iter_decision_batches
    from flair_rec.threads import configure_threads

    if index not in ("ivf", "flat"):
        raise UsageError(f"--index must be ivf or flat, got {index!r}")
    if executor not in ("local", "ray", "both"):
        raise UsageError(f"--executor must be local, ray or both, got {executor!r}")
    workdir = Path(workdir)
    info = _ensure_setup(workdir, num_decisions, num_items, nlist=nlist, nprobe=nprobe,
                         echo=echo)
    bundle = Path(info["bundle_ivf"] if index == "ivf" else info["bundle"])

    configure_threads(faiss_threads=faiss_threads)
    config = EvaluationConfig(estimators=("ips", "snips", "dr"), batch_size=batch_size)
    end_to_end = report = None
    if executor in ("local", "both"):
        report, end_to_end = _evaluate_local(workdir / "log", bundle, config,
                                             faiss_threads=faiss_threads, echo=echo)
    ray_results = None
    if executor in ("ray", "both"):
        ray_results = _evaluate_ray(workdir / "log", bundle, config, tasks=ray_tasks,
                                    cpus=ray_cpus or os.cpu_count() or 1, address=ray_address,
                                    local_report=report)
        echo(f"ray: {ray_results['decisions']:,} decisions in {ray_results['seconds']:.1f}s "
             f"(+ {ray_results['startup_seconds']:.1f}s cluster start-up)")
    first = next(iter_decision_batches(workdir / "log", columns=["state"],
                                       batch_size=batch_size))
    states = np.asarray(first.column("state").flatten().to_numpy(), dtype=np.float32).reshape(
        first.num_rows, -1)
    profile = _profile_inference(bundle, states, CHUNK_ROWS)
    recall = estimates = None
    if index == "ivf" and executor != "ray":
        recall = _recall(Path(info["bundle"]), bundle, states)
        if compare_decisions > 0:
            estimates = _compare_estimates(
                workdir / "log", {"flat": Path(info["bundle"]), "ivf": bundle}, config,
                min(compare_decisions, num_decisions))
    alone = _estimators_alone(num_decisions, batch_size)
    return {
        "setup": info,
        "index": {"bundle": str(bundle), "kind": index, "faiss_threads": faiss_threads,
                  **({"nlist": info["ivf"]["nlist"], "nprobe": info["ivf"]["nprobe"]}
                     if index == "ivf" else {})},
        "end_to_end": end_to_end,
        "ray": ray_results,
        "inference_profile": profile,
        "recall": recall,
        "estimates_flat_vs_ivf": estimates,
        "estimators_alone": alone,
        "batch_size": batch_size,
    }


def format_results(results: dict[str, Any]) -> str:
    e2e, alone, prof = results["end_to_end"], results["estimators_alone"], \
        results["inference_profile"]
    idx = results["index"]
    lines = []
    if e2e is not None:
        t, load = e2e["timings"], e2e["load_average_before_after"]
        lines += [
            f"end to end (IPS+SNIPS+DR, bundle inference): {e2e['decisions']:,} decisions in "
            f"{e2e['seconds']:.1f}s = {e2e['decisions_per_s']:,.0f} decisions/s; "
            f"peak RSS {e2e['peak_rss_mib']:,.0f} MiB (ru_maxrss {e2e['ru_maxrss_mib']:,.0f} MiB)",
            "  split: " + ", ".join(f"{key} {value:.1f}s" for key, value in t.items()
                                    if key not in ("total", "wall")),
            f"  cpu {e2e['cpu_seconds']:.1f}s; load average {load[0]:.1f} -> {load[1]:.1f}; "
            f"index {idx['kind']} {idx.get('nlist', '')}/{idx.get('nprobe', '')}, "
            f"faiss threads {idx['faiss_threads']}",
        ]
    ray = results.get("ray")
    if ray is not None:
        load = ray["load_average_before_after"]
        workers = ", ".join(f"{peak:,.0f}" for peak in ray["worker_peak_rss_mib"])
        lines += [
            f"ray ({ray['executor']['tasks']} tasks, {ray['executor']['cluster_cpus']} CPUs): "
            f"{ray['decisions']:,} decisions in {ray['seconds']:.1f}s = "
            f"{ray['decisions_per_s']:,.0f} decisions/s ({ray['decisions_per_s_with_startup']:,.0f}"
            f"/s with the {ray['startup_seconds']:.1f}s cluster start-up); load {load[0]:.1f} -> "
            f"{load[1]:.1f}",
            f"  peak RSS: driver {ray['driver_peak_rss_mib']:,.0f} MiB, workers [{workers}] MiB",
        ]
        if ray["max_abs_difference_vs_local"]:
            lines.append("  |ray - local|: " + ", ".join(
                f"{name} {diff:.1e}" for name, diff in ray["max_abs_difference_vs_local"].items()))
    lines.append(f"  one batch of {prof['decisions']:,}: actor {prof['actor'] * 1e3:.0f} ms, "
                 f"index {prof['index'] * 1e3:.0f} ms, selection {prof['selection'] * 1e3:.0f} ms")
    if results.get("recall"):
        r = results["recall"]
        lines.append(f"  index vs exact on {r['states']:,} log states: recall@1 "
                     f"{r['recall_at_1']:.4f}, recall@10 {r['recall_at_10']:.4f}, same slate "
                     f"{r['same_greedy_slate']:.4f}")
    for name, est in (results.get("estimates_flat_vs_ivf") or {}).items():
        lines.append(f"  {name} on the first {est['decisions']:,}: " + ", ".join(
            f"{key} {value['value']:.5f} +- {value['stderr']:.5f}" for key, value in est.items()
            if isinstance(value, dict)))
    lines.append(f"estimators alone: {alone['decisions']:,} decisions in {alone['seconds']:.2f}s"
                 f" = {alone['decisions_per_s']:,.0f} decisions/s")
    return "\n".join(lines)
