#!/usr/bin/env bash
# Model v2.2 (models/v2_2.pt): model v2.1 given the pair's motion as an input of its head
# (`--head-reads-motion`: the translation and rotation of T_init, through weights that start
# at zero, trained at 10 x the learning rate), fine-tuned in two stages on v2's data plus
# the randomised-layout sequences (3 epochs at lr 1e-4, then 3 more at 5e-5 from the first
# stage's best), then exported with its calibration. Usage:
#   bash scripts/train_v2_2.sh V2_DATA_DIR LAYOUT_DATA_DIR [RUN_DIR] [OUT_MODEL]
# V2_DATA_DIR: v2's training sets as v2 was trained on them (scripts/train_v2_1.sh's header
# says how to build them at commit 9a3080c). LAYOUT_DATA_DIR: the 8 randomised-layout
# training sets of the layout record,
#   WORK=/scratch bash docs/results/v2_1/experiments/randomised_layouts/build_layouts.sh
# (into /scratch/data_layouts: 7,420 registrations in about 2 minutes). On the 2-core
# development machine (AMD EPYC, shared with evaluations) the stages took 6.8 and 5.5
# minutes with 2 ranks; the best epoch by validation NLL was the second of each. The export
# with calibration: about 20 s.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${1:?V2_DATA_DIR}"
LAYOUTS="${2:?LAYOUT_DATA_DIR}"
RUN="${3:-runs/v2_2}"
OUT="${4:-models/v2_2.pt}"
TRAIN=()
for dir in "$DATA"/train/*/ "$DATA"/train2/*/ "$LAYOUTS"/train/*/; do TRAIN+=(--data "${dir%/}"); done
.venv/bin/dbicp train "${TRAIN[@]}" --val "$DATA/val" --init-from models/v2_1.pt --input-alignment initial_guess \
  --head-reads-motion --motion-lr-factor 10 \
  --out "$RUN/stage1" --epochs 3 --batch-size 8 --lr 1e-4 --lr-decay 0.85 --val-max-pairs 400 --val-mc-samples 8 \
  --threads 1 --nproc 2 --no-progress --checkpoint-minutes 5 --resume
.venv/bin/dbicp train "${TRAIN[@]}" --val "$DATA/val" --init-from "$RUN/stage1/best.pt" \
  --out "$RUN/stage2" --epochs 3 --batch-size 8 --lr 5e-5 --lr-decay 0.85 --val-max-pairs 400 --val-mc-samples 8 \
  --threads 1 --nproc 2 --no-progress --checkpoint-minutes 5 --resume
.venv/bin/dbicp export --checkpoint "$RUN/stage2/best.pt" --out "$OUT" --calibrate-on "$DATA/val" --dropout-start regression
