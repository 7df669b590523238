#!/usr/bin/env bash
# Recipe of the failure covariance's factors (outcome.prior_spread_factor in
# config/covariance_node.yaml and dbicp_ros/covariance/outcome.py):
#   bash scripts/recipes/outcome_fit.sh WORK
# Five simulated drives (seeds 41-45, none of them a test drive of docs/results.md), each
# replayed with the node's defaults at 10 Hz and as 2 Hz key frames (--stride 5); then
# `dbicp fit-outcome` fits the factors on the failed pairs (31 of 1790 in the record, all of
# them on the Livox-class drive: 6 at 10 Hz, 25 as key frames) and prints them: [1.4786,
# 0.8366] with the yaw sweep (hypotheses.yaw_steps 2), [1.4879, 0.8988] on 34 failed pairs
# without it. The record took about 12 minutes on 2 cores.
# The logistic model it prints beside them (outcome.bias, outcome.weights) was not adopted:
# on these pairs it separates the failures no better than the shipped weights (AUROC 0.80
# and 0.80), and 31 failures are too few to move weights fitted on 64.
set -euo pipefail
work=${1:?usage: outcome_fit.sh WORK}
dbicp=${DBICP:-dbicp}
mkdir -p "$work/sims" "$work/replays"
simulate() {  # name, then dbicp sim options
    local name=$1; shift
    [ -d "$work/sims/$name/kitti" ] || "$dbicp" sim "$@" --scans 300 --format kitti --no-progress --out "$work/sims/$name"
}
simulate handheld --world campus --platform handheld --sensor os0_64 --seed 41
simulate legged --world construction --platform legged --sensor vlp16 --seed 42
simulate livox --world campus --platform handheld --sensor livox_avia --seed 43
simulate car --world street --platform car --sensor hdl32 --seed 44
simulate fastcar --world street --platform car --sensor hesai_p64 --seed 45 --min-speed 15 --max-speed 25
folders=()
for name in handheld legged livox car fastcar; do
    for stride in 1 5; do
        out="$work/replays/${name}_stride$stride"
        "$dbicp" replay "$work/sims/$name/kitti" --out "$out" --stride "$stride" --methods model,hessian,constant \
            --no-plots --no-progress > "$out.log" 2>&1
        folders+=("$out")
    done
done
"$dbicp" fit-outcome "${folders[@]}"
