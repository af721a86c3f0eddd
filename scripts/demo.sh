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
echo "== 5. train FLAIR on RecSim over the catalog (short run: 48 000 env steps, a few minutes on 2 cores)"
# The RecSim preset (Table 1: 16 envs, k = 4, batch 256) with a demo schedule; the full
# Table 1 budget is 640 000 steps (docs/results/recsim-10k.md).
$FLAIR train --catalog "$OUT/items.parquet" --agent flair --steps 48000 --seed 0 --out "$OUT/run" \
  --set warmup_steps=2048 --set eval_every=12000 --set eval_episodes=32 \
  --set reference_episodes=32 --set checkpoint_every=24000 --set buffer_size=100000
echo "== 6. the learning summary (random policy vs best-item reference vs FLAIR) and the run folder"
.venv/bin/python - "$OUT/run" <<'PY'
import json, sys
from pathlib import Path
import pyarrow.parquet as pq
run = Path(sys.argv[1])
s = json.loads((run / "summary.json").read_text())
print(f"random {s['random_return']:.2f} | reference {s['reference_return']:.2f} | "
      f"FLAIR final {s['final_eval_return']:.2f}, best {s['best_eval_return']:.2f} "
      f"(step {s['best_eval_step']}) | gap closed {s['gap_closed_percent']:.1f}%")
episodes = pq.read_table(run / "episodes.parquet")
slates = sorted(p.name for p in (run / "slates").glob("part-*.parquet"))
print(f"{episodes.num_rows} episodes logged, {len(slates)} decision-log parts:",
      ", ".join(slates[:4]), "..." if len(slates) > 4 else "")
PY

echo "== 7. export: ONNX actor + selection, faiss index, manifest (parity checked against torch)"
BUNDLE="$OUT/bundle"
$FLAIR export "$OUT/run" --out "$BUNDLE" --overwrite
STATE=$(.venv/bin/python -c "import json,sys; m=json.load(open(sys.argv[1])); print(','.join(['0.1']*m['state_dim']))" \
  "$BUNDLE/manifest.json")
echo "== 8. recommend from the bundle (onnxruntime + faiss, no torch): one slate, items 0 and 1 excluded"
$FLAIR recommend "$BUNDLE" --state "$STATE" --exclude 0,1

echo "== 9. offline evaluation: collect an epsilon-mixed log (frozen interests), evaluate the bundle on it"
$FLAIR collect "$BUNDLE" --env recsim --catalog "$OUT/items.parquet" --episodes 200 \
  --epsilon 0.3 --pool candidates --freeze-interests --seed 1 --out "$OUT/eval-log"
$FLAIR collect "$BUNDLE" --env recsim --catalog "$OUT/items.parquet" --episodes 200 \
  --epsilon 0 --freeze-interests --seed 2 --out "$OUT/onpolicy-log"
ON_POLICY=$(.venv/bin/python -c "import json,sys; print(json.load(open(sys.argv[1]))['mean_reward'])" \
  "$OUT/onpolicy-log/_collect.json")
$FLAIR evaluate --logs "$OUT/eval-log" --policy "$BUNDLE" --estimators ips,snips,dm,dr \
  --bootstrap 200 --on-policy "$ON_POLICY" --out "$OUT/eval-report.json"

echo "== 10. the production loop: serve the bundle (epsilon 0.2) on 127.0.0.1, logging decisions and feedback"
PORT=$(.venv/bin/python -c "import socket; s = socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")
$FLAIR serve "$BUNDLE" --port "$PORT" --epsilon 0.2 --seed 3 --log-dir "$OUT/served" \
  --feedback-dir "$OUT/feedback" &
SERVER=$!
trap 'kill "$SERVER" 2>/dev/null || true' EXIT
echo "== 11. simulated users: 2000 recommend requests, their clicks sent back as feedback"
ON_POLICY=$(.venv/bin/python scripts/simulate_users.py --url "http://127.0.0.1:$PORT" \
  --bundle "$BUNDLE" --catalog "$OUT/items.parquet" --users 2000 --seed 4)
kill -TERM "$SERVER" && wait "$SERVER" || true
trap - EXIT
echo "== 12. join the served decisions with their feedback, and evaluate the greedy bundle on them"
$FLAIR logs join --decisions "$OUT/served" --feedback "$OUT/feedback" --out "$OUT/joined"
$FLAIR evaluate --logs "$OUT/joined" --policy "$BUNDLE" --estimators ips,snips \
  --on-policy "$ON_POLICY" --out "$OUT/served-report.json"
echo "== done: everything is in $OUT/"
