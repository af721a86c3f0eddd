"""flair-rec's side of docs/results/open-bandit.md: the Open Bandit Dataset sample, evaluated
and learnt from with flair-rec's commands only (no obp import; see the page for why).

    .venv/bin/python scripts/open_bandit.py --work /tmp/obd \\
        [--data tests/fixtures/open_bandit] [--steps 3000] [--holdout 0.5]

1. ``flair-rec logs import --format obp`` of OBP's bandit_feedback of the random log
   (``random_all.npz``, written by ``scripts/obp_reference.py data``);
2. the Bernoulli-TS policy's ``action_dist`` as ``--target-probs`` (one row per decision);
3. ``flair-rec evaluate`` with IPS, SNIPS, DM, DR, SNDR, Switch-DR, DRos; the reward model's
   predictions for every (decision, item, position) go to ``--predictions`` for OBP
   (``scripts/obp_reference.py estimate``), so both sides use the same model;
4. ``flair-rec train --logs --holdout`` (FLAIR on the random log with a one-hot catalog)
   and its held-out estimate;
5. the table of the page, with OBP's numbers from ``--reference`` (the committed
   ``obp_reference.json``) next to ours.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "fixtures" / "open_bandit"
ESTIMATORS = ("ips", "snips", "dm", "dr", "sndr", "switch-dr", "dros")
LABELS = {"ips": "IPW", "snips": "SNIPW", "dm": "DM", "dr": "DR", "sndr": "SNDR",
          "switch-dr": "Switch-DR", "dros": "DRos"}


def flair_rec(*args: object) -> str:
    """Run a flair-rec command (this interpreter's); its stdout, or exit with its error."""
    done = subprocess.run([sys.executable, "-m", "flair_rec.cli.main", *map(str, args)],
                          capture_output=True, text=True)
    if done.returncode:
        sys.exit(f"flair-rec {' '.join(map(str, args))}: {done.stderr.strip()}")
    return done.stdout


def target_probs(data: Path, decisions: int, out: Path) -> None:
    """BTS's action_dist (80 items x 3 positions, the same for every decision) as the
    Parquet of ``evaluate --target-probs``: one row per decision."""
    dist = np.load(data / "bts_action_dist.npy")  # (80, 3)
    probs = pa.FixedSizeListArray.from_arrays(
        pa.FixedSizeListArray.from_arrays(np.tile(dist.reshape(-1), decisions), 3), 80)
    pq.write_table(pa.table({"decision": np.arange(decisions, dtype=np.int64),
                             "probs": probs.cast(pa.list_(pa.list_(pa.float64())))}), out)


def predictions(log: Path, items: Path, probs: Path, report_params: dict) -> np.ndarray:
    """The fitted reward model's clipped predictions for every decision, item and position:
    OBP's ``estimated_rewards_by_reg_model`` (n, 80, 3)."""
    from flair_rec.catalog import ItemCatalog
    from flair_rec.evaluation.stochastic import catalog_target
    from flair_rec.evaluation.streaming import EvaluationConfig, evaluate_log
    from flair_rec.logs import open_decisions

    catalog = ItemCatalog.read(items)
    target = catalog_target(probs, catalog)
    report = evaluate_log(log, target, EvaluationConfig(estimators=("dm",), **report_params))
    model = report.models["reward"]
    table = model.item_table(target.representations)
    states = np.asarray(open_decisions(log).to_table(columns=["state"]).column(
        "state").to_pylist(), dtype=np.float32)
    n = len(states)
    return np.stack([np.clip(model.predict_items(states, table, np.full(n, p)), 0.0, 1.0)
                     for p in range(3)], axis=2)


def _estimates_table(ours: dict, reference: dict | None, summary: dict) -> tuple[str, float]:
    """BTS's estimates, OBP's beside ours (Markdown), and the largest gap between them."""
    rows = ["| estimator | OBP 0.5.7 | flair-rec | flair-rec 95% CI | ESS |",
            "|---|---|---|---|---|"]
    worst = 0.0
    for name in ESTIMATORS:
        est = ours["estimates"][name]
        theirs = reference["estimates"][name] if reference else None
        if theirs is not None:
            worst = max(worst, abs(theirs - est["value"]))
        shown = "-" if theirs is None else f"{theirs:.6f}"
        rows.append(f"| {LABELS[name]} | {shown} | {est['value']:.6f} | "
                    f"[{est['ci_low']:.4f}, {est['ci_high']:.4f}] ({est['interval']}) | "
                    f"{est['ess']:,.0f} |")
    rows.append(f"| BTS log, on-policy mean | {summary['bts_mean_reward']:.4f} | | | |")
    rows.append(f"| random log, on-policy mean | {summary['random_mean_reward']:.4f} | | | |")
    return "\n".join(rows), worst


def _holdout_table(held: dict) -> str:
    """FLAIR's held-out estimates and the logging policy's mean (Markdown)."""
    lines = ["| held-out estimate | value | 95% CI | ESS | reliable |", "|---|---|---|---|---|"]
    for name in ("ips", "snips", "dr", "logged"):
        est = held[name]
        label = "logging (random) policy" if name == "logged" else f"FLAIR, {name.upper()}"
        lines.append(f"| {label} | {est['value']:.4f} | [{est['ci_low']:.4f}, "
                     f"{est['ci_high']:.4f}] | {est['ess']:,.0f} | "
                     f"{'yes' if est['reliable'] else 'no'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, required=True, help="scratch folder (replaced)")
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--reference", type=Path, default=DATA / "obp_reference.json")
    parser.add_argument("--predictions", type=Path, help="write the reward model's "
                        "predictions here for scripts/obp_reference.py estimate")
    parser.add_argument("--steps", type=int, default=3000, help="FLAIR's gradient updates")
    parser.add_argument("--holdout", type=float, default=0.5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bootstrap", type=int, default=400)
    args = parser.parse_args(argv)
    work = args.work
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    summary = json.loads((args.data / "obd.json").read_text())
    reference = json.loads(args.reference.read_text()) if args.reference.is_file() else None
    params = reference["estimator_params"] if reference else {
        "switch-dr": {"lambda": 10.0}, "dros": {"lambda": 100.0}}

    # 1-3: BTS from the random log
    print(flair_rec("logs", "import", args.data / "random_all.npz", "--out", work / "random"),
          end="")
    probs = work / "bts_probs.parquet"
    target_probs(args.data, summary["random_rounds"], probs)
    param_args = [f"--estimator-param={name}.{key}={value}"
                  for name, values in params.items() for key, value in values.items()]
    start = time.perf_counter()
    print(flair_rec("evaluate", "--logs", work / "random", "--target-probs", probs,
                    "--catalog", work / "random" / "_items.parquet", "--estimators",
                    ",".join(ESTIMATORS), *param_args, "--bootstrap", args.bootstrap,
                    "--out", work / "bts.json"), end="")
    evaluate_seconds = time.perf_counter() - start
    ours = json.loads((work / "bts.json").read_text())
    if args.predictions is not None:
        q_hat = predictions(work / "random", work / "random" / "_items.parquet", probs,
                            {"estimator_params": {}})
        np.savez(args.predictions, estimated_rewards_by_reg_model=q_hat)
        print(f"wrote {args.predictions}: predictions sum {q_hat.sum():.9f}")

    # 4: FLAIR learnt from the random log, estimated on held-out episodes
    print(flair_rec("logs", "import", args.data / "random_all.npz", "--out", work / "onehot",
                    "--action-context", "one-hot"), end="")
    start = time.perf_counter()
    trained = flair_rec("train", "--logs", work / "onehot", "--catalog",
                        work / "onehot" / "_items.parquet", "--steps", args.steps,
                        "--holdout", args.holdout, "--seed", args.seed, "--out", work / "flair",
                        "--no-progress")
    train_seconds = time.perf_counter() - start
    print(trained, end="")
    held = json.loads((work / "flair" / "summary.json").read_text())["holdout"]

    # 5: the tables
    table, worst = _estimates_table(ours, reference, summary)
    print(table)
    if reference:
        print(f"largest |OBP - flair-rec|: {worst:.2e}")
    print(f"evaluate: {evaluate_seconds:.1f} s; train: {train_seconds:.1f} s")
    print(f"FLAIR on {held['decisions']} held-out decisions ({args.holdout:.0%} of the "
          f"episodes), {args.steps} updates:")
    print(_holdout_table(held))


if __name__ == "__main__":
    main()
