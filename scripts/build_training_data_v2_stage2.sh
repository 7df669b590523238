#!/usr/bin/env bash
# The second-stage training data of model v2: the solid-state Livox-class pattern and the
# platforms and worlds beyond the car in a street (handheld, legged, indoor robot; campus,
# construction site, indoor storey, parking garage, stairwell), domain-randomised, heavy-tailed
# guesses (--preset v2). Usage: bash scripts/build_training_data_v2_stage2.sh [DATA_DIR]
# CONFIG=FILE (environment; default config/covariance_node.yaml): the parameter file whose icp.*
# settings the registrations are made with (a model for another chain needs its own data).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${1:-data_v2}"
COMMON=(--sim-randomise-noise --preset v2 --config "${CONFIG:-config/covariance_node.yaml}" --workers 2 --sim-scans 30)
run() { .venv/bin/dbicp dataset "${COMMON[@]}" "$@"; }
run -o "$DATA/train2/livox_handheld" --sim-sensor livox_avia --sim-world street campus construction indoor \
    --sim-platform handheld --sim-seed 500 --seed 5000
run -o "$DATA/train2/livox_car" --sim-sensor livox_avia --sim-world street garage --sim-platform car \
    --sim-seed 510 --seed 5001
run -o "$DATA/train2/os1_indoor" --sim-sensor os1_64 --sim-world indoor garage stairwell --sim-platform handheld indoor \
    --sim-seed 520 --seed 5002
run -o "$DATA/train2/hesai_legged" --sim-sensor hesai_xt32 --sim-world campus construction --sim-platform legged \
    --sim-seed 530 --seed 5003
# test2: in distribution for the second stage (seeds never trained on): the Livox-class pattern
# handheld, the OS1-64 indoors and in the garage, the XT32 legged on campus.
run -o "$DATA/test2" --sim-sensor livox_avia os1_64 hesai_xt32 --sim-world campus indoor garage \
    --sim-platform handheld --sim-scans 20 --sim-seed 980 --seed 6000
