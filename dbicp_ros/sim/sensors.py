"""LiDAR models: beam layout or scan pattern, sweep timing and measurement effects.

One model (`LidarSensor`) covers spinning heads (Velodyne, Ouster, Hesai: a fixed grid of
columns and lasers) and non-repetitive Livox-class scanners (a rosette or spiral pattern
whose phase follows the absolute time); the ray caster asks it for the direction and
firing time of every ray (`firing_pattern`). Sensor frame REP 103 (x forward, y left,
z up); a spinning head turns clockwise seen from above, and a sweep is centred on the
scan's stamp with the forward column firing at it, as in KITTI. `randomised_sensor` and
`randomised_layout` draw measurement effects and layouts for training data. Layouts,
noise figures and patterns of the built-in models: docs/architecture.md.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from dbicp_ros.errors import ConfigError


@dataclass(frozen=True)
class RosettePattern:
    """The non-repetitive scan of a Risley-prism head (Livox Avia, Mid-70 class), facing +x.

    Two prisms turning at `prism_hz` (revolutions per second, opposite signs: opposite
    directions) each deflect the beam by half the field of view, so the deflection is the
    sum of two rotating vectors, a rosette through the centre:

        u(t) = (cos(2 pi f1 t) + cos(2 pi f2 t)) / 2,  v(t) = (sin(2 pi f1 t) + sin(2 pi f2 t)) / 2

    (|u, v| <= 1), and laser b points at azimuth `half_width_deg * u(t) + azimuth_offsets_deg[b]`,
    elevation `half_height_deg * v(t) + LidarSensor.elevations_deg[b]` (degrees; the lasers
    share the prisms and sit side by side). t is the absolute time in seconds, so the curve
    goes on from one sweep to the next; with an irrational ratio f1 / f2 it never closes.

    Attributes:
        half_width_deg: half the azimuth span of one laser's rosette, degrees.
        half_height_deg: half its elevation span, degrees.
        prism_hz: (f1, f2), revolutions per second of the two prisms.
        azimuth_offsets_deg: per-laser azimuth offset, degrees (len = number of lasers).
    """

    half_width_deg: float
    half_height_deg: float
    prism_hz: tuple[float, float]
    azimuth_offsets_deg: tuple[float, ...]
    kind: str = dataclasses.field(default="rosette", init=False)

    def deflection(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(azimuth, elevation) of the pattern's centre line at absolute `times` (K,)
        seconds, radians, before the lasers' offsets."""
        f1, f2 = self.prism_hz
        phase1, phase2 = 2.0 * np.pi * f1 * times, 2.0 * np.pi * f2 * times
        u = 0.5 * (np.cos(phase1) + np.cos(phase2))
        v = 0.5 * (np.sin(phase1) + np.sin(phase2))
        return np.deg2rad(self.half_width_deg) * u, np.deg2rad(self.half_height_deg) * v

    def check(self, sensor_name: str) -> None:
        if not (self.half_width_deg > 0 and self.half_height_deg > 0):
            raise ConfigError(f"sensor {sensor_name!r}: the rosette's half width and height must be > 0")
        if len(self.prism_hz) != 2 or not all(np.isfinite(self.prism_hz)):
            raise ConfigError(f"sensor {sensor_name!r}: prism_hz must be two finite numbers")


@dataclass(frozen=True)
class SpiralPattern:
    """The non-repetitive 360-degree scan of a Livox Mid-360-class head: the head turns at
    `spin_hz` revolutions per second (counter-clockwise seen from above, azimuth increasing)
    while the elevation weaves between `centre_deg - half_span_deg` and `centre_deg +
    half_span_deg` as the mean of two sines of incommensurate frequencies `weave_hz`:

        azimuth(t) = 2 pi spin_hz t,  elevation(t) = centre + half_span (sin(2 pi w1 t) + sin(2 pi w2 t)) / 2

    and laser b adds its offsets (azimuth `azimuth_offsets_deg[b]`, elevation
    `LidarSensor.elevations_deg[b]`). t is the absolute time, seconds: the weave goes on from
    one sweep to the next, and the spin is not tied to the frame rate, so a point's azimuth
    does not give its time.

    Attributes:
        centre_deg, half_span_deg: the elevation band, degrees.
        spin_hz: revolutions per second of the head.
        weave_hz: (w1, w2), Hz, of the elevation weave.
        azimuth_offsets_deg: per-laser azimuth offset, degrees (len = number of lasers).
    """

    centre_deg: float
    half_span_deg: float
    spin_hz: float
    weave_hz: tuple[float, float]
    azimuth_offsets_deg: tuple[float, ...]
    kind: str = dataclasses.field(default="spiral", init=False)

    def deflection(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(azimuth, elevation) of the pattern's centre line at absolute `times` (K,)
        seconds, radians, before the lasers' offsets (azimuth wrapped to (-pi, pi])."""
        w1, w2 = self.weave_hz
        turns = self.spin_hz * times
        azimuth = 2.0 * np.pi * (turns - np.round(turns))
        weave = 0.5 * (np.sin(2.0 * np.pi * w1 * times) + np.sin(2.0 * np.pi * w2 * times))
        return azimuth, np.deg2rad(self.centre_deg + self.half_span_deg * weave)

    def check(self, sensor_name: str) -> None:
        if not (self.half_span_deg > 0 and np.isfinite(self.spin_hz) and self.spin_hz != 0):
            raise ConfigError(f"sensor {sensor_name!r}: the spiral needs half_span_deg > 0 and a non-zero spin_hz")
        if len(self.weave_hz) != 2 or not all(np.isfinite(self.weave_hz)):
            raise ConfigError(f"sensor {sensor_name!r}: weave_hz must be two finite numbers")


SCAN_PATTERN_SPINNING = "spinning"


@dataclass(frozen=True)
class LidarSensor:
    """A multi-beam LiDAR, spinning or with a non-repetitive pattern (module docstring), and
    its measurement effects.

    Attributes:
        name: short identifier (a key of `SENSORS`).
        elevations_deg: per-beam elevation angle in degrees, positive up; beam index is
            the ring number. With a `pattern`: each laser's elevation offset from the
            pattern's centre line.
        azimuth_steps: firing columns per revolution (horizontal resolution
            360 / azimuth_steps degrees); with a `pattern`: firings per sweep (each fires
            every laser once).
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
        low_intensity_dropout_prob: extra loss probability of a return whose intensity
            (reflectivity x |cos incidence|, in [0, 1]) is 0, falling linearly to 0 at
            `low_intensity`: dark, absorbing or grazing surfaces lose returns first.
        low_intensity: the intensity, in [0, 1], above which intensity costs no returns.
        mixed_pixel_prob: probability that a return is a mixed pixel or an early return
            (beam split by an edge, foliage, dust): its range is drawn uniformly between
            min_range and the true range. The heavy tail of real range errors.
        fixed_columns: the column count does not depend on the rate (Ouster's 1024x10 and
            1024x20 modes); False: a fixed firing rate, so twice the rate gives half the
            columns (Velodyne, Hesai, Livox). See `at_rate`.
        pattern: None for a spinning head (the grid above); a RosettePattern or
            SpiralPattern for a non-repetitive scanner, whose lasers fire together
            `azimuth_steps` times per sweep at a fixed rate along the pattern.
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
    low_intensity_dropout_prob: float = 0.0
    low_intensity: float = 0.05
    mixed_pixel_prob: float = 0.0
    fixed_columns: bool = False
    pattern: RosettePattern | SpiralPattern | None = None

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
        for field in ("dropout_prob", "range_dropout_prob", "low_intensity_dropout_prob",
                      "low_intensity", "mixed_pixel_prob"):
            if not 0.0 <= getattr(self, field) <= 1.0:
                raise ConfigError(f"sensor {self.name!r}: {field} must lie in [0, 1]")
        object.__setattr__(self, "elevations_deg", tuple(float(e) for e in elevations))
        object.__setattr__(self, "azimuth_steps", int(self.azimuth_steps))
        if self.pattern is not None:
            if not isinstance(self.pattern, (RosettePattern, SpiralPattern)):
                raise ConfigError(f"sensor {self.name!r}: pattern must be a RosettePattern, a "
                                  f"SpiralPattern or None, got {type(self.pattern).__name__}")
            self.pattern.check(self.name)
            if len(self.pattern.azimuth_offsets_deg) != elevations.size:
                raise ConfigError(f"sensor {self.name!r}: the pattern gives {len(self.pattern.azimuth_offsets_deg)} "
                                  f"azimuth offsets for {elevations.size} lasers")

    @property
    def spinning(self) -> bool:
        """True for a spinning head (a point's azimuth gives its firing time), False for a
        non-repetitive pattern."""
        return self.pattern is None

    @property
    def scan_pattern(self) -> str:
        """"spinning", or the kind of the non-repetitive pattern ("rosette", "spiral")."""
        return SCAN_PATTERN_SPINNING if self.pattern is None else self.pattern.kind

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
        from +pi (rear) decreasing through 0 (forward) towards -pi (spinning heads)."""
        step = 2.0 * np.pi / self.azimuth_steps
        return np.pi - step * (np.arange(self.azimuth_steps) + 0.5)

    def column_times(self) -> np.ndarray:
        """Firing time of each column relative to the scan's reference time, seconds,
        (azimuth_steps,), spanning [-sweep_period / 2, +sweep_period / 2], evenly spaced
        (`-sweep_period / 2 + (k + 1/2) sweep_period / azimuth_steps`); for a spinning head
        the column at azimuth 0 fires at 0."""
        return -self.column_azimuths() / (2.0 * np.pi) * self.sweep_period

    def firing_pattern(self, stamp: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The nominal rays of the sweep referenced at `stamp` (absolute, seconds), in firing
        order: (elevation, azimuth) radians and firing time in seconds relative to `stamp`,
        each (C, B) = (azimuth_steps firings, num_beams lasers). A spinning head's grid does
        not depend on `stamp`; a pattern's rays are those at the absolute times
        `stamp + time`. Calibration errors and jitter are not included (the ray caster adds
        them)."""
        shape = (self.azimuth_steps, self.num_beams)
        times = np.broadcast_to(self.column_times()[:, None], shape)
        if self.pattern is None:
            return (np.broadcast_to(self.elevations()[None, :], shape),
                    np.broadcast_to(self.column_azimuths()[:, None], shape), times)
        elevation, azimuth = self.pattern_angles(float(stamp) + self.column_times())
        return elevation, azimuth, times

    def pattern_angles(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(elevation, azimuth), radians, (K, num_beams), of every laser of a non-repetitive
        pattern fired at the absolute `times` (K,) seconds (azimuth wrapped to (-pi, pi])."""
        if self.pattern is None:
            raise ConfigError(f"sensor {self.name!r} spins: its rays are a fixed grid, not a pattern")
        azimuth, elevation = self.pattern.deflection(np.asarray(times, dtype=np.float64).reshape(-1))
        azimuth = azimuth[:, None] + np.deg2rad(np.asarray(self.pattern.azimuth_offsets_deg))[None, :]
        azimuth = np.angle(np.exp(1j * azimuth))
        return elevation[:, None] + self.elevations()[None, :], azimuth

    def beam_errors(self) -> tuple[np.ndarray, np.ndarray]:
        """This unit's fixed per-laser errors: (true minus table elevation, radians,
        including `elevation_bias_deg`; range offset, metres), each (num_beams,)."""
        rng = np.random.default_rng([int(self.calibration_seed), self.num_beams])
        elevation_error = self.beam_elevation_error_std_deg * rng.standard_normal(self.num_beams)
        range_offset = self.beam_range_offset_std * rng.standard_normal(self.num_beams)
        return np.deg2rad(self.elevation_bias_deg + elevation_error), range_offset

    def at_rate(self, rate: float) -> "LidarSensor":
        """This sensor at `rate` Hz (sweeps per second): sweep_period 1 / rate and, unless
        `fixed_columns`, the columns (a pattern's firings) scaled by 0.1 s / sweep_period
        (the built-in counts are those at 10 Hz); at 10 Hz the sensor itself."""
        if not (np.isfinite(rate) and rate > 0):
            raise ConfigError(f"sensor {self.name!r}: rate must be positive (Hz), got {rate}")
        period = 1.0 / float(rate)
        columns = self.azimuth_steps
        if not self.fixed_columns and abs(period - 0.1) > 1e-12:
            columns = max(1, int(round(self.azimuth_steps * period / 0.1)))
        return self.replace(sweep_period=period, azimuth_steps=columns)

    def replace(self, **changes) -> "LidarSensor":
        """A copy with some attributes changed (e.g. `sensor.replace(range_noise_std=0)`)."""
        return dataclasses.replace(self, **changes)

    def noiseless(self) -> "LidarSensor":
        """The same beam layout with every random and systematic effect switched off."""
        return self.replace(range_noise_std=0.0, beam_jitter_std_deg=0.0, elevation_bias_deg=0.0,
                            beam_elevation_error_std_deg=0.0, beam_range_offset_std=0.0,
                            dropout_prob=0.0, range_dropout_prob=0.0,
                            low_intensity_dropout_prob=0.0, mixed_pixel_prob=0.0)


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


def _vlp32c_elevations() -> tuple[float, ...]:
    # VLP-32C: 32 lasers from -25 to +15 deg, densest (1/3 deg) around the horizon
    # (approximation of the user manual's table).
    return (-25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0, -3.667,
            -3.333, -3.0, -2.667, -2.333, -2.0, -1.667, -1.333, -1.0, -0.667, -0.333, 0.0,
            0.333, 0.667, 1.0, 1.333, 1.667, 2.333, 3.333, 4.667, 7.0, 10.333, 15.0)


def _pandar64_elevations() -> tuple[float, ...]:
    # Hesai Pandar64 layout: 64 lasers from -25 to +15 deg, 0.167 deg around the horizon
    # (an approximation of the datasheet's channel table: 6 sparse upper, 48 dense, 10
    # sparse lower lasers).
    upper = (15.0, 11.0, 8.0, 5.0, 3.0, 2.0)
    dense = tuple(1.833 - 0.167 * np.arange(48))
    lower = (-7.0, -8.0, -9.0, -10.0, -11.0, -12.0, -13.0, -14.0, -19.0, -25.0)
    return upper + dense + lower


def _ouster(family: str, beams: int, half_fov_deg: float, min_range: float, max_range: float,
            range_noise_std: float) -> LidarSensor:
    return LidarSensor(
        name=f"{family}_{beams}", elevations_deg=tuple(np.linspace(-half_fov_deg, half_fov_deg, beams)),
        azimuth_steps=1024, min_range=min_range, max_range=max_range, range_noise_std=range_noise_std,
        beam_jitter_std_deg=0.01, beam_elevation_error_std_deg=0.03, beam_range_offset_std=0.01,
        dropout_prob=0.03, range_dropout_prob=0.3, frame_id="os_sensor", fixed_columns=True)


# The Ouster families (uniform beam spacing, 1024 columns in the 1024x10 and 1024x20 modes):
# OS0 +-45 deg (short range), OS1 +-22.5 deg, OS2 +-11.25 deg (long range), 32 / 64 / 128
# beams. Ranges and precision rounded from the datasheets (OS0 about 50 m, OS1 120 m, OS2
# 200 m at the reflectivities a scene has; 2-4 cm precision). The os1_64 defined above keeps its own figures.
for _family, _half_fov, _min_range, _max_range, _noise in (
        ("os0", 45.0, 0.3, 50.0, 0.03), ("os1", 22.5, 0.3, 120.0, 0.03), ("os2", 11.25, 1.0, 200.0, 0.04)):
    for _beams in (32, 64, 128):
        _name = f"{_family}_{_beams}"
        if _name not in SENSORS:
            SENSORS[_name] = _ouster(_family, _beams, _half_fov, _min_range, _max_range, _noise)
SENSORS["os1_64"] = SENSORS["os1_64"].replace(fixed_columns=True)
SENSORS["vlp32c"] = LidarSensor(
    name="vlp32c", elevations_deg=_vlp32c_elevations(), azimuth_steps=1800, min_range=1.0,
    max_range=200.0, range_noise_std=0.03, beam_jitter_std_deg=0.01,
    beam_elevation_error_std_deg=0.05, beam_range_offset_std=0.01, dropout_prob=0.04,
    range_dropout_prob=0.3, frame_id="velodyne")
SENSORS["hesai_xt32"] = LidarSensor(
    name="hesai_xt32", elevations_deg=tuple(np.linspace(-16.0, 15.0, 32)), azimuth_steps=2000,
    min_range=0.5, max_range=120.0, range_noise_std=0.02, beam_jitter_std_deg=0.01,
    beam_elevation_error_std_deg=0.03, beam_range_offset_std=0.01, dropout_prob=0.03,
    range_dropout_prob=0.3, frame_id="hesai_lidar")
SENSORS["hesai_p64"] = LidarSensor(
    name="hesai_p64", elevations_deg=_pandar64_elevations(), azimuth_steps=1800, min_range=0.3,
    max_range=200.0, range_noise_std=0.02, beam_jitter_std_deg=0.01,
    beam_elevation_error_std_deg=0.05, beam_range_offset_std=0.01, dropout_prob=0.04,
    range_dropout_prob=0.3, frame_id="hesai_lidar")
# Livox-class non-repetitive scanners (module docstring; rounded datasheet figures,
# approximated patterns). Avia: 6 lasers 1.36 deg apart in elevation under one rosette of
# +-35.2 deg, so 70.4 x 77.2 deg; prisms at +304.3 and -197.9 rev/s (about 50 strokes through
# the centre per 0.1 s; an irrational-looking ratio, so the rosette never closes).
SENSORS["livox_avia"] = LidarSensor(
    name="livox_avia", elevations_deg=tuple(np.linspace(-3.4, 3.4, 6)), azimuth_steps=4000,
    min_range=0.5, max_range=190.0, range_noise_std=0.02, beam_jitter_std_deg=0.05,
    beam_elevation_error_std_deg=0.03, beam_range_offset_std=0.01, dropout_prob=0.03,
    range_dropout_prob=0.3, frame_id="livox_frame",
    pattern=RosettePattern(half_width_deg=35.2, half_height_deg=35.2, prism_hz=(304.3, -197.9),
                           azimuth_offsets_deg=(0.0,) * 6))
# Mid-360: 4 lasers a quarter turn apart, 1 deg apart in elevation, under a weave of
# 22.5 +- 28.5 deg (so -7 to +52 deg); head at 26.3 rev/s, weave at 1417 and 1103 Hz.
SENSORS["livox_mid360"] = LidarSensor(
    name="livox_mid360", elevations_deg=(-1.5, -0.5, 0.5, 1.5), azimuth_steps=5000,
    min_range=0.1, max_range=70.0, range_noise_std=0.02, beam_jitter_std_deg=0.15,
    beam_elevation_error_std_deg=0.03, beam_range_offset_std=0.01, dropout_prob=0.03,
    range_dropout_prob=0.3, frame_id="livox_frame",
    pattern=SpiralPattern(centre_deg=22.5, half_span_deg=28.0, spin_hz=26.3, weave_hz=(1417.0, 1103.0),
                          azimuth_offsets_deg=(0.0, 90.0, 180.0, 270.0)))


@dataclass(frozen=True)
class NoiseRanges:
    """The ranges `randomised_sensor` draws a sequence's measurement effects from: (low,
    high) for each. They cover the datasheets of current spinning LiDARs (range precision
    0.7-5 cm, calibrations to a few hundredths of a degree) and worse (old or badly
    calibrated units, rain, dust). Range noise and mixed pixels are drawn log-uniformly (a
    scale parameter), the rest uniformly."""

    range_noise_std: tuple[float, float] = (0.005, 0.08)
    beam_jitter_std_deg: tuple[float, float] = (0.0, 0.05)
    elevation_bias_deg: tuple[float, float] = (-0.3, 0.3)
    beam_elevation_error_std_deg: tuple[float, float] = (0.0, 0.15)
    beam_range_offset_std: tuple[float, float] = (0.0, 0.05)
    dropout_prob: tuple[float, float] = (0.0, 0.25)
    range_dropout_prob: tuple[float, float] = (0.0, 0.6)
    low_intensity_dropout_prob: tuple[float, float] = (0.0, 0.8)
    low_intensity: tuple[float, float] = (0.02, 0.15)
    mixed_pixel_prob: tuple[float, float] = (1e-4, 0.02)


LOG_UNIFORM_FIELDS = ("range_noise_std", "mixed_pixel_prob")


def randomised_sensor(sensor: LidarSensor, rng: np.random.Generator,
                      ranges: NoiseRanges = NoiseRanges()) -> LidarSensor:
    """`sensor`'s beam layout or pattern with every measurement effect drawn from `ranges` by `rng`
    (domain randomisation: one draw per sequence, so that a network trained on many
    sequences must read the noise level from the clouds), and a new unit (calibration_seed).
    The draws come in the order of NoiseRanges' fields, then the calibration seed."""
    changes = {}
    for field in dataclasses.fields(ranges):
        low, high = getattr(ranges, field.name)
        if field.name in LOG_UNIFORM_FIELDS:
            changes[field.name] = float(np.exp(rng.uniform(np.log(low), np.log(high))))
        else:
            changes[field.name] = float(rng.uniform(low, high))
    changes["calibration_seed"] = int(rng.integers(0, 2 ** 31 - 1))
    return sensor.replace(**changes)


@dataclass(frozen=True)
class LayoutRanges:
    """The ranges `randomised_layout` draws a spinning sensor's beam layout from: the
    vertical field of view scaled about its centre by `fov_scale` (log-uniform) and shifted
    by `centre_shift_deg` (uniform, degrees); every `keep_every` beam kept (a uniform choice,
    so 2 drops every second beam), unless that leaves fewer than `min_beams`; the columns
    per revolution scaled by `column_scale` (log-uniform). Elevations stay within
    +-`max_elevation_deg`."""

    fov_scale: tuple[float, float] = (0.6, 1.6)
    centre_shift_deg: tuple[float, float] = (-4.0, 4.0)
    keep_every: tuple[int, ...] = (1, 2)
    min_beams: int = 16
    column_scale: tuple[float, float] = (0.5, 1.5)
    max_elevation_deg: float = 60.0


def randomised_layout(sensor: LidarSensor, rng: np.random.Generator,
                      ranges: LayoutRanges = LayoutRanges()) -> LidarSensor:
    """`sensor` with its beam layout drawn from `ranges` by `rng` (one draw per sequence;
    LayoutRanges says how). The draws come in the order scale, shift, decimation, columns.
    A sensor with a non-repetitive pattern is returned as it is: its pattern is its layout."""
    if not sensor.spinning:
        return sensor
    elevations = np.asarray(sensor.elevations_deg, dtype=float)
    scale = float(np.exp(rng.uniform(*np.log(ranges.fov_scale))))
    shift = float(rng.uniform(*ranges.centre_shift_deg))
    keep_every = int(rng.choice(ranges.keep_every))
    column_scale = float(np.exp(rng.uniform(*np.log(ranges.column_scale))))
    centre = 0.5 * (elevations.min() + elevations.max())
    drawn = np.clip(centre + shift + scale * (elevations - centre), -ranges.max_elevation_deg,
                    ranges.max_elevation_deg)
    if len(elevations) // keep_every >= ranges.min_beams:  # every keep_every-th beam from the lowest
        kept = np.sort(np.argsort(elevations, kind="stable")[::keep_every])
        drawn = drawn[kept]
    return sensor.replace(elevations_deg=tuple(float(e) for e in drawn),
                          azimuth_steps=max(16, int(round(sensor.azimuth_steps * column_scale))))


def get_sensor(name: str) -> LidarSensor:
    """The built-in sensor `name`; ValueError naming the known ones otherwise."""
    try:
        return SENSORS[name]
    except KeyError:
        raise ConfigError(f"unknown sensor {name!r}; known: {', '.join(SENSORS)}") from None
