#!/usr/bin/env bash
# Recipe of v2_4.pt's calibration for deskewed sweeps (output.calibration_deskewed of
# models/v2_4.json; models/v2_4.md, "Inputs and ICP settings"):
#   bash scripts/recipes/v2_4_deskewed_calibration.sh WORK [BASE.pt]
# It writes WORK/model/v2_4.pt, v2_4.json and manifest.json: the same weights and raw calibration,
# with the new block; the record copied the two files into models/ and their sha256 into
# models/manifest.json. BASE.pt (default: the installed v2_4.pt) is the model whose calibration
# the replays divide out; the record started from v2_4.pt without the block (commit 0f08b90).
# Six simulated 10 Hz drives (seeds 41-46, none of them a test drive of docs/results.md), written
# as MCAP bags with the simulator's per-point time field, replayed through the node's chain with
# deskew.mode field (time, s, stamp) and fitted together by `dbicp calibrate` (894 pairs, failure
# growth held fixed). The record took under 2 minutes on 2 cores; the factors it printed were
# 0.9758 (translation) and 0.9138 (rotation), against the raw calibration's 1.2638 and 0.9562.
set -euo pipefail
work=${1:?usage: v2_4_deskewed_calibration.sh WORK [BASE.pt]}
base=${2:-v2_4.pt}
out=$work/model/v2_4.pt
dbicp=${DBICP:-dbicp}
mkdir -p "$work/sims"
simulate() {  # name, then dbicp sim options
    local name=$1; shift
    [ -d "$work/sims/$name/rosbag2" ] || "$dbicp" sim "$@" --scans 150 --format rosbag2 --storage mcap \
        --no-progress --out "$work/sims/$name"
}
simulate livox_handheld --world campus --platform handheld --sensor livox_avia --seed 41
simulate mid360_handheld --world construction --platform handheld --sensor livox_mid360 --seed 46
simulate os1_handheld --world street --platform handheld --sensor os1_64 --seed 42
simulate legged --world construction --platform legged --sensor hesai_xt32 --seed 43
simulate indoor --world indoor --platform indoor --sensor os0_64 --seed 44
simulate car --world street --platform car --sensor hdl64 --seed 45
params="$work/deskew.yaml"
cat > "$params" <<'YAML'
covariance_node:
  ros__parameters:
    deskew:
      mode: field
      time_field: time
      time_unit: s
      time_reference: stamp
YAML
bags=()
for name in livox_handheld mid360_handheld os1_handheld legged indoor car; do
    bags+=("$work/sims/$name/rosbag2")
done
"$dbicp" calibrate "${bags[@]}" --params "$params" --model "$base" --out "$out" --no-progress
