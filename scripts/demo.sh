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
