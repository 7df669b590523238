#!/usr/bin/env bash
# Evaluate a model directly (no fine-tuning) on the shared real data sets, every registration
# including divergences, and once more on the converged ones. Usage:
#   bash scripts/evaluate_real_v2.sh [MODEL] [WORK_DIR] [SHARED_DATA]
# nuScenes (HDL-32E, 39 scans): the mixture protocol of scripts/nuscenes_finetune.sh (paper
# fraction 0.3, 8 guesses per pair); Livox Avia (457 keyframes): the paper's protocol, 2
# guesses per pair (912 registrations). Data sets are built once into WORK_DIR (git-ignored).
# Both sets are for evaluation only (their READMEs): nothing here trains or calibrates.
# CONFIG=FILE (environment; default config/covariance_node.yaml): the parameter file whose icp.*
# settings the registrations are made with (a model for another chain needs its own data).
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL="${1:-models/v2_3.pt}"
WORK="${2:-data_v2/real}"
SHARED="${3:-../shared/data}"
name="$(basename "$MODEL" .pt)"
mkdir -p "$WORK"
build() {  # name source environment strategy-args...
  local out="$WORK/$1" source="$2" environment="$3"; shift 3
  [ -f "$out/manifest.json" ] || .venv/bin/dbicp dataset -o "$out" --source "$source" --environment "$environment" \
    --config "${CONFIG:-config/covariance_node.yaml}" --workers 2 --no-progress "$@" > /dev/null
}
build nuscenes "$SHARED/nuscenes_lidartop_39" nuscenes --strategy mixture --paper-fraction 0.3 --guesses 8 --seed 12
build livox "$SHARED/livox_avia_hku_mb_457" livox --strategy paper --guesses 2 --seed 21
EVAL=(--model "$MODEL" --mc-samples 20 --mean-corrected --threads 1 --no-progress)
for set in nuscenes livox; do
  .venv/bin/dbicp evaluate --data "$WORK/$set" "${EVAL[@]}" --json "$WORK/eval_${set}_$name.json" \
    > "$WORK/eval_${set}_$name.txt"
  .venv/bin/dbicp evaluate --data "$WORK/$set" "${EVAL[@]}" --max-rotation-error-deg 2 \
    --json "$WORK/eval_${set}_${name}_converged.json" > "$WORK/eval_${set}_${name}_converged.txt"
done
