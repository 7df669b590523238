"""A simulated sequence: world + sensor + trajectory, scans made on demand.

`SimulatedSequence` is a `dbicp_ros.readers.scan.ScanSequence`, so the dataset builder,
replay and training read simulated data exactly as they read KITTI or a bag. Scan i is
simulated from the generator `numpy.random.default_rng([seed, i])`: the same scan comes
back whatever order the scans are read in, in any process.
"""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from dbicp_ros.readers.scan import ScanSequence
from dbicp_ros.sim.raycast import Scan, simulate_sweep
from dbicp_ros.sim.sensors import LidarSensor, randomised_layout, randomised_sensor
from dbicp_ros.sim.motion import Trajectory
from dbicp_ros.sim.world import World


class SimulatedSequence(ScanSequence):
    """Scans of `sensor` along `trajectory` in `world`.

    gt_poses are the exact T_world_sensor at the stamps (world frame "map"); frame_id is
    the sensor's. Each dataset Scan's `extra` holds "intensity" (N,) float64, "ring" (N,)
    and "time" (N,) (seconds from the stamp). With `motion_distortion` each firing column
    is cast from the pose at its own time within the sweep.
    """

    def __init__(self, world: World, sensor: LidarSensor, trajectory: Trajectory, seed: int,
                 motion_distortion: bool = True) -> None:
        super().__init__(trajectory.stamps, sensor.frame_id,
                         f"sim:{world.kind}/{world.seed}/{sensor.name}")
        self.world, self.sensor, self.trajectory = world, sensor, trajectory
        self.seed, self.motion_distortion = int(seed), bool(motion_distortion)
        self._set_gt_poses(trajectory.poses, "the simulated trajectory")

    def sweep(self, k: int) -> Scan:
        """The full simulated sweep of source frame k (points, intensity, ring, time)."""
        rng = np.random.default_rng([self.seed, int(k)])
        pose_at = self.trajectory.pose_at if self.motion_distortion else None
        return simulate_sweep(self.world, self.sensor, self.trajectory.poses[k], rng, pose_at,
                              float(self.trajectory.stamps[k]))

    def sweeps(self) -> Iterator[Scan]:
        """Every sweep in order."""
        for k in self.source_indices:
            yield self.sweep(int(k))

    def _read_frame(self, k: int):
        scan = self.sweep(k)
        extra = {"intensity": scan.intensity.astype(np.float64), "ring": scan.ring,
                 "time": scan.time.astype(np.float64)}
        return scan.points, extra


def sequence_sensor(sensor: LidarSensor, seed: int, rate: float = 10.0,
                    randomise_noise: bool = False, randomise_layout: bool = False) -> LidarSensor:
    """The sensor a simulated sequence of `seed` uses: `sensor` at `rate` Hz; with
    `randomise_layout`, its beam layout drawn from default_rng([seed, 3]) (a spinning
    sensor's; `sensors.randomised_layout`); with `randomise_noise`, its measurement effects
    drawn from default_rng([seed, 2])."""
    sensor = sensor.at_rate(rate)
    if randomise_layout:
        sensor = randomised_layout(sensor, np.random.default_rng([int(seed), 3]))
    if randomise_noise:
        sensor = randomised_sensor(sensor, np.random.default_rng([int(seed), 2]))
    return sensor


def world_length_for(num_scans: int, max_speed: float, rate: float) -> float:
    """World length (metres) that holds a trajectory of `num_scans` sweeps at up to
    `max_speed` (m/s) and `rate` (Hz), with margin: at least 300 m."""
    return max(300.0, 1.1 * num_scans * max_speed / rate + 50.0)


def make_simulated_sequence(world_kind: str, sensor: LidarSensor, num_scans: int, seed: int, *,
                            rate: float = 10.0, speed_range: tuple[float, float] | None = None,
                            mount_height: float | None = None, motion_distortion: bool = True,
                            world_length: float | None = None, platform: str = "car",
                            moving_objects: int = 0, vegetation: int = 0,
                            randomise_noise: bool = False, randomise_layout: bool = False,
                            rotation_scale: float = 1.0) -> SimulatedSequence:
    """The one construction of a simulated sequence, shared by `dbicp sim` and the data set
    builder so that both give the same scans for the same settings.

    The world is make_world(world_kind, seed, length, moving_objects=..., vegetation=...)
    long enough for the trajectory (or `world_length` metres); the trajectory is drawn with
    default_rng([seed, 1]) for `platform` (dbicp_ros.sim.platforms: car, handheld, legged,
    indoor) at `rate` Hz, speeds in `speed_range` (m/s; None: the platform's, the car's
    (0, 15)), the sensor `mount_height` metres above the ground (None: the platform's, the
    car's 1.73); the sensor runs at `rate` (`LidarSensor.at_rate`). With `randomise_noise`
    every measurement effect of the sensor is drawn for this sequence by
    `sensors.randomised_sensor(sensor, default_rng([seed, 2]))` (domain randomisation), and
    with `randomise_layout` its beam layout (`sequence_sensor`). `rotation_scale` multiplies
    the platform's rotation rates (`Platform.with_rotation_scale`; 1: as the platform is)."""
    from dbicp_ros.sim.platforms import get_platform
    from dbicp_ros.sim.trajectory import make_trajectory
    from dbicp_ros.sim.worlds import make_world

    spec = get_platform(platform).with_rotation_scale(rotation_scale)
    speed_range = spec.speed_range if speed_range is None else speed_range
    length = world_length or world_length_for(num_scans, speed_range[1], rate)
    world = make_world(world_kind, seed, length=length, moving_objects=moving_objects, vegetation=vegetation)
    trajectory = make_trajectory(world, num_scans, np.random.default_rng([seed, 1]), platform=spec,
                                 rate=rate, speed_range=speed_range, mount_height=mount_height)
    sensor = sequence_sensor(sensor, seed, rate, randomise_noise, randomise_layout)
    return SimulatedSequence(world, sensor, trajectory,
                             seed=seed, motion_distortion=motion_distortion)
