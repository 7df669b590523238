"""Simulate one LiDAR sweep by ray casting a `World` with open3d's RaycastingScene.

A sweep's rays (directions and times from `LidarSensor.firing_pattern(stamp)`) are cast at
the world's meshes and its moving objects at `stamp`. With `pose_at`, each firing is cast
from the sensor pose at its own time and reported in the sensor frame of that instant,
stacked as if taken at the reference pose: motion distortion, as a real sensor without
deskewing gives. Ranges carry the noise; jitter and elevation bias move points off the
surface. Random effects are drawn from `rng` in a fixed order whatever their magnitudes,
so sensors differing in one effect see the same draws of the others.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dbicp_ros import se3
from dbicp_ros.sim.sensors import LidarSensor
from dbicp_ros.sim.world import World


@dataclass
class Scan:
    """One simulated sweep.

    Attributes:
        points: (N, 3) float64, metres, in the sensor frame at the reference time (distorted
            by the motion during the sweep when it was simulated with a pose function).
        intensity: (N,) float32 in [0, 1]: material reflectivity times |cos(incidence)|.
        ring: (N,) uint16 beam index into `sensor.elevations_deg`.
        time: (N,) float32 seconds of each return relative to `stamp`, in
            [-sweep_period / 2, +sweep_period / 2] (its firing's time, spinning or not).
        stamp: the reference time, seconds.
        T_world_sensor: (4, 4) the exact sensor pose at `stamp` (ground truth).
    """

    points: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    time: np.ndarray
    stamp: float
    T_world_sensor: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def simulate_sweep(world: World, sensor: LidarSensor, T_world_sensor: np.ndarray,
                   rng: np.random.Generator,
                   pose_at: Callable[[np.ndarray], np.ndarray] | None = None,
                   stamp: float = 0.0) -> Scan:
    """Simulate one sweep of `sensor` in `world`.

    Args:
        world: the world to cast into.
        sensor: beam layout and measurement effects.
        T_world_sensor: (4, 4) sensor pose at the reference time `stamp` (maps sensor
            points into the world frame).
        rng: source of every random effect.
        pose_at: optional motion: maps absolute times (K,) seconds to sensor poses
            (K, 4, 4) in the world frame; enables motion distortion within the sweep. It
            must return T_world_sensor at `stamp`.
        stamp: the reference time of the sweep, seconds.

    Returns:
        the Scan, returns ordered by firing (column by column, beams within a column).
    """
    T_world_sensor = _check_pose(T_world_sensor, "T_world_sensor")
    if not isinstance(rng, np.random.Generator):
        raise ValueError("rng must be a numpy.random.Generator")
    beams, columns = sensor.num_beams, sensor.azimuth_steps
    elevation, azimuth, ray_times = sensor.firing_pattern(stamp)  # (C, B) each
    jitter = np.deg2rad(sensor.beam_jitter_std_deg)
    elevation_error, range_offset = sensor.beam_errors()
    elevation_fired = (elevation + elevation_error[None, :]
                       + jitter * rng.standard_normal((columns, beams)))
    azimuth_fired = azimuth + jitter * rng.standard_normal((columns, beams))
    range_noise = sensor.range_noise_std * rng.standard_normal((columns, beams))
    keep_draw = rng.random((columns, beams))
    mixed_draw = rng.random((columns, beams))
    mixed_fraction = rng.random((columns, beams))

    directions_fired = _unit_directions(elevation_fired, azimuth_fired)  # (C, B, 3)
    poses = _firing_poses(T_world_sensor, pose_at, stamp, ray_times)  # (C, 1 or B, 4, 4)
    directions_world = np.einsum("cbij,cbj->cbi", poses[..., :3, :3], directions_fired)
    origins = np.broadcast_to(poses[..., :3, 3], (columns, beams, 3))
    rays = np.concatenate([origins, directions_world], axis=-1).reshape(-1, 6).astype(np.float32)

    hits = world.cast_rays(rays, stamp)  # the static meshes and the movers at `stamp`
    true_range = hits["t_hit"].reshape(columns, beams).astype(np.float64)
    hit = np.isfinite(true_range)
    mixed = hit & (mixed_draw < sensor.mixed_pixel_prob)
    returned_range = np.where(mixed, sensor.min_range + mixed_fraction * (true_range - sensor.min_range),
                              true_range)
    measured = returned_range + range_offset[None, :] + range_noise

    normals = hits["primitive_normals"].reshape(columns, beams, 3)[hit].astype(np.float64)
    incidence = np.abs(np.einsum("ni,ni->n", normals, directions_world[hit]))
    reflectivity = world.reflectivity(hits["geometry_ids"].reshape(columns, beams)[hit])
    intensity = np.zeros((columns, beams))
    intensity[hit] = np.clip(reflectivity * incidence, 0.0, 1.0)

    relative_range = np.where(hit, true_range, sensor.max_range) / sensor.max_range
    drop = sensor.dropout_prob + sensor.range_dropout_prob * relative_range ** 2
    if sensor.low_intensity_dropout_prob > 0.0:
        dark = np.clip(1.0 - intensity / max(sensor.low_intensity, 1e-9), 0.0, 1.0)
        drop = drop + sensor.low_intensity_dropout_prob * dark
    valid = (hit & (true_range <= sensor.max_range)
             & (measured >= sensor.min_range) & (measured <= sensor.max_range)
             & (keep_draw >= drop))

    nominal = _unit_directions(elevation, azimuth)
    points = nominal[valid] * measured[valid][:, None]
    ring = np.broadcast_to(np.arange(beams, dtype=np.uint16)[None, :], (columns, beams))[valid]
    time = ray_times[valid]
    return Scan(points=points,
                intensity=intensity[valid].astype(np.float32),
                ring=ring.astype(np.uint16), time=time.astype(np.float32),
                stamp=float(stamp), T_world_sensor=T_world_sensor.copy())


def simulate_scan(world: World, sensor: LidarSensor, T_world_sensor: np.ndarray,
                  rng: np.random.Generator,
                  pose_at: Callable[[np.ndarray], np.ndarray] | None = None,
                  stamp: float = 0.0) -> np.ndarray:
    """Points (N, 3) float64, metres, in the sensor frame, of one simulated sweep; see
    `simulate_sweep` for the arguments."""
    return simulate_sweep(world, sensor, T_world_sensor, rng, pose_at, stamp).points


def _firing_poses(T_world_sensor: np.ndarray, pose_at: Callable[[np.ndarray], np.ndarray] | None,
                  stamp: float, ray_times: np.ndarray) -> np.ndarray:
    """The sensor pose of every ray, (C, 1, 4, 4) when the lasers of each firing fire
    together (one pose per firing), else (C, B, 4, 4); the reference pose without
    `pose_at`."""
    columns, beams = ray_times.shape
    if pose_at is None:
        return np.broadcast_to(T_world_sensor, (columns, 1, 4, 4))
    together = bool(np.all(ray_times == ray_times[:, :1]))
    times = ray_times[:, 0] if together else ray_times.reshape(-1)
    poses = np.asarray(pose_at(stamp + times), dtype=float)
    if poses.shape != (len(times), 4, 4) or not np.all(np.isfinite(poses)):
        raise ValueError(f"pose_at must return finite poses of shape ({len(times)}, 4, 4), "
                         f"got {poses.shape}")
    return poses.reshape(columns, 1 if together else beams, 4, 4)


def _unit_directions(elevation: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    cos_elevation = np.cos(elevation)
    return np.stack([cos_elevation * np.cos(azimuth), cos_elevation * np.sin(azimuth),
                     np.sin(elevation)], axis=-1)


def _check_pose(T, name: str) -> np.ndarray:
    if np.shape(T) != (4, 4):
        raise ValueError(f"{name} must be a finite (4, 4) homogeneous transform, got shape {np.shape(T)}")
    return se3.check_transform(T, name)
