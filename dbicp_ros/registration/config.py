"""ICPConfig: every setting of the ICP chain (crop, sampling, normals, point-to-plane ICP).

One dataclass read by the node (ROS parameters `icp.*`), the replay tool, training and the
benchmarks, so that all of them register scans the same way. Defaults follow the paper's
setup (after Landry et al. 2019): 2048 random points, normals from the nearest points of the
full cloud, point-to-plane ICP; but normals from 30 neighbours instead of the paper's 10
(the chain drifts far less on street scans) and a fine pass within 0.5 m after the pass
within 1 m (what only one scan sees no longer pulls the estimate). `ICPConfig.from_yaml`
(and `from_mapping`) accepts a flat mapping, an `icp:` section or the node's ROS 2
parameter file; invalid values and unknown keys raise ConfigError naming the key; `to_dict`
gives the flat mapping, `from_record` reads one recorded before a field existed.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Mapping

import yaml

from dbicp_ros.errors import ConfigError
from dbicp_ros.parameters import check_fields, parameter

ROS_PARAMETERS_KEY = "ros__parameters"
SECTION_KEY = "icp"
# The fields that do not change what a covariance model learns from the registrations of a
# chain: `seed` (one random draw of the sampling, not its distribution; data set builders
# draw their own) and `sensor_noise_std` (read only by the Censi covariance). A model, its
# training data and its calibration data are compatible when they differ in these alone.
FIELDS_NOT_LEARNED = ("seed", "sensor_noise_std")
# Fields added after models and data sets were recorded, with the value that reproduces the
# chain of the code that recorded them (a record without the field ran that chain).
FIELDS_ADDED = {"fine_correspondence_distance": 0.0, "fine_kernel_scale": 0.0,
                "fine_kernel_max_change": (0.05, 0.0087)}


@dataclass(frozen=True)
class ICPConfig:
    """Settings of the ICP chain, the `icp` section of the configuration (ROS parameters
    `icp.<field>`). Each field's unit, meaning and bounds are its `parameter(...)` metadata
    below (dbicp_ros.parameters), the one description the node's parameters, the docs'
    parameter table and config/covariance_node.yaml are checked against. Invalid values
    raise dbicp_ros.errors.ConfigError naming the parameter (`icp.<field>`)."""

    PARAMETER_PREFIX: ClassVar[str] = "icp."

    min_range: float = parameter(
        1.0, "m", "Points closer to the sensor origin are cropped before sampling.", minimum=0.0)
    max_range: float = parameter(
        100.0, "m", "Points farther from the sensor origin are cropped before sampling; "
        "> min_range.", minimum=0.0, minimum_exclusive=True)
    num_samples: int = parameter(
        2048, "points", "Points drawn at random, without replacement, from each cropped scan "
        "(seeded); a scan with fewer keeps them all.", minimum=7)
    normal_neighbours: int = parameter(
        30, "points", "Nearest points of the full cropped cloud (the sample itself included) "
        "whose covariance gives each sample's normal (the paper used 10; with 30 the chain "
        "drifts far less on street scans).", minimum=3)
    normal_max_radius: float = parameter(
        math.inf, "m", "Neighbours farther than this from the sample are not used for its "
        "normal; a sample left with fewer than 3 is dropped. .inf keeps all normal_neighbours "
        "(libpointmatcher's default).", minimum=0.0, minimum_exclusive=True, allow_inf=True)
    max_correspondence_distance: float = parameter(
        1.0, "m", "A reading point is matched to its nearest reference sample only when closer "
        "than this.", minimum=0.0, minimum_exclusive=True)
    fine_correspondence_distance: float = parameter(
        0.5, "m", "When > 0 and below max_correspondence_distance, ICP refines its result in a "
        "second pass matching only within this distance (correspondences out to the main "
        "distance pull the alignment where the scans overlap in part); 0 turns it off.",
        minimum=0.0)
    fine_kernel_scale: float = parameter(
        0.0, "m", "When > 0 (and the fine pass is on), a robust pass refines the fine pass's result "
        "within the fine distance, each Gauss-Newton step weighing a point-to-plane residual r by the "
        "Geman-McClure kernel (k^2 / (k^2 + r^2))^2 of this scale k, so that moving objects and "
        "outliers pull less; 0 turns it off (least squares only).", minimum=0.0)
    fine_kernel_max_change: tuple[float, ...] = parameter(
        (0.05, 0.0087), "m, rad", "The robust pass's result is kept only when it is within this "
        "translation and rotation of the fine pass's result; farther, the kernel found another "
        "alignment instead of refining this one, and the fine pass's result stands.", length=2,
        minimum=0.0)
    max_iterations: int = parameter(
        50, "iterations", "Maximum number of point-to-plane Gauss-Newton iterations.", minimum=1)
    relative_fitness: float = parameter(
        1e-6, "", "Convergence: the fitness (matched fraction of the reading) changes by less "
        "than this fraction of its previous value (and the RMSE by less than relative_rmse).",
        minimum=0.0)
    relative_rmse: float = parameter(
        1e-6, "", "Convergence: the inlier point-to-plane RMSE changes by less than this "
        "fraction of its previous value (and the fitness by less than relative_fitness).",
        minimum=0.0)
    min_correspondences: int = parameter(
        50, "correspondences", "Fewer correspondences, at any iteration, make the registration "
        "fail (the scan is dropped as registration_failed); 6 unknowns plus one degree of "
        "freedom for the residual variance need at least 7.", minimum=7)
    sensor_noise_std: float = parameter(
        0.02, "m", "Isotropic standard deviation of each point, the sensor noise of the Censi "
        "covariance (covariance_source censi).", minimum=0.0, minimum_exclusive=True)
    seed: int = parameter(
        0, "", "Seed of the random point sampling (numpy.random.default_rng(seed)) and of the "
        "learned model's dropout masks.", minimum=0)

    def __post_init__(self) -> None:
        check_fields(self)
        if not self.min_range < self.max_range:
            raise ConfigError(f"ICPConfig needs 0 <= min_range < max_range, got "
                              f"min_range={self.min_range}, max_range={self.max_range}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "ICPConfig":
        """An ICPConfig from a flat mapping of field names; missing fields keep their
        defaults, unknown keys raise ConfigError naming them."""
        if not isinstance(values, Mapping):
            raise ConfigError(f"ICP settings must be a mapping, got {type(values).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(str(k) for k in values if k not in names)
        if unknown:
            raise ConfigError(f"unknown ICP setting(s) {unknown}; known: {sorted(names)}")
        return cls(**dict(values))

    @classmethod
    def from_record(cls, values: Mapping[str, Any]) -> "ICPConfig":
        """The ICPConfig of recorded settings (a model's metadata, a data set's manifest):
        as `from_dict`, but a field of FIELDS_ADDED that the record lacks takes the value
        of the chain that wrote it, not today's default."""
        if not isinstance(values, Mapping):
            raise ConfigError(f"ICP settings must be a mapping, got {type(values).__name__}")
        return cls.from_dict({**FIELDS_ADDED, **dict(values)})

    @classmethod
    def from_mapping(cls, document: Mapping[str, Any]) -> "ICPConfig":
        """An ICPConfig from a parsed YAML document of any accepted shape (module docstring)."""
        return cls.from_dict(_icp_section(document))

    @classmethod
    def from_yaml(cls, path: str | Path) -> "ICPConfig":
        """An ICPConfig from a YAML file: flat, with an `icp:` section, or a ROS 2 parameter
        file whose node has `ros__parameters: {icp: {...}}`."""
        path = Path(path)
        try:
            document = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as error:
            raise ConfigError(f"cannot read ICP settings from {path}: {error}") from error
        if document is None:
            document = {}
        try:
            return cls.from_mapping(document)
        except ValueError as error:
            raise ConfigError(f"{path}: {error}") from error

    def differences(self, other: "ICPConfig", ignore: tuple[str, ...] = ()) -> dict[str, tuple[Any, Any]]:
        """{field: (value here, value in `other`)} of every field whose values differ, in
        field order, leaving out the names in `ignore` (e.g. FIELDS_NOT_LEARNED). Raises
        ValueError for a field name in `ignore` that ICPConfig does not have."""
        if not isinstance(other, ICPConfig):
            raise TypeError(f"ICPConfig.differences compares with an ICPConfig, got {type(other).__name__}")
        names = [f.name for f in dataclasses.fields(self)]
        unknown = sorted(set(ignore) - set(names))
        if unknown:
            raise ValueError(f"unknown ICP setting(s) to ignore {unknown}; known: {sorted(names)}")
        return {name: (getattr(self, name), getattr(other, name)) for name in names
                if name not in ignore and getattr(self, name) != getattr(other, name)}

    def to_dict(self) -> dict[str, Any]:
        """Flat mapping of every field (YAML/JSON-writable, tuples as lists, so that a record
        read back from JSON or YAML equals it; `from_dict` reads it back)."""
        return {name: list(value) if isinstance(value, tuple) else value
                for name, value in dataclasses.asdict(self).items()}


def _icp_section(document: Mapping[str, Any]) -> Mapping[str, Any]:
    """The flat field mapping inside any accepted document shape."""
    if not isinstance(document, Mapping):
        raise ConfigError(f"ICP settings must be a mapping, got {type(document).__name__}")
    if SECTION_KEY in document:
        return _section(document[SECTION_KEY], SECTION_KEY)
    nodes = {name: body[ROS_PARAMETERS_KEY] for name, body in document.items()
             if isinstance(body, Mapping) and ROS_PARAMETERS_KEY in body}
    if not nodes:
        return document
    with_icp = {}
    for name, parameters in nodes.items():
        if not isinstance(parameters, Mapping):
            raise ConfigError(f"{name}.{ROS_PARAMETERS_KEY} must be a mapping")
        dotted = {k[len(SECTION_KEY) + 1:]: v for k, v in parameters.items()
                  if isinstance(k, str) and k.startswith(SECTION_KEY + ".")}
        if SECTION_KEY in parameters or dotted:
            nested = dict(_section(parameters.get(SECTION_KEY, {}), f"{name}.{ROS_PARAMETERS_KEY}.icp"))
            both = sorted(set(nested) & set(dotted))
            if both:
                raise ConfigError(f"{name}.{ROS_PARAMETERS_KEY} sets icp setting(s) {both} twice")
            with_icp[name] = {**nested, **dotted}
    if len(with_icp) > 1:
        raise ConfigError(f"several nodes have icp parameters: {sorted(with_icp)}")
    if not with_icp:
        raise ConfigError(f"ROS parameter file has no {SECTION_KEY} parameters "
                         f"(nodes: {sorted(nodes)})")
    return next(iter(with_icp.values()))


def _section(section: Any, where: str) -> Mapping[str, Any]:
    if section is None:
        return {}
    if not isinstance(section, Mapping):
        raise ConfigError(f"{where} must be a mapping, got {type(section).__name__}")
    return section
