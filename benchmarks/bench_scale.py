"""Training cost against the catalog size: 10 000, 100 000 and 1 000 000 RecSim items.

For each catalog size and agent, one child process runs ``bench_train.bench_agent`` on the
RecSim preset of that size (``recsim``, ``recsim-100k``, ``recsim-1m``: the last two act
through an approximate IVF index, the first through the exact search) and reports:

* CPU ms per env step of training (act, env step, log, replay, update; the warm-up and
  the set-up excluded), and inside it act and update;
* CPU seconds of one evaluation (32 greedy episodes with the retrieval diagnostics, the
  best item on the same users, the index's recall@1), and that cost spread over the
  preset's ``eval_every`` = 20 000 env steps;
* CPU seconds of the set-up (catalog generation, envs, agent, index build);
* peak RSS of the whole child (the kernel's ``ru_maxrss`` of the finished process).

CPU times are the child's own (user + sys) and so do not count what other processes take
from a shared machine; the cases run one after the other.

    python benchmarks/bench_scale.py [--items 10000,100000,1000000]
        [--agents flair,ddpg-knn,dqn-oracle] [--steps 1600] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

PRESETS = {10_000: "recsim", 100_000: "recsim-100k", 1_000_000: "recsim-1m"}
EVAL_EVERY = 20_000


def _one(items: int, agent: str, steps: int, out: Path) -> None:
    """Child: one case, its result as JSON in ``out``."""
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_train import bench_agent

    from flair_rec.threads import configure_threads

    configure_threads(1, 1)
    env = PRESETS.get(items, "recsim-1m")
    sets = [] if items in PRESETS else [f"env.num_items={items}"]
    result = bench_agent(agent, steps, 1, sets=sets, env=env)
    result.pop("stages")
    out.write_text(json.dumps({"items": items, "env": env, **result}))


def run_case(items: int, agent: str, steps: int) -> dict:
    """One case in a child process; its result plus the child's peak RSS."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.json"
        process = subprocess.Popen([sys.executable, __file__, "--one", str(items), agent,
                                    "--steps", str(steps), "--json", str(out)])
        _, status, usage = os.wait4(process.pid, 0)
        if os.waitstatus_to_exitcode(status) != 0:
            raise SystemExit(f"case {items} items / {agent} failed")
        result = json.loads(out.read_text())
    result["peak_rss_mib"] = usage.ru_maxrss / 1024  # kB on Linux
    result["eval_ms_per_env_step"] = 1e3 * result["eval_cpu_s"] / EVAL_EVERY
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--items", default="10000,100000,1000000")
    parser.add_argument("--agents", default="flair,ddpg-knn,dqn-oracle")
    parser.add_argument("--steps", type=int, default=1600)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--one", nargs=2, metavar=("ITEMS", "AGENT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        _one(int(args.one[0]), args.one[1], args.steps, args.json)
        return
    results = []
    print(f"{args.steps} timed env steps per case after a 4 096-step random warm-up; one "
          f"torch / faiss / BLAS thread; load average at the start "
          f"{os.getloadavg()[0]:.1f}\n")
    print("| items | agent | index | CPU ms / env step | act ms / vector step | update ms "
          "| one evaluation (CPU s) | evaluation / env step (ms) | recall@1 | set-up CPU s "
          "| peak RSS MiB |")
    print("|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|", flush=True)
    for items in (int(v) for v in args.items.split(",")):
        for agent in args.agents.split(","):
            r = run_case(items, agent, args.steps)
            results.append(r)
            recall = "-" if r["recall_at_1"] is None else f"{r['recall_at_1']:.3f}"
            print(f"| {items:,} | {agent} | {r['index_kind']} | {r['cpu_ms_per_env_step']:.2f} "
                  f"| {r['act_ms']:.2f} | {r['update_ms']:.2f} | {r['eval_cpu_s']:.1f} "
                  f"| {r['eval_ms_per_env_step']:.3f} | {recall} | {r['setup_cpu_s']:.1f} "
                  f"| {r['peak_rss_mib']:.0f} |", flush=True)
    for agent in args.agents.split(","):
        rows = {r["items"]: r for r in results if r["agent"] == agent}
        if min(rows, default=0) and len(rows) > 1:
            small, large = rows[min(rows)], rows[max(rows)]
            total = [r["cpu_ms_per_env_step"] + r["eval_ms_per_env_step"] for r in (small, large)]
            print(f"\n{agent}: CPU per env step at {max(rows):,} items / at {min(rows):,}: "
                  f"{large['cpu_ms_per_env_step'] / small['cpu_ms_per_env_step']:.2f}x "
                  f"(with evaluations: {total[1] / total[0]:.2f}x)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
