"""A simulated sequence: world + sensor + trajectory, scans made on demand.

`SimulatedSequence` is a `dbicp_ros.datasets.scan.ScanSequence`, so the dataset builder,
replay and training read simulated data exactly as they read KITTI or a bag. Scan i is
simulated from the generator `numpy.random.default_rng([seed, i])`: the same scan comes
back whatever order the scans are read in, in any process.
"""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from dbicp_ros.datasets.scan import ScanSequence
from dbicp_ros.sim.raycast import Scan, simulate_sweep
from dbicp_ros.sim.sensors import LidarSensor
from dbicp_ros.sim.trajectory import Trajectory
from dbicp_ros.sim.worlds import World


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
