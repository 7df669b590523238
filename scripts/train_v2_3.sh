#!/usr/bin/env bash
# Model v2.3 (models/v2_3.pt): model v2.2 fine-tuned for the chain whose normals come from
# 30 nearest neighbours (icp.normal_neighbours 30, the node's default from v2.3 on; v2.2 and
# older were trained with 10), on v2's data plus the randomised-layout sequences rebuilt with
# that chain, in two stages (4 epochs at lr 5e-5 from v2.2, then 3 more at 3e-5 from the
# first stage's best), then exported with its calibration on v2's validation set. On the
# 2-core development machine the stages took about 10 minutes each with 2 ranks (shared
# with evaluations); the best epochs by validation NLL were the last of the first stage and
# the first of the second. The 16,472 training registrations were built in under 5 minutes.
# Usage:
#   bash scripts/train_v2_3.sh V2_DATA_DIR LAYOUT_DATA_DIR [RUN_DIR] [OUT_MODEL]
# V2_DATA_DIR: v2's training sets built at commit 9a3080c (scripts/train_v2_1.sh's header)
# with CONFIG=config/covariance_node.yaml of this commit (normal_neighbours 30), e.g.
#   C=$PWD/config/covariance_node.yaml; git worktree add /tmp/v2data 9a3080c &&
#   (cd /tmp/v2data && bash scripts/setup.sh && CONFIG=$C bash scripts/build_training_data_v2.sh D &&
#    CONFIG=$C bash scripts/build_training_data_v2_stage2.sh D)
# (build_training_data_v2.sh also builds v2's test sets; only val, train and train2 are read here).
# LAYOUT_DATA_DIR: the randomised layouts,
#   WORK=/scratch bash docs/results/v2_1/experiments/randomised_layouts/build_layouts.sh
# (it reads CONFIG too). The training data's ICP settings are checked against each other
# and recorded in the model; the node refuses the model under other icp.* parameters.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${1:?V2_DATA_DIR}"
LAYOUTS="${2:?LAYOUT_DATA_DIR}"
RUN="${3:-runs/v2_3}"
OUT="${4:-models/v2_3.pt}"
TRAIN=()
for dir in "$DATA"/train/*/ "$DATA"/train2/*/ "$LAYOUTS"/train/*/; do TRAIN+=(--data "${dir%/}"); done
.venv/bin/dbicp train "${TRAIN[@]}" --val "$DATA/val" --init-from models/v2_2.pt \
  --out "$RUN/stage1" --epochs 4 --batch-size 8 --lr 5e-5 --lr-decay 0.85 --val-max-pairs 400 --val-mc-samples 8 \
  --threads 1 --nproc 2 --no-progress --checkpoint-minutes 5 --resume
.venv/bin/dbicp train "${TRAIN[@]}" --val "$DATA/val" --init-from "$RUN/stage1/best.pt" \
  --out "$RUN/stage2" --epochs 3 --batch-size 8 --lr 3e-5 --lr-decay 0.85 --val-max-pairs 400 --val-mc-samples 8 \
  --threads 1 --nproc 2 --no-progress --checkpoint-minutes 5 --resume
.venv/bin/dbicp export --checkpoint "$RUN/stage2/best.pt" --out "$OUT" --calibrate-on "$DATA/val" --dropout-start regression
