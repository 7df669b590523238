#!/usr/bin/env bash
set -uo pipefail
cd "$(dirname "$0")/../../../../.."
WORK="${WORK:?set WORK to a scratch folder (data sets, runs, candidates)}"
RUN=$WORK/runs/v2_1_stride
TRAIN=()
for dir in $WORK/data_v2old/train/*/ $WORK/data_v2old/train2/*/ $WORK/data_stride/train/*/; do TRAIN+=(--data "${dir%/}"); done
.venv/bin/dbicp train "${TRAIN[@]}" --val $WORK/data_v2old/val --init-from models/v2_1.pt --input-alignment initial_guess --out "$RUN" \
  --epochs 2 --batch-size 8 --lr 1e-4 --lr-decay 0.85 --val-max-pairs 400 --val-mc-samples 8 \
  --threads 1 --nproc 2 --no-progress --checkpoint-minutes 5 --resume
mkdir -p $WORK/cand/v2_1s
.venv/bin/dbicp export --checkpoint "$RUN/best.pt" --out $WORK/cand/v2_1s/v2_1s.pt --calibrate-on $WORK/data_v2old/val --dropout-start regression
M=$WORK/cand/v2_1s/v2_1s.pt
mkdir -p $WORK/eval_s
for set in heldout_worlds heldout test_worlds test test2; do
  .venv/bin/dbicp evaluate --data "$WORK/data_v3/$set" --model $M --mc-samples 20 --mean-corrected --threads 1 --no-progress --json $WORK/eval_s/$set.json > $WORK/eval_s/$set.txt 2>&1
done
bash scripts/evaluate_real_v2.sh $M $WORK/data_v3/real > $WORK/eval_s/real.log 2>&1
touch $WORK/eval_s/done
