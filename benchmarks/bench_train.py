"""Training throughput on the RecSim Table 1 preset (``flair-rec bench train``).

For each agent: 10 000 items, D = 30, 16 envs, k = 4, batch 256, one update per
vector step, decision logging on. A random warm-up fills the replay buffer,
then ``--steps`` env steps are timed with the agent acting and learning. The
time of ``act``, ``update`` and the rest (env step, replay, logging) is
measured separately; the full Table 1 budget (640 000 env steps = 40 000
vector steps with one update each) is extrapolated from the per-vector-step
time. With ``--profile`` the FLAIR run is also profiled with cProfile and the
top functions by cumulative and own time are printed.

    flair-rec bench train [--steps 1600] [--agents flair,ddpg-knn,dqn-oracle] [--threads 1]
    python benchmarks/bench_train.py
"""

from __future__ import annotations

import cProfile
import io
import os
import pstats
import shutil
import tempfile
import time
from pathlib import Path

FULL_BUDGET = 640_000  # Table 1 RecSim: 2000 epochs x 16 envs x 20 steps


class _Timed:
    """Wraps an agent method and accumulates its wall time."""

    def __init__(self, fn):  # noqa: ANN001 - any bound method
        self.fn = fn
        self.seconds = 0.0
        self.calls = 0

    def __call__(self, *args, **kwargs):  # noqa: ANN002, ANN003, ANN204
        start = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start
            self.calls += 1


def bench_agent(agent: str, steps: int, threads: int, profile: bool = False,
                sets: list[str] | None = None) -> dict:
    """Time ``steps`` learning env steps of ``agent`` on the RecSim preset (``sets``: extra
    ``--set`` items); the stage clock (``flair_rec.profiling``) splits each vector step."""
    from flair_rec.config import resolve_config
    from flair_rec.profiling import clock, stage_table
    from flair_rec.training import Trainer

    warmup = 4096  # 256 vector steps of random actions: enough for batch 256
    config = resolve_config(
        # one vector step more than timed: the run never reaches its final eval / checkpoint
        "recsim", agent=agent, steps=warmup + steps + 16,
        sets=[f"warmup_steps={warmup}", "eval_every=0", "checkpoint_every=0",
              "reference_episodes=0", "eval_episodes=16", f"threads={threads}",
              *(sets or [])],
    )
    run_dir = Path(tempfile.mkdtemp(prefix=f"bench-train-{agent}-"))
    try:
        trainer = Trainer(config, run_dir / "run")
        trainer.run(stop_after_vector_steps=warmup // config.num_envs)
        vector_steps = steps // config.num_envs
        profiler = cProfile.Profile() if profile else None
        start, cpu_start = time.perf_counter(), time.process_time()
        if profiler is not None:
            profiler.enable()
        with clock.recording() as stages:
            trainer.run(stop_after_vector_steps=vector_steps)
        if profiler is not None:
            profiler.disable()
        seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
        trainer.close()
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)
    env_steps = vector_steps * config.num_envs
    act, update = stages.get("act"), stages.get("update")
    act_cpu = act.cpu_s if act else 0.0
    update_cpu = update.cpu_s if update else 0.0
    result = {
        "agent": agent,
        "env_steps_per_s": env_steps / seconds,
        "cpu_ms_per_env_step": 1e3 * cpu_seconds / env_steps,
        "act_ms": 1e3 * act_cpu / vector_steps,
        "update_ms": 1e3 * update_cpu / max(update.calls if update else 0, 1),
        "other_ms": 1e3 * (cpu_seconds - act_cpu - update_cpu) / vector_steps,
        # CPU minutes of the whole Table 1 budget at this per-env-step CPU time
        "full_budget_min": cpu_seconds / env_steps * FULL_BUDGET / 60.0,
        "stages": stage_table(stages, per=vector_steps),
    }
    if profiler is not None:
        result["profile"] = _profile_text(profiler)
    return result


def _profile_text(profiler: cProfile.Profile, top: int = 18) -> str:
    out = io.StringIO()
    stats = pstats.Stats(profiler, stream=out).strip_dirs()
    stats.sort_stats("cumulative").print_stats(top)
    stats.sort_stats("tottime").print_stats(top)
    return out.getvalue()


def main(steps: int = 1600, agents: list[str] | None = None, threads: int = 1,
         profile: bool = False, sets: list[str] | None = None) -> list[dict]:
    """Run the benchmark and print a Markdown table (plus the FLAIR profile)."""
    import platform

    import torch

    agents = agents or ["flair", "ddpg-knn", "dqn-oracle"]
    print(f"RecSim Table 1 preset (10 000 items, D = 30, 16 envs, k = 4, batch 256), "
          f"{steps} timed env steps after a 4096-step warm-up, torch {torch.__version__}, "
          f"{threads} torch thread(s), faiss 1 thread, "
          f"{platform.processor() or platform.machine()}")
    print()
    print("CPU times are this process's (user + sys); wall-clock speeds move with the load.")
    print()
    print("| agent | env steps/s | CPU ms / env step | act CPU ms / vector step | update CPU ms "
          "| other CPU ms / vector step | 640k-step budget (CPU min) | load avg (1 min) |",
          flush=True)
    print("|---|---:|---:|---:|---:|---:|---:|---:|", flush=True)
    results = []
    for name in agents:  # one row as soon as each agent is measured
        r = bench_agent(name, steps, threads, profile=profile and name == "flair", sets=sets)
        r["load_avg"] = os.getloadavg()[0]  # the machine is shared: figures move with load
        results.append(r)
        print(f"| {r['agent']} | {r['env_steps_per_s']:.0f} | {r['cpu_ms_per_env_step']:.2f} | "
              f"{r['act_ms']:.2f} | {r['update_ms']:.2f} | {r['other_ms']:.2f} | "
              f"{r['full_budget_min']:.1f} | {r['load_avg']:.1f} |", flush=True)
    for r in results:
        print(f"\nStages of the {r['agent']} run (per vector step of 16 env steps):\n"
              f"{r['stages']}")
        if "profile" in r:
            print(f"\ncProfile of the {r['agent']} run:\n{r['profile']}")
    return results


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1600)
    parser.add_argument("--agents", default="flair,ddpg-knn,dqn-oracle")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--set", action="append", default=[], dest="sets")
    args = parser.parse_args()
    from flair_rec.threads import configure_threads

    configure_threads(args.threads, 1)
    main(args.steps, args.agents.split(","), args.threads, args.profile, args.sets)
