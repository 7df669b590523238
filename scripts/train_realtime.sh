#!/usr/bin/env bash
# Train the shipped realtime covariance network in resumable chunks (one chunk a session is
# fine: each call continues from RUN_DIR/last.pt and stops cleanly after MINUTES). Usage:
#   bash scripts/train_realtime.sh [DATA_DIR] [RUN_DIR] [MINUTES]
# Exit code 3: the time budget ended the chunk (run it again); 0: all epochs are done.
set -uo pipefail
cd "$(dirname "$0")/.."
DATA="${1:-data_local}"
RUN="${2:-runs/realtime}"
MINUTES="${3:-60}"
.venv/bin/dbicp train --data "$DATA/train" --val "$DATA/val" --config realtime --out "$RUN" \
  --epochs 20 --batch-size 8 --lr 1e-3 --lr-decay 0.9 --val-max-pairs 400 --val-mc-samples 8 \
  --threads 1 --no-progress --max-minutes "$MINUTES" --checkpoint-minutes 10 --resume
