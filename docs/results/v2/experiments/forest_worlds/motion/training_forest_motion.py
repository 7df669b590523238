"""The true motion of the simulated car in the forest sequences of model v2's data sets
(scripts/build_training_data_v2.sh: train seeds 100 + 10 k at 10 and 20 Hz, val 900, test
950, test_worlds 951-954, heldout 970), and of this experiment's twelve worlds (951-962):
trajectories only (the simulator's make_world and make_trajectory, as a data set source
builds them), no ray casting. Prints JSON: per sequence the median speed (m/s) and rotation
rate (deg/s) between consecutive scans, the measure `dbicp evaluate --by-source` reports.

    PYTHONPATH=. .venv/bin/python docs/results/v2/experiments/forest_worlds/motion/training_forest_motion.py
"""
import json

import numpy as np

from dbicp_ros.evaluation.report import source_motion
from dbicp_ros.sim.platforms import get_platform
from dbicp_ros.sim.sequence import world_length_for
from dbicp_ros.sim.trajectory import make_trajectory
from dbicp_ros.sim.worlds import make_world

SETS = {"train": [(100 + 10 * k, 30, rate) for k in range(8) for rate in (10.0, 20.0)],
        "val": [(900, 24, 10.0)], "test": [(950, 24, 10.0)],
        "test_worlds": [(seed, 12, 10.0) for seed in range(951, 955)], "heldout": [(970, 24, 10.0)],
        "worlds12": [(seed, 12, 10.0) for seed in range(951, 963)]}


def forest_motion(seed: int, num_scans: int, rate: float) -> dict:
    car = get_platform("car")
    world = make_world("forest", seed, length=world_length_for(num_scans, car.speed_range[1], rate))
    trajectory = make_trajectory(world, num_scans, np.random.default_rng([seed, 1]), platform=car, rate=rate,
                                 speed_range=car.speed_range, mount_height=car.mount_height)
    relative = np.stack([np.linalg.inv(a) @ b for a, b in zip(trajectory.poses[:-1], trajectory.poses[1:])])
    return {"seed": seed, "rate_hz": rate, **source_motion(relative, np.full(len(relative), 1.0 / rate))}


print(json.dumps({name: [forest_motion(*item) for item in items] for name, items in SETS.items()}, indent=1))
