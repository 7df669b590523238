"""Platform trajectories through a world: continuous in time, sampled at the sensor rate.

`make_trajectory(world, num_scans, rng, platform=...)` moves a car (default, here), a person
with a hand-held scanner, a legged robot or an indoor wheeled robot
(dbicp_ros.sim.platform_motion). The car follows the world's drivable path with a random
speed profile and a sideways wander, sits on the terrain through a suspension and sways a
little. The motion is computed on a fine grid and interpolated (dbicp_ros.sim.motion's
Trajectory): that interpolant is the trajectory, so the ground-truth pose of a scan is
`pose_at(stamp)`, exact by construction. Poses are T_world_sensor (world frame "map"),
4x4 float64, the sensor `mount_height` metres above the vehicle's ground reference point.
Details: docs/architecture.md.
"""
from __future__ import annotations


import numpy as np
from scipy.spatial.transform import Rotation

from dbicp_ros.errors import ConfigError
from dbicp_ros.sim.platforms import Platform, get_platform
from dbicp_ros.sim.motion import (Trajectory, check_fits_path, fine_grid_and_path, oscillation, sideways_wander,
                                  speed_limit, trajectory_from_fine_grid)
from dbicp_ros.sim.platform_motion import platform_trajectory
from dbicp_ros.sim.world import World



def make_trajectory(world: World, num_scans: int, rng: np.random.Generator, *,
                    platform: str | Platform = "car", rate: float = 10.0,
                    speed_range: tuple[float, float] | None = None,
                    mount_height: float | None = None, start_time: float = 0.0,
                    max_acceleration: float | None = None,
                    max_lateral_acceleration: float | None = None,
                    sway_deg: float | None = None) -> Trajectory:
    """A random trajectory of `num_scans` stamps at `rate` Hz along `world.path`.

    Args:
        world: the world whose path the platform follows (its height along the path,
            `World.path_height`, is added to the terrain's: the stairwell's path climbs).
        num_scans: number of scan stamps (>= 1).
        rng: source of the speed profile, sideways wander and every oscillation.
        platform: a key of dbicp_ros.sim.platforms.PLATFORMS (car, handheld, legged,
            indoor) or a Platform; "car" is the road vehicle (module docstring).
        rate: sensor rate, Hz.
        speed_range: (min, max) target speeds, m/s, 0 <= min <= max <= the platform's
            max_speed (None: the platform's speed_range; the car's is (0, 15)).
        mount_height: sensor height above the ground contact point, metres (None: the
            platform's; the car's is 1.73).
        start_time: time of the first stamp, seconds.
        max_acceleration: longitudinal acceleration limit, m/s^2 (None: the platform's).
        max_lateral_acceleration: sets the speed limit in turns (v^2 kappa <= this), m/s^2
            (None: the platform's).
        sway_deg: amplitude scale of the small pitch and roll oscillations, degrees (None:
            the platform's).

    Raises ConfigError (a ValueError) for bad arguments, and when the trajectory would run
    past the end of the world's path (make the world longer or lower the speed).
    """
    spec = get_platform(platform)
    speed_range = spec.speed_range if speed_range is None else speed_range
    mount_height = spec.mount_height if mount_height is None else float(mount_height)
    max_acceleration = spec.max_acceleration if max_acceleration is None else max_acceleration
    max_lateral_acceleration = (spec.max_lateral_acceleration if max_lateral_acceleration is None
                                else max_lateral_acceleration)
    sway_deg = spec.sway_deg if sway_deg is None else sway_deg
    num_scans = int(num_scans)
    lo, hi = (float(v) for v in speed_range)
    if num_scans < 1:
        raise ConfigError(f"num_scans must be >= 1, got {num_scans}")
    if not rate > 0:
        raise ConfigError(f"rate must be positive (Hz), got {rate}")
    if not 0.0 <= lo <= hi:
        raise ConfigError(f"speed_range must satisfy 0 <= min <= max (m/s), got {speed_range}")
    if hi > spec.max_speed:
        raise ConfigError(f"speed_range {speed_range} m/s: the {spec.name} platform moves at most "
                          f"{spec.max_speed:g} m/s")
    if not (max_acceleration > 0 and max_lateral_acceleration > 0):
        raise ConfigError("max_acceleration and max_lateral_acceleration must be positive")
    if not (np.isfinite(mount_height) and mount_height > 0):
        raise ConfigError(f"mount_height must be a positive number of metres, got {mount_height}")
    if spec.name != "car":
        return platform_trajectory(world, num_scans, rng, spec, rate=rate, speed_range=(lo, hi),
                                   mount_height=mount_height, start_time=start_time,
                                   max_acceleration=max_acceleration,
                                   max_lateral_acceleration=max_lateral_acceleration,
                                   sway_deg=sway_deg)

    dt, t0, times, path_s, heading, curvature = fine_grid_and_path(world, num_scans, rate, start_time)
    v_allowed = speed_limit(path_s, curvature, hi, max_lateral_acceleration, max_acceleration,
                             cap=_rough_ground_limit(world, path_s, heading, spec))

    # Speed and arc length on the fine grid.
    target_times = np.cumsum(rng.uniform(2.0, 6.0, size=int((times[-1] - t0) / 2.0) + 2)) + t0
    targets = rng.uniform(lo, hi, size=len(target_times) + 1)
    speed = np.empty(len(times))
    s = np.empty(len(times))
    speed[0] = min(rng.uniform(lo, hi), np.interp(0.0, path_s, v_allowed))
    s[0] = 0.0
    for k in range(1, len(times)):
        target = targets[np.searchsorted(target_times, times[k])]
        dv = np.clip((target - speed[k - 1]) / 1.5, -max_acceleration, max_acceleration) * dt
        limit = np.interp(s[k - 1], path_s, v_allowed)
        speed[k] = max(0.0, min(speed[k - 1] + dv, limit))
        s[k] = s[k - 1] + 0.5 * (speed[k] + speed[k - 1]) * dt
    check_fits_path(s, path_s, world)

    # Position: path point plus a smooth sideways offset.
    xy, path_heading, d_offset = sideways_wander(rng, s, path_s, world.path, heading,
                                                 world.lane_half_width / 2.0)
    yaw = path_heading + np.arctan(d_offset)

    # Attitude and height: the body rides on its four wheels through the suspension, plus
    # acceleration sway and small oscillations.
    heave, ground_pitch, ground_roll = wheel_ground_attitude(world, xy, yaw, spec)
    heave, ground_pitch, ground_roll = suspension_response(
        np.column_stack([heave, ground_pitch, ground_roll]), dt, spec.suspension_frequency_hz,
        spec.suspension_damping).T
    acceleration = np.gradient(speed, dt)
    lateral_acceleration = speed ** 2 * np.interp(s, path_s, curvature)
    sway = np.deg2rad(sway_deg)
    pitch = (ground_pitch - np.deg2rad(0.4) * acceleration / max_acceleration
             + sway * oscillation(rng, times))
    roll = (ground_roll - np.deg2rad(0.5) * lateral_acceleration / max_lateral_acceleration
            + sway * oscillation(rng, times))
    rotation = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll]))
    ground = heave
    if world.path_height is not None:
        ground = ground + world.path_elevation(s)
    # The sensor sits mount_height above the body's ground reference point along its z axis.
    positions = np.column_stack([xy, ground]) + rotation.apply([0.0, 0.0, mount_height])
    return trajectory_from_fine_grid(start_time, num_scans, rate, times, speed, positions, rotation)


def wheel_ground_attitude(world: World, xy: np.ndarray, yaw: np.ndarray,
                          spec: Platform) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the terrain puts a four-wheeled body centred at `xy` (T, 2) m, heading `yaw`
    (T,) rad, with `spec.wheelbase` and `spec.track` (m): the mean terrain height under its
    wheels (T,) m, and its pitch and roll (T,) rad as ZYX Euler angles (REP 103: x forward,
    y left): pitch = -arctan((front - rear) / wheelbase), so nose up where the front axle
    is higher; roll = arctan((left - right) / track), the left side up where its wheels are
    higher. Waves shorter than the wheelbase or track tilt it less than they tilt the ground
    at one point."""
    forward = np.column_stack([np.cos(yaw), np.sin(yaw)])
    left = np.column_stack([-np.sin(yaw), np.cos(yaw)])
    half_base, half_track = spec.wheelbase / 2.0, spec.track / 2.0
    heights = {}
    for name, along, across in (("fl", half_base, half_track), ("fr", half_base, -half_track),
                                ("rl", -half_base, half_track), ("rr", -half_base, -half_track)):
        wheel = xy + along * forward + across * left
        heights[name] = world.terrain.height(wheel[:, 0], wheel[:, 1])
    front, rear = (heights["fl"] + heights["fr"]) / 2.0, (heights["rl"] + heights["rr"]) / 2.0
    left_side, right_side = (heights["fl"] + heights["rl"]) / 2.0, (heights["fr"] + heights["rr"]) / 2.0
    heave = (front + rear) / 2.0
    pitch = -np.arctan((front - rear) / spec.wheelbase)
    roll = np.arctan((left_side - right_side) / spec.track)
    return heave, pitch, roll


def suspension_response(ground: np.ndarray, dt: float, frequency_hz: float,
                        damping: float) -> np.ndarray:
    """The body's response (T, C) to the ground's input `ground` (T, C) sampled every `dt`
    seconds, for each column alone: a spring and damper between the wheels and the body,
    x'' = w^2 (u - x) + 2 zeta w (u' - x'), natural frequency `frequency_hz` (Hz, w = 2 pi f)
    and damping ratio `damping`; it starts at rest on the ground (x = u, x' = u'). Slow
    ground changes pass, bumps above about 1.4 times the natural frequency are attenuated
    (base excitation; semi-implicit Euler steps, stable for w dt << 1)."""
    omega = 2.0 * np.pi * frequency_hz
    rate = np.gradient(ground, dt, axis=0)
    body = np.empty_like(ground)
    position, velocity = ground[0].copy(), rate[0].copy()
    for k in range(len(ground)):
        body[k] = position
        acceleration = omega ** 2 * (ground[k] - position) + 2.0 * damping * omega * (rate[k] - velocity)
        velocity = velocity + acceleration * dt
        position = position + velocity * dt
    return body


def _rough_ground_limit(world: World, path_s: np.ndarray, heading: np.ndarray,
                        spec: Platform) -> np.ndarray:
    """Speed at each path point (m/s) at which the ground under the wheels, on the path's
    centre line, tilts the body at most `spec.max_tilt_rate_deg` deg/s in pitch and in roll:
    a driver slows for bumps as for turns. The tilt per metre is the largest within one
    wheelbase ahead or behind (the bump the driver sees coming)."""
    _, pitch, roll = wheel_ground_attitude(world, world.path, heading, spec)
    tilt_per_metre = np.maximum(np.abs(np.gradient(pitch, path_s)), np.abs(np.gradient(roll, path_s)))
    spacing = max(float(np.median(np.diff(path_s))), 1e-9)
    window = max(1, int(np.ceil(spec.wheelbase / spacing)))
    padded = np.pad(tilt_per_metre, window, mode="edge")
    worst = np.lib.stride_tricks.sliding_window_view(padded, 2 * window + 1).max(axis=1)
    return np.deg2rad(spec.max_tilt_rate_deg) / np.maximum(worst, 1e-9)


