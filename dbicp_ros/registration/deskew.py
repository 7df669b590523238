"""Constant-velocity deskewing of a LiDAR sweep: every point moved into the sensor frame of
the scan's stamp.

Each point of a sweep is reported in the sensor frame of its own firing instant; while the
sensor moves this distorts the cloud and biases ICP. With per-point times (`point_times`,
seconds from the stamp, from a PointCloud2 field or from the azimuth of a spinning sensor)
and a constant body twist `[v; w]` (sensor frame, from the last relative motion), a point
p at time tau becomes `p' = exp(tau twist) p` (`deskew_points`). Both scans of a pair are
deskewed, or neither. Settings: DeskewSettings (the `deskew.` parameters); metres, radians,
seconds. Bad times raise InputError, unusable settings ConfigError. Details:
docs/architecture.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Mapping

import numpy as np

from dbicp_ros import se3
from dbicp_ros.errors import ConfigError, InputError
from dbicp_ros.parameters import check_fields, parameter
from dbicp_ros.registration.icp import PreparedScan

MODE_OFF = "none"
MODE_FIELD = "field"
MODE_AZIMUTH = "azimuth"
MODE_UPSTREAM = "upstream"  # the sweeps arrive motion-compensated (LIO key frames, a deskewing driver)
DESKEWING_MODES = (MODE_FIELD, MODE_AZIMUTH)  # the modes in which this package deskews
DESKEW_MODES = (MODE_OFF, *DESKEWING_MODES, MODE_UPSTREAM)
# Seconds per unit of a time field.
TIME_UNITS: dict[str, float] = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
REFERENCE_STAMP = "stamp"      # the field holds offsets from header.stamp (scan start or middle)
REFERENCE_ABSOLUTE = "absolute"  # the field holds times on the header.stamp clock
TIME_REFERENCES = (REFERENCE_STAMP, REFERENCE_ABSOLUTE)
# A point more than this far from its scan's stamp means a wrong time unit or reference
# (a sweep lasts 0.05-0.2 s): the scan is refused (invalid_point_times), not deskewed.
MAX_POINT_TIME_OFFSET_S = 1.0
# The fields drivers publish (docs/node.md, "Deskewing"): field -> (unit, reference).
DRIVER_TIME_FIELDS: dict[str, tuple[str, str, str]] = {
    "ouster": ("t", "ns", REFERENCE_STAMP),
    "velodyne": ("time", "s", REFERENCE_STAMP),
    "hesai": ("timestamp", "s", REFERENCE_ABSOLUTE),
    "livox": ("offset_time", "ns", REFERENCE_STAMP),
}


@dataclass(frozen=True)
class DeskewSettings:
    """Where the per-point times come from, the `deskew` section of the configuration (ROS
    parameters `deskew.<field>`; unit, meaning and bounds are each field's metadata). Off by
    default: the shipped model was trained on scans that were not deskewed."""

    PARAMETER_PREFIX: ClassVar[str] = "deskew."

    mode: str = parameter(
        MODE_OFF, "", "Constant-velocity deskewing of each scan before sampling: none (off, raw "
        "sweeps); field (per-point times from the PointCloud2 field deskew.time_field); azimuth "
        "(times from each point's azimuth, spinning sensors without a time field; never for "
        "non-repetitive Livox patterns, whose azimuths say nothing of the time); upstream (not "
        "deskewed here: the sweeps arrive motion-compensated, as LIO key frames or from a "
        "deskewing driver). With field, azimuth or upstream the model's covariance uses its "
        "calibration for deskewed sweeps, when it has one.", choices=DESKEW_MODES)
    time_field: str = parameter(
        "time", "", "PointCloud2 field of the per-point times for mode field: t (Ouster, ns), "
        "time (Velodyne and the simulator, s), timestamp (Hesai, absolute s), offset_time "
        "(Livox, ns). A scan without it is dropped (missing_point_times).", non_empty=True)
    time_unit: str = parameter(
        "s", "", "Unit of deskew.time_field: s, ms, us or ns.", choices=tuple(TIME_UNITS))
    time_reference: str = parameter(
        REFERENCE_STAMP, "", "What deskew.time_field counts from: stamp (offsets from the "
        "scan's header.stamp, negative before it) or absolute (times on the header.stamp clock).",
        choices=TIME_REFERENCES)
    scan_period: float = parameter(
        0.1, "s", "Duration of one revolution, for mode azimuth (1 / rate).",
        minimum=0.0, minimum_exclusive=True)
    stamp_azimuth: float = parameter(
        0.0, "rad", "For mode azimuth: the azimuth (from +x towards +y, sensor frame) the head "
        "faces at header.stamp; the head spins clockwise seen from above (Velodyne, Ouster, "
        "Hesai).")
    stamp_fraction: float = parameter(
        0.5, "", "For mode azimuth: the fraction of the sweep fired before header.stamp (0: "
        "stamped at the sweep's start, 0.5: at its middle as KITTI and the simulator, 1: at its "
        "end); in [0, 1].", minimum=0.0)

    def __post_init__(self) -> None:
        check_fields(self)
        if self.stamp_fraction > 1.0:
            raise ConfigError(f"parameter deskew.stamp_fraction must be <= 1, got {self.stamp_fraction}")

    @property
    def enabled(self) -> bool:
        """This package deskews the scans (mode field or azimuth)."""
        return self.mode in DESKEWING_MODES

    @property
    def sweeps_deskewed(self) -> bool:
        """The sweeps ICP reads are deskewed: here (`enabled`) or upstream."""
        return self.mode != MODE_OFF


def check_azimuth_applies(settings: DeskewSettings, scan_pattern: str | None, what: str) -> None:
    """ConfigError when `settings` derive the point times from azimuths (mode azimuth) but
    `what` (a source, a recording) comes from a sensor whose scan pattern (`scan_pattern`,
    dbicp_ros.sim.LidarSensor.scan_pattern: "spinning", "rosette", ...; None: unknown, not
    checked) is not a spinning head: there a point's azimuth does not give its time."""
    if settings.mode != MODE_AZIMUTH or scan_pattern is None or scan_pattern == "spinning":
        return
    raise ConfigError(f"deskew mode azimuth derives each point's time from its azimuth, which only a "
                      f"spinning head allows; {what} comes from a non-repetitive ({scan_pattern}) scan "
                      "pattern: use deskew mode field with its per-point time field (the simulator's: "
                      "time, s; Livox drivers: offset_time, ns)")


def point_times_from_field(values: np.ndarray, stamp: float, unit: str, reference: str) -> np.ndarray:
    """Seconds of each point relative to `stamp` (s) from the raw values of a time field
    (`unit` one of TIME_UNITS, `reference` one of TIME_REFERENCES)."""
    if unit not in TIME_UNITS:
        raise ConfigError(f"time unit must be one of {list(TIME_UNITS)}, got {unit!r}")
    if reference not in TIME_REFERENCES:
        raise ConfigError(f"time reference must be one of {list(TIME_REFERENCES)}, got {reference!r}")
    seconds = np.asarray(values, dtype=np.float64).reshape(-1) * TIME_UNITS[unit]
    return seconds - float(stamp) if reference == REFERENCE_ABSOLUTE else seconds


def azimuth_point_times(points: np.ndarray, scan_period: float, stamp_azimuth: float = 0.0,
                        stamp_fraction: float = 0.5) -> np.ndarray:
    """Seconds of each point relative to the stamp, from its azimuth, for a head spinning
    clockwise seen from above (azimuth decreasing) once per `scan_period` seconds that faces
    `stamp_azimuth` (rad) at the stamp with `stamp_fraction` of its sweep behind it:
    `tau = T (frac((stamp_azimuth - azimuth) / 2 pi + f) - f)`, in [-f T, (1 - f) T)."""
    points = np.asarray(points, dtype=np.float64)
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    phase = (float(stamp_azimuth) - azimuth) / (2.0 * np.pi) + float(stamp_fraction)
    return float(scan_period) * ((phase - np.floor(phase)) - float(stamp_fraction))


def scan_point_times(settings: DeskewSettings, points: np.ndarray, stamp: float,
                     field_values: np.ndarray | None) -> np.ndarray | None:
    """The per-point times (s from `stamp`) of a scan under `settings`: None when this
    package does not deskew (mode none or upstream); from `field_values` (the raw values of
    settings.time_field, None when the scan has no such field: InputError) in mode field;
    from the azimuths of `points` in mode azimuth. The times are not checked here
    (check_point_times)."""
    if not settings.enabled:
        return None
    if settings.mode == MODE_AZIMUTH:
        return azimuth_point_times(points, settings.scan_period, settings.stamp_azimuth,
                                   settings.stamp_fraction)
    if field_values is None:
        raise InputError(f"deskew.mode is field but the scan has no per-point field "
                         f"{settings.time_field!r}")
    return point_times_from_field(field_values, stamp, settings.time_unit, settings.time_reference)


def scan_times_from_extra(settings: DeskewSettings, points: np.ndarray, stamp: float,
                          extra: Mapping[str, np.ndarray]) -> np.ndarray | None:
    """`scan_point_times` of a reader's Scan (its per-point `extra` arrays); InputError naming
    the fields there are when mode is field and the time field is not among them."""
    values = extra.get(settings.time_field) if settings.mode == MODE_FIELD else None
    if settings.mode == MODE_FIELD and values is None:
        raise InputError(f"deskew.mode is field but the scan has no per-point field "
                         f"{settings.time_field!r} (fields: x, y, z"
                         + "".join(f", {name}" for name in extra) + "); set deskew.time_field, or "
                         "deskew.mode azimuth for a spinning sensor")
    return scan_point_times(settings, points, stamp, values)


def check_point_times(times: np.ndarray, num_points: int) -> np.ndarray:
    """`times` as (num_points,) float64 seconds; InputError when their number differs, one is
    not finite, or one lies more than MAX_POINT_TIME_OFFSET_S from the stamp (a wrong unit or
    reference)."""
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    if len(times) != num_points:
        raise InputError(f"{len(times)} point times for {num_points} points")
    finite = np.isfinite(times)
    if not finite.all():
        raise InputError(f"{int((~finite).sum())} of {len(times)} point times are not finite")
    if len(times) and np.abs(times).max() > MAX_POINT_TIME_OFFSET_S:
        raise InputError(f"point times span [{times.min():.6g}, {times.max():.6g}] s from the stamp, beyond "
                         f"+-{MAX_POINT_TIME_OFFSET_S:g} s: check deskew.time_unit and deskew.time_reference")
    return times


def constant_velocity_twist(T_rel_prev: np.ndarray | None, dt_prev: float | None) -> np.ndarray | None:
    """The body twist [v; w] (m/s, rad/s, sensor frame) that moves by `T_rel_prev` (the last
    relative motion, scan i -> scan i-1, sensor frame) in `dt_prev` seconds:
    `log(T_rel_prev)^vee / dt_prev`; None without a previous motion."""
    if T_rel_prev is None or dt_prev is None:
        return None
    if not dt_prev > 0.0:
        raise ValueError(f"dt_prev must be > 0 seconds, got {dt_prev}")
    return se3.log(T_rel_prev) / float(dt_prev)


def deskew_points(points: np.ndarray, times: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """The points (N, 3) measured at `times` (N,) seconds from the stamp, each in the sensor
    frame of its own time, moved into the sensor frame of the stamp under the constant body
    twist `twist` [v; w] (m/s, rad/s): `p' = exp(tau twist) p` (se3.apply_scaled_exp)."""
    return se3.apply_scaled_exp(_checked_twist(twist), times, points)


def deskew_prepared_scan(scan: PreparedScan, times: np.ndarray, twist: np.ndarray) -> PreparedScan:
    """A scan prepared for ICP without deskewing (its samples taken at `times[scan.indices]`,
    `times` the (N,) times of the cloud given to prepare_scan) deskewed afterwards: the
    samples moved as `deskew_points` moves them, their normals rotated with them. The odometry
    uses it once after a start or reset, when the motion becomes known only after the scan was
    prepared; the normals come from the distorted neighbourhood, which a sweep deskews as a
    nearly rigid motion over a few neighbouring columns."""
    twist = _checked_twist(twist)
    sample_times = np.asarray(times, dtype=np.float64)[scan.indices]
    points = se3.apply_scaled_exp(twist, sample_times, scan.points)
    normals = se3.apply_scaled_exp(twist, sample_times, scan.normals, rotation_only=True)
    return PreparedScan(points, normals / np.linalg.norm(normals, axis=1, keepdims=True), scan.indices,
                        scan.num_cropped)


def _checked_twist(twist: np.ndarray) -> np.ndarray:
    twist = np.asarray(twist, dtype=np.float64)
    if twist.shape != (6,) or not np.isfinite(twist).all():
        raise ValueError(f"twist must be 6 finite numbers [v; w], got {twist.tolist()}")
    return twist


def deskewed_scan(settings: DeskewSettings, points: np.ndarray, stamp: float,
                  extra: Mapping[str, np.ndarray], T_rel_prev: np.ndarray | None,
                  dt_prev: float | None) -> np.ndarray:
    """A reader's scan (points (N, 3), `stamp` s, per-point `extra` arrays) deskewed under the
    twist of the motion `T_rel_prev` over `dt_prev` s (constant_velocity_twist): what the
    odometry does to it, for tools that know the previous motion from the ground truth (the
    data set builder, `replay --init paper`). The points unchanged when deskewing is off or
    there is no previous motion; InputError for missing or invalid times."""
    times = scan_times_from_extra(settings, points, stamp, extra)
    if times is None:
        return points
    times = check_point_times(times, len(points))
    twist = constant_velocity_twist(T_rel_prev, dt_prev)
    return points if twist is None else deskew_points(points, times, twist)
