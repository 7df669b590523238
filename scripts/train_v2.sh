#!/usr/bin/env bash
# Train model v2 (network config `fast`, dropout from up2) on the data sets of
# scripts/build_training_data_v2.sh, in resumable chunks: each call continues from
# RUN_DIR/last.pt and stops cleanly after MINUTES. Usage:
#   bash scripts/train_v2.sh [DATA_DIR] [RUN_DIR] [MINUTES] [EPOCHS]
# Exit code 3: the time budget ended the chunk (run it again); 0: all epochs are done.
set -uo pipefail
cd "$(dirname "$0")/.."
DATA="${1:-data_v2}"
RUN="${2:-runs/v2}"
MINUTES="${3:-60}"
EPOCHS="${4:-24}"
TRAIN=()
for dir in "$DATA"/train/*/; do TRAIN+=(--data "${dir%/}"); done
.venv/bin/dbicp train "${TRAIN[@]}" --val "$DATA/val" --config fast --out "$RUN" \
  --epochs "$EPOCHS" --batch-size 8 --lr 1e-3 --lr-decay 0.9 --val-max-pairs 400 --val-mc-samples 8 \
  --threads 1 --no-progress --max-minutes "$MINUTES" --checkpoint-minutes 5 --resume
