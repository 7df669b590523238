#!/usr/bin/env bash
set -euo pipefail
cd "$(dirname "$0")/../../../../.."
WORK="${WORK:?set WORK to a scratch folder (data sets, runs, candidates)}"
DATA=$WORK/data_stride
TRAIN_SENSORS=(hdl64 hdl32 vlp32c os1_64 os1_128 os2_64 hesai_xt32 hesai_p64)
k=0
for sensor in "${TRAIN_SENSORS[@]}"; do
  .venv/bin/dbicp dataset -o "$DATA/train/$sensor" --sim-sensor "$sensor" --sim-rate 20 --sim-scans 60 \
      --sim-seed $((600 + 10 * k)) --seed $((6000 + k)) --pair-stride 10 \
      --sim-world street plain --sim-randomise-noise --preset v2 \
      --config config/covariance_node.yaml --workers 2 --no-progress
  k=$((k + 1))
done
touch $DATA/build.done
