#!/usr/bin/env bash
# The RecSim-100k / RecSim-1M runs of docs/results/recsim-scale.md, most telling first
# (one seed of each at 100k, then 1M, then the other seeds, then the oracle); every step
# skips the runs already finished, so the script can be re-run after an interruption.
set -euo pipefail
cd "$(dirname "$0")/.."
run=".venv/bin/flair-rec experiment run"
$run docs/results/recsim-100k.toml --seeds 1 --out runs/recsim-100k --workers 2
$run docs/results/recsim-1m.toml --out runs/recsim-1m --workers 2
$run docs/results/recsim-100k.toml --out runs/recsim-100k --workers 2
$run docs/results/recsim-100k-oracle.toml --out runs/recsim-100k-oracle --workers 2
