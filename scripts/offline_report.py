"""The table and figure of docs/results/offline.md from ``scripts/offline_results.sh OUT``.

    python scripts/offline_report.py OUT     # prints the Markdown table, writes OUT/offline.png
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from flair_rec.logs import open_decisions

POLICIES = [("behaviour", "behaviour policy, greedy"), ("offline-cql", "offline, cql"),
            ("offline-bc", "offline, bc"), ("offline-cql-bc", "offline, cql+bc"),
            ("offline-none", "offline, none")]
STEPS = 20  # RecSim episode length


def simulator_returns(log: Path) -> np.ndarray:
    """Per-episode returns of a ``collect`` log."""
    table = open_decisions(log).to_table(columns=["episode_id", "reward"])
    sums = table.group_by("episode_id").aggregate([("reward", "sum")])
    return pc.cast(sums.column("reward_sum"), "double").to_numpy()


def interval(values: np.ndarray) -> tuple[float, float]:
    return float(values.mean()), float(1.96 * values.std(ddof=1) / np.sqrt(len(values)))


def main(out: Path) -> None:
    summary = json.loads((out / "behaviour" / "summary.json").read_text())
    logged = json.loads((out / "logs-train" / "_collect.json").read_text())
    rows = [("random", summary["random_return"], None, None),
            ("best item (reference)", summary["reference_return"], None, None),
            ("behaviour policy, epsilon 0.3 (the logger)", logged["mean_return"], None, None)]
    ope: dict[str, dict] = {}
    for name, label in POLICIES:
        report = json.loads((out / f"{name}-ope.json").read_text())
        ope[name] = report["estimates"]  # name -> value, ci_low, ci_high, ...
        mean, half = interval(simulator_returns(out / f"{name}-sim"))
        rows.append((label, mean, half, ope[name]))
        logged_value = report["logged_value"]
    print("| policy | simulator return (300 users, 95% CI) | reward / decision | "
          "OPE SNIPS | OPE DR | OPE IPS |")
    print("|---|---|---|---|---|---|")
    for label, mean, half, estimates in rows:
        sim = f"{mean:.2f}" + (f" ± {half:.2f}" if half is not None else "")
        per = f"{mean / STEPS:.3f}"
        if estimates is None:
            cells = ["", "", ""]
            if "logger" in label:
                cells = [f"{logged_value['value']:.3f} (logged mean)"] * 3
        else:
            cells = [f"{estimates[n]['value']:.3f} [{estimates[n]['ci_low']:.3f}, "
                     f"{estimates[n]['ci_high']:.3f}]" for n in ("snips", "dr", "ips")]
        print(f"| {label} | {sim} | {per} | " + " | ".join(cells) + " |")
    _figure(out, rows)


def _figure(out: Path, rows: list) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    labels = [r[0].replace(" (the logger)", "").replace("policy, ", "") for r in rows]
    means = [r[1] for r in rows]
    halves = [r[2] or 0.0 for r in rows]
    colors = ["#999999", "#999999", "#d9a441", "#d9a441"] + ["#3b75af"] * (len(rows) - 4)
    left.barh(labels, means, xerr=halves, color=colors)
    left.invert_yaxis()
    left.set_xlabel("return in the simulator (20 steps)")
    left.set_title("on-policy, RecSim")
    measured = [r for r in rows if r[3] is not None]
    x = np.arange(len(measured))
    for offset, name in ((-0.2, "snips"), (0.0, "dr"), (0.2, "ips")):
        values = [r[3][name]["value"] for r in measured]
        low = [r[3][name]["value"] - r[3][name]["ci_low"] for r in measured]
        high = [r[3][name]["ci_high"] - r[3][name]["value"] for r in measured]
        right.errorbar(x + offset, values, yerr=[low, high], fmt="o", capsize=3, label=name)
    right.scatter(x, [r[1] / STEPS for r in measured], marker="x", color="black",
                  label="simulator reward / decision", zorder=3)
    right.set_xticks(x, [r[0].replace("policy, ", "") for r in measured], rotation=20)
    right.set_ylabel("reward per decision")
    right.set_title("off-policy estimates on the held-out log")
    right.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "offline.png", dpi=110)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
