"""LiDAR simulator: procedural worlds, sensor models, trajectories, ray casting, writers.

    import numpy as np
    from dbicp_ros.sim import SENSORS, make_trajectory, make_world, simulate_scan

    world = make_world("street", seed=3)              # WORLD_KINDS: corridor, plain, street,
                                                       # forest, indoor, stairwell, garage,
                                                       # campus, construction
    sensor = SENSORS["hdl64"]                          # hdl64, hdl32, vlp16, vlp32c, os0_32 ..
                                                       # os2_128, hesai_xt32, hesai_p64, os1_64,
                                                       # livox_avia, livox_mid360 (non-repetitive)
    trajectory = make_trajectory(world, 50, np.random.default_rng(3))   # platform="car"
    # platforms: car, handheld, legged, indoor (dbicp_ros.sim.platforms); options of the
    # worlds: make_world("street", 3, moving_objects=20), make_world("plain", 3, vegetation=2)
    rng = np.random.default_rng(0)
    points = simulate_scan(world, sensor, trajectory.poses[0], rng)          # static sweep
    points = simulate_scan(world, sensor, trajectory.poses[0], rng,          # motion-distorted
                           pose_at=trajectory.pose_at, stamp=trajectory.stamps[0])

`dbicp_ros.sim.sequence.SimulatedSequence` wraps world, sensor and trajectory as a
`dbicp_ros.readers.scan.ScanSequence`; `dbicp_ros.sim.writers` writes KITTI folders and
rosbag2; `dbicp sim` is the command line.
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
