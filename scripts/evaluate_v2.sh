#!/usr/bin/env bash
# Every table of model v2's card (models/README.md, "Model v2"), for one model file, on the
# data sets of scripts/build_training_data_v2.sh and the shared real sets. Usage:
#   bash scripts/evaluate_v2.sh MODEL [DATA_DIR] [OUT_DIR]
# Writes OUT_DIR/{test,heldout,test_worlds,heldout_worlds}_NAME.{txt,json} (in distribution;
# sensors never trained on; in distribution on four worlds per environment; the sensors never
# trained on, on those worlds), OUT_DIR/epistemic_ratio_NAME.json (heldout over test),
# OUT_DIR/epistemic_ratio_worlds_NAME.json (heldout_worlds over test_worlds), and through
# scripts/evaluate_real_v2.sh the nuScenes and Livox results (direct, every registration and
# the converged ones) into DATA_DIR/real/, copied to OUT_DIR.
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL="$1"
DATA="${2:-data_v2}"
OUT="${3:-docs/results/v2}"
name="$(basename "$MODEL" .pt)"
mkdir -p "$OUT"
EVAL=(--model "$MODEL" --mc-samples 20 --mean-corrected --threads 1 --no-progress)
for set in test heldout test_worlds heldout_worlds; do
  .venv/bin/dbicp evaluate --data "$DATA/$set" "${EVAL[@]}" --trajectories \
    --json "$OUT/${set}_$name.json" > "$OUT/${set}_$name.txt"
done
.venv/bin/python scripts/epistemic_ratio.py "$OUT/heldout_$name.json" "$OUT/test_$name.json" \
  > "$OUT/epistemic_ratio_$name.json"
.venv/bin/python scripts/epistemic_ratio.py "$OUT/heldout_worlds_$name.json" "$OUT/test_worlds_$name.json" \
  > "$OUT/epistemic_ratio_worlds_$name.json"
if [ -d ../shared/data/nuscenes_lidartop_39 ] && [ -d ../shared/data/livox_avia_hku_mb_457 ]; then
  bash scripts/evaluate_real_v2.sh "$MODEL" "$DATA/real"
  for set in nuscenes livox; do
    cp "$DATA/real/eval_${set}_$name".{txt,json} "$DATA/real/eval_${set}_${name}_converged".{txt,json} "$OUT/"
  done
fi
