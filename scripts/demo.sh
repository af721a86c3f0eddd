#!/usr/bin/env bash
# The main job on the embedded default: a synthetic catalog and RecSim.
# Called by `make demo`; idempotent (re-creates its output folder).
set -euo pipefail
OUT=${1:-demo-output}
FLAIR=.venv/bin/flair-rec
rm -rf "$OUT" && mkdir -p "$OUT"

echo "== 1. synthesise a catalog (10 000 items, D = 30)"
$FLAIR catalog synth --items 10000 --dim 30 --seed 0 --out "$OUT/items.parquet"
echo "== 2. validate it"
$FLAIR catalog validate "$OUT/items.parquet"
echo "== 3. index it with faiss"
$FLAIR catalog index "$OUT/items.parquet" --out "$OUT/index" --kind auto
echo "== 4. search it"
$FLAIR catalog search "$OUT/index" --catalog "$OUT/items.parquet" --random-queries 3 --n 5

# Export the trained run to a model bundle and recommend from it (no torch on this path).
RUN=${RUN:-$OUT/run}
if [ -f "$RUN/checkpoint.pt" ]; then
  echo "== export: ONNX actor + selection, HNSW/flat index, manifest (parity checked vs torch)"
  $FLAIR export "$RUN" --out "${BUNDLE:-$OUT/bundle}" --overwrite
  STATE=$(.venv/bin/python -c "import json,sys; m=json.load(open(sys.argv[1])); print(','.join(['0.1']*m['state_dim']))" \
    "${BUNDLE:-$OUT/bundle}/manifest.json")
  echo "== recommend: one slate for a state, excluding items 0 and 1"
  $FLAIR recommend "${BUNDLE:-$OUT/bundle}" --state "$STATE" --exclude 0,1
else
  echo "== export: skipped ($RUN has no checkpoint.pt: the training step did not run)"
fi

# Offline evaluation of the exported bundle on a log it collected with exploration.
BUNDLE=${BUNDLE:-$OUT/bundle}
if [ -f "$BUNDLE/manifest.json" ]; then
  echo "== evaluate: collect an epsilon-mixed log (frozen interests), evaluate the bundle on it"
  $FLAIR collect "$BUNDLE" --env recsim --catalog "$OUT/items.parquet" --episodes 200 \
    --epsilon 0.3 --pool candidates --freeze-interests --seed 1 --out "$OUT/eval-log"
  $FLAIR collect "$BUNDLE" --env recsim --catalog "$OUT/items.parquet" --episodes 200 \
    --epsilon 0 --freeze-interests --seed 2 --out "$OUT/onpolicy-log"
  ON_POLICY=$(.venv/bin/python -c "import json,sys; print(json.load(open(sys.argv[1]))['mean_reward'])" \
    "$OUT/onpolicy-log/collect.json")
  $FLAIR evaluate --logs "$OUT/eval-log" --policy "$BUNDLE" --estimators ips,snips,dm,dr \
    --bootstrap 200 --on-policy "$ON_POLICY" --out "$OUT/eval-report.json"
else
  echo "== evaluate: skipped ($BUNDLE has no manifest.json: the export step did not run)"
fi
