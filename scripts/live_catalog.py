"""The live-catalog experiment (docs/results/live-catalog.md): do items added after training
get recommended, and what do they bring?

For each seed, with the runs of ``docs/results/live-catalog.toml`` (``train80-seedS`` on
the 80% training catalog, ``full-seedS`` on the whole one) under ``--root``:

1. export ``train80-seedS`` (``before``, 800 items) and ``full-seedS`` (``full``);
2. ``flair-rec bundle update before --add added.parquet --out after`` (1000 items, the
   same graphs);
3. roll each out greedily (epsilon 0) for ``--episodes`` RecSim episodes with the
   runs' simulator settings (``[env]`` of their config.toml; what ``flair-rec collect``
   does, through its Python API because the CLI has no option for them): ``before``
   over the 800-item catalog (the items that exist before the update), ``after`` and
   ``full`` over the 1000-item one;
4. from the decision logs: the mean episode return and the share of recommendations
   that are added items.

Writes ``--out``/live-catalog.json and live-catalog.png and prints a Markdown table.

    python scripts/live_catalog.py --root runs/live --seeds 0 1 2 --out docs/results/live-catalog
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from flair_rec.evaluation.collect import CollectConfig, collect
from flair_rec.evaluation.targets import BundleTarget
from flair_rec.logs import open_decisions

CLI = [sys.executable, "-c", "from flair_rec.cli.main import main; main()"]


def flair_rec(*argv: str) -> None:
    print("$ flair-rec " + " ".join(argv), flush=True)
    subprocess.run([*CLI, *argv], check=True)


def measure(log_dir: Path, added_ids: np.ndarray) -> dict:
    table = open_decisions(log_dir).to_table(columns=["episode_id", "reward", "slate_ids"])
    rewards = table.column("reward").to_numpy()
    episodes = table.column("episode_id").to_numpy()
    returns = np.bincount(episodes - episodes.min(), weights=rewards)
    slates = pc.list_flatten(table.column("slate_ids")).to_numpy()
    return {"episodes": int(len(returns)), "mean_return": float(returns.mean()),
            "return_sem": float(returns.std(ddof=1) / np.sqrt(len(returns))),
            "added_share": float(np.isin(slates, added_ids).mean()),
            "distinct_added_items": int(len(np.unique(slates[np.isin(slates, added_ids)])))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("runs/live"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--out", type=Path, default=Path("docs/results/live-catalog"))
    args = parser.parse_args()
    root = args.root
    added_ids = pq.read_table(root / "added.parquet", columns=["item_id"]).column(
        "item_id").to_numpy()
    results: dict[str, dict] = {}
    for seed in args.seeds:
        work = root / f"seed{seed}"
        if work.exists():
            shutil.rmtree(work)
        work.mkdir(parents=True)
        flair_rec("export", str(root / f"train80-seed{seed}"), "--out", str(work / "before"))
        flair_rec("export", str(root / f"full-seed{seed}"), "--out", str(work / "full"))
        flair_rec("bundle", "update", str(work / "before"), "--add", str(root / "added.parquet"),
                  "--out", str(work / "after"))
        env_kwargs = tomllib.loads((root / f"full-seed{seed}" / "config.toml").read_text())[
            "env"]
        row = {}
        for name, catalog in (("before", "train.parquet"), ("after", "full.parquet"),
                              ("full", "full.parquet")):
            config = CollectConfig(catalog=str(root / catalog), episodes=args.episodes,
                                   epsilon=0.0, seed=100, env_kwargs=env_kwargs)
            summary = collect(BundleTarget(work / name), work / f"log-{name}", config)
            print(f"{name}: {summary.decisions} decisions, mean return "
                  f"{summary.mean_return:.3f}", flush=True)
            row[name] = measure(work / f"log-{name}", added_ids)
        results[str(seed)] = row
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "live-catalog.json").write_text(json.dumps(results, indent=2) + "\n")
    print("| seed | return before (800 items) | after update (1000) | retrained on 1000 | "
          "added share after | added share, retrained |")
    print("|---|---|---|---|---|---|")
    for seed, row in results.items():
        print(f"| {seed} | {row['before']['mean_return']:.2f} ± {row['before']['return_sem']:.2f}"
              f" | {row['after']['mean_return']:.2f} ± {row['after']['return_sem']:.2f} | "
              f"{row['full']['mean_return']:.2f} ± {row['full']['return_sem']:.2f} | "
              f"{row['after']['added_share']:.1%} | {row['full']['added_share']:.1%} |")
    plot(results, args.out / "live-catalog.png")


def plot(results: dict, path: Path) -> None:
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib.pyplot as plt

    seeds = list(results)
    names = [("before", "before update (800 items)"), ("after", "after update (+200 items)"),
             ("full", "retrained on 1000 items")]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
    width = 0.27
    for j, (name, label) in enumerate(names):
        x = np.arange(len(seeds)) + (j - 1) * width
        left.bar(x, [results[s][name]["mean_return"] for s in seeds], width,
                 yerr=[results[s][name]["return_sem"] for s in seeds], label=label, color=f"C{j}")
        if name != "before":
            right.bar(x, [100 * results[s][name]["added_share"] for s in seeds], width,
                      label=label, color=f"C{j}")
    for axis, title in ((left, "greedy return per episode"),
                        (right, "recommendations of the 200 added items (%)")):
        axis.set_xticks(np.arange(len(seeds)), [f"seed {s}" for s in seeds])
        axis.set_title(title)
    right.axhline(20, color="grey", linestyle=":", label="their share of the catalog")
    left.legend(fontsize=7, loc="lower right")
    right.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
