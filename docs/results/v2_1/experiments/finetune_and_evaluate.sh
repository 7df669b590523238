#!/usr/bin/env bash
# The fine-tunings of v2.1's experiment records: from models/v2_1.pt (or INIT), on v2's data
# (rebuilt at 9a3080c in $WORK/data_v2old, see scripts/train_v2_1.sh) plus EXTRA's train/*
# sets, through the initial guess; export calibrated on v2's validation set; evaluate on the
# car-on-wheels sets ($WORK/data_v3, scripts/build_training_data_v2*.sh at HEAD) and the real
# ones (scripts/evaluate_real_v2.sh). Usage:
#   WORK=/scratch bash docs/results/v2_1/experiments/finetune_and_evaluate.sh EXTRA NAME [EPOCHS] [LR] [INIT]
# randomised_layouts: EXTRA=$WORK/data_layouts NAME=v2_1l (2 epochs, lr 1e-4; "longer": 3 more
# epochs at 5e-5 from runs/v2_1l/best.pt, NAME=v2_1lb); key_frame_pairs: EXTRA=$WORK/data_stride NAME=v2_1s;
# motion_input: TRAIN_ARGS=--head-reads-motion EXTRA=$WORK/data_stride NAME=v2_1m. TRAIN_ARGS: more
# `dbicp train` options. EVAL_SETS: more data set folders to evaluate on (the key-frame validation set).
# EXTRA may be an empty folder: v2's data alone.
# CALIBRATE_ON: the validation sets the export's calibration is fitted on (default: v2's).
set -uo pipefail
cd "$(dirname "$0")/../../../.."
WORK="${WORK:?set WORK to a scratch folder (data sets, runs, candidates)}"
EXTRA="$1"; NAME="$2"; EPOCHS="${3:-2}"; LR="${4:-1e-4}"; INIT="${5:-models/v2_1.pt}"
RUN=$WORK/runs/$NAME
OUT=$WORK/cand/$NAME
TRAIN=()
shopt -s nullglob  # (an EXTRA without train/* sets adds nothing)
for dir in $WORK/data_v2old/train/*/ $WORK/data_v2old/train2/*/ "$EXTRA"/train/*/; do TRAIN+=(--data "${dir%/}"); done
.venv/bin/dbicp train "${TRAIN[@]}" --val $WORK/data_v2old/val --init-from "$INIT" --input-alignment initial_guess \
  --out "$RUN" --epochs "$EPOCHS" --batch-size 8 --lr "$LR" --lr-decay 0.85 --val-max-pairs 400 --val-mc-samples 8 \
  --threads 1 --nproc 2 --no-progress --checkpoint-minutes 5 --resume ${TRAIN_ARGS:-}
mkdir -p "$OUT"
.venv/bin/dbicp export --checkpoint "$RUN/best.pt" --out "$OUT/$NAME.pt" --calibrate-on ${CALIBRATE_ON:-$WORK/data_v2old/val} \
  --dropout-start regression
for set in heldout_worlds heldout test_worlds test test2; do
  .venv/bin/dbicp evaluate --data "$WORK/data_v3/$set" --model "$OUT/$NAME.pt" --mc-samples 20 --mean-corrected \
    --threads 1 --no-progress --json "$OUT/$set.json" > "$OUT/$set.txt" 2>&1
done
for dir in ${EVAL_SETS:-}; do
  set=$(basename "$(dirname "$dir")")_$(basename "$dir")
  .venv/bin/dbicp evaluate --data "$dir" --model "$OUT/$NAME.pt" --mc-samples 20 --mean-corrected \
    --threads 1 --no-progress --json "$OUT/$set.json" > "$OUT/$set.txt" 2>&1
done
bash scripts/evaluate_real_v2.sh "$OUT/$NAME.pt" $WORK/data_v3/real
