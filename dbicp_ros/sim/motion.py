"""A platform's trajectory (`Trajectory`: a 200 Hz motion grid and its interpolant) and the
helpers every platform's motion is built from (time grid, path geometry, speed limits,
sideways wander, oscillations). Poses are T_world_sensor, 4x4 float64; metres, seconds,
radians (dbicp_ros.sim.trajectory for the conventions)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from dbicp_ros import se3
from dbicp_ros.errors import ConfigError
from dbicp_ros.sim.terrain import path_arc_length
from dbicp_ros.sim.world import World

FINE_RATE = 200.0  # Hz, integration grid of the motion
GUARD_S = 0.25  # s of trajectory before the first and after the last stamp (sweep margin)


@dataclass
class Trajectory:
    """A trajectory and its scan stamps.

    Attributes:
        stamps: (n,) scan reference times, seconds.
        poses: (n, 4, 4) exact T_world_sensor at each stamp.
        speeds: (n,) forward speed at each stamp, m/s.
        fine_times: (M,) the dense grid the motion was generated on, seconds.
        fine_positions: (M, 3) sensor positions on that grid, metres.
        fine_quaternions: (M, 4) sensor orientations (x, y, z, w) on that grid.
    """

    stamps: np.ndarray
    poses: np.ndarray
    speeds: np.ndarray
    fine_times: np.ndarray
    fine_positions: np.ndarray
    fine_quaternions: np.ndarray

    def __len__(self) -> int:
        return len(self.stamps)

    def pose_at(self, times) -> np.ndarray:
        """T_world_sensor (K, 4, 4) at the given times (K,) seconds (scalar -> (4, 4))."""
        times = np.asarray(times, dtype=float)
        scalar = times.ndim == 0
        times = np.atleast_1d(times)
        if np.any(times < self.fine_times[0]) or np.any(times > self.fine_times[-1]):
            raise ValueError(f"times outside the trajectory's span [{self.fine_times[0]:.3f}, "
                             f"{self.fine_times[-1]:.3f}] s")
        slerp = Slerp(self.fine_times, Rotation.from_quat(self.fine_quaternions))
        T = np.tile(np.eye(4), (len(times), 1, 1))
        T[:, :3, :3] = slerp(times).as_matrix()
        for axis in range(3):
            T[:, axis, 3] = np.interp(times, self.fine_times, self.fine_positions[:, axis])
        return T[0] if scalar else T

    def relative_poses(self) -> np.ndarray:
        """(n-1, 4, 4) ground-truth T mapping scan i+1 into the frame of scan i
        (T_i^-1 T_{i+1}), the registration target of each consecutive pair."""
        return se3.inverse(self.poses[:-1]) @ self.poses[1:]

    def twist_at(self, times, half_step: float = 0.005) -> np.ndarray:
        """Body-frame velocity (K, 6) [v; omega] of the sensor at `times` (K,) seconds, m/s
        and rad/s in the sensor frame: log(T(t - h)^-1 T(t + h)) / 2h (central difference,
        clamped to the trajectory's span)."""
        times = np.atleast_1d(np.asarray(times, dtype=float))
        before = np.clip(times - half_step, self.fine_times[0], self.fine_times[-1])
        after = np.clip(times + half_step, self.fine_times[0], self.fine_times[-1])
        delta = se3.inverse(self.pose_at(before)) @ self.pose_at(after)
        return se3.log(delta) / (after - before)[:, None]


def trajectory_from_fine_grid(start_time: float, num_scans: int, rate: float, times: np.ndarray,
                              speed: np.ndarray, positions: np.ndarray, rotation: Rotation) -> Trajectory:
    """The Trajectory of `num_scans` stamps at `rate` Hz from `start_time` (s) whose motion is
    given on the fine grid `times` (s): speeds (m/s), sensor positions (T, 3) m and
    orientations `rotation` (T) in the world frame; the scans' poses interpolated from it."""
    stamps = start_time + np.arange(num_scans) / rate
    trajectory = Trajectory(stamps=stamps, poses=np.zeros((num_scans, 4, 4)),
                            speeds=np.interp(stamps, times, speed), fine_times=times,
                            fine_positions=positions, fine_quaternions=rotation.as_quat())
    trajectory.poses = trajectory.pose_at(stamps)
    return trajectory


def fine_grid_and_path(world: World, num_scans: int, rate: float, start_time: float):
    """The fine time grid of a trajectory and the geometry of the world's path: (dt s, the
    grid's first time t0 s, times (T,) s covering the scans at `rate` Hz from `start_time`
    with a guard on both sides, the path's arc lengths (K,) m, headings (K,) rad
    (unwrapped) and curvatures (K,) 1/m)."""
    dt = 1.0 / FINE_RATE
    t0 = start_time - GUARD_S
    times = t0 + dt * np.arange(int(np.ceil(((num_scans - 1) / rate + 2 * GUARD_S) / dt)) + 1)
    path_s = path_arc_length(world.path)
    heading = np.unwrap(np.arctan2(*np.gradient(world.path, axis=0).T[::-1]))
    curvature = np.gradient(heading, path_s)
    return dt, t0, times, path_s, heading, curvature


def check_fits_path(s: np.ndarray, path_s: np.ndarray, world: World) -> None:
    """ConfigError when the arc lengths `s` (m) run past the end of the world's path."""
    if s[-1] > path_s[-1] - 1.0:
        raise ConfigError(f"the trajectory needs {s[-1]:.0f} m but the {world.kind} world's path is "
                          f"{path_s[-1]:.0f} m long: build the world with a larger length")


def sideways_wander(rng: np.random.Generator, s: np.ndarray, path_s: np.ndarray, path_xy: np.ndarray,
                    heading: np.ndarray, amplitude: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points at arc lengths `s` (m) along the path (`path_xy` (K, 2) at arc lengths `path_s`,
    headings `heading` rad) moved sideways by two sines of `amplitude` m each (wavelengths
    30-150 m and phases drawn from `rng`, in that order): xy (len(s), 2) in the world frame,
    the path's heading at s (rad) and the slope d offset / d s of the sideways offset."""
    centre = np.column_stack([np.interp(s, path_s, path_xy[:, i]) for i in range(2)])
    path_heading = np.interp(s, path_s, heading)
    left = np.stack([-np.sin(path_heading), np.cos(path_heading)], axis=1)
    wavelengths = rng.uniform(30.0, 150.0, size=2)
    phases = rng.uniform(0.0, 2.0 * np.pi, size=2)
    offset = sum(amplitude * np.sin(2 * np.pi * s / w + p) for w, p in zip(wavelengths, phases))
    d_offset = sum(amplitude * 2 * np.pi / w * np.cos(2 * np.pi * s / w + p) for w, p in zip(wavelengths, phases))
    return centre + offset[:, None] * left, path_heading, d_offset


def speed_limit(path_s, curvature, v_max, lateral_acceleration, acceleration, cap=None) -> np.ndarray:
    """Largest speed at each path point that respects the turn limit there (and `cap`, m/s
    per path point, if given) and can brake (at `acceleration`) in time for every lower
    limit ahead."""
    limit = np.minimum(v_max, np.sqrt(lateral_acceleration / np.maximum(np.abs(curvature), 1e-9)))
    if cap is not None:
        limit = np.minimum(limit, cap)
    for k in range(len(limit) - 2, -1, -1):
        ds = path_s[k + 1] - path_s[k]
        limit[k] = min(limit[k], np.sqrt(limit[k + 1] ** 2 + 2.0 * acceleration * ds))
    return limit


def oscillation(rng, times) -> np.ndarray:
    """Sum of three sinusoids of 0.3-2 Hz with unit total amplitude."""
    frequencies = rng.uniform(0.3, 2.0, size=3)
    weights = rng.uniform(0.2, 1.0, size=3)
    phases = rng.uniform(0.0, 2.0 * np.pi, size=3)
    return sum(w * np.sin(2 * np.pi * f * times + p) for w, f, p in zip(weights, frequencies, phases)) / weights.sum()
