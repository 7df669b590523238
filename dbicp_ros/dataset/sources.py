"""Where the scans of an ICP-error data set come from: recorded sequences or the simulator.

A source description is a small JSON-able object, written into the manifest, that any
process can re-open by itself (the builder's workers open their own copy): SequenceSource
(anything `dbicp_ros.readers.open_sequence` reads, with ground truth) or SimulatedSource
(scans simulated lazily from world kind, seed, sensor and number of scans, exactly as
`dbicp sim` builds them). Both carry `environment` (the label stored with every
registration) and `censi_noise_std` (metres; None: ICPConfig.sensor_noise_std).
Construction details: docs/architecture.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dbicp_ros.errors import ConfigError, InputError
from dbicp_ros.readers import ScanSequence, open_sequence
from dbicp_ros.readers.factory import detect_layout
from dbicp_ros.readers.rosbag import GROUND_TRUTH_TYPES, GT_TOPIC_AUTO
from dbicp_ros.sim import WORLD_KINDS, LidarSensor, get_sensor
from dbicp_ros.sim.platforms import get_platform
from dbicp_ros.sim.worlds import MOVING_OBJECT_WORLDS, VEGETATION_WORLDS
from dbicp_ros.sim.recording import recorded_environment, recorded_scan_pattern
from dbicp_ros.sim.sequence import SimulatedSequence, make_simulated_sequence, sequence_sensor

SIM_RATE_HZ = 10.0


@dataclass(frozen=True)
class SequenceSource:
    """A recorded sequence opened with dbicp_ros.readers.open_sequence.

    path:            file or folder (made absolute).
    options:         keyword options of open_sequence (JSON values). A bag given neither
                     gt_topic nor gt_file takes its only Odometry / PoseStamped /
                     PoseWithCovarianceStamped topic as ground truth (gt_topic "auto").
    environment:     label stored with every registration (default: the world kind in the
                     sim.json `dbicp sim` wrote beside the path, else the path's name).
    censi_noise_std: sensor noise std for the Censi covariance, metres; None: the ICP
                     configuration's sensor_noise_std.
    """

    path: str
    options: dict = field(default_factory=dict)
    environment: str = ""
    censi_noise_std: float | None = None
    kind: str = field(default="sequence", init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", str(Path(self.path).expanduser().resolve()))
        object.__setattr__(self, "options", dict(self.options))
        if not self.environment:
            label = recorded_environment(self.path) or Path(self.path).stem or "sequence"
            object.__setattr__(self, "environment", label)
        _check_noise(self.censi_noise_std)

    @property
    def name(self) -> str:
        return Path(self.path).name

    def open(self) -> ScanSequence:
        options = dict(self.options)
        is_bag_source = detect_layout(self.path, options.get("sequence")) == "rosbag"
        if is_bag_source and options.get("gt_topic") is None and options.get("gt_file") is None:
            options["gt_topic"] = GT_TOPIC_AUTO
        seq = open_sequence(self.path, **options)
        if seq.gt_poses is None:
            found = (f"the bag has no {' / '.join(t.split('/')[-1] for t in GROUND_TRUTH_TYPES)} topic; "
                     if is_bag_source else "")
            raise InputError(f"{self.path}: the sequence has no ground truth; the data set needs "
                             f"it ({found}give gt_file=POSES or gt_topic=TOPIC with --source-option)")
        return seq

    def to_dict(self) -> dict:
        return {"kind": self.kind, "path": self.path, "options": self.options,
                "environment": self.environment, "censi_noise_std": self.censi_noise_std}


@dataclass(frozen=True)
class SimulatedSource:
    """A simulated sequence (see the module docstring for how it is generated).

    world:       world kind (dbicp_ros.sim.WORLD_KINDS).
    sensor:      sensor name (dbicp_ros.sim.SENSORS).
    num_scans:   scans in the sequence (>= 2).
    seed:        world, trajectory and sensor-noise seed.
    speed_range: (min, max) target speeds of the platform, m/s (None: the platform's;
                 the car's (0, 15)).
    motion_distortion: cast each column from the pose at its firing time.
    platform:    what carries the sensor (dbicp_ros.sim.platforms.PLATFORMS).
    moving_objects: cars and pedestrians moving in the world (street, campus).
    vegetation:  grass tufts and bushes per 100 square metres (forest, campus, plain).
    rate_hz:     sensor rate, Hz (10 or 20 for the sensors users have; the trajectory's
                 stamps and the sweep period follow it, `LidarSensor.at_rate`).
    randomise_noise: the sensor's measurement effects drawn for this sequence
                 (dbicp_ros.sim.sequence.sequence_sensor, domain randomisation); the Censi
                 noise std is then the drawn range noise.
    randomise_layout: a spinning sensor's beam layout drawn for this sequence
                 (sequence_sensor, sensors.LayoutRanges).
    rotation_scale: the platform's rotation rates times this (> 0;
                 dbicp_ros.sim.platforms.Platform.with_rotation_scale).
    """

    world: str
    sensor: str = "hdl64"
    num_scans: int = 100
    seed: int = 0
    speed_range: tuple[float, float] | None = None
    motion_distortion: bool = True
    environment: str = ""
    censi_noise_std: float | None = None
    platform: str = "car"
    moving_objects: int = 0
    vegetation: int = 0
    rate_hz: float = SIM_RATE_HZ
    randomise_noise: bool = False
    randomise_layout: bool = False
    rotation_scale: float = 1.0
    kind: str = field(default="sim", init=False)

    def __post_init__(self) -> None:
        if self.world not in WORLD_KINDS:
            raise ConfigError(f"unknown simulated world {self.world!r}; known: {', '.join(WORLD_KINDS)}")
        get_sensor(self.sensor)
        if int(self.num_scans) != self.num_scans or self.num_scans < 2:
            raise ConfigError(f"a simulated source needs num_scans >= 2, got {self.num_scans}")
        if int(self.seed) != self.seed or self.seed < 0:
            raise ConfigError(f"simulator seed must be a non-negative integer, got {self.seed}")
        object.__setattr__(self, "num_scans", int(self.num_scans))
        object.__setattr__(self, "seed", int(self.seed))
        platform = get_platform(self.platform)
        platform.with_rotation_scale(self.rotation_scale)  # ConfigError for a bad scale
        object.__setattr__(self, "rotation_scale", float(self.rotation_scale))
        for name, worlds in (("moving_objects", MOVING_OBJECT_WORLDS), ("vegetation", VEGETATION_WORLDS)):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 0:
                raise ConfigError(f"{name} must be a non-negative integer, got {value!r}")
            if value and self.world not in worlds:
                raise ConfigError(f"{name} is made for the {', '.join(worlds)} worlds, not {self.world!r}")
            object.__setattr__(self, name, int(value))
        speeds = tuple(float(v) for v in (platform.speed_range if self.speed_range is None else self.speed_range))
        if len(speeds) != 2 or not 0.0 <= speeds[0] <= speeds[1] or not np.isfinite(speeds[1]):
            raise ConfigError(f"speed_range must be (min, max) m/s with 0 <= min <= max, got {self.speed_range}")
        if speeds[1] > platform.max_speed:
            raise ConfigError(f"speed_range {speeds} m/s: the {platform.name} platform moves at most "
                              f"{platform.max_speed:g} m/s")
        object.__setattr__(self, "speed_range", speeds)
        if not self.environment:
            object.__setattr__(self, "environment", self.world)
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ConfigError(f"a simulated source needs a positive rate_hz, got {self.rate_hz}")
        object.__setattr__(self, "rate_hz", float(self.rate_hz))
        object.__setattr__(self, "randomise_noise", bool(self.randomise_noise))
        object.__setattr__(self, "randomise_layout", bool(self.randomise_layout))
        if self.censi_noise_std is None:
            object.__setattr__(self, "censi_noise_std", float(self.sensor_model().range_noise_std))
        _check_noise(self.censi_noise_std)

    @property
    def name(self) -> str:
        platform = "" if self.platform == "car" else f"-{self.platform}"
        rate = "" if self.rate_hz == SIM_RATE_HZ else f"-{self.rate_hz:g}hz"
        noise = "-randomised" if self.randomise_noise else ""
        layout = "-layout" if self.randomise_layout else ""
        turns = "" if self.rotation_scale == 1.0 else f"-turns{self.rotation_scale:g}"
        return f"sim-{self.world}-{self.sensor}{platform}{turns}{rate}{noise}{layout}-seed{self.seed}"

    def sensor_model(self) -> LidarSensor:
        """The sensor model of this sequence (rate and, if on, the drawn effects applied)."""
        return sequence_sensor(get_sensor(self.sensor), self.seed, self.rate_hz, self.randomise_noise,
                               self.randomise_layout)

    def open(self) -> SimulatedSequence:
        return open_simulated(self)

    @property
    def scan_pattern(self) -> str:
        """The sensor's scan pattern (LidarSensor.scan_pattern: "spinning", "rosette", ...)."""
        return get_sensor(self.sensor).scan_pattern

    def to_dict(self) -> dict:
        """The JSON description (manifest). Platform, moving objects, vegetation, rate,
        randomised noise and layout and the rotation scale only when not the defaults, and a
        non-spinning sensor's `scan_pattern` (informative: source_from_dict ignores it), so
        that older manifests (car, none, none, 10 Hz, fixed noise and layout, spinning, scale
        1) stay valid and their data sets resume."""
        spec = {"kind": self.kind, "world": self.world, "sensor": self.sensor,
                "num_scans": self.num_scans, "seed": self.seed,
                "speed_range": list(self.speed_range), "motion_distortion": self.motion_distortion,
                "environment": self.environment, "censi_noise_std": self.censi_noise_std}
        for name, default in (("platform", "car"), ("moving_objects", 0), ("vegetation", 0),
                              ("rate_hz", SIM_RATE_HZ), ("randomise_noise", False),
                              ("randomise_layout", False), ("rotation_scale", 1.0)):
            if getattr(self, name) != default:
                spec[name] = getattr(self, name)
        if self.scan_pattern != "spinning":
            spec["scan_pattern"] = self.scan_pattern
        return spec


def source_scan_pattern(source: "SequenceSource | SimulatedSource") -> str | None:
    """The scan pattern of a source's sensor: a simulated source's, a recorded sequence's
    from the sim.json `dbicp sim` wrote beside it; None when unknown (real recordings)."""
    if isinstance(source, SimulatedSource):
        return source.scan_pattern
    return recorded_scan_pattern(source.path)


def open_simulated(source: SimulatedSource) -> SimulatedSequence:
    """The lazily simulated sequence of `source` (the construction of `dbicp sim`)."""
    return make_simulated_sequence(source.world, get_sensor(source.sensor), source.num_scans,
                                   source.seed, rate=source.rate_hz, speed_range=source.speed_range,
                                   mount_height=get_platform(source.platform).mount_height,
                                   motion_distortion=source.motion_distortion, platform=source.platform,
                                   moving_objects=source.moving_objects, vegetation=source.vegetation,
                                   randomise_noise=source.randomise_noise,
                                   randomise_layout=source.randomise_layout,
                                   rotation_scale=source.rotation_scale)


def source_from_dict(spec: dict) -> SequenceSource | SimulatedSource:
    """Inverse of `to_dict()` (as stored in a manifest)."""
    if not isinstance(spec, dict):
        raise InputError(f"a source description must be a dict, got {spec!r}")
    fields = {key: value for key, value in spec.items() if key not in ("kind", "scan_pattern")}
    kind = spec.get("kind")
    try:
        if kind == "sequence":
            return SequenceSource(**fields)
        if kind == "sim":
            return SimulatedSource(**fields)
    except TypeError as error:
        raise InputError(f"bad {kind} source description {spec!r}: {error}") from None
    raise InputError(f"unknown source kind {kind!r} (expected 'sequence' or 'sim')")


def _check_noise(value) -> None:
    if value is None:
        return
    if not (np.isfinite(value) and value > 0.0):
        raise ConfigError(f"censi_noise_std must be a positive number of metres, got {value}")
