"""Marginal CPU time per env step of ``flair-rec train``, this checkout next to another one.

Each run is a whole ``flair-rec train`` process (the RecSim preset unless ``--env``) whose
CPU time (user + sys, from the kernel's accounting of the finished child) is read with
``os.wait4``: the machine may be shared, and CPU time does not count what other processes
take. Two budgets per agent (default 8 000 and 24 000 env steps) cancel the start-up
(imports, catalog, references, the random warm-up):

    marginal CPU ms / env step = (CPU(long) - CPU(short)) / (long - short)

Runs alternate between the checkouts (baseline short, ours short, baseline long, ours long,
for each round), so a change of load hits both alike. The baseline is another checkout with
its own virtual environment (``BASELINE/.venv/bin/flair-rec``), e.g. a git worktree of an
older commit set up with ``make setup``.

    python benchmarks/bench_marginal.py --baseline ../old-checkout [--agents flair,ddpg-knn]
        [--steps 8000,24000] [--rounds 1] [--seed 7] [--set agent.index_kind=ivf]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def timed_train(flair_rec: Path, env: str, agent: str, steps: int, seed: int,
                sets: list[str]) -> tuple[float, float]:
    """(CPU seconds, wall seconds) of one ``flair-rec train`` run, the run folder deleted."""
    out = Path(tempfile.mkdtemp(prefix="bench-marginal-"))
    command = [str(flair_rec), "train", "--env", env, "--agent", agent, "--steps", str(steps),
               "--seed", str(seed), "--out", str(out / "run"), "--no-progress",
               "--set", "threads=1", *(arg for item in sets for arg in ("--set", item))]
    try:
        start = time.perf_counter()
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        _, status, usage = os.wait4(process.pid, 0)
        wall = time.perf_counter() - start
        if os.waitstatus_to_exitcode(status) != 0:
            raise SystemExit(f"{' '.join(command)} failed:\n{process.stderr.read().decode()}")
        return usage.ru_utime + usage.ru_stime, wall
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, required=True,
                        help="another checkout with its own .venv (set up with make setup)")
    parser.add_argument("--agents", default="flair,ddpg-knn")
    parser.add_argument("--env", default="recsim")
    parser.add_argument("--steps", default="8000,24000", help="short,long budgets")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--set", action="append", default=[], dest="sets",
                        help="a setting for this checkout's runs only (repeatable)")
    args = parser.parse_args()
    short, long = (int(v) for v in args.steps.split(","))
    ours = Path(sys.executable).parent / "flair-rec"
    theirs = args.baseline / ".venv" / "bin" / "flair-rec"
    if not theirs.is_file():
        raise SystemExit(f"{theirs}: no flair-rec there; run make setup in {args.baseline}")
    checkouts = {"baseline": (theirs, []), "this": (ours, args.sets)}
    cpu: dict[tuple[str, str, int], list[float]] = {}
    wall: dict[tuple[str, str, int], list[float]] = {}
    for _ in range(args.rounds):
        for agent in args.agents.split(","):
            for steps in (short, long):
                for name, (program, sets) in checkouts.items():
                    seconds, elapsed = timed_train(program, args.env, agent, steps, args.seed,
                                                   sets)
                    cpu.setdefault((name, agent, steps), []).append(seconds)
                    wall.setdefault((name, agent, steps), []).append(elapsed)
                    print(f"  {name} {agent} {steps} steps: {seconds:.1f} CPU s, "
                          f"{elapsed:.1f} s wall, load {os.getloadavg()[0]:.1f}", flush=True)
    print(f"\n{args.env}, seed {args.seed}, {args.rounds} round(s), one torch thread; "
          f"this checkout's extra settings: {args.sets or 'none'}\n")
    print(f"| agent | checkout | CPU s at {short} | CPU s at {long} | marginal CPU ms / env "
          f"step | baseline / this |")
    print("|---|---|---:|---:|---:|---:|")
    for agent in args.agents.split(","):
        marginal = {}
        for name in checkouts:
            low = statistics.median(cpu[(name, agent, short)])
            high = statistics.median(cpu[(name, agent, long)])
            marginal[name] = 1e3 * (high - low) / (long - short)
            ratio = (f"{marginal['baseline'] / marginal[name]:.2f}x" if name == "this" else "")
            print(f"| {agent} | {name} | {low:.1f} | {high:.1f} | {marginal[name]:.3f} | "
                  f"{ratio} |")


if __name__ == "__main__":
    main()
