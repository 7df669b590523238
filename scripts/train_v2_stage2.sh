#!/usr/bin/env bash
# Second training stage of model v2: from the first stage's best checkpoint, on the first
# stage's data and the stage-2 data (scripts/build_training_data_v2_stage2.sh: the
# Livox-class pattern, handheld / legged / indoor platforms, campus, construction site,
# indoor storey, garage, stairwell), at a lower learning rate, in resumable chunks. Usage:
#   bash scripts/train_v2_stage2.sh [DATA_DIR] [STAGE1_CHECKPOINT] [RUN_DIR] [MINUTES] [EPOCHS]
# Exit code 3: the time budget ended the chunk (run it again); 0: all epochs are done.
set -uo pipefail
cd "$(dirname "$0")/.."
DATA="${1:-data_v2}"
STAGE1="${2:-runs/v2/best.pt}"
RUN="${3:-runs/v2_stage2}"
MINUTES="${4:-60}"
EPOCHS="${5:-5}"
TRAIN=()
for dir in "$DATA"/train/*/ "$DATA"/train2/*/; do TRAIN+=(--data "${dir%/}"); done
.venv/bin/dbicp train "${TRAIN[@]}" --val "$DATA/val" --init-from "$STAGE1" --out "$RUN" \
  --epochs "$EPOCHS" --batch-size 8 --lr 5e-4 --lr-decay 0.85 --val-max-pairs 400 --val-mc-samples 8 \
  --threads 1 --no-progress --max-minutes "$MINUTES" --checkpoint-minutes 5 --resume
