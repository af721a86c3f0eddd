"""Do two checkouts train the same numbers? Seeded runs of each, their logs compared.

For each agent, a short ``flair-rec train`` on the RecSim preset (or ``--env``) runs in this
checkout and in ``--baseline`` (another checkout with its own ``.venv``) with the same seed
and settings; then the runs' episode logs (every return, without run ids and wall times)
and decision logs (slates, candidates, selection scores, propensities, rewards of every
decision, training and evaluation) are compared value for value. A refactor or a speed-up
that claims "the same numbers" shows it here.

``--offline``: the offline path instead (``flair-rec train --logs``). One decision log is
made once (a short online FLAIR run of this checkout over a synthetic catalog: its
``slates/``); each checkout trains each agent from it with a holdout, and then rolls the
trained run out with ``flair-rec collect`` (greedy and ε-mixing). Compared: the summary's
final losses and holdout estimates, every tensor of the checkpoint's agent state, and the
collected episodes and decisions.

    python benchmarks/same_numbers.py --baseline ../old-checkout [--agents flair,savo]
        [--env recsim] [--steps 6400] [--seed 3] [--set env.slate_size=3 ...] [--offline]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import pyarrow.dataset as ds
import pyarrow.parquet as pq

DECISION_COLUMNS = ("slate_ids", "candidate_ids", "candidate_scores", "slate_pscore",
                    "pscore_item_position", "pscore_cascade", "reward")
OFFLINE_COLUMNS = ("losses", "holdout", "agent state", "collect episodes", *DECISION_COLUMNS)


def run(program: Path, *args: str) -> None:
    command = [str(program), *args]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{done.stderr}")


def train(program: Path, out: Path, env: str, agent: str, steps: int, seed: int,
          sets: list[str]) -> None:
    extra = [arg for item in sets for arg in ("--set", item)]
    run(program, "train", "--env", env, "--agent", agent, "--steps", str(steps), "--seed",
        str(seed), "--out", str(out), "--no-progress", "--set", f"warmup_steps={steps // 3}",
        "--set", f"eval_every={steps // 2}", "--set", "checkpoint_every=0", *extra)


def same_logs(first: Path, second: Path, episodes: str = "episodes.parquet",
              decisions: str = "slates") -> dict[str, bool]:
    """Which logs of two run (or collect) folders hold the same values."""
    same = {}
    if (first / episodes).exists():
        drop = ["wall_time", "run_id"]
        a = pq.read_table(first / episodes).drop_columns(drop)
        b = pq.read_table(second / episodes).drop_columns(drop)
        same["episodes"] = a.equals(b)
    x, y = ds.dataset(first / decisions), ds.dataset(second / decisions)
    for column in DECISION_COLUMNS:
        if column in x.schema.names and column in y.schema.names:
            same[column] = x.to_table(columns=[column]).equals(y.to_table(columns=[column]))
    return same


def same_agent_state(first: Path, second: Path) -> bool:
    """Every tensor (and number) of the two checkpoints' agent states is the same."""
    import torch

    def flat(value, prefix=""):  # noqa: ANN001, ANN202 - nested state dicts
        if isinstance(value, dict):
            for key in sorted(value, key=str):
                yield from flat(value[key], f"{prefix}/{key}")
        elif isinstance(value, list | tuple):
            for i, item in enumerate(value):
                yield from flat(item, f"{prefix}/{i}")
        else:
            yield prefix, value

    a = dict(flat(torch.load(first / "checkpoint.pt", weights_only=True)["agent"]))
    b = dict(flat(torch.load(second / "checkpoint.pt", weights_only=True)["agent"]))
    if a.keys() != b.keys():
        return False
    return all(torch.equal(a[k], b[k]) if torch.is_tensor(a[k]) else a[k] == b[k] for k in a)


def online(args: argparse.Namespace, ours: Path, theirs: Path, tmp: Path) -> bool:
    print(f"| agent | episodes | {' | '.join(DECISION_COLUMNS)} |")
    print(f"|---|---|{'---|' * len(DECISION_COLUMNS)}", flush=True)
    failed = False
    for agent in args.agents.split(","):
        runs = [tmp / f"{agent}-{name}" for name in ("baseline", "this")]
        for program, out in zip((theirs, ours), runs, strict=True):
            train(program, out, args.env, agent, args.steps, args.seed, args.set)
        same = same_logs(*runs)
        failed |= not all(same.values())
        cells = ["same" if same.get(c, True) else "DIFFERENT"
                 for c in ("episodes", *DECISION_COLUMNS)]
        print(f"| {agent} | {' | '.join(cells)} |", flush=True)
    return failed


def offline(args: argparse.Namespace, ours: Path, theirs: Path, tmp: Path) -> bool:
    items, source = tmp / "items.parquet", tmp / "source"
    run(ours, "catalog", "synth", "--items", "300", "--dim", "8", "--seed", str(args.seed),
        "--out", str(items))
    run(ours, "train", "--catalog", str(items), "--agent", "flair", "--steps", "1600",
        "--seed", str(args.seed), "--out", str(source), "--no-progress", "--set",
        "warmup_steps=400", "--set", "eval_every=800", "--set", "checkpoint_every=0",
        *[arg for item in args.set for arg in ("--set", item)])
    print(f"offline: {args.steps // 10} updates on the decision log of a 1 600-step FLAIR run "
          f"(holdout 0.2), then flair-rec collect of the trained run\n")
    print(f"| agent | collect | {' | '.join(OFFLINE_COLUMNS)} |")
    print(f"|---|---|{'---|' * len(OFFLINE_COLUMNS)}", flush=True)
    failed = False
    for agent in args.offline_agents.split(","):
        for epsilon in ("0", "0.3"):
            runs = [tmp / f"offline-{agent}-{epsilon}-{name}" for name in ("baseline", "this")]
            for program, out in zip((theirs, ours), runs, strict=True):
                run(program, "train", "--logs", str(source / "slates"), "--catalog",
                    str(items), "--agent", agent, "--steps", str(args.steps // 10), "--seed",
                    str(args.seed), "--out", str(out), "--holdout", "0.2", "--no-progress",
                    "--set", "agent.batch_size=32")
                run(program, "collect", str(out), "--out", str(out / "collected"),
                    "--episodes", "24", "--num-envs", "8", "--epsilon", epsilon, "--seed",
                    str(args.seed + 1))
            summaries = [json.loads((r / "summary.json").read_text()) for r in runs]
            same = {"losses": summaries[0]["losses"] == summaries[1]["losses"],
                    "holdout": summaries[0].get("holdout") == summaries[1].get("holdout"),
                    "agent state": same_agent_state(*runs)}
            collected = [r / "collected" for r in runs]  # a decision log and its summary
            summaries = [json.loads((c / "_collect.json").read_text()) for c in collected]
            same["collect episodes"] = all(
                summaries[0][key] == summaries[1][key]
                for key in ("decisions", "episodes", "mean_reward", "mean_return"))
            same.update(same_logs(*collected, decisions="."))
            failed |= not all(same.values())
            cells = ["same" if same.get(c, True) else "DIFFERENT" for c in OFFLINE_COLUMNS]
            print(f"| {agent} | ε {epsilon} | {' | '.join(cells)} |", flush=True)
    return failed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, required=True)
    parser.add_argument("--agents", default="flair,savo,ddpg-knn,ddpg2-knn,joint")
    parser.add_argument("--env", default="recsim")
    parser.add_argument("--steps", type=int, default=6400)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--set", action="append", default=[],
                        help="a --set of every run (repeatable), e.g. env.slate_size=3")
    parser.add_argument("--offline", action="store_true",
                        help="compare the offline path (train --logs, then collect)")
    parser.add_argument("--offline-agents", default="flair")
    args = parser.parse_args()
    ours = Path(sys.executable).parent / "flair-rec"
    theirs = args.baseline / ".venv" / "bin" / "flair-rec"
    sets = f", --set {' --set '.join(args.set)}" if args.set else ""
    print(f"{args.env}, {args.steps} env steps (a third of them the random warm-up), seed "
          f"{args.seed}{sets}: this checkout against {args.baseline}\n")
    with tempfile.TemporaryDirectory() as tmp:
        failed = (offline if args.offline else online)(args, ours, theirs, Path(tmp))
    raise SystemExit(1 if failed else 0)


if __name__ == "__main__":
    main()
