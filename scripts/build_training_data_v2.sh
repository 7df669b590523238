#!/usr/bin/env bash
# Build the simulated ICP-error data sets of model v2 (issue 10): domain-randomised sensor
# noise (--sim-randomise-noise), ten sensor layouts at 10 and 20 Hz, heavy-tailed initial
# guesses (--preset v2). Deterministic and resumable (run it again after an interruption).
# Usage: bash scripts/build_training_data_v2.sh [DATA_DIR]   (default: data_v2/, git-ignored)
# Sets (seeds never shared between sets):
#   val        4 worlds x 4 training sensors, 10 Hz, 24 scans (seed 900; the sensors share it)
#   train      4 worlds x 8 training sensors x 10 and 20 Hz, 30 scans (seeds 100 + 10 k)
#   test       in distribution: 4 worlds x 4 training sensors, 10 Hz, 24 scans (seed 950)
#   heldout    sensors never trained on: the wide field-of-view Ouster OS0 layouts and the
#              16-beam VLP-16, 4 worlds, 10 Hz, 24 scans (seed 970)
#   test_worlds in distribution on more worlds: the test sensors on four worlds per
#              environment where test has one (seeds 951-954), 10 Hz, 12 scans
#   heldout_worlds the heldout sensors on test_worlds' worlds, motion and guesses (the same
#              seeds): heldout's one drive (seed 970) is slow, 3.2-3.7 m/s
# CONFIG=FILE (environment; default config/covariance_node.yaml): the parameter file whose icp.*
# settings the registrations are made with (a model for another chain needs its own data).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${1:-data_v2}"
WORLDS=(street corridor plain forest)
TRAIN_SENSORS=(hdl64 hdl32 vlp32c os1_64 os1_128 os2_64 hesai_xt32 hesai_p64)
COMMON=(--sim-world "${WORLDS[@]}" --sim-randomise-noise --preset v2
        --config "${CONFIG:-config/covariance_node.yaml}" --workers 2)
run() { .venv/bin/dbicp dataset "$@" "${COMMON[@]}"; }
run -o "$DATA/val" --sim-sensor hdl64 os1_128 hesai_p64 hdl32 --sim-scans 24 --sim-seed 900 --seed 1000
k=0
for sensor in "${TRAIN_SENSORS[@]}"; do
  run -o "$DATA/train/$sensor" --sim-sensor "$sensor" --sim-rate 10 20 --sim-scans 30 \
      --sim-seed $((100 + 10 * k)) --seed $((2000 + k))
  k=$((k + 1))
done
run -o "$DATA/test" --sim-sensor os1_64 vlp32c hesai_xt32 os2_64 --sim-scans 24 --sim-seed 950 --seed 3000
run -o "$DATA/heldout" --sim-sensor os0_32 os0_64 os0_128 vlp16 --sim-scans 24 --sim-seed 970 --seed 4000
run -o "$DATA/test_worlds" --sim-sensor os1_64 vlp32c hesai_xt32 os2_64 --sim-scans 12 --sim-seed 951 \
    --sim-sequences 4 --seed 3100
run -o "$DATA/heldout_worlds" --sim-sensor os0_32 os0_64 os0_128 vlp16 --sim-scans 12 --sim-seed 951 \
    --sim-sequences 4 --seed 3100
