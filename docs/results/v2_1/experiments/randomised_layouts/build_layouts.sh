#!/usr/bin/env bash
# The randomised-layout training sequences of this experiment (the 8 training sensors of v2).
# Run from anywhere: WORK=/scratch bash docs/results/v2_1/experiments/randomised_layouts/build_layouts.sh
# CONFIG=FILE (environment; default config/covariance_node.yaml): the parameter file whose icp.*
# settings the registrations are made with.
set -euo pipefail
cd "$(dirname "$0")/../../../../.."
WORK="${WORK:?set WORK to a scratch folder (data sets, runs, candidates)}"
DATA=$WORK/data_layouts
WORLDS=(street corridor plain forest)
TRAIN_SENSORS=(hdl64 hdl32 vlp32c os1_64 os1_128 os2_64 hesai_xt32 hesai_p64)
k=0
for sensor in "${TRAIN_SENSORS[@]}"; do
  .venv/bin/dbicp dataset -o "$DATA/train/$sensor" --sim-sensor "$sensor" --sim-rate 10 --sim-scans 30 \
      --sim-seed $((500 + 10 * k)) --sim-sequences 2 --seed $((5000 + k)) \
      --sim-world "${WORLDS[@]}" --sim-randomise-noise --sim-randomise-layout --preset v2 \
      --config "${CONFIG:-config/covariance_node.yaml}" --workers 2 --no-progress
  k=$((k + 1))
done
touch $DATA/build.done
