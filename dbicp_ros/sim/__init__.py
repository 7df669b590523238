"""LiDAR simulator: procedural worlds, sensor models, trajectories, ray casting, writers.

    import numpy as np
    from dbicp_ros.sim import SENSORS, make_trajectory, make_world, simulate_scan
    world = make_world("street", seed=3)                  # WORLD_KINDS
    trajectory = make_trajectory(world, 50, np.random.default_rng(3))  # platform="car"
    points = simulate_scan(world, SENSORS["hdl64"], trajectory.poses[0], np.random.default_rng(0),
                           pose_at=trajectory.pose_at, stamp=trajectory.stamps[0])  # motion-distorted

`sim.sequence.SimulatedSequence` wraps world, sensor and trajectory as a ScanSequence,
`sim.writers` writes KITTI folders and rosbag2, and `dbicp sim` is the command line.
"""
from dbicp_ros.sim.platforms import PLATFORMS, Platform, get_platform
from dbicp_ros.sim.raycast import Scan, simulate_scan, simulate_sweep
from dbicp_ros.sim.sensors import SENSORS, LidarSensor, get_sensor
from dbicp_ros.sim.motion import Trajectory
from dbicp_ros.sim.trajectory import make_trajectory
from dbicp_ros.sim.world import World
from dbicp_ros.sim.worlds import WORLD_KINDS, make_world

__all__ = [
    "PLATFORMS", "SENSORS", "WORLD_KINDS", "LidarSensor", "Platform", "Scan", "Trajectory", "World",
    "get_platform", "get_sensor", "make_trajectory", "make_world", "simulate_scan", "simulate_sweep",
]
