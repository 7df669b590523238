#!/usr/bin/env bash
# The real-data check of a model on the shared nuScenes sequence (../shared/data/
# nuscenes_lidartop_39, 39 keyframes, not part of this repository), directly and after
# fine-tuning on its first part. Usage:
#   bash scripts/nuscenes_finetune.sh [MODEL] [WORK_DIR] [NUSCENES_DIR]
# defaults: models/v2_3.pt, data_local/nuscenes, ../shared/data/nuscenes_lidartop_39.
# A model of the 10-neighbour chain (v2.2 and older) needs CONFIG with icp.normal_neighbours 10.
# Split (scan indices; each set registers its consecutive pairs, 8 initial guesses each,
# the mixture strategy of the training data):
#   fttrain  scans 0-20   (20 pairs, 160 registrations)  fine-tuning
#   ftval    scans 20-25  ( 5 pairs,  40 registrations)  checkpoint choice and calibration
#   heldout  scans 26-38  (12 pairs,  96 registrations)  every reported number
# The folders hold symbolic links to the shared files, never copies. Writes WORK_DIR/
# eval_direct.{txt,json} and eval_finetuned.{txt,json}, and the same over the registrations
# where ICP converged (true rotation error at most 2 degrees: *_converged.*, which also say
# how many diverged); the fine-tuned model stays in
# WORK_DIR/model (nuScenes is CC BY-NC-SA: derived weights are not shipped).
# CONFIG=FILE (environment; default config/covariance_node.yaml): the parameter file whose icp.*
# settings the registrations are made with (a model for another chain needs its own data).
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL="${1:-models/v2_3.pt}"
WORK="${2:-data_local/nuscenes}"
NUSCENES="${3:-../shared/data/nuscenes_lidartop_39}"
if [ ! -d "$NUSCENES/clouds" ]; then
  echo "nuscenes_finetune.sh: $NUSCENES/clouds not found (the shared nuScenes set is absent)" >&2
  exit 2
fi
NUSCENES="$(cd "$NUSCENES" && pwd)"
mkdir -p "$WORK"
split() {  # name first last
  local dir="$WORK/raw_$1"
  mkdir -p "$dir/clouds" "$dir/poses"
  for i in $(seq "$2" "$3"); do
    ln -sf "$NUSCENES/clouds/$i.pcd" "$dir/clouds/$i.pcd"
    ln -sf "$NUSCENES/poses/$i.txt" "$dir/poses/$i.txt"
  done
}
split fttrain 0 20
split ftval 20 25
split heldout 26 38
COMMON=(--strategy mixture --paper-fraction 0.3 --guesses 8 --config "${CONFIG:-config/covariance_node.yaml}"
        --environment nuscenes --workers 1 --no-progress)
seed=12
for name in fttrain ftval heldout; do
  .venv/bin/dbicp dataset -o "$WORK/$name" --source "$WORK/raw_$name" "${COMMON[@]}" --seed "$seed" > /dev/null
  seed=$((seed + 1))
done
EVAL=(--mc-samples 20 --mean-corrected --trajectories --threads 1 --no-progress)
evaluate() {  # model name
  .venv/bin/dbicp evaluate --data "$WORK/heldout" --model "$1" "${EVAL[@]}" \
    --json "$WORK/eval_$2.json" | tee "$WORK/eval_$2.txt"
  .venv/bin/dbicp evaluate --data "$WORK/heldout" --model "$1" "${EVAL[@]}" --max-rotation-error-deg 2 \
    --json "$WORK/eval_$2_converged.json" | tee "$WORK/eval_$2_converged.txt"
}
evaluate "$MODEL" direct
rm -rf "$WORK/run"
status=0
.venv/bin/dbicp train --data "$WORK/fttrain" --val "$WORK/ftval" --init-from "$MODEL" --out "$WORK/run" \
  --epochs 8 --batch-size 8 --lr 2e-4 --val-mc-samples 8 --threads 1 --no-progress > "$WORK/train.json" || status=$?
if [ "$status" -ne 0 ]; then echo "fine-tuning failed ($status)" >&2; exit "$status"; fi
mkdir -p "$WORK/model"
name="$(basename "$MODEL" .pt)"
.venv/bin/dbicp export --checkpoint "$WORK/run/best.pt" --out "$WORK/model/${name}_nuscenes.pt" \
  --calibrate-on "$WORK/ftval" --threads 1 > "$WORK/export.json"
evaluate "$WORK/model/${name}_nuscenes.pt" finetuned
