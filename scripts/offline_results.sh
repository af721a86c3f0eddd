#!/usr/bin/env bash
# docs/results/offline.md: FLAIR trained from logged RecSim decisions, no simulator.
#   scripts/offline_results.sh [OUT]      (about 10 minutes on 2 cores)
# 1. a behaviour policy: FLAIR trained online for 3 000 env steps (weak on purpose);
# 2. its epsilon-greedy (epsilon = 0.3) decisions: 1 000 episodes to train on, 300 held out;
# 3. flair-rec train --logs on the training log, once per offline safeguard;
# 4. every policy measured twice: OPE on the held-out log (flair-rec evaluate) and its
#    greedy return in the simulator (flair-rec collect --epsilon 0, 300 new users).
set -euo pipefail
OUT=${1:-offline-results}
FLAIR="nice -n 19 .venv/bin/flair-rec"
CONFIG=docs/results/offline-cpu.toml
UPDATES=${UPDATES:-2000}
rm -rf "$OUT" && mkdir -p "$OUT"
export OMP_NUM_THREADS=1 FLAIR_REC_PROGRESS_SECONDS=60

$FLAIR catalog synth --items 1000 --dim 8 --seed 0 --out "$OUT/items.parquet"
$FLAIR train --catalog "$OUT/items.parquet" --config $CONFIG --steps 3000 --seed 0 \
  --out "$OUT/behaviour" --no-progress
$FLAIR collect "$OUT/behaviour" --epsilon 0.3 --episodes 1000 --seed 1 --out "$OUT/logs-train"
$FLAIR collect "$OUT/behaviour" --epsilon 0.3 --episodes 300 --seed 2 --out "$OUT/logs-heldout"

for safeguard in cql bc cql+bc none; do
  name=offline-${safeguard/+/-}
  $FLAIR train --logs "$OUT/logs-train" --catalog "$OUT/items.parquet" --config $CONFIG \
    --steps "$UPDATES" --seed 0 --set agent.offline_safeguard=$safeguard --out "$OUT/$name"
done

for policy in behaviour offline-cql offline-bc offline-cql-bc offline-none; do
  $FLAIR evaluate --logs "$OUT/logs-heldout" --policy "$OUT/$policy" \
    --estimators ips,snips,dm,dr --bootstrap 200 --out "$OUT/$policy-ope.json" > /dev/null
  $FLAIR collect "$OUT/$policy" --epsilon 0 --episodes 300 --seed 3 --out "$OUT/$policy-sim"
done
.venv/bin/python scripts/offline_report.py "$OUT"
