"""covariance_node: PointCloud2 scans in, covariance-annotated LiDAR odometry out (rclpy).

A thin adapter over dbicp_ros.odometry.LidarOdometry: decode the scan, call the core,
convert and publish. Subscribes `points` (sensor_msgs/PointCloud2, sensor frame);
publishes `~/odom` (nav_msgs/Odometry, odom_frame -> base_frame, stamped with the scan's
stamp), `~/pose` (PoseWithCovarianceStamped), `/diagnostics` and the live topics switched
on (ros/live_topics.py). Every parameter is declared from dbicp_ros.settings; the command
line is checked first (ros/arguments.py). A processing thread takes the newest scan from a
one-slot mailbox, so latency stays bounded by one scan's processing. Topics, covariance
source and threads: docs/node.md and docs/architecture.md.
"""
from __future__ import annotations

import faulthandler
import os
import re
import sys
import threading
import time
import traceback
from collections import Counter, deque
from typing import Any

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

from dbicp_ros import cpu_affinity, native_threads
from dbicp_ros.covariance.estimate import estimate_epistemic_shares
from dbicp_ros.errors import ConfigError
from dbicp_ros.latest_mailbox import LatestMailbox
from dbicp_ros.odometry import DROP_MISSING_POINT_TIMES, DROP_REASONS, OdometryUpdate
from dbicp_ros.pipeline import calibration_note, make_odometry, resolve_covariance
from dbicp_ros.pointcloud2 import MissingField, read_xyz, read_xyz_and_field
from dbicp_ros.registration.deskew import MODE_AZIMUTH, MODE_FIELD, scan_point_times
from dbicp_ros.ros.arguments import help_text, parse_node_arguments, ros_error_text
from dbicp_ros.ros.conversions import (make_header, make_odometry_msg, make_pose_with_covariance_stamped,
                                       stamp_to_seconds)
from dbicp_ros.ros.live_topics import LiveTopics
from dbicp_ros.settings import (NODE_NAME, ParameterSpec, judge_parameter_problems, parameter_file_values,
                                parameter_specs, settings_from_parameters, unknown_parameter_problems)
from dbicp_ros.stamp_monitor import StampMonitor

DROP_DECODE_FAILED = "decode_failed"
DROP_STALE = "stale"  # replaced in the mailbox by a newer scan before it was processed
DROP_INTERNAL_ERROR = "internal_error"
NODE_DROP_REASONS = (DROP_DECODE_FAILED, DROP_STALE, *DROP_REASONS, DROP_INTERNAL_ERROR)
DROP_WARNING_PERIOD_S = 1.0  # a drop reason is logged at most once in this period
LATENCY_HISTORY = 500  # scans whose latency the status line and the summary summarise
WORKER_POLL_S = 0.2    # the processing thread checks for shutdown this often
RELIABILITY = {"best_effort": ReliabilityPolicy.BEST_EFFORT, "reliable": ReliabilityPolicy.RELIABLE}


class CovarianceNode(Node):
    """The covariance_node: see the module docstring."""

    def __init__(self, parameter_files=(), **node_kwargs):
        """`parameter_files`: the --params-file paths of the command line, checked for a
        section of this node (rclpy ignores a file keyed under another name silently).
        A start that fails (invalid parameters, an unusable model, a stop signal) destroys
        what it built, the node's DDS participant and its shared-memory segments included,
        before the error leaves."""
        super().__init__(NODE_NAME, **node_kwargs)
        self.covariance = None
        self.odometry = None
        try:
            self._start(tuple(parameter_files))
        except BaseException:
            self._release()
            raise

    def _release(self) -> None:
        """Undo a failed start: the odometry's and the estimator's workers (the learned
        model's child process), then the node itself (rcl destroys the DDS participant
        with the context's last node)."""
        try:
            if self.odometry is not None:
                self.odometry.close()
            elif self.covariance is not None and hasattr(self.covariance.estimator, "close"):
                self.covariance.estimator.close()
        finally:
            self.destroy_node()

    def _start(self, parameter_files: tuple) -> None:
        for spec in parameter_specs():
            self.declare_parameter(spec.name, spec.default, _descriptor(spec))
        self.settings = settings_from_parameters(
            {spec.name: self.get_parameter(spec.name).value for spec in parameter_specs()})
        s = self.settings
        problems = []
        name = self.get_fully_qualified_name()
        name = name[1:] if name.count("/") == 1 else name  # as `dbicp replay` names it, in the root namespace
        for path in parameter_files:
            problems += parameter_file_values(path, name)[1]
        problems += unknown_parameter_problems(self._unknown_override_names())
        for message in judge_parameter_problems(problems, s.checks.strict_parameters):
            self.get_logger().warning(message)
        cpu_affinity.configure(s.cpu_affinity.processing_cpu, s.cpu_affinity.worker_cpu)  # before any pool
        native_threads.configure(s.odometry.library_threads)  # before torch sets model_threads
        self.get_logger().info("loading the covariance source (a learned model takes seconds)")
        self.covariance = _unless_stopped(resolve_covariance, s, context=self.context)
        self.odometry = make_odometry(s, self.covariance.estimator)
        self._covariance_values = self._covariance_diagnostics()
        self._affinity_text = _affinity_text(s.cpu_affinity)
        self._library_threads_text = native_threads.describe()
        self.node_drop_counts: Counter[str] = Counter()
        self._last_drop_warning: dict[str, float] = {}
        self.scans_processed = 0
        self.updates_published = 0
        self.epistemic_warnings = 0  # scans whose epistemic share exceeded epistemic_share_warn
        self._resets_seen = 0
        self._lost_references_seen = 0
        self._worker_failures_seen = 0
        self._latencies_ms: deque[float] = deque(maxlen=LATENCY_HISTORY)
        self._status_since = (time.monotonic(), 0, 0)  # (time, scans received, published) at the last status line
        self.mailbox: LatestMailbox = LatestMailbox()
        self.input_monitor = StampMonitor(rate_window_s=s.monitoring.input_window_s)
        topics = s.topics
        points_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=topics.points_depth,
                                reliability=RELIABILITY[topics.points_reliability],
                                durability=DurabilityPolicy.VOLATILE)
        self.odom_publisher = self.create_publisher(Odometry, topics.odom_topic, 10)
        self.pose_publisher = self.create_publisher(PoseWithCovarianceStamped, topics.pose_topic, 10)
        self.diagnostics_publisher = self.create_publisher(DiagnosticArray, topics.diagnostics_topic, 10)
        self.live = LiveTopics(self, s)
        self.points_subscription = self.create_subscription(PointCloud2, topics.points_topic, self.on_points,
                                                            points_qos)
        self.status_timer = self.create_timer(s.monitoring.status_period_s, self.log_status)
        self._worker = threading.Thread(target=self._process_loop, name="dbicp_processing", daemon=True)
        self._worker.start()
        self._log_start()

    def _log_start(self) -> None:
        """The start-up lines: the covariance source, one line per topic, details at DEBUG."""
        s, logger = self.settings, self.get_logger()
        covariance = f"covariance source {self.covariance.source} ({self.covariance.reason})"
        (logger.warning if self.covariance.fallback else logger.info)(covariance)
        if self.covariance.source == "model":
            learned = self.covariance.estimator
            runtime = learned.runtime.split(" ", 1)[0]
            where = re.sub(r" \(runtime .*\)$", "", learned.worker_text())
            logger.info(f"model {learned.name} (config {learned.config_name}, sha256 {learned.sha256[:12]}, "
                        f"verified): {learned.mc_samples} MC-dropout samples, runtime {runtime}, {where}, "
                        f"calibration for {learned.calibration} sweeps")
            note = calibration_note(learned.describe(), s.deskew)
            if note is not None:
                logger.info(note)
            if s.model_runtime == "auto" and runtime == "compiled":
                logger.info(f"optional speed-up: `dbicp compile-model --model {learned.path.name} --mc-samples "
                            f"{learned.mc_samples}` builds this CPU's AOTInductor form (details at DEBUG)")
            logger.debug(f"model file {learned.path}, sha256 {learned.sha256}, runtime {learned.runtime}, "
                         f"{s.model_threads} torch thread(s), mean correction "
                         f"{'on' if s.model_mean_correction else 'off'}, input alignment {learned.input_alignment}")
        topics, frames = s.topics, s.frames
        logger.info(f"subscribed to {self.points_subscription.topic_name} (sensor_msgs/PointCloud2, "
                    f"{topics.points_reliability}, depth {topics.points_depth})")
        logger.info(f"publishing {self.odom_publisher.topic_name} (nav_msgs/Odometry, {frames.odom_frame} -> "
                    f"{frames.base_frame}), {self.pose_publisher.topic_name}, {self.diagnostics_publisher.topic_name}")
        for publisher in self.live.publishers():
            logger.info(f"publishing {publisher.topic_name} ({_message_type_name(publisher.msg_type)})")
        if self.live.tf_unavailable:
            logger.warning("publish_tf is on, but tf2_msgs is not installed (it comes with a ROS installation): "
                           f"no {frames.odom_frame} -> {frames.base_frame} transform is broadcast")
        deskew = _deskew_text(s.deskew)
        if deskew:
            logger.info(deskew.removeprefix(", "))
        logger.debug(f"threads {self._affinity_text}, {self._library_threads_text}")

    @property
    def scans_received(self) -> int:
        """PointCloud2 messages received since start."""
        return self.mailbox.received

    def on_points(self, msg: PointCloud2) -> None:
        """The subscription callback: record the stamp, hand the message to the processing
        thread (replacing one it has not taken yet). Never raises."""
        self.input_monitor.observe(stamp_to_seconds(msg.header.stamp), time.monotonic())
        self.mailbox.put(msg)

    def close(self) -> None:
        """Stop the processing thread (the scan it is processing is finished first), then
        the odometry's worker threads (the last scan's deferred normals are finished too):
        nothing runs in native code while the node and rclpy are torn down."""
        self.mailbox.close()
        self._worker.join(timeout=30.0)
        if not self._worker.is_alive():
            self.odometry.close()

    def _process_loop(self) -> None:
        """The processing thread: the newest message, one at a time, until close()."""
        cpu_affinity.start_processing_thread()
        while True:
            taken = self.mailbox.take(timeout=WORKER_POLL_S)
            if taken is None:
                if self.mailbox.closed:
                    return
                continue
            msg, waited_s = taken
            try:
                self.process_scan(msg, waited_s)
            except Exception:  # publishing after the context was shut down: the node is stopping
                if rclpy.ok(context=self.context):
                    raise
                return

    def process_scan(self, msg: PointCloud2, waited_s: float = 0.0) -> None:
        """One scan: decode, register, publish odometry and diagnostics. Never raises for
        a scan: an unexpected error is logged with its traceback and counted."""
        start = time.perf_counter()
        try:
            latency_ms, update, drop_reason = self._process(msg)
        except Exception as error:  # the node must outlive any one scan; logged with traceback
            self.node_drop_counts[DROP_INTERNAL_ERROR] += 1
            self.get_logger().error(f"scan dropped ({DROP_INTERNAL_ERROR}): {error!r}\n"
                                    f"{traceback.format_exc()}")
            latency_ms, update, drop_reason = {}, None, DROP_INTERNAL_ERROR
        self.scans_processed += 1
        latency_ms["queue"] = 1e3 * waited_s
        latency_ms["total"] = 1e3 * (time.perf_counter() - start) + latency_ms["queue"]
        self._latencies_ms.append(latency_ms["total"])
        self._report_recovery()
        shares = None if update is None else estimate_epistemic_shares(update.covariance)
        out_of_distribution = self._check_epistemic_share(shares)
        self.diagnostics_publisher.publish(self._diagnostics(msg, update, drop_reason, latency_ms,
                                                             shares, out_of_distribution))

    def _check_epistemic_share(self, shares: np.ndarray | None) -> bool:
        """Whether a scan's epistemic shares [translation, rotation] (None: the covariance
        source does not separate them) exceed monitoring's epistemic_share_warn; such a scan
        is counted and warned about (at most once a second)."""
        threshold = self.settings.monitoring.epistemic_share_warn
        if shares is None or not np.any(shares > threshold):
            return False
        self.epistemic_warnings += 1
        self._warn_throttled("epistemic_share", _epistemic_share_text(shares, threshold))
        return True

    def _report_recovery(self) -> None:
        """Warn once for each reset of the odometry (a jump back in the stamps) and each
        reference lost to its normals (the scan after it became the reference)."""
        if self.odometry.resets > self._resets_seen:
            self._resets_seen = self.odometry.resets
            self.get_logger().warning(f"time jump back: {self.odometry.last_reset_detail}; odometry reset "
                                      f"(new {self.settings.frames.odom_frame} origin, reset "
                                      f"{self.odometry.resets})")
        learned = self.covariance.estimator if self.covariance.source == "model" else None
        if learned is not None and learned.worker_failures > self._worker_failures_seen:
            self._worker_failures_seen = learned.worker_failures
            self.get_logger().warning(f"the learned model's process failed ({learned.last_worker_failure}); "
                                      "it now predicts on a thread of this process (slower, the same covariance)")
        if self.odometry.lost_references > self._lost_references_seen:
            self._lost_references_seen = self.odometry.lost_references
            self.get_logger().warning(f"re-anchored: {self.odometry.last_reanchor_detail}; this scan is the new "
                                      f"reference, the pose held over it (re-anchor {self.odometry.reanchors})")

    def _unknown_override_names(self) -> list[str]:
        """Names set by the parameter files and -p arguments of this node that it does not
        declare (rclpy keeps them in the node's parameter overrides and ignores them)."""
        return list(getattr(self, "_parameter_overrides", {}) or {})

    def _process(self, msg: PointCloud2) -> tuple[dict[str, float], OdometryUpdate | None, str | None]:
        """(latency per stage in ms, the update or None, the drop reason or None)."""
        start = time.perf_counter()
        deskew = self.settings.deskew
        stamp = stamp_to_seconds(msg.header.stamp)
        try:
            if deskew.mode == MODE_FIELD:
                points, time_values = read_xyz_and_field(msg, deskew.time_field)
            else:
                points, time_values = read_xyz(msg), None
        except MissingField as error:  # deskewing by a field the cloud does not have
            self.node_drop_counts[DROP_MISSING_POINT_TIMES] += 1
            self._warn_drop(DROP_MISSING_POINT_TIMES, f"{error} (deskew.time_field)")
            return {}, None, DROP_MISSING_POINT_TIMES
        except ValueError as error:
            self.node_drop_counts[DROP_DECODE_FAILED] += 1
            self._warn_drop(DROP_DECODE_FAILED, str(error))
            return {}, None, DROP_DECODE_FAILED
        point_times = scan_point_times(deskew, points, stamp, time_values)
        latency_ms = {"decode": 1e3 * (time.perf_counter() - start)}
        update = self.odometry.process(points, stamp, point_times)
        if update is None:
            reason = self.odometry.last_drop_reason
            if reason is not None:
                self._warn_drop(reason, self.odometry.last_drop_detail)
            return latency_ms, None, reason
        latency_ms.update({k: v for k, v in update.timings_ms.items() if k != "total"})
        latency_ms.update(update.covariance.timings_ms)  # e.g. model_inference, inside covariance
        start = time.perf_counter()
        self._publish(update)
        if self.live.enabled:
            self.live.publish(update, points, self.odometry.resets)
        latency_ms["publish"] = 1e3 * (time.perf_counter() - start)
        return latency_ms, update, None

    def _publish(self, update: OdometryUpdate) -> None:
        frames = self.settings.frames
        self.odom_publisher.publish(make_odometry_msg(
            update.stamp, frames.odom_frame, frames.base_frame, update.T_odom_base, update.cov_odom_base,
            update.twist, update.cov_twist))
        self.pose_publisher.publish(make_pose_with_covariance_stamped(
            update.stamp, frames.odom_frame, update.T_odom_base, update.cov_odom_base))
        self.updates_published += 1

    def _warn_drop(self, reason: str, detail: str | None) -> None:
        """Warn about a drop, at most once a second for each reason."""
        self._warn_throttled(reason, f"scan dropped ({reason}): {detail}")

    def _warn_throttled(self, key: str, text: str) -> None:
        """Log `text` as a warning, at most once every DROP_WARNING_PERIOD_S for each key."""
        now = time.monotonic()
        if now - self._last_drop_warning.get(key, -np.inf) >= DROP_WARNING_PERIOD_S:
            self._last_drop_warning[key] = now
            self.get_logger().warning(text)

    def drop_counts(self) -> dict[str, int]:
        """Dropped scans by reason since start (every reason listed, zeros included)."""
        counts = self.node_drop_counts + self.odometry.drop_counts
        counts[DROP_STALE] = self.mailbox.overwritten
        return {reason: int(counts.get(reason, 0)) for reason in NODE_DROP_REASONS}

    def status_line(self) -> str:
        """The periodic INFO line: input rate, scans and odometry since the last line, then
        the totals since start (`_totals_text`)."""
        now = time.monotonic()
        since, received_then, published_then = self._status_since
        self._status_since = (now, self.scans_received, self.updates_published)
        return (f"{self.scans_received - received_then} scans in {now - since:.1f} s "
                f"({self.input_monitor.input_rate_hz(now):.1f} Hz in), "
                f"{self.updates_published - published_then} odometry published; since start: "
                f"{self._totals_text()}")

    def log_status(self) -> None:
        self.get_logger().info(self.status_line())

    def summary_text(self) -> str:
        """The shutdown summary: everything the node did since start. `main` logs it under
        the node's name once the node is destroyed (by then the context may be shut down,
        and /rosout with it: a live node's logger would try to publish there)."""
        return (f"shutting down: {self.scans_received} scans received, {self.scans_processed} processed, "
                f"{self._totals_text()}")

    def _totals_text(self) -> str:
        """Odometry published, drops by reason, missing upstream, resets, re-anchors,
        latency median and max over the last LATENCY_HISTORY scans, covariance source."""
        latencies = np.array(self._latencies_ms) if self._latencies_ms else np.zeros(1)
        drops = {reason: count for reason, count in self.drop_counts().items() if count}
        epistemic = (f" ({self.epistemic_warnings} epistemic warnings)"
                     if self.covariance.source == "model" else "")
        return (f"{self.updates_published} odometry published, {_dropped_text(drops)}, "
                f"{self.input_monitor.missing_total} missing upstream, {self.odometry.resets} resets, "
                f"{self.odometry.reanchors} re-anchors, latency median {np.median(latencies):.1f} ms, "
                f"max {latencies.max():.1f} ms (last {len(self._latencies_ms)} scans), covariance "
                f"{self.covariance.source}{epistemic}")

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
                           "model.runtime": learned.runtime, "model.calibration": learned.calibration,
                           "model.calibration_std_scale": " ".join(
                               f"{v:.4g}" for v in learned.describe()["calibration_std_scale"] or [])})
        return values

    def _diagnostics(self, msg: PointCloud2, update: OdometryUpdate | None, drop_reason: str | None,
                     latency_ms: dict[str, float], shares: np.ndarray | None = None,
                     out_of_distribution: bool = False) -> DiagnosticArray:
        drops = self.drop_counts()
        now = time.monotonic()
        period = self.input_monitor.period_s
        missing_recent = self.input_monitor.missing_recent(now)
        values = {
            **self._covariance_values,
            "scans_received": self.scans_received,
            "scans_processed": self.scans_processed,
            "odometry_published": self.updates_published,
            "last_drop_reason": drop_reason or "",
            "dropped_scans_total": sum(drops.values()),
            **{f"dropped_scans.{reason}": count for reason, count in drops.items()},
            "resets": self.odometry.resets,
            "reanchors": self.odometry.reanchors,
            "prior_published": self.odometry.prior_published,
            "last_prior_detail": self.odometry.last_prior_detail or "",
            "suspect_pairs": self.odometry.suspect_pairs,
            **{f"hypotheses.{name}": count for name, count in self.odometry.hypothesis_counts.items()},
            "input_rate_hz": f"{self.input_monitor.input_rate_hz(now):.3f}",
            "sensor_period_s": f"{period:.6f}" if period is not None else "",
            "scans_missing_upstream_total": self.input_monitor.missing_total,
            "scans_missing_upstream_recent": missing_recent,
            "epistemic_warnings": self.epistemic_warnings,
            "cpu_affinity": self._affinity_text,
            "library_threads": self._library_threads_text,
            **{f"latency_ms.{stage}": f"{ms:.3f}" for stage, ms in latency_ms.items()},
        }
        if update is not None:
            cov_xi, cov_pose = update.cov_rel_sensor, update.cov_odom_base
            values.update({
                "icp.fitness": f"{update.result.fitness:.6f}",
                "icp.inlier_rmse_m": f"{update.result.inlier_rmse:.6f}",
                "icp.iterations": update.result.num_iterations,
                "icp.converged": bool(update.result.converged),
                "published": update.published,
                "failure_probability": f"{update.failure_probability:.4g}",
                "hypothesis": "" if update.hypothesis is None else update.hypothesis.chosen,
                "registration_cov_trace_translation_m2": f"{np.trace(cov_xi[:3, :3]):.6g}",
                "registration_cov_trace_rotation_rad2": f"{np.trace(cov_xi[3:, 3:]):.6g}",
                "pose_cov_trace_translation_m2": f"{np.trace(cov_pose[:3, :3]):.6g}",
                "pose_cov_trace_rotation_rad2": f"{np.trace(cov_pose[3:, 3:]):.6g}",
            })
            values.update(_learned_diagnostics(update, shares))
        if self.covariance.source == "model" and self.covariance.estimator.runtime_fallbacks is not None:
            values["model.aot_fallbacks"] = self.covariance.estimator.runtime_fallbacks
        if self.covariance.source == "model":
            values["model.input_alignment"] = self.covariance.estimator.input_alignment
            values["model.pairs_predicted_beside_icp"] = self.covariance.estimator.pairs_prepared
            values["model.worker"] = self.covariance.estimator.worker
            values["model.worker_failures"] = self.covariance.estimator.worker_failures
            values["model.last_worker_failure"] = self.covariance.estimator.last_worker_failure or ""
        status = DiagnosticStatus()
        status.name = f"{self.get_name()}: lidar odometry"
        status.hardware_id = self.settings.frames.base_frame
        warnings = []
        if out_of_distribution:
            warnings.append(_epistemic_share_text(shares, self.settings.monitoring.epistemic_share_warn))
        if self.covariance.source == "model" and self.covariance.estimator.worker_failures:
            warnings.append("the learned model's process failed: "
                            f"{self.covariance.estimator.last_worker_failure}; predicting on a thread")
        if missing_recent:
            warnings.append(f"{missing_recent} scans missing upstream in the last "
                            f"{self.input_monitor.rate_window_s:g} s (see docs/troubleshooting.md)")
        if drop_reason is not None:
            status.level = DiagnosticStatus.WARN
            status.message = f"scan dropped: {drop_reason}"
        elif warnings:
            status.level = DiagnosticStatus.WARN
            status.message = "; ".join(warnings)
        else:
            status.level = DiagnosticStatus.OK
            status.message = "odometry published" if update is not None else "first scan stored as reference"
        status.values = [KeyValue(key=key, value=str(value)) for key, value in values.items()]
        array = DiagnosticArray()
        array.header = make_header(stamp_to_seconds(msg.header.stamp), self.settings.frames.base_frame)
        array.status = [status]
        return array


def _message_type_name(msg_type) -> str:
    """"nav_msgs/Path" of a message class."""
    return f"{msg_type.__module__.split('.')[0]}/{msg_type.__name__}"


def _affinity_text(affinity) -> str:
    """"processing on CPU 0, workers on CPU 1", "not pinned" or a mix (cpu_affinity.*)."""
    def where(cpu):
        return "not pinned" if cpu is None else f"on CPU {cpu}"
    if affinity.processing_cpu is None and affinity.worker_cpu is None:
        return "not pinned"
    return f"processing {where(affinity.processing_cpu)}, workers {where(affinity.worker_cpu)}"


def _deskew_text(deskew) -> str:
    """", deskewing with the per-point field time (s, from the stamp)" or "" when off."""
    if deskew.mode == MODE_FIELD:
        return (f", deskewing with the per-point field {deskew.time_field} ({deskew.time_unit}, "
                f"{'from the stamp' if deskew.time_reference == 'stamp' else 'absolute'})")
    if deskew.mode == MODE_AZIMUTH:
        return f", deskewing with azimuth-derived point times (sweep {deskew.scan_period:g} s)"
    return ""


def _dropped_text(drops: dict[str, int]) -> str:
    """"3 dropped (decode_failed 1, stale 2)" or "0 dropped"."""
    detail = ", ".join(f"{reason} {count}" for reason, count in drops.items())
    return f"{sum(drops.values())} dropped" + (f" ({detail})" if detail else "")


def _epistemic_share_text(shares: np.ndarray, threshold: float) -> str:
    """The WARN message of a scan whose epistemic share exceeds `threshold`."""
    return (f"epistemic share {shares[0]:.2f} (translation), {shares[1]:.2f} (rotation) above "
            f"{threshold:g}: the scans are outside what the covariance model was trained on, its "
            "covariance is less trustworthy (docs/node.md, \"Epistemic share\")")


def _learned_diagnostics(update: OdometryUpdate, shares: np.ndarray | None = None) -> dict[str, str]:
    """Traces of the aleatoric and epistemic parts (m^2, rad^2), the epistemic shares
    (`shares`, covariance.estimate.epistemic_shares: fractions of the total trace) and the
    predicted mean of xi of an estimate that separates them (the learned model); empty
    otherwise."""
    estimate = update.covariance
    values = {}
    for part, cov in (("aleatoric", estimate.cov_aleatoric), ("epistemic", estimate.cov_epistemic)):
        if cov is not None:
            values[f"{part}_cov_trace_translation_m2"] = f"{np.trace(cov[:3, :3]):.6g}"
            values[f"{part}_cov_trace_rotation_rad2"] = f"{np.trace(cov[3:, 3:]):.6g}"
    if shares is not None:
        values["epistemic_share_translation"] = f"{shares[0]:.6g}"
        values["epistemic_share_rotation"] = f"{shares[1]:.6g}"
    if estimate.mean is not None:
        values["model_mean_xi"] = " ".join(f"{v:.6g}" for v in estimate.mean)
    return values


def _descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    """The read-only descriptor of a parameter: its description with the unit in brackets,
    its bounds as additional_constraints."""
    # Numbers accept ints and floats alike (YAML `1` for 1.0); settings_from_parameters
    # checks every type, so typing is left dynamic for numeric parameters.
    numeric = spec.kind in ("int", "float", "tuple[float, ...]")
    description = f"{spec.description} [{spec.unit}]" if spec.unit else spec.description
    return ParameterDescriptor(name=spec.name, description=description, read_only=True,
                               additional_constraints=spec.bounds, dynamic_typing=numeric)


STARTUP_POLL_S = 0.05


def _unless_stopped(function, *args, context):
    """`function(*args)` run on a start-up thread while this thread watches `context`.

    Loading and compiling a learned model takes seconds, inside native code that a signal
    cannot interrupt. A SIGINT or SIGTERM in that time shuts the context down (rclpy's
    handlers); the start-up then ends at once with ExternalShutdownException instead of
    finishing the load first. The abandoned thread is a daemon and holds nothing to tear
    down: `entry_point` leaves the process through os._exit. The function's own exception,
    if it raises one, is raised here."""
    outcome: dict[str, Any] = {}

    def run() -> None:
        try:
            outcome["value"] = function(*args)
        except BaseException as error:  # noqa: BLE001 - handed to the waiting thread
            outcome["error"] = error

    thread = threading.Thread(target=run, name="dbicp_startup", daemon=True)
    thread.start()
    while thread.is_alive():
        thread.join(timeout=STARTUP_POLL_S)
        if thread.is_alive() and not rclpy.ok(context=context):
            raise ExternalShutdownException(f"stopped during start-up, while running {function.__name__}")
    if "error" in outcome:
        raise outcome["error"]
    return outcome["value"]


def main(args: list[str] | None = None) -> int:
    """Entry point of the `covariance_node` executable; `args` the command line without the
    program name (None: sys.argv). Returns the exit code: 0 after --help and after SIGINT
    or SIGTERM, 2 for bad arguments, parameters or model (one line on stderr, or the
    node's FATAL log line once it exists).

    rclpy's signal handlers shut the context down on SIGINT/SIGTERM. A signal can arrive at
    any point of the start-up (while the node is being built, before the executor exists),
    so the executor is made first and any error raised once the context has been shut down
    counts as the requested stop, not as a failure."""
    argv = list(sys.argv[1:] if args is None else args)
    try:
        arguments = parse_node_arguments(argv)
    except ConfigError as error:
        print(f"{NODE_NAME}: error: {error}", file=sys.stderr)
        return 2
    if arguments.help:
        print(help_text())
        return 0
    faulthandler.enable()  # a native crash prints every thread's Python stack to stderr
    try:
        rclpy.init(args=[NODE_NAME, *arguments.ros_argv])
    except Exception as error:  # rcl's RCLError, rclpy's UnknownROSArgsError: a bad command line
        print(f"{NODE_NAME}: error: {ros_error_text(error)}", file=sys.stderr)
        return 2
    executor = SingleThreadedExecutor()
    node = None
    try:
        node = CovarianceNode(arguments.parameter_files)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException) as stop:
        if node is None and str(stop):  # a process logger: the node's /rosout is gone with the context
            rclpy.logging.get_logger(NODE_NAME).info(str(stop))
    except ConfigError as error:
        if not rclpy.ok():
            return 0
        rclpy.logging.get_logger(NODE_NAME).fatal(f"invalid configuration: {' '.join(str(error).split())}")
        return 2
    except Exception:
        if rclpy.ok():
            raise
    finally:
        summary = None
        if node is not None:
            node.close()
            summary = (node.get_name(), node.summary_text())
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        if summary is not None:
            rclpy.logging.get_logger(summary[0]).info(summary[1])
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
