"""The motion of the walking and slow platforms (handheld, legged, indoor) along a world's
path; `dbicp_ros.sim.trajectory.make_trajectory` calls it for every platform but the car.

Like the car, the platform follows the path with a random speed profile and a smooth
sideways wander on the fine grid of dbicp_ros.sim.motion; on top of that it slows for turns
and slopes, may stop to turn on the spot, and oscillates (look-around, hand shake, gait bob
and rock, sway), tilting with the ground only if the platform does
(dbicp_ros.sim.platforms holds the numbers; the rules are in docs/architecture.md).

Rates are those of the ZYX Euler angles (yaw, pitch, roll) of T_world_sensor, rad/s inside,
deg/s in the platform table; positions metres, world frame "map".
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from dbicp_ros.sim.platforms import Platform
from dbicp_ros.sim.motion import (Trajectory, check_fits_path, fine_grid_and_path, oscillation, sideways_wander,
                                  speed_limit, trajectory_from_fine_grid)
from dbicp_ros.sim.world import World

_FULL_TURN_PROBABILITY = 0.2
_TURN_ANGLE_DEG = (60.0, 180.0)


def platform_trajectory(world: World, num_scans: int, rng: np.random.Generator, spec: Platform, *,
                        rate: float, speed_range: tuple[float, float], mount_height: float,
                        start_time: float, max_acceleration: float,
                        max_lateral_acceleration: float, sway_deg: float) -> Trajectory:
    """The trajectory of platform `spec` (arguments checked by make_trajectory)."""
    lo, hi = speed_range
    dt, t0, times, path_s, heading, curvature = fine_grid_and_path(world, num_scans, rate, start_time)
    elevation = world.path_elevation(path_s)
    climb = np.gradient(elevation, path_s)
    yaw_rate_limit = np.deg2rad(spec.path_yaw_rate_deg) if spec.path_yaw_rate_deg else np.inf
    cap = np.minimum(hi / np.sqrt(1.0 + climb ** 2), yaw_rate_limit / np.maximum(np.abs(curvature), 1e-9))
    v_allowed = speed_limit(path_s, curvature, hi, max_lateral_acceleration, max_acceleration, cap=cap)

    duration = times[-1] - t0
    target_times = np.cumsum(rng.uniform(2.0, 6.0, size=int(duration / 2.0) + 2)) + t0
    targets = rng.uniform(lo, hi, size=len(target_times) + 1)
    turns = _draw_turns(rng, spec, duration)
    level = np.abs(climb) < 0.05  # where a turn on the spot may start (not on the stairs)
    speed, s, turn_windows = _speed_profile(times, targets, target_times, turns, path_s, v_allowed, level,
                                            lo, hi, max_acceleration, rng)
    check_fits_path(s, path_s, world)

    # Position on the path plus a smooth sideways wander.
    amplitude = world.lane_half_width / 2.0
    if spec.wander_max is not None:
        amplitude = min(amplitude, spec.wander_max / 2.0)
    xy, path_heading, d_offset = sideways_wander(rng, s, path_s, world.path, heading, amplitude)

    yaw = path_heading + np.arctan(d_offset) + _turn_offsets(times, turn_windows)
    pitch = np.zeros(len(times))
    roll = np.zeros(len(times))
    height = np.zeros(len(times))
    shake = np.zeros((len(times), 3))
    if spec.tilts_with_ground:
        gx, gy = world.terrain.gradient(xy[:, 0], xy[:, 1])
        slope_forward = gx * np.cos(yaw) + gy * np.sin(yaw)
        slope_left = -gx * np.sin(yaw) + gy * np.cos(yaw)
        # The path's climb tilts the body over a body length (about 0.5 m of path).
        path_climb = gaussian_filter1d(climb, 0.5 / max(np.median(np.diff(path_s)), 1e-3), mode="nearest")
        slope_forward = slope_forward + np.interp(s, path_s, path_climb) * np.cos(yaw - path_heading)
        pitch += -np.arctan(slope_forward)
        roll += np.arctan(slope_left)
    sway = np.deg2rad(sway_deg)
    pitch += sway * oscillation(rng, times)
    roll += sway * oscillation(rng, times)
    if spec.look_yaw_rate_deg > 0:
        yaw = yaw + _bounded_oscillation(rng, times, np.deg2rad(spec.look_yaw_rate_deg), (0.15, 0.6))
    if spec.look_tilt_rate_deg[1] > 0:
        tilt_rate = np.deg2rad(rng.uniform(*spec.look_tilt_rate_deg))
        pitch += np.deg2rad(rng.uniform(-10.0, 5.0)) + _bounded_oscillation(rng, times, tilt_rate, (0.3, 1.2))
        roll += _bounded_oscillation(rng, times, tilt_rate, (0.3, 1.2))
    if spec.shake_rate_deg > 0:
        shake_rate = np.deg2rad(spec.shake_rate_deg)
        yaw = yaw + _bounded_oscillation(rng, times, shake_rate, (4.0, 9.0))
        pitch += _bounded_oscillation(rng, times, shake_rate, (4.0, 9.0))
        roll += _bounded_oscillation(rng, times, shake_rate, (4.0, 9.0))
        for axis in range(3):
            shake[:, axis] = spec.shake_translation * _oscillation_in(rng, times, (4.0, 9.0))
    if spec.gait_frequency_hz[1] > 0:
        frequency = rng.uniform(*spec.gait_frequency_hz)
        phase = 2.0 * np.pi * frequency * times + rng.uniform(0.0, 2.0 * np.pi)
        effort = 0.3 + 0.7 * np.clip(speed / max(hi, 1e-9), 0.0, 1.0)
        height += effort * rng.uniform(*spec.gait_height) * np.sin(2.0 * phase)  # once per step
        if spec.gait_tilt_deg[1] > 0:
            tilt = np.deg2rad(rng.uniform(*spec.gait_tilt_deg, size=2))
            pitch += effort * tilt[0] * np.sin(phase + rng.uniform(0.0, 2.0 * np.pi))  # once per stride
            roll += effort * tilt[1] * np.sin(phase + rng.uniform(0.0, 2.0 * np.pi))

    rotation = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll]))
    ground = world.terrain.height(xy[:, 0], xy[:, 1]) + world.path_elevation(s)
    pivot = mount_height if spec.pivot_below_sensor is None else min(spec.pivot_below_sensor, mount_height)
    positions = (np.column_stack([xy, ground + mount_height - pivot + height])
                 + rotation.apply([0.0, 0.0, pivot]) + shake)
    return trajectory_from_fine_grid(start_time, num_scans, rate, times, speed, positions, rotation)


def _draw_turns(rng, spec: Platform, duration: float) -> list[tuple[float, float, float]]:
    """Pre-drawn turns on the spot: (walk time before it s, yaw angle rad, duration s)."""
    if not spec.turn_rate_deg:
        return []
    rate = np.deg2rad(spec.turn_rate_deg)
    count = int(duration / spec.turn_interval_s[0]) + 2
    walks = rng.uniform(*spec.turn_interval_s, size=count)
    full = rng.random(count) < _FULL_TURN_PROBABILITY
    angles = np.deg2rad(rng.uniform(*_TURN_ANGLE_DEG, size=count)) * rng.choice([-1.0, 1.0], size=count)
    turns = []
    for walk, is_full, angle in zip(walks, full, angles):
        if is_full:
            # offset 2 pi (u - sin(2 pi u) / 2 pi): peak rate 4 pi / D.
            turns.append((float(walk), float(np.sign(angle) * 2.0 * np.pi), 4.0 * np.pi / rate))
        else:
            # offset angle sin^2(pi u): peak rate pi |angle| / D.
            turns.append((float(walk), float(angle), np.pi * abs(angle) / rate))
    return turns


def _speed_profile(times, targets, target_times, turns, path_s, v_allowed, level, lo, hi, acceleration, rng):
    """Speed (M,), arc length (M,) and the turn windows [(start s, duration s, angle rad,
    full turn?)] of the platform: it walks towards the target speeds within the path's speed
    limit, and before each turn on the spot brakes at `acceleration` to a stand; a turn
    falling due where the path is not `level` (K,) waits for level ground."""
    dt = times[1] - times[0]
    speed = np.empty(len(times))
    s = np.empty(len(times))
    speed[0] = min(rng.uniform(lo, hi), np.interp(0.0, path_s, v_allowed))
    s[0] = 0.0
    windows = []
    turn_index = 0
    next_turn = times[0] + turns[0][0] if turns else np.inf
    state, turn_end = "walk", -np.inf
    for k in range(1, len(times)):
        t = times[k]
        if state == "turn" and t >= turn_end:
            state = "walk"
            next_turn = t + turns[turn_index][0] if turn_index < len(turns) else np.inf
        if state == "walk" and t >= next_turn and level[min(np.searchsorted(path_s, s[k - 1]), len(level) - 1)]:
            state = "stop"
        limit = np.interp(s[k - 1], path_s, v_allowed)
        if state == "walk":
            target = targets[np.searchsorted(target_times, t)]
            dv = np.clip((target - speed[k - 1]) / 1.5, -acceleration, acceleration) * dt
        else:
            dv = -acceleration * dt
        speed[k] = max(0.0, min(speed[k - 1] + dv, limit))
        s[k] = s[k - 1] + 0.5 * (speed[k] + speed[k - 1]) * dt
        if state == "stop" and speed[k] == 0.0:
            _, angle, duration = turns[turn_index]
            windows.append((t, duration, angle, abs(abs(angle) - 2.0 * np.pi) < 1e-12))
            turn_index += 1
            state, turn_end = "turn", t + duration
    return speed, s, windows


def _turn_offsets(times, windows) -> np.ndarray:
    """Yaw offset (M,) rad of the turns on the spot: sin^2 out-and-back or a smooth full
    turn, each with zero rate at both ends."""
    offset = np.zeros(len(times))
    for start, duration, angle, full in windows:
        u = np.clip((times - start) / duration, 0.0, 1.0)
        if full:
            offset += angle * (u - np.sin(2.0 * np.pi * u) / (2.0 * np.pi))
        else:
            offset += angle * np.sin(np.pi * u) ** 2
    return offset


def _bounded_oscillation(rng, times, peak_rate: float, frequency_range, count: int = 3) -> np.ndarray:
    """Sum of `count` sinusoids (frequencies uniform in frequency_range, Hz) scaled so that
    its largest rate over `times` is `peak_rate` (per s): the rate reaches the cap once in
    the sequence; over a short span where the sinusoids' rates cancel, the amplitude is kept
    within twice that of the sum of their peak rates."""
    frequencies = rng.uniform(*frequency_range, size=count)
    weights = rng.uniform(0.2, 1.0, size=count)
    phases = rng.uniform(0.0, 2.0 * np.pi, size=count)
    omega = 2.0 * np.pi * frequencies
    signal = sum(w * np.sin(o * times + p) for w, o, p in zip(weights, omega, phases))
    rate = sum(w * o * np.cos(o * times + p) for w, o, p in zip(weights, omega, phases))
    return peak_rate / max(np.abs(rate).max(), 0.5 * np.sum(weights * omega)) * signal


def _oscillation_in(rng, times, frequency_range) -> np.ndarray:
    """Sum of three sinusoids of frequencies in frequency_range (Hz), unit total amplitude."""
    frequencies = rng.uniform(*frequency_range, size=3)
    weights = rng.uniform(0.2, 1.0, size=3)
    phases = rng.uniform(0.0, 2.0 * np.pi, size=3)
    return sum(w * np.sin(2 * np.pi * f * times + p) for w, f, p in zip(weights, frequencies, phases)) / weights.sum()
