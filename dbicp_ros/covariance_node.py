"""covariance_node: PointCloud2 scans in, covariance-annotated LiDAR odometry out (rclpy).

A thin adapter over dbicp_ros.odometry.LidarOdometry: decode the scan, call the core,
convert and publish. Topics (names are parameters; `~` is the node's namespace):

- subscribes `points` (sensor_msgs/PointCloud2, sensor frame; sensor-data QoS with
  configurable reliability and depth),
- publishes `~/odom` (nav_msgs/Odometry, header.frame_id = odom_frame, child_frame_id =
  base_frame, stamped with the scan's stamp), `~/pose` (PoseWithCovarianceStamped of the
  same pose) and `/diagnostics` (diagnostic_msgs/DiagnosticArray, one status per scan).

Covariance conventions of the messages: see dbicp_ros/ros_conversions.py and README.md ("Covariance in the ROS messages").
Covariance source: `covariance_source` auto (default) resolves at start to model when the
model file named by `model_path` exists, else to hessian (`resolve_node_estimator`); the
learned model is verified (sha256 against the manifest beside it) and checked against the
icp.* parameters, and runs `mc_samples` MC-dropout passes per scan
(dbicp_ros/covariance/learned.py).
Every parameter is declared below with its description and units; config/covariance_node.yaml
holds the defaults in the standard `covariance_node: {ros__parameters: {...}}` form.
"""
from __future__ import annotations

import dataclasses
import faulthandler
import os
import sys
import time
import traceback
from collections import Counter
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2

from dbicp_ros.covariance.estimators import CovarianceEstimator, make_covariance_estimator
from dbicp_ros.errors import ConfigError
from dbicp_ros.model_files import SOURCE_CHOICES, existing_model_file, resolve_covariance_source
from dbicp_ros.odometry import DROP_REASONS, LidarOdometry, OdometryUpdate
from dbicp_ros.pointcloud2 import read_xyz
from dbicp_ros.registration import ICPConfig
from dbicp_ros.ros_conversions import (make_header, make_odometry_msg, make_pose_with_covariance_stamped,
                                       stamp_to_seconds, transform_from_xyz_rpy)

NODE_NAME = "covariance_node"
DROP_DECODE_FAILED = "decode_failed"
DROP_INTERNAL_ERROR = "internal_error"
NODE_DROP_REASONS = (DROP_DECODE_FAILED, *DROP_REASONS, DROP_INTERNAL_ERROR)
DROP_WARNING_PERIOD_S = 1.0  # a drop reason is logged at most once in this period
RELIABILITY = {"best_effort": ReliabilityPolicy.BEST_EFFORT, "reliable": ReliabilityPolicy.RELIABLE}


@dataclass(frozen=True)
class ParameterSpec:
    """A node parameter: dotted name, default value and description (with units)."""

    name: str
    default: Any
    description: str


NODE_PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec("points_topic", "points", "Input sensor_msgs/PointCloud2 topic; points in the sensor frame [m]."),
    ParameterSpec("odom_topic", "~/odom", "Output nav_msgs/Odometry topic."),
    ParameterSpec("pose_topic", "~/pose", "Output geometry_msgs/PoseWithCovarianceStamped topic."),
    ParameterSpec("diagnostics_topic", "/diagnostics", "Output diagnostic_msgs/DiagnosticArray topic."),
    ParameterSpec("points_qos.reliability", "best_effort",
                  "Reliability of the points subscription: best_effort (sensor-data QoS, matches "
                  "any publisher) or reliable (needs a reliable publisher)."),
    ParameterSpec("points_qos.depth", 5, "Queue depth of the points subscription [messages], >= 1."),
    ParameterSpec("odom_frame", "odom", "Fixed odometry frame: the pose of base_frame at the first scan (REP 105)."),
    ParameterSpec("base_frame", "base_link", "Robot frame; child_frame_id of the odometry."),
    ParameterSpec("base_to_sensor.xyz", [0.0, 0.0, 0.0],
                  "Position of the sensor frame in base_frame [m] (x, y, z); fixed extrinsic T_base_sensor."),
    ParameterSpec("base_to_sensor.rpy", [0.0, 0.0, 0.0],
                  "Orientation of the sensor frame in base_frame [rad] (roll, pitch, yaw; URDF "
                  "convention R = Rz(yaw) Ry(pitch) Rx(roll))."),
    ParameterSpec("min_points", 100, "Scans with fewer finite points are dropped [points], >= 1."),
    ParameterSpec("compounding_order", 4,
                  "Order of the pose covariance compounding, 2 or 4 (Barfoot and Furgale 2014) [-]."),
    ParameterSpec("covariance_source", "auto",
                  "Covariance of each registration: auto (model when the file named by model_path "
                  "exists, else hessian; resolved at start), model (learned network, MC dropout), "
                  "hessian (residual variance x inverse Gauss-Newton information), censi (Censi "
                  "2007 closed form, sensor noise icp.sensor_noise_std), constant "
                  "(constant_covariance_std)."),
    ParameterSpec("constant_covariance_std", [0.02, 0.02, 0.02, 0.002, 0.002, 0.002],
                  "Standard deviations of xi = [rho; phi] for covariance_source constant "
                  "[m, m, m, rad, rad, rad], all > 0."),
    ParameterSpec("model_path", "realtime.pt",
                  "Exported covariance model (NAME.pt with NAME.json and manifest.json beside it) "
                  "for covariance_source model or auto; a relative path is looked up in the "
                  "installed share/dbicp_ros/models (ament index), else the source tree's models/."),
    ParameterSpec("mc_samples", 20,
                  "Monte-Carlo dropout passes of the learned model per scan [samples], >= 1; "
                  "covariance = cov(mu_1..N) + mean(Sigma_1..N)."),
    ParameterSpec("model_threads", 1,
                  "torch CPU threads for the learned model, set at start [threads], >= 1 (1 is "
                  "robust on a shared CPU: 2 threads next to a busy core were 10-15x slower)."),
    ParameterSpec("model_mean_correction", False,
                  "Correct T_hat by the learned model's predicted mean of xi, T_hat exp(mean), "
                  "before the extrinsic and compounding (beyond the paper; needs the model)."),
)

# One description per ICPConfig field, under the `icp.` prefix (test_node_e2e checks that
# every field has one).
ICP_DESCRIPTIONS: dict[str, str] = {
    "min_range": "Points closer to the sensor origin are cropped before sampling [m].",
    "max_range": "Points farther from the sensor origin are cropped before sampling [m].",
    "num_samples": "Points randomly sampled from each cropped scan for ICP [points].",
    "normal_neighbours": "Nearest points of the full cropped cloud used for each normal [points], >= 3.",
    "normal_max_radius": "Neighbours farther than this are not used for a normal [m]; .inf keeps all.",
    "max_correspondence_distance": "Largest distance of an ICP correspondence [m].",
    "max_iterations": "Maximum number of point-to-plane Gauss-Newton iterations [-].",
    "relative_fitness": "Convergence: relative change of the fitness below this [-] (and rmse).",
    "relative_rmse": "Convergence: relative change of the inlier RMSE below this [-] (and fitness).",
    "min_correspondences": "Fewer ICP correspondences make the registration fail (dropped scan) [-], >= 7.",
    "sensor_noise_std": "Isotropic point noise standard deviation, used by covariance_source censi [m].",
    "seed": "Seed of the random point sampling and of the learned model's dropout masks [-].",
}


def icp_parameters() -> tuple[ParameterSpec, ...]:
    """`icp.<field>` parameters for every ICPConfig field, defaults from ICPConfig()."""
    defaults = ICPConfig()
    return tuple(
        ParameterSpec(f"icp.{f.name}", getattr(defaults, f.name),
                      ICP_DESCRIPTIONS.get(f.name, f"ICPConfig.{f.name} (dbicp_ros/registration/config.py)."))
        for f in dataclasses.fields(ICPConfig))


def all_parameters() -> tuple[ParameterSpec, ...]:
    """Every parameter the node declares."""
    return NODE_PARAMETERS + icp_parameters()


@dataclass(frozen=True)
class NodeSettings:
    """Validated node configuration (see NODE_PARAMETERS for meanings and units)."""

    points_topic: str
    odom_topic: str
    pose_topic: str
    diagnostics_topic: str
    points_reliability: str
    points_depth: int
    odom_frame: str
    base_frame: str
    T_base_sensor: np.ndarray
    min_points: int
    compounding_order: int
    covariance_source: str          # as requested: auto or a source (resolve_node_estimator)
    constant_covariance_std: list[float]
    model_path: str
    mc_samples: int
    model_threads: int
    model_mean_correction: bool
    icp_config: ICPConfig


def settings_from_parameters(values: Mapping[str, Any]) -> NodeSettings:
    """Validate parameter values (name -> value, every name of all_parameters()); raises
    ValueError naming the offending parameter."""
    reliability = _string(values, "points_qos.reliability")
    if reliability not in RELIABILITY:
        raise ValueError(f"parameter points_qos.reliability must be one of {sorted(RELIABILITY)}, "
                         f"got {reliability!r}")
    source = _string(values, "covariance_source")
    if source not in SOURCE_CHOICES:
        raise ValueError(f"parameter covariance_source must be one of {SOURCE_CHOICES}, got {source!r}")
    order = _integer(values, "compounding_order", minimum=2)
    if order not in (2, 4):
        raise ValueError(f"parameter compounding_order must be 2 or 4, got {order}")
    icp_values = {spec.name.removeprefix("icp."): values[spec.name] for spec in icp_parameters()}
    try:
        icp_config = ICPConfig.from_dict(icp_values)
    except (TypeError, ValueError) as error:
        raise ValueError(f"icp parameters: {error}") from error
    return NodeSettings(
        points_topic=_string(values, "points_topic", non_empty=True),
        odom_topic=_string(values, "odom_topic", non_empty=True),
        pose_topic=_string(values, "pose_topic", non_empty=True),
        diagnostics_topic=_string(values, "diagnostics_topic", non_empty=True),
        points_reliability=reliability,
        points_depth=_integer(values, "points_qos.depth", 1),
        odom_frame=_string(values, "odom_frame", non_empty=True),
        base_frame=_string(values, "base_frame", non_empty=True),
        T_base_sensor=transform_from_xyz_rpy(_numbers(values, "base_to_sensor.xyz", 3),
                                             _numbers(values, "base_to_sensor.rpy", 3)),
        min_points=_integer(values, "min_points", 1),
        compounding_order=order,
        covariance_source=source,
        constant_covariance_std=_numbers(values, "constant_covariance_std", 6, positive=True),
        model_path=_string(values, "model_path"),
        mc_samples=_integer(values, "mc_samples", 1),
        model_threads=_integer(values, "model_threads", 1),
        model_mean_correction=_boolean(values, "model_mean_correction"),
        icp_config=icp_config,
    )


@dataclass(frozen=True)
class ResolvedCovariance:
    """The covariance source the node runs: `source` (never auto), `reason` (why: auto's
    choice), `estimator` (make_covariance_estimator's CovarianceEstimator)."""

    source: str
    reason: str
    estimator: CovarianceEstimator


def resolve_node_estimator(settings: NodeSettings) -> ResolvedCovariance:
    """Resolve covariance_source (auto -> model or hessian) and the model file, and build
    the estimator; raises ConfigError for a missing model or model_mean_correction without
    the model, ModelError for an unverifiable model or one whose ICP settings differ from
    the icp.* parameters."""
    source, reason = resolve_covariance_source(settings.covariance_source, settings.model_path)
    if settings.model_mean_correction and source != "model":
        raise ConfigError(f"parameter model_mean_correction needs the learned model, but the covariance "
                          f"source is {source} ({reason})")
    params = {
        "hessian": {},
        "censi": {"sensor_noise_std": settings.icp_config.sensor_noise_std},
        "constant": {"std": settings.constant_covariance_std},
        "model": {"model_path": existing_model_file(settings.model_path) if source == "model" else None,
                  "icp_config": settings.icp_config,
                  "mc_samples": settings.mc_samples, "seed": settings.icp_config.seed,
                  "num_threads": settings.model_threads,
                  "mean_correction": settings.model_mean_correction},
    }[source]
    return ResolvedCovariance(source, reason, make_covariance_estimator(source, **params))


def _string(values, name: str, non_empty: bool = False) -> str:
    value = values[name]
    if not isinstance(value, str) or (non_empty and not value):
        raise ValueError(f"parameter {name} must be a{' non-empty' if non_empty else ''} string, got {value!r}")
    return value


def _boolean(values, name: str) -> bool:
    value = values[name]
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"parameter {name} must be true or false, got {value!r}")
    return bool(value)


def _integer(values, name: str, minimum: int | None) -> int:
    value = values[name]
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"parameter {name} must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"parameter {name} must be >= {minimum}, got {value}")
    return int(value)


def _number(values, name: str, positive: bool = False) -> float:
    value = values[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f"parameter {name} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise ValueError(f"parameter {name} must be > 0, got {value}")
    return float(value)


def _numbers(values, name: str, count: int, positive: bool = False) -> list[float]:
    value = values[name]
    items = list(value) if isinstance(value, (list, tuple, np.ndarray)) else None
    if items is None or len(items) != count:
        raise ValueError(f"parameter {name} must be a list of {count} numbers, got {value!r}")
    return [_number({name: item}, name, positive) for item in items]


class CovarianceNode(Node):
    """The covariance_node: see the module docstring."""

    def __init__(self, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        for spec in all_parameters():
            self.declare_parameter(spec.name, spec.default, _descriptor(spec))
        try:
            self.settings = settings_from_parameters(
                {spec.name: self.get_parameter(spec.name).value for spec in all_parameters()})
        except ValueError as error:  # parameter validation only: every such error is a bad value
            raise ConfigError(str(error)) from error
        s = self.settings
        self.covariance = resolve_node_estimator(s)
        self.odometry = LidarOdometry(s.icp_config, self.covariance.estimator, s.T_base_sensor,
                                      order=s.compounding_order, min_points=s.min_points,
                                      mean_correction=s.model_mean_correction)
        self._covariance_values = self._covariance_diagnostics()
        self.node_drop_counts: Counter[str] = Counter()
        self._last_drop_warning: dict[str, float] = {}
        self.scans_received = 0
        self.updates_published = 0
        points_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=s.points_depth,
                                reliability=RELIABILITY[s.points_reliability],
                                durability=DurabilityPolicy.VOLATILE)
        self.odom_publisher = self.create_publisher(Odometry, s.odom_topic, 10)
        self.pose_publisher = self.create_publisher(PoseWithCovarianceStamped, s.pose_topic, 10)
        self.diagnostics_publisher = self.create_publisher(DiagnosticArray, s.diagnostics_topic, 10)
        self.points_subscription = self.create_subscription(PointCloud2, s.points_topic, self.on_points,
                                                            points_qos)
        self.get_logger().info(f"covariance source {self.covariance.source} ({self.covariance.reason})")
        if self.covariance.source == "model":
            learned = self.covariance.estimator
            self.get_logger().info(
                f"learned covariance model {learned.path} (config {learned.config_name}, sha256 "
                f"{learned.sha256}, verified against its manifest), {learned.mc_samples} MC-dropout "
                f"samples, {s.model_threads} torch thread(s), mean correction "
                f"{'on' if s.model_mean_correction else 'off'}")
        self.get_logger().info(
            f"registering {self.points_subscription.topic_name} ({s.points_reliability}, depth "
            f"{s.points_depth}), covariance {self.covariance.source}, publishing "
            f"{self.odom_publisher.topic_name} in {s.odom_frame} -> {s.base_frame}")

    def on_points(self, msg: PointCloud2) -> None:
        """One scan: decode, register, publish odometry and diagnostics. Never raises."""
        self.scans_received += 1
        start = time.perf_counter()
        try:
            latency_ms, update, drop_reason = self._process(msg)
        except Exception as error:  # the node must outlive any one scan; logged with traceback
            self.node_drop_counts[DROP_INTERNAL_ERROR] += 1
            self.get_logger().error(f"scan dropped ({DROP_INTERNAL_ERROR}): {error!r}\n"
                                    f"{traceback.format_exc()}")
            latency_ms, update, drop_reason = {}, None, DROP_INTERNAL_ERROR
        latency_ms["total"] = 1e3 * (time.perf_counter() - start)
        self.diagnostics_publisher.publish(self._diagnostics(msg, update, drop_reason, latency_ms))

    def _process(self, msg: PointCloud2) -> tuple[dict[str, float], OdometryUpdate | None, str | None]:
        """(latency per stage in ms, the update or None, the drop reason or None)."""
        start = time.perf_counter()
        try:
            points = read_xyz(msg)
        except ValueError as error:
            self.node_drop_counts[DROP_DECODE_FAILED] += 1
            self._warn_drop(DROP_DECODE_FAILED, str(error))
            return {}, None, DROP_DECODE_FAILED
        latency_ms = {"decode": 1e3 * (time.perf_counter() - start)}
        update = self.odometry.process(points, stamp_to_seconds(msg.header.stamp))
        if update is None:
            reason = self.odometry.last_drop_reason
            if reason is not None:
                self._warn_drop(reason, self.odometry.last_drop_detail)
            return latency_ms, None, reason
        latency_ms.update({k: v for k, v in update.timings_ms.items() if k != "total"})
        latency_ms.update(update.covariance.timings_ms)  # e.g. model_inference, inside covariance
        start = time.perf_counter()
        self._publish(update)
        latency_ms["publish"] = 1e3 * (time.perf_counter() - start)
        return latency_ms, update, None

    def _publish(self, update: OdometryUpdate) -> None:
        s = self.settings
        self.odom_publisher.publish(make_odometry_msg(
            update.stamp, s.odom_frame, s.base_frame, update.T_odom_base, update.cov_odom_base,
            update.twist, update.cov_twist))
        self.pose_publisher.publish(make_pose_with_covariance_stamped(
            update.stamp, s.odom_frame, update.T_odom_base, update.cov_odom_base))
        self.updates_published += 1

    def _warn_drop(self, reason: str, detail: str | None) -> None:
        """Warn about a drop, at most once a second for each reason."""
        now = time.monotonic()
        if now - self._last_drop_warning.get(reason, -np.inf) >= DROP_WARNING_PERIOD_S:
            self._last_drop_warning[reason] = now
            self.get_logger().warning(f"scan dropped ({reason}): {detail}")

    def drop_counts(self) -> dict[str, int]:
        """Dropped scans by reason since start (every reason listed, zeros included)."""
        counts = self.node_drop_counts + self.odometry.drop_counts
        return {reason: int(counts.get(reason, 0)) for reason in NODE_DROP_REASONS}

    def _covariance_diagnostics(self) -> dict[str, Any]:
        """The diagnostics values of the covariance source that do not change per scan."""
        values: dict[str, Any] = {"covariance_source": self.covariance.source,
                                  "covariance_source_requested": self.settings.covariance_source,
                                  "covariance_source_reason": self.covariance.reason}
        if self.covariance.source == "model":
            learned = self.covariance.estimator
            values.update({"model.name": learned.name, "model.path": str(learned.path),
                           "model.config": learned.config_name, "model.sha256": learned.sha256,
                           "model.mc_samples": learned.mc_samples,
                           "model.threads": self.settings.model_threads,
                           "model.mean_correction": self.settings.model_mean_correction,
                           "model.calibration_std_scale": " ".join(
                               f"{v:.4g}" for v in learned.describe()["calibration_std_scale"] or [])})
        return values

    def _diagnostics(self, msg: PointCloud2, update: OdometryUpdate | None, drop_reason: str | None,
                     latency_ms: dict[str, float]) -> DiagnosticArray:
        drops = self.drop_counts()
        values = {
            **self._covariance_values,
            "scans_received": self.scans_received,
            "odometry_published": self.updates_published,
            "last_drop_reason": drop_reason or "",
            "dropped_scans_total": sum(drops.values()),
            **{f"dropped_scans.{reason}": count for reason, count in drops.items()},
            **{f"latency_ms.{stage}": f"{ms:.3f}" for stage, ms in latency_ms.items()},
        }
        if update is not None:
            cov_xi, cov_pose = update.cov_rel_sensor, update.cov_odom_base
            values.update({
                "icp.fitness": f"{update.result.fitness:.6f}",
                "icp.inlier_rmse_m": f"{update.result.inlier_rmse:.6f}",
                "icp.iterations": update.result.num_iterations,
                "icp.converged": bool(update.result.converged),
                "registration_cov_trace_translation_m2": f"{np.trace(cov_xi[:3, :3]):.6g}",
                "registration_cov_trace_rotation_rad2": f"{np.trace(cov_xi[3:, 3:]):.6g}",
                "pose_cov_trace_translation_m2": f"{np.trace(cov_pose[:3, :3]):.6g}",
                "pose_cov_trace_rotation_rad2": f"{np.trace(cov_pose[3:, 3:]):.6g}",
            })
            values.update(_learned_diagnostics(update))
        status = DiagnosticStatus()
        status.name = f"{self.get_name()}: lidar odometry"
        status.hardware_id = self.settings.base_frame
        if drop_reason is not None:
            status.level = DiagnosticStatus.WARN
            status.message = f"scan dropped: {drop_reason}"
        else:
            status.level = DiagnosticStatus.OK
            status.message = "odometry published" if update is not None else "first scan stored as reference"
        status.values = [KeyValue(key=key, value=str(value)) for key, value in values.items()]
        array = DiagnosticArray()
        array.header = make_header(stamp_to_seconds(msg.header.stamp), self.settings.base_frame)
        array.status = [status]
        return array


def _learned_diagnostics(update: OdometryUpdate) -> dict[str, str]:
    """Traces of the aleatoric and epistemic parts (m^2, rad^2) and the predicted mean of xi
    of an estimate that separates them (the learned model); empty otherwise."""
    estimate = update.covariance
    values = {}
    for part, cov in (("aleatoric", estimate.cov_aleatoric), ("epistemic", estimate.cov_epistemic)):
        if cov is not None:
            values[f"{part}_cov_trace_translation_m2"] = f"{np.trace(cov[:3, :3]):.6g}"
            values[f"{part}_cov_trace_rotation_rad2"] = f"{np.trace(cov[3:, 3:]):.6g}"
    if estimate.mean is not None:
        values["model_mean_xi"] = " ".join(f"{v:.6g}" for v in estimate.mean)
    return values


def _descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    # Numbers accept ints and floats alike (YAML `1` for 1.0); settings_from_parameters
    # checks every type, so typing is left dynamic for numeric parameters.
    numeric = isinstance(spec.default, (int, float, list)) and not isinstance(spec.default, bool)
    return ParameterDescriptor(name=spec.name, description=spec.description, read_only=True,
                               dynamic_typing=numeric)


def main(args: list[str] | None = None) -> int:
    """Entry point of the `covariance_node` executable; returns the exit code (0 after
    SIGINT or SIGTERM, 2 when the parameters are invalid).

    rclpy's signal handlers shut the context down on SIGINT/SIGTERM. A signal can arrive at
    any point of the start-up (while the node is being built, before the executor exists),
    so the executor is made first and any error raised once the context has been shut down
    counts as the requested stop, not as a failure."""
    faulthandler.enable()  # a native crash prints every thread's Python stack to stderr
    rclpy.init(args=args)
    executor = SingleThreadedExecutor()
    node = None
    try:
        node = CovarianceNode()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ConfigError as error:
        if not rclpy.ok():
            return 0
        rclpy.logging.get_logger(NODE_NAME).fatal(f"invalid configuration: {error}")
        return 2
    except Exception:
        if rclpy.ok():
            raise
    finally:
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def entry_point() -> None:
    """The `covariance_node` console script: run `main`, then leave the process at once.

    By then the node, its executor and the rclpy context have been torn down cleanly (the
    graph has seen the node leave). Python's own interpreter finalisation, which would run
    next, destroys the native runtimes this process holds (Fast DDS, OpenMP, numpy/scipy) in
    no defined order, and rclpy processes are known to crash there now and then (exit code
    -11 after Ctrl-C); nothing is left to clean up, so the process exits with main's code
    without it, after flushing its output."""
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    entry_point()
