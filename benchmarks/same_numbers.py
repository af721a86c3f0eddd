"""Do two checkouts train the same numbers? Seeded runs of each, their logs compared.

For each agent, a short ``flair-rec train`` on the RecSim preset (or ``--env``) runs in this
checkout and in ``--baseline`` (another checkout with its own ``.venv``) with the same seed
and settings; then the runs' episode logs (every return, without run ids and wall times)
and decision logs (slates, candidates, selection scores, propensities, rewards of every
decision, training and evaluation) are compared value for value. A refactor or a speed-up
that claims "the same numbers" shows it here.

    python benchmarks/same_numbers.py --baseline ../old-checkout [--agents flair,savo]
        [--env recsim] [--steps 6400] [--seed 3]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import pyarrow.dataset as ds
import pyarrow.parquet as pq

DECISION_COLUMNS = ("slate_ids", "candidate_ids", "candidate_scores", "slate_pscore",
                    "pscore_item_position", "reward")


def train(program: Path, out: Path, env: str, agent: str, steps: int, seed: int) -> None:
    command = [str(program), "train", "--env", env, "--agent", agent, "--steps", str(steps),
               "--seed", str(seed), "--out", str(out), "--no-progress",
               "--set", f"warmup_steps={steps // 3}", "--set", f"eval_every={steps // 2}",
               "--set", "checkpoint_every=0"]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{done.stderr}")


def compare(first: Path, second: Path) -> dict[str, bool]:
    """Which logs of two run folders hold the same values."""
    drop = ["wall_time", "run_id"]
    a = pq.read_table(first / "episodes.parquet").drop_columns(drop)
    b = pq.read_table(second / "episodes.parquet").drop_columns(drop)
    same = {"episodes": a.equals(b)}
    x, y = ds.dataset(first / "slates"), ds.dataset(second / "slates")
    for column in DECISION_COLUMNS:
        if column in x.schema.names and column in y.schema.names:
            same[column] = x.to_table(columns=[column]).equals(y.to_table(columns=[column]))
    return same


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, required=True)
    parser.add_argument("--agents", default="flair,savo,ddpg-knn,ddpg2-knn,joint")
    parser.add_argument("--env", default="recsim")
    parser.add_argument("--steps", type=int, default=6400)
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()
    ours = Path(sys.executable).parent / "flair-rec"
    theirs = args.baseline / ".venv" / "bin" / "flair-rec"
    print(f"{args.env}, {args.steps} env steps (a third of them the random warm-up), seed "
          f"{args.seed}: this checkout against {args.baseline}\n")
    print(f"| agent | episodes | {' | '.join(DECISION_COLUMNS)} |")
    print(f"|---|---|{'---|' * len(DECISION_COLUMNS)}", flush=True)
    failed = False
    with tempfile.TemporaryDirectory() as tmp:
        for agent in args.agents.split(","):
            runs = [Path(tmp) / f"{agent}-{name}" for name in ("baseline", "this")]
            for program, out in zip((theirs, ours), runs, strict=True):
                train(program, out, args.env, agent, args.steps, args.seed)
            same = compare(*runs)
            failed |= not all(same.values())
            cells = ["same" if same.get(c, True) else "DIFFERENT"
                     for c in ("episodes", *DECISION_COLUMNS)]
            print(f"| {agent} | {' | '.join(cells)} |", flush=True)
    raise SystemExit(1 if failed else 0)


if __name__ == "__main__":
    main()
