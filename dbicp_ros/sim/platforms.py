"""Platforms that carry the simulated LiDAR: how fast they move and how they rotate.

A `Platform` holds the motion character that `dbicp_ros.sim.trajectory.make_trajectory`
turns into a trajectory. Speeds are m/s, rates deg/s (of the ZYX Euler angles yaw, pitch
and roll of T_world_sensor, REP 103 axes), lengths metres, frequencies Hz. Built in:
"car" (the default road vehicle on a suspension, sensor 1.73 m up as in KITTI),
"handheld" (a walking person: strong, fast rotations, bob and hand shake), "legged" (a
quadruped's gait oscillation, turning on the spot) and "indoor" (a slow planar wheeled
robot). Their figures: docs/architecture.md.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from dbicp_ros.errors import ConfigError


@dataclass(frozen=True)
class Platform:
    """The motion character of one platform kind (see the module docstring).

    Attributes:
        name: key of PLATFORMS.
        speed_range: default (min, max) target speeds, m/s.
        max_speed: highest target speed a caller may ask for, m/s.
        mount_height: sensor height above the ground contact point, metres.
        max_acceleration: longitudinal acceleration limit, m/s^2.
        max_lateral_acceleration: sets the speed limit in turns (v^2 kappa <= this), m/s^2.
        sway_deg: amplitude of the small random pitch and roll oscillation (0.3-2 Hz), deg.
        path_yaw_rate_deg: speed limit in turns so that following the path turns the
            platform at most this fast, deg/s (None: no such limit, the car).
        turn_rate_deg: peak yaw rate of a turn on the spot, deg/s (None: never turns on the
            spot).
        turn_interval_s: (min, max) time walked between two turns on the spot, seconds.
        look_yaw_rate_deg: peak yaw rate of the look-around oscillation, deg/s (0: none).
        look_tilt_rate_deg: (min, max) of the per-sequence peak pitch and roll rate of the
            look-around oscillation, deg/s ((0, 0): none).
        shake_rate_deg: peak rate of the hand shake in each of yaw, pitch and roll, deg/s.
        shake_translation: amplitude of the hand shake along each axis, metres.
        gait_frequency_hz: (min, max) of the per-sequence stride frequency (one cycle of the
            gait, two steps), Hz: the height bobs once per step, pitch and roll rock once
            per stride.
        gait_height: (min, max) amplitude of the height bob at full speed, metres.
        gait_tilt_deg: (min, max) amplitude of the pitch and roll oscillation at full speed,
            degrees.
        tilts_with_ground: pitch and roll follow the ground slope (the hand does not).
        pivot_below_sensor: metres below the sensor about which the platform's attitude
            rotates (None: the ground contact point, mount_height below).
        wander_max: largest amplitude of the sideways wander, metres (None: half the
            world's lane half width, the car's).
        wheelbase: distance between the front and rear axles, metres (the car's; None for
            the others): pitch from the ground follows the two axles' heights.
        track: distance between the left and right wheels, metres (the car's): roll from
            the ground follows the two sides' heights.
        suspension_frequency_hz: natural frequency of the body on its springs, Hz (the
            car's): bumps faster than about 1.4 times it are attenuated.
        suspension_damping: damping ratio of the suspension (the car's).
        max_tilt_rate_deg: the car slows where the ground under its wheels would tilt the
            body faster than this, in pitch or roll, deg/s (a driver slowing for bumps).
    """

    name: str
    speed_range: tuple[float, float]
    max_speed: float
    mount_height: float
    max_acceleration: float
    max_lateral_acceleration: float
    sway_deg: float
    path_yaw_rate_deg: float | None = None
    turn_rate_deg: float | None = None
    turn_interval_s: tuple[float, float] = (8.0, 25.0)
    look_yaw_rate_deg: float = 0.0
    look_tilt_rate_deg: tuple[float, float] = (0.0, 0.0)
    shake_rate_deg: float = 0.0
    shake_translation: float = 0.0
    gait_frequency_hz: tuple[float, float] = (0.0, 0.0)
    gait_height: tuple[float, float] = (0.0, 0.0)
    gait_tilt_deg: tuple[float, float] = (0.0, 0.0)
    tilts_with_ground: bool = True
    pivot_below_sensor: float | None = None
    wander_max: float | None = None
    wheelbase: float | None = None
    track: float | None = None
    suspension_frequency_hz: float | None = None
    suspension_damping: float | None = None
    max_tilt_rate_deg: float | None = None

    def with_rotation_scale(self, scale: float) -> "Platform":
        """This platform with every rotation rate of its own motion times `scale` (> 0): the
        path-following yaw-rate limit, turns on the spot, the look-around yaw and tilt and the
        hand shake (a calmer or a more hurried operator; 1 returns self). The gait's and the
        sway's angles, the speeds and the translations are unchanged. ConfigError otherwise."""
        try:
            value = float(scale)
        except (TypeError, ValueError):
            value = float("nan")
        if isinstance(scale, bool) or not (np.isfinite(value) and value > 0):
            raise ConfigError(f"rotation scale must be a positive number, got {scale!r}")
        scale = value
        if scale == 1.0:
            return self

        def scaled(rate_deg):
            return None if rate_deg is None else rate_deg * scale

        return replace(self, path_yaw_rate_deg=scaled(self.path_yaw_rate_deg),
                       turn_rate_deg=scaled(self.turn_rate_deg),
                       look_yaw_rate_deg=self.look_yaw_rate_deg * scale,
                       look_tilt_rate_deg=(self.look_tilt_rate_deg[0] * scale, self.look_tilt_rate_deg[1] * scale),
                       shake_rate_deg=self.shake_rate_deg * scale)

    def peak_yaw_rate_deg(self) -> float:
        """Bound on |d yaw / dt|, deg/s, from the platform's own motion on a path whose
        sideways wander adds at most 2 deg/s (the walkers'; not a bound for the car)."""
        moving = (self.path_yaw_rate_deg or 0.0) + self.look_yaw_rate_deg + self.shake_rate_deg
        return max(moving, self.turn_rate_deg or 0.0) + 2.0

    def peak_tilt_rate_deg(self) -> float:
        """Bound on |d pitch / dt| and |d roll / dt| on level ground, deg/s (the gait's
        amplitude grows with the speed, hence the 10 % margin on its rate)."""
        gait = 2.0 * np.pi * self.gait_frequency_hz[1] * self.gait_tilt_deg[1]
        return float(self.look_tilt_rate_deg[1] + self.shake_rate_deg + 1.1 * gait
                     + 2.0 * np.pi * 2.0 * self.sway_deg)


PLATFORMS: dict[str, Platform] = {
    "car": Platform(name="car", speed_range=(0.0, 15.0), max_speed=25.0, mount_height=1.73,
                    max_acceleration=2.0, max_lateral_acceleration=3.0, sway_deg=0.3,
                    wheelbase=2.7, track=1.6, suspension_frequency_hz=1.3, suspension_damping=0.35,
                    max_tilt_rate_deg=25.0),
    "handheld": Platform(
        name="handheld", speed_range=(0.5, 1.8), max_speed=1.8, mount_height=1.35,
        max_acceleration=1.0, max_lateral_acceleration=1.0, sway_deg=0.0, path_yaw_rate_deg=30.0,
        look_yaw_rate_deg=50.0, look_tilt_rate_deg=(22.0, 52.0), shake_rate_deg=8.0,
        shake_translation=0.0015, gait_frequency_hz=(0.8, 1.1), gait_height=(0.01, 0.025),
        tilts_with_ground=False, pivot_below_sensor=0.0, wander_max=0.25),
    "legged": Platform(
        name="legged", speed_range=(0.3, 1.5), max_speed=1.5, mount_height=0.65,
        max_acceleration=1.0, max_lateral_acceleration=1.0, sway_deg=0.2, path_yaw_rate_deg=30.0,
        turn_rate_deg=60.0, turn_interval_s=(10.0, 30.0), gait_frequency_hz=(1.5, 2.5),
        gait_height=(0.01, 0.03), gait_tilt_deg=(0.5, 2.0), pivot_below_sensor=0.15,
        wander_max=0.25),
    "indoor": Platform(
        name="indoor", speed_range=(0.2, 1.2), max_speed=1.2, mount_height=0.45,
        max_acceleration=0.7, max_lateral_acceleration=0.8, sway_deg=0.05, path_yaw_rate_deg=30.0,
        turn_rate_deg=45.0, turn_interval_s=(15.0, 40.0), wander_max=0.1),
}
"""The built-in platforms by name."""

PLATFORM_KINDS = tuple(PLATFORMS)


def get_platform(name: str | Platform) -> Platform:
    """The platform `name` (a key of PLATFORMS, or a Platform, returned as is); ConfigError
    naming the known ones otherwise."""
    if isinstance(name, Platform):
        return name
    try:
        return PLATFORMS[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown platform {name!r}; known: {', '.join(PLATFORMS)}") from None

PLATFORM_FOR_WORLD: dict[str, str] = {
    "corridor": "car", "plain": "car", "street": "car", "forest": "legged", "indoor": "indoor",
    "stairwell": "handheld", "garage": "car", "campus": "handheld", "construction": "legged"}
"""A platform each world kind suits (what the benchmarks and tests drive through it)."""
