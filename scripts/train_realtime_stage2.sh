#!/usr/bin/env bash
# Second training stage of the shipped realtime network: the best checkpoint of
# scripts/train_realtime.sh (its validation NLL stopped improving after 4 epochs on the 5
# worlds per environment of train/) fine-tuned on train/ + train2/ (8 worlds per
# environment), two gloo processes. Usage:
#   bash scripts/train_realtime_stage2.sh [DATA_DIR] [STAGE1_CHECKPOINT] [RUN_DIR] [MINUTES]
# defaults: data_local, runs/realtime/best.pt, runs/realtime_b, 45. Exit code 3: the time
# budget ended it (after a checkpoint; best.pt holds the best validated epoch so far).
set -uo pipefail
cd "$(dirname "$0")/.."
DATA="${1:-data_local}"
STAGE1="${2:-runs/realtime/best.pt}"
RUN="${3:-runs/realtime_b}"
MINUTES="${4:-45}"
.venv/bin/dbicp train --data "$DATA/train" --data "$DATA/train2" --val "$DATA/val" --init-from "$STAGE1" \
  --out "$RUN" --epochs 3 --batch-size 8 --lr 5e-4 --lr-decay 0.7 --val-max-pairs 400 --val-mc-samples 8 \
  --nproc 2 --threads 1 --no-progress --max-minutes "$MINUTES" --checkpoint-minutes 10
