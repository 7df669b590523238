"""The simulated car's motion per world, printed as JSON (a probe of the car-on-wheels record).

For each world kind (forest, plain, street) and world seed 951-962 (those of test_worlds and
the forest worlds experiment; 400 m long worlds), one 60-scan car drive at 10 Hz
(`make_trajectory(world, 60, default_rng(seed))`): the median speed (m/s), the median
rotation between consecutive scans as a rate (|log(T_i^-1 T_i+1)| rotation part x 10 Hz,
deg/s), and the 95th percentile of the pitch and roll rates (deg/s, ZYX Euler angles of the
interpolated trajectory every 0.01 s or so).

    PYTHONPATH=. .venv/bin/python docs/results/v2/experiments/car_on_wheels/car_rates.py
"""
from __future__ import annotations

import json

import numpy as np
from scipy.spatial.transform import Rotation

from dbicp_ros import se3
from dbicp_ros.sim import make_trajectory, make_world


def drive_rates(kind: str, seed: int) -> dict:
    world = make_world(kind, seed, length=400.0)
    trajectory = make_trajectory(world, 60, np.random.default_rng(seed))
    pair_rate = np.degrees(np.linalg.norm(se3.log(trajectory.relative_poses())[:, 3:], axis=1)) * 10.0
    times = np.linspace(trajectory.stamps[0], trajectory.stamps[-1], 600)
    euler = Rotation.from_matrix(trajectory.pose_at(times)[:, :3, :3]).as_euler("ZYX")
    tilt_rates = np.degrees(np.abs(np.diff(euler[:, 1:], axis=0)) / (times[1] - times[0]))
    return {"seed": seed, "median_speed_m_s": round(float(np.median(trajectory.speeds)), 2),
            "median_rotation_rate_deg_s": round(float(np.median(pair_rate)), 1),
            "p95_pitch_rate_deg_s": round(float(np.percentile(tilt_rates[:, 0], 95)), 1),
            "p95_roll_rate_deg_s": round(float(np.percentile(tilt_rates[:, 1], 95)), 1)}


if __name__ == "__main__":
    print(json.dumps({kind: [drive_rates(kind, seed) for seed in range(951, 963)]
                      for kind in ("forest", "plain", "street")}, indent=1))
