"""Drift of the node's own chain with and without deskewing, printed as JSON.

Simulated HDL-64E street drives with motion distortion (`dbicp sim`'s recording: the
simulator casts every firing column from the pose at its own time and writes the per-point
`time` field, seconds from header.stamp) are replayed through the node's pipeline
(`dbicp_ros.replay.run.run_replay`, constant-velocity guesses, exactly the node) under each
configuration below; the drift is metrics.json's `trajectory.drift_pct` (final translation
error in % of the path length), next to the ATE and RPE (m) and the D_M of the registration
covariance (single registrations, t and r).

Configurations (covariance source x deskewing x the model's predicted-mean correction):
hessian, model, model + model_mean_correction, each with deskew.mode none and field, and
hessian with deskew.mode azimuth (times derived from the azimuths).

    .venv/bin/python benchmarks/drift_deskew.py --simulate 101,102,103 --folder /tmp/drives
    .venv/bin/python benchmarks/drift_deskew.py --simulate 101,102,103 --folder /tmp/drives \
        --no-motion-distortion --configurations hessian,model+mean
    .venv/bin/python benchmarks/drift_deskew.py --bags /tmp/drives/street_101/rosbag2 ...
    .venv/bin/python benchmarks/drift_deskew.py --bags ... --configurations hessian \
        --normal-neighbours 10 20 30 40

`--normal-neighbours K ...` runs every configuration once per K with `icp.normal_neighbours`
set to K (names `CONFIGURATION@nnK`). The shipped models were trained on registrations
with the node's default (10), so a model configuration with another K stops at the model's
ICP check (its ModelError is recorded in the JSON instead of a row).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
CONFIG = REPO_ROOT / "config" / "covariance_node.yaml"

# name -> (node parameter overrides, covariance methods scored)
CONFIGURATIONS: dict[str, tuple[dict, tuple[str, ...]]] = {
    "hessian": ({"covariance_source": "hessian", "deskew.mode": "none"}, ("hessian",)),
    "hessian+deskew": ({"covariance_source": "hessian", "deskew.mode": "field"}, ("hessian",)),
    "hessian+deskew-azimuth": ({"covariance_source": "hessian", "deskew.mode": "azimuth"}, ("hessian",)),
    "model": ({"covariance_source": "model", "deskew.mode": "none"}, ("model", "hessian")),
    "model+deskew": ({"covariance_source": "model", "deskew.mode": "field"}, ("model", "hessian")),
    "model+mean": ({"covariance_source": "model", "deskew.mode": "none", "model_mean_correction": True},
                   ("model", "hessian")),
    "model+mean+deskew": ({"covariance_source": "model", "deskew.mode": "field", "model_mean_correction": True},
                          ("model", "hessian")),
}


def simulate(folder: Path, seed: int, scans: int, min_speed: float, max_speed: float,
             motion_distortion: bool = True) -> Path:
    """`dbicp sim --world street --sensor hdl64 --seed SEED --scans N --min-speed --max-speed
    --format rosbag2 --storage mcap [--no-motion-distortion]` into folder/street_SEED (or
    street_SEED_nodist); returns the bag."""
    from dbicp_ros.sim.recording import record_simulation, sensor_with_overrides

    out = folder / (f"street_{seed}" if motion_distortion else f"street_{seed}_nodist")
    if not (out / "rosbag2").exists():
        record_simulation(out, "street", sensor_with_overrides("hdl64", 10.0), scans, seed,
                          speed_range=(min_speed, max_speed), motion_distortion=motion_distortion,
                          output_format="rosbag2", storage="mcap")
    return out / "rosbag2"


def replay_drift(bag: Path, overrides: dict, methods: tuple[str, ...], mc_samples: int,
                 model: Path | None = None) -> dict:
    from dbicp_ros.commands.replay import model_argument
    from dbicp_ros.replay.run import ReplayOptions, prepare, run_replay, score

    overrides = {**overrides, "mc_samples": mc_samples}
    if model is not None and overrides.get("covariance_source") == "model":
        overrides["model_path"] = model_argument(str(model))
    options = ReplayOptions(params_file=CONFIG, overrides=overrides,
                            methods=methods, progress=False, plots=False)
    start = time.perf_counter()
    run = run_replay(bag, options, prepare(options))
    document, _ = score(run)
    trajectory = document[methods[0]]["trajectory"]
    row = {"drift_pct": trajectory["drift_pct"], "ate_m": trajectory["ate_m"], "rpe_m": trajectory["rpe_m"],
           "path_m": trajectory["path_m"], "pairs": len(run.records), "dropped": run.drop_counts,
           "run_time_s": round(time.perf_counter() - start, 1)}
    for method in methods:
        row[f"{method}_dm_t"], row[f"{method}_dm_r"] = document[method]["dm_t"], document[method]["dm_r"]
        row[f"{method}_cover95"] = document[method]["cover95"]
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bags", nargs="*", type=Path, default=[], help="recordings to replay")
    parser.add_argument("--simulate", default="", metavar="SEEDS", help="comma-separated seeds of drives to simulate")
    parser.add_argument("--folder", type=Path, default=Path("/tmp/drift_deskew"), help="where simulated drives go")
    parser.add_argument("--scans", type=int, default=100)
    parser.add_argument("--min-speed", type=float, default=10.0)
    parser.add_argument("--max-speed", type=float, default=15.0)
    parser.add_argument("--no-motion-distortion", action="store_true",
                        help="simulate the --simulate drives without motion distortion (the reference)")
    parser.add_argument("--mc-samples", type=int, default=20)
    parser.add_argument("--model", type=Path, default=None,
                        help="model file of the model configurations, a path from the working directory "
                             "or a name in the package's models folder (default: the node's model_path)")
    parser.add_argument("--configurations", default=",".join(CONFIGURATIONS),
                        help="comma-separated subset of " + ", ".join(CONFIGURATIONS))
    parser.add_argument("--normal-neighbours", type=int, nargs="+", default=None, metavar="K",
                        help="run each configuration with icp.normal_neighbours = K, for each K")
    args = parser.parse_args(argv)
    if args.normal_neighbours and min(args.normal_neighbours) < 3:
        parser.error("--normal-neighbours must be at least 3 (a plane needs 3 points)")
    bags = list(args.bags)
    for seed in (int(s) for s in args.simulate.split(",") if s.strip()):
        bags.append(simulate(args.folder, seed, args.scans, args.min_speed, args.max_speed,
                             not args.no_motion_distortion))
    if not bags:
        parser.error("give --bags or --simulate")
    names = [n.strip() for n in args.configurations.split(",") if n.strip()]
    unknown = sorted(set(names) - set(CONFIGURATIONS))
    if unknown:
        parser.error(f"unknown configuration(s) {unknown}")
    # Drives by their folder and name (street_950/rosbag2), never the machine's absolute path.
    results: dict = {"bags": [f"{b.resolve().parent.name}/{b.name}" for b in bags], "mc_samples": args.mc_samples,
                     "model": str(args.model) if args.model else "the node's model_path",
                     "load_average": os.getloadavg(), "configurations": {}}
    from dbicp_ros.errors import ModelError

    runs = [(name, name, CONFIGURATIONS[name][0]) for name in names]  # (label, configuration, overrides)
    if args.normal_neighbours:
        runs = [(f"{name}@nn{k}", name, {**overrides, "icp.normal_neighbours": k})
                for _, name, overrides in runs for k in args.normal_neighbours]
    for label, name, overrides in runs:
        methods = CONFIGURATIONS[name][1]
        try:
            rows = [replay_drift(bag, overrides, methods, args.mc_samples, args.model) for bag in bags]
        except ModelError as error:
            results["configurations"][label] = {"overrides": overrides,
                                                "error": str(error).replace(f"{REPO_ROOT}/", "")}
            print(f"{label}: {error}", file=sys.stderr, flush=True)
            continue
        drifts = [row["drift_pct"] for row in rows]
        results["configurations"][label] = {"overrides": overrides, "per_bag": rows,
                                            "mean_drift_pct": sum(drifts) / len(drifts),
                                            "max_drift_pct": max(drifts)}
        print(f"{label}: drift % {[round(d, 2) for d in drifts]}", file=sys.stderr, flush=True)
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
