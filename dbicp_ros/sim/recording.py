"""Record a simulated LiDAR sequence to disk (what `dbicp sim` runs).

Output folder `out`: out/kitti/ (a KITTI odometry sequence), out/rosbag2/ (/points and
/ground_truth, map -> the sensor frame) and out/sim.json (everything needed to regenerate
the sequence, the world pose of the first scan, the environment label that `dbicp dataset
--source` reads and the sensor's `scan_pattern`, which azimuth deskewing checks). The
sequence is dbicp_ros.sim.sequence.make_simulated_sequence, the construction the data set
builder's simulated sources use, so the files hold the scans a SimulatedSource of the same
settings yields. Units: metres, seconds, m/s, Hz; poses T_map_sensor.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbicp_ros.errors import ConfigError
from dbicp_ros.sim.sensors import LidarSensor, get_sensor
from dbicp_ros.sim.sequence import make_simulated_sequence, world_length_for
from dbicp_ros.sim.writers import KITTI_TR, KittiWriter, Rosbag2Writer

LOGGER = logging.getLogger(__name__)

FORMATS = ("kitti", "rosbag2", "both")
SIM_METADATA_NAME = "sim.json"
# The sensor fields `sensor_with_overrides` may change (LidarSensor names, their units).
SENSOR_OVERRIDES = ("range_noise_std", "beam_jitter_std_deg", "elevation_bias_deg",
                    "beam_elevation_error_std_deg", "beam_range_offset_std", "calibration_seed",
                    "dropout_prob", "range_dropout_prob", "azimuth_steps")


def sensor_with_overrides(name: str, rate: float, **overrides) -> LidarSensor:
    """The sensor model `name` (dbicp_ros.sim.SENSORS) with a sweep period of 1 / rate
    seconds and the given LidarSensor fields (SENSOR_OVERRIDES; None leaves a field as it
    is). ConfigError for an unknown sensor, field or a non-positive rate."""
    if not rate > 0:
        raise ConfigError(f"--rate must be positive (Hz), got {rate}")
    unknown = sorted(set(overrides) - set(SENSOR_OVERRIDES))
    if unknown:
        raise ConfigError(f"unknown sensor overrides {unknown}; known: {', '.join(SENSOR_OVERRIDES)}")
    changes = {key: value for key, value in overrides.items() if value is not None}
    return get_sensor(name).at_rate(rate).replace(**changes)


@dataclass(frozen=True)
class SimulationRecording:
    """What record_simulation wrote: the folder and the content of its sim.json."""

    out: Path
    metadata: dict

    def summary(self) -> dict:
        """The one-line JSON `dbicp sim` prints."""
        return {"out": str(self.out), "scans": self.metadata["trajectory"]["scans"],
                "points_per_scan": self.metadata["points_per_scan"],
                "distance_m": self.metadata["trajectory"]["distance_m"]}


def record_simulation(out: str | os.PathLike, world: str, sensor: LidarSensor, scans: int, seed: int, *,
                      rate: float = 10.0, speed_range: tuple[float, float] | None = None,
                      mount_height: float | None = None, motion_distortion: bool = True,
                      world_length: float | None = None, output_format: str = "both",
                      storage: str = "sqlite3", preview: str | os.PathLike | None = None,
                      preview_scan: int = 0, progress: bool = False, platform: str = "car",
                      moving_objects: int = 0, vegetation: int = 0,
                      randomise_noise: bool = False, randomise_layout: bool = False,
                      rotation_scale: float = 1.0) -> SimulationRecording:
    """Simulate `scans` sweeps of `sensor` in the world kind `world` (seed `seed`) and write
    them under `out` (see the module docstring) as output_format "kitti", "rosbag2" or
    "both" (rosbag2 storage "sqlite3" or "mcap"); with `preview` also a bird's-eye PNG of
    sweep `preview_scan` (0-based). world_length: metres of drivable path (None: enough
    for the trajectory at the top speed, at least 300). platform, moving_objects,
    vegetation, speed_range (None: the platform's) and mount_height (None: the platform's):
    see make_simulated_sequence. randomise_noise: draw the sensor's measurement effects for
    this sequence, randomise_layout its beam layout, rotation_scale the platform's rotation
    rates (make_simulated_sequence). ConfigError for bad settings or an output folder that
    already holds a recording."""
    from dbicp_ros.sim.platforms import get_platform

    from tqdm import tqdm

    from dbicp_ros.sim.preview import save_preview

    if isinstance(scans, bool) or int(scans) != scans or scans < 1:
        raise ConfigError(f"--scans must be >= 1, got {scans}")
    if not rate > 0:
        raise ConfigError(f"--rate must be positive (Hz), got {rate}")
    if output_format not in FORMATS:
        raise ConfigError(f"--format must be one of {', '.join(FORMATS)}, got {output_format!r}")
    if preview is not None and not 0 <= preview_scan < scans:
        raise ConfigError(f"--preview-scan must lie in [0, {scans - 1}], got {preview_scan}")
    out = Path(out)
    spec = get_platform(platform).with_rotation_scale(rotation_scale)
    speed_range = tuple(spec.speed_range if speed_range is None else speed_range)
    mount_height = spec.mount_height if mount_height is None else mount_height
    length = world_length or world_length_for(scans, speed_range[1], rate)
    sequence = make_simulated_sequence(world, sensor, scans, seed, rate=rate, speed_range=speed_range,
                                       mount_height=mount_height, motion_distortion=motion_distortion,
                                       world_length=length, platform=spec.name,
                                       moving_objects=moving_objects, vegetation=vegetation,
                                       randomise_noise=randomise_noise, randomise_layout=randomise_layout,
                                       rotation_scale=rotation_scale)
    sensor = sequence.sensor
    trajectory = sequence.trajectory
    twists = trajectory.twist_at(trajectory.stamps)

    out.mkdir(parents=True, exist_ok=True)
    kitti = KittiWriter(out / "kitti") if output_format in ("kitti", "both") else None
    bag = (Rosbag2Writer(out / "rosbag2", sensor.frame_id, storage=storage)
           if output_format in ("rosbag2", "both") else None)
    num_points = []
    try:
        for index, scan in enumerate(tqdm(sequence.sweeps(), total=len(sequence), unit="scan",
                                          desc=f"sim {world}/{sensor.name}", disable=not progress)):
            num_points.append(len(scan))
            if kitti:
                kitti.write(scan)
            if bag:
                bag.write(scan, twists[index])
            if preview is not None and index == preview_scan:
                relative = np.linalg.solve(scan.T_world_sensor, np.column_stack(
                    [trajectory.poses[:, :3, 3], np.ones(len(trajectory))]).T).T
                save_preview(scan.points, preview, trajectory_xy=relative[:, :2],
                             title=f"{world} / {sensor.name} / seed {seed} / scan {index}: "
                                   f"{len(scan)} points")
    finally:
        if bag:
            bag.close()
    if kitti:
        kitti.close()

    metadata = {
        "world": {"kind": sequence.world.kind, "seed": sequence.world.seed,
                  "length_m": length, "triangles": sequence.world.num_triangles,
                  "moving_objects": int(moving_objects), "vegetation_per_100m2": int(vegetation)},
        "platform": spec.name,
        "platform_rotation_scale": float(rotation_scale),
        "environment": sequence.world.kind,
        "sensor": dataclasses.asdict(sensor),
        "scan_pattern": sensor.scan_pattern,
        "azimuth_gives_point_time": sensor.spinning,
        "trajectory": {"scans": int(scans), "rate_hz": rate, "speed_range_mps": list(speed_range),
                       "mount_height_m": mount_height, "seed": [seed, 1],
                       "distance_m": float(np.sum(np.linalg.norm(np.diff(trajectory.poses[:, :3, 3], axis=0),
                                                                 axis=1)))},
        "motion_distortion": motion_distortion,
        "randomise_noise": bool(randomise_noise),
        "randomise_layout": bool(randomise_layout),
        "scan_seeds": f"numpy.random.default_rng([{seed}, index])",
        "frames": {"world": "map", "sensor": sensor.frame_id,
                   "bag_ground_truth": f"nav_msgs/Odometry map -> {sensor.frame_id}"},
        "T_map_sensor_first_scan": trajectory.poses[0].tolist(),
        "kitti_Tr_cam0_lidar": KITTI_TR.tolist() if kitti else None,
        "rosbag2_storage": storage if bag else None,
        "points_per_scan": {"mean": float(np.mean(num_points)), "min": int(np.min(num_points)),
                            "max": int(np.max(num_points))},
    }
    text = json.dumps(metadata, indent=2) + "\n"
    (out / SIM_METADATA_NAME).write_text(text)
    return SimulationRecording(out=out, metadata=json.loads(text))


def recorded_scan_pattern(path: str | os.PathLike) -> str | None:
    """The scan pattern ("spinning", "rosette", ...) of the sensor of a sequence `dbicp sim`
    wrote (the sim.json beside `path`, found as `recorded_environment` finds it); None when
    there is none or it does not say (written before the field existed: a spinning sensor)."""
    metadata = _recorded_metadata(path, "scan pattern")
    pattern = None if metadata is None else metadata.get("scan_pattern")
    return str(pattern) if pattern else None


def recorded_environment(path: str | os.PathLike) -> str | None:
    """The environment label of a sequence `dbicp sim` wrote: the world kind in the sim.json
    beside `path` (out/kitti or out/rosbag2; also out itself or a file in out/rosbag2), None
    when there is none or it names no world."""
    metadata = _recorded_metadata(path, "environment label")
    if metadata is None:
        return None
    world = metadata.get("world")
    label = metadata.get("environment")
    if not label and isinstance(world, dict):
        label = world.get("kind")
    return str(label) if label else None


def _recorded_metadata(path: str | os.PathLike, what: str) -> dict | None:
    """The content of the sim.json beside `path` (out/kitti or out/rosbag2, out itself or a
    file in out/rosbag2); None when there is none, or (warned about: no `what` from it) it
    is not a readable JSON object."""
    path = Path(path)
    folders = [path, path.parent] if path.is_dir() else [path.parent, path.parent.parent]
    for folder in folders:
        candidate = folder / SIM_METADATA_NAME
        if not candidate.is_file():
            continue
        try:
            metadata = json.loads(candidate.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            LOGGER.warning("%s: not readable as dbicp sim metadata (%s); no %s from it", candidate, error, what)
            return None
        return metadata if isinstance(metadata, dict) else None
    return None
