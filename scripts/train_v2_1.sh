#!/usr/bin/env bash
# Model v2.1 (models/v2_1.pt): model v2's weights fine-tuned for one epoch to read each pair
# through ICP's initial guess (`--input-alignment initial_guess`), so that the node can run
# it while ICP registers the pair (docs/node.md, "A model that runs beside ICP"), then
# exported with its calibration. Usage:
#   bash scripts/train_v2_1.sh [DATA_DIR] [RUN_DIR] [OUT_MODEL]
# DATA_DIR holds v2's training sets as v2 was trained on them: built by
# scripts/build_training_data_v2.sh and scripts/build_training_data_v2_stage2.sh at commit
# 9a3080c (before the simulated car rode on wheels, 82732de), e.g. in a worktree:
#   git worktree add /tmp/v2data 9a3080c && (cd /tmp/v2data && bash scripts/setup.sh &&
#     bash scripts/build_training_data_v2.sh /tmp/data_v2old &&
#     bash scripts/build_training_data_v2_stage2.sh /tmp/data_v2old)
# On the 2-core development machine (AMD EPYC) the epoch took 1.1 minutes with 2 ranks, the
# export with calibration 12 s.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${1:-data_v2}"
RUN="${2:-runs/v2_1}"
OUT="${3:-models/v2_1.pt}"
TRAIN=()
for dir in "$DATA"/train/*/ "$DATA"/train2/*/; do TRAIN+=(--data "${dir%/}"); done
.venv/bin/dbicp train "${TRAIN[@]}" --val "$DATA/val" --init-from models/v2.pt --input-alignment initial_guess \
  --out "$RUN" --epochs 1 --batch-size 8 --lr 5e-5 --lr-decay 0.85 --val-max-pairs 400 --val-mc-samples 8 \
  --threads 1 --nproc 2 --no-progress --checkpoint-minutes 5 --resume
.venv/bin/dbicp export --checkpoint "$RUN/best.pt" --out "$OUT" --calibrate-on "$DATA/val" --dropout-start regression
