"""Spinning LiDAR models: beam layout, sweep timing and measurement effects.

Sensor frame (REP 103): x forward, y left, z up, origin at the optical centre. A beam's
elevation is its angle above the x-y plane (positive up); azimuth is measured from +x
towards +y. The head spins clockwise seen from above (azimuth decreasing), as Velodyne
and Ouster heads do. A sweep lasts `sweep_period` seconds and is centred on the scan's
reference time: the rear-facing column (azimuth +pi) fires first, at -sweep_period / 2,
the forward-facing column (azimuth 0) at the reference time, as in KITTI, where the
scan is stamped when the head faces forward.

Beam layouts (degrees, positive up):

- HDL-64E (KITTI): upper block of 32 lasers from +2.0 to -8.33 at 1/3 deg, lower block of
  32 lasers from -8.87 to -24.87 at about 0.52 deg. This is an approximation of the
  per-unit calibration (Velodyne states +2 to -24.8 deg, 1/3 deg and 1/2 deg spacing).
- HDL-32E (nuScenes): 32 lasers from -30.67 to +10.67 at 4/3 deg (user manual table).
- VLP-16: 16 lasers from -15 to +15 at 2 deg (datasheet).
- OS1-64: 64 lasers uniform over +-22.5 deg (Ouster OS1 rev6 45 deg field of view).

Measurement effects of the built-in models (1 sigma): range noise 2-3 cm (datasheets: HDL-64E
< 2 cm, HDL-32E +-2 cm, VLP-16 +-3 cm, OS1 1.5-5 cm; 3 cm for the HDL-64E, as KITTI's scans
are noisier than the datasheet), beam jitter 0.01 deg, per-laser calibration residuals of
0.05 deg (Ouster 0.03 deg) in elevation and 1 cm in range, fixed per unit, random dropout
3-6 % and up to 30 % more at maximum range. With these, the HDL-64E street under the paper's
protocol gives ICP errors close to those reported for KITTI (see the project notes).

Horizontal resolutions are those at 10 Hz: HDL-64E 2083 columns (0.173 deg, about 120k
returns in a street), HDL-32E 1084 (0.33 deg), VLP-16 1800 (0.2 deg), OS1-64 1024
(0.35 deg).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from dbicp_ros.errors import ConfigError


@dataclass(frozen=True)
class LidarSensor:
    """A spinning multi-beam LiDAR and its measurement effects.

    Attributes:
        name: short identifier (a key of `SENSORS`).
        elevations_deg: per-beam elevation angle in degrees, positive up; beam index is
            the ring number.
        azimuth_steps: firing columns per revolution (horizontal resolution
            360 / azimuth_steps degrees).
        min_range, max_range: valid range of a return, metres; rays hitting nothing
            within max_range give no point.
        range_noise_std: standard deviation of the Gaussian range noise, metres.
        beam_jitter_std_deg: standard deviation of the Gaussian jitter, degrees, applied
            independently to each ray's elevation and azimuth (firing timing and encoder
            noise); the reported point keeps the nominal direction of the beam, so jitter
            moves the point off the true surface, as it does in a real sensor.
        elevation_bias_deg: systematic error, degrees, of every beam's true elevation over
            the elevation the sensor reports (an intrinsic calibration error: the scan
            bends into a shallow cone; KITTI's HDL-64E scans carry about 0.22 deg, found by
            Deschaud, IMLS-SLAM, ICRA 2018). Positive: beams fire higher than reported.
        beam_elevation_error_std_deg: std, degrees, of the per-laser error of the unit's
            calibration table: each laser fires `error` higher than its table elevation,
            fixed for the unit (drawn from `calibration_seed`).
        beam_range_offset_std: std, metres, of the per-laser range offset left by the
            calibration (the residual of Velodyne's distCorrection), fixed for the unit.
        calibration_seed: which unit: seeds the per-laser errors above.
        dropout_prob: probability that a return is lost regardless of range.
        range_dropout_prob: extra loss probability at max_range, growing as
            (range / max_range)^2 (weak far returns).
        sweep_period: duration of one revolution, seconds (10 Hz -> 0.1).
        frame_id: the frame of the scan's points, used as header.frame_id.
    """

    name: str
    elevations_deg: tuple[float, ...]
    azimuth_steps: int
    min_range: float
    max_range: float
    range_noise_std: float = 0.02
    beam_jitter_std_deg: float = 0.0
    elevation_bias_deg: float = 0.0
    beam_elevation_error_std_deg: float = 0.0
    beam_range_offset_std: float = 0.0
    calibration_seed: int = 0
    dropout_prob: float = 0.0
    range_dropout_prob: float = 0.0
    sweep_period: float = 0.1
    frame_id: str = "velodyne"

    def __post_init__(self) -> None:
        elevations = np.asarray(self.elevations_deg, dtype=float)
        if elevations.ndim != 1 or elevations.size == 0:
            raise ConfigError(f"sensor {self.name!r}: elevations_deg must be a non-empty list")
        if np.any(np.abs(elevations) >= 90.0):
            raise ConfigError(f"sensor {self.name!r}: elevations must lie in (-90, 90) degrees")
        if int(self.azimuth_steps) < 1:
            raise ConfigError(f"sensor {self.name!r}: azimuth_steps must be >= 1")
        if not 0.0 <= self.min_range < self.max_range:
            raise ConfigError(
                f"sensor {self.name!r}: need 0 <= min_range < max_range, got "
                f"{self.min_range}, {self.max_range}")
        for field in ("range_noise_std", "beam_jitter_std_deg", "sweep_period",
                      "beam_elevation_error_std_deg", "beam_range_offset_std"):
            if getattr(self, field) < 0.0:
                raise ConfigError(f"sensor {self.name!r}: {field} must be >= 0")
        for field in ("dropout_prob", "range_dropout_prob"):
            if not 0.0 <= getattr(self, field) <= 1.0:
                raise ConfigError(f"sensor {self.name!r}: {field} must lie in [0, 1]")
        object.__setattr__(self, "elevations_deg", tuple(float(e) for e in elevations))
        object.__setattr__(self, "azimuth_steps", int(self.azimuth_steps))

    @property
    def num_beams(self) -> int:
        """Number of lasers (rings)."""
        return len(self.elevations_deg)

    @property
    def num_rays(self) -> int:
        """Rays fired per revolution (beams x columns)."""
        return self.num_beams * self.azimuth_steps

    def elevations(self) -> np.ndarray:
        """Beam elevations in radians, (num_beams,)."""
        return np.deg2rad(np.asarray(self.elevations_deg))

    def column_azimuths(self) -> np.ndarray:
        """Azimuth of each firing column in radians, (azimuth_steps,), in firing order:
        from +pi (rear) decreasing through 0 (forward) towards -pi."""
        step = 2.0 * np.pi / self.azimuth_steps
        return np.pi - step * (np.arange(self.azimuth_steps) + 0.5)

    def column_times(self) -> np.ndarray:
        """Firing time of each column relative to the scan's reference time, seconds,
        (azimuth_steps,), spanning [-sweep_period / 2, +sweep_period / 2]; the column at
        azimuth 0 fires at 0."""
        return -self.column_azimuths() / (2.0 * np.pi) * self.sweep_period

    def beam_errors(self) -> tuple[np.ndarray, np.ndarray]:
        """This unit's fixed per-laser errors: (true minus table elevation, radians,
        including `elevation_bias_deg`; range offset, metres), each (num_beams,)."""
        rng = np.random.default_rng([int(self.calibration_seed), self.num_beams])
        elevation_error = self.beam_elevation_error_std_deg * rng.standard_normal(self.num_beams)
        range_offset = self.beam_range_offset_std * rng.standard_normal(self.num_beams)
        return np.deg2rad(self.elevation_bias_deg + elevation_error), range_offset

    def replace(self, **changes) -> "LidarSensor":
        """A copy with some attributes changed (e.g. `sensor.replace(range_noise_std=0)`)."""
        return dataclasses.replace(self, **changes)

    def noiseless(self) -> "LidarSensor":
        """The same beam layout with every random and systematic effect switched off."""
        return self.replace(range_noise_std=0.0, beam_jitter_std_deg=0.0, elevation_bias_deg=0.0,
                            beam_elevation_error_std_deg=0.0, beam_range_offset_std=0.0,
                            dropout_prob=0.0, range_dropout_prob=0.0)


def _hdl64_elevations() -> tuple[float, ...]:
    upper = 2.0 - np.arange(32) / 3.0
    lower = np.linspace(-8.87, -24.87, 32)
    return tuple(np.concatenate([upper, lower]))


SENSORS: dict[str, LidarSensor] = {
    "hdl64": LidarSensor(
        name="hdl64", elevations_deg=_hdl64_elevations(), azimuth_steps=2083,
        min_range=2.5, max_range=120.0, range_noise_std=0.03, beam_jitter_std_deg=0.01,
        beam_elevation_error_std_deg=0.05, beam_range_offset_std=0.01,
        dropout_prob=0.06, range_dropout_prob=0.3, frame_id="velodyne"),
    "hdl32": LidarSensor(
        name="hdl32", elevations_deg=tuple(np.linspace(-30.67, 10.67, 32)), azimuth_steps=1084,
        min_range=1.0, max_range=100.0, range_noise_std=0.02, beam_jitter_std_deg=0.01,
        beam_elevation_error_std_deg=0.05, beam_range_offset_std=0.01,
        dropout_prob=0.04, range_dropout_prob=0.3, frame_id="lidar_top"),
    "vlp16": LidarSensor(
        name="vlp16", elevations_deg=tuple(np.linspace(-15.0, 15.0, 16)), azimuth_steps=1800,
        min_range=0.5, max_range=100.0, range_noise_std=0.03, beam_jitter_std_deg=0.01,
        beam_elevation_error_std_deg=0.05, beam_range_offset_std=0.01,
        dropout_prob=0.03, range_dropout_prob=0.3, frame_id="velodyne"),
    "os1_64": LidarSensor(
        name="os1_64", elevations_deg=tuple(np.linspace(-22.5, 22.5, 64)), azimuth_steps=1024,
        min_range=0.3, max_range=120.0, range_noise_std=0.03, beam_jitter_std_deg=0.01,
        beam_elevation_error_std_deg=0.03, beam_range_offset_std=0.01,
        dropout_prob=0.03, range_dropout_prob=0.3, frame_id="os_sensor"),
}
"""The built-in sensor models by name; copy one with `.replace(...)` to change effects."""


def get_sensor(name: str) -> LidarSensor:
    """The built-in sensor `name`; ValueError naming the known ones otherwise."""
    try:
        return SENSORS[name]
    except KeyError:
        raise ConfigError(f"unknown sensor {name!r}; known: {', '.join(SENSORS)}") from None
