#!/usr/bin/env bash
# The held-out simulated evaluation of a model (the model card's main table). Usage:
#   bash scripts/evaluate_model.sh [MODEL] [DATA_DIR] [OUT_DIR]
# defaults: models/realtime.pt, data_local (from scripts/build_training_data.sh), results/.
# Writes OUT_DIR/test_<model>.{txt,json}: every method (Hessian, Censi, the constant fitted
# on the test set itself, the model, its aleatoric part, the mean-corrected model), per
# environment, the covariance parts and the trajectories (guess 0 chains), N = 20.
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL="${1:-models/realtime.pt}"
DATA="${2:-data_local}"
OUT="${3:-results}"
mkdir -p "$OUT"
name="$(basename "$MODEL" .pt)"
.venv/bin/dbicp evaluate --data "$DATA/test" --model "$MODEL" --mc-samples 20 --mean-corrected \
  --trajectories --threads 1 --no-progress --json "$OUT/test_$name.json" | tee "$OUT/test_$name.txt"
