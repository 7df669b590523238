#!/usr/bin/env bash
# Build the simulated ICP-error data sets of the shipped realtime model (deterministic, resumable:
# run it again after an interruption and it continues). Usage:
#   bash scripts/build_training_data.sh [DATA_DIR]      (default: data_local/, git-ignored)
# train: 4 worlds x 5 sequences x 199 pairs x 4 guesses = 15,920 registrations (about 765 MB,
# 17.5 min on 2 shared cores); val and test: 4 worlds x 1 sequence, 3,184 each, on worlds
# (seeds 900 and 950) that the training set never sees. train2: 3 more sequences per world
# (seeds 105-107, 9,552 registrations) for the second training stage
# (scripts/train_realtime_stage2.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${1:-data_local}"
# --preset realtime: mixture strategy, paper fraction 0.3, 4 guesses per pair, and
# realtime.pt's ICP chain: the node's settings with normals from 10 neighbours, the default
# before model v2.3 (dbicp_ros/dataset/presets.py).
COMMON=(--sim-world street corridor plain forest --sim-sensor hdl64 --sim-scans 200
        --preset realtime --workers 2)
.venv/bin/dbicp dataset -o "$DATA/train" "${COMMON[@]}" --sim-seed 100 --sim-sequences 5 --seed 0
.venv/bin/dbicp dataset -o "$DATA/val" "${COMMON[@]}" --sim-seed 900 --sim-sequences 1 --seed 1
.venv/bin/dbicp dataset -o "$DATA/test" "${COMMON[@]}" --sim-seed 950 --sim-sequences 1 --seed 2
.venv/bin/dbicp dataset -o "$DATA/train2" "${COMMON[@]}" --sim-seed 105 --sim-sequences 3 --seed 3
