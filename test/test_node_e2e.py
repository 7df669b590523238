"""covariance_node end to end: the installed executable, real PointCloud2 over DDS.

The node runs as its own process (`.venv/bin/covariance_node --ros-args --params-file
config/covariance_node.yaml` plus overrides); this test process holds a publisher node that
sends simulated scans of a street (dbicp_ros.sim, Ouster OS1-64, about 58k points) seen from a
sensor mounted on a moving base with a non-trivial extrinsic, and subscribers for the
odometry, the pose and /diagnostics. Every DDS participant uses the `ros_env` fixture.
"""
from __future__ import annotations

import dataclasses
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from dbicp_ros import se3
from dbicp_ros.registration import ICPConfig
from dbicp_ros.ros_conversions import transform_from_xyz_rpy

REPO_ROOT = Path(__file__).resolve().parents[1]
EXECUTABLE = REPO_ROOT / ".venv" / "bin" / "covariance_node"
CONFIG = REPO_ROOT / "config" / "covariance_node.yaml"
LAUNCH_FILE = REPO_ROOT / "launch" / "covariance_node.launch.py"

# Sensor mounted 0.4 m ahead, 0.1 m right, 1.73 m up, yawed 0.15 rad and pitched 0.02 rad.
MOUNT_XYZ = (0.4, -0.1, 1.73)
MOUNT_RPY = (0.0, 0.02, 0.15)
NUM_SCANS = 14
MALFORMED_AFTER = 6           # the bad clouds are sent after this many good scans
# Scan-to-scan odometry: each registration within STEP_*, the accumulated pose within 3 cm
# plus 2% of the distance driven (about 6 m) and DRIFT_ROTATION. Measured on this drive: at
# most 2.3 cm and 0.1 degree per registration, 9 cm (tolerance 16 cm) and 0.27 degree
# accumulated after 13 registrations.
STEP_POSITION_TOLERANCE_M = 0.04
STEP_ROTATION_TOLERANCE_RAD = np.deg2rad(0.25)
DRIFT_ROTATION_TOLERANCE_RAD = np.deg2rad(0.8)
DISCOVERY_TIMEOUT_S = 30.0
SCAN_TIMEOUT_S = 10.0


def flatten(parameters: dict, prefix: str = "") -> dict:
    """Nested YAML parameters as ROS's dotted names."""
    flat = {}
    for key, value in parameters.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat


# ----------------------------------------------------------------------------- configuration

def test_config_file_declares_exactly_the_node_parameters():
    from dbicp_ros.covariance_node import ICP_DESCRIPTIONS, all_parameters, settings_from_parameters

    document = yaml.safe_load(CONFIG.read_text())
    values = flatten(document["covariance_node"]["ros__parameters"])
    specs = {spec.name: spec for spec in all_parameters()}
    assert set(values) == set(specs)
    assert set(ICP_DESCRIPTIONS) == {f.name for f in dataclasses.fields(ICPConfig)}
    for spec in specs.values():
        assert len(spec.description) > 20, spec.name
    settings = settings_from_parameters(values)
    assert settings.icp_config == ICPConfig.from_yaml(CONFIG)
    assert settings.points_reliability == "best_effort" and settings.covariance_source == "hessian"
    np.testing.assert_allclose(settings.T_base_sensor, np.eye(4))


def test_settings_reject_bad_values_by_name():
    from dbicp_ros.covariance_node import settings_from_parameters

    values = flatten(yaml.safe_load(CONFIG.read_text())["covariance_node"]["ros__parameters"])
    for name, bad in [("points_qos.reliability", "sometimes"), ("points_qos.depth", 0),
                      ("covariance_source", "guess"), ("compounding_order", 3),
                      ("base_to_sensor.xyz", [0.0, 1.0]), ("mc_samples", 0),
                      ("constant_covariance_std", [0.1] * 5), ("icp.sensor_noise_std", -1.0),
                      ("icp.max_iterations", 2.5)]:
        with pytest.raises(ValueError, match=name.split(".")[-1]):
            settings_from_parameters({**values, name: bad})


def test_launch_file_compiles():
    import py_compile

    py_compile.compile(str(LAUNCH_FILE), doraise=True)
    source = LAUNCH_FILE.read_text()
    assert "generate_launch_description" in source and 'executable="covariance_node"' in source


# ----------------------------------------------------------------------------- helpers

def start_node(env: dict, log_path: Path, *overrides: str) -> subprocess.Popen:
    command = [str(EXECUTABLE), "--ros-args", "--params-file", str(CONFIG)]
    for override in overrides:
        command += ["-p", override]
    log = open(log_path, "w")
    return subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT)


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.kill()
        process.wait(timeout=10)


class Probe:
    """A node in the test process: publishes scans, records what the node publishes."""

    def __init__(self, name: str):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.points = self.node.create_publisher(PointCloud2, "points", reliable)
        self.odom, self.pose, self.diagnostics = [], [], []
        self.subscriptions = [
            self.node.create_subscription(Odometry, "/covariance_node/odom", self.odom.append, reliable),
            self.node.create_subscription(PoseWithCovarianceStamped, "/covariance_node/pose",
                                          self.pose.append, reliable),
            self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, reliable),
        ]

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if status.name.startswith("covariance_node"):
                self.diagnostics.append({kv.key: kv.value for kv in status.values})

    def spin_until(self, predicate, timeout: float, process: subprocess.Popen, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            assert process.poll() is None, f"covariance_node exited ({process.returncode}) while waiting for {what}"
            assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {what}"
            self.executor.spin_once(timeout_sec=0.02)

    def discovered(self) -> bool:
        return (self.points.get_subscription_count() >= 1
                and all(s.get_publisher_count() >= 1 for s in self.subscriptions))

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def cloud(points: np.ndarray, stamp: float, frame_id: str = "velodyne"):
    from std_msgs.msg import Header

    from dbicp_ros.pointcloud2 import create_cloud
    from dbicp_ros.ros_conversions import seconds_to_stamp

    return create_cloud(Header(stamp=seconds_to_stamp(stamp), frame_id=frame_id), points,
                        {"intensity": np.linspace(0.0, 1.0, len(points), dtype=np.float32)})


def cloud_without_z(stamp: float):
    """A PointCloud2 with x and y fields only: undecodable as a scan."""
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header

    from dbicp_ros.ros_conversions import seconds_to_stamp

    msg = PointCloud2(header=Header(stamp=seconds_to_stamp(stamp), frame_id="velodyne"),
                      height=1, width=4, point_step=8, row_step=32, is_dense=True)
    msg.fields = [PointField(name="x", offset=0, datatype=PointField.FLOAT32, count=1),
                  PointField(name="y", offset=4, datatype=PointField.FLOAT32, count=1)]
    msg.data = np.arange(8, dtype=np.float32).tobytes()
    return msg


@pytest.fixture(scope="module")
def drive():
    """Simulated scans of a street and the true base_link poses at their stamps."""
    from dbicp_ros.sim import SENSORS, make_trajectory, make_world, simulate_scan

    world = make_world("street", seed=4, length=120.0)
    rng = np.random.default_rng(4)
    trajectory = make_trajectory(world, NUM_SCANS, rng, speed_range=(3.0, 6.0), start_time=100.0)
    T_base_sensor = transform_from_xyz_rpy(MOUNT_XYZ, MOUNT_RPY)
    T_world_base = trajectory.poses @ se3.inverse(T_base_sensor)
    scans = [simulate_scan(world, SENSORS["os1_64"], T, rng) for T in trajectory.poses]
    T_odom_base = se3.inverse(T_world_base[0]) @ T_world_base
    return trajectory.stamps, scans, T_odom_base


# ----------------------------------------------------------------------------- the node

@pytest.mark.ros
def test_node_publishes_odometry_that_follows_the_motion(ros_env, tmp_path, drive):
    stamps, scans, T_odom_base_true = drive
    xyz = ",".join(str(v) for v in MOUNT_XYZ)
    rpy = ",".join(str(v) for v in MOUNT_RPY)
    process = start_node(ros_env, tmp_path / "node.log", "points_qos.reliability:=reliable",
                         "points_qos.depth:=50", f"base_to_sensor.xyz:=[{xyz}]",
                         f"base_to_sensor.rpy:=[{rpy}]")
    probe = Probe("e2e_probe")
    try:
        probe.spin_until(probe.discovered, DISCOVERY_TIMEOUT_S, process, "discovery")
        sent = 0
        for k, (stamp, points) in enumerate(zip(stamps, scans)):
            if k == MALFORMED_AFTER:
                for bad in (cloud_without_z(stamp - 0.05), cloud(np.zeros((0, 3)), stamp - 0.04)):
                    probe.points.publish(bad)
                    sent += 1
                    probe.spin_until(lambda: len(probe.diagnostics) >= sent, SCAN_TIMEOUT_S, process,
                                     f"diagnostics of malformed cloud {sent}")
            probe.points.publish(cloud(points, stamp))
            sent += 1
            probe.spin_until(lambda: len(probe.diagnostics) >= sent, SCAN_TIMEOUT_S, process,
                             f"diagnostics of scan {k}")
        probe.spin_until(lambda: len(probe.odom) >= NUM_SCANS - 1 and len(probe.pose) >= NUM_SCANS - 1,
                         SCAN_TIMEOUT_S, process, "the last odometry")

        check_odometry(probe.odom, stamps, T_odom_base_true)
        check_pose_messages(probe.pose, probe.odom)
        check_diagnostics(probe.diagnostics)

        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=15) == 0
    finally:
        stop(process)
        probe.close()
    log = (tmp_path / "node.log").read_text()
    assert "Traceback" not in log, log
    assert "decode_failed" in log and "too_few_points" in log  # drops are logged


def check_odometry(odom, stamps, T_odom_base_true) -> None:
    from dbicp_ros.ros_conversions import msg_to_pose, stamp_to_seconds

    assert len(odom) == len(stamps) - 1
    previous_trace, distance, T_previous = 0.0, 0.0, np.eye(4)
    for i, msg in enumerate(odom):
        k = i + 1  # scan 0 gives no odometry; every later scan gives one, in order
        assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
        assert abs(stamp_to_seconds(msg.header.stamp) - stamps[k]) < 1e-6
        T = msg_to_pose(msg.pose.pose)
        T_rel_true = se3.inverse(T_odom_base_true[k - 1]) @ T_odom_base_true[k]
        distance += np.linalg.norm(T_rel_true[:3, 3])
        step_error = se3.inverse(T_rel_true) @ se3.inverse(T_previous) @ T
        assert np.linalg.norm(step_error[:3, 3]) < STEP_POSITION_TOLERANCE_M, (k, step_error[:3, 3])
        assert np.linalg.norm(se3.log_so3(step_error[:3, :3])) < STEP_ROTATION_TOLERANCE_RAD, k
        error = se3.inverse(T_odom_base_true[k]) @ T
        assert np.linalg.norm(error[:3, 3]) < 0.03 + 0.02 * distance, (k, error[:3, 3])
        assert np.linalg.norm(se3.log_so3(error[:3, :3])) < DRIFT_ROTATION_TOLERANCE_RAD, k
        T_previous = T
        for name, flat in (("pose", msg.pose.covariance), ("twist", msg.twist.covariance)):
            cov = np.reshape(np.asarray(flat), (6, 6))
            np.testing.assert_array_equal(cov, cov.T, err_msg=name)
            np.linalg.cholesky(cov)  # positive definite, else LinAlgError
            assert np.all(np.diag(cov) > 0.0), name
        trace = float(np.trace(np.reshape(np.asarray(msg.pose.covariance), (6, 6))[:3, :3]))
        assert trace >= previous_trace  # the accumulated pose uncertainty only grows
        previous_trace = trace
    assert distance > 3.0
    # The twist is the body velocity of base_link: forward at the driven speed (3-6 m/s).
    speeds = np.array([msg.twist.twist.linear.x for msg in odom])
    assert np.all((speeds > 2.0) & (speeds < 7.0)), speeds


def check_pose_messages(poses, odom) -> None:
    assert len(poses) == len(odom)
    for pose, o in zip(poses, odom):
        assert pose.header.frame_id == "odom" and pose.header.stamp == o.header.stamp
        assert pose.pose.pose == o.pose.pose
        assert list(pose.pose.covariance) == list(o.pose.covariance)


def check_diagnostics(diagnostics) -> None:
    assert len(diagnostics) == NUM_SCANS + 2
    last = diagnostics[-1]
    assert last["covariance_source"] == "hessian"
    assert last["dropped_scans.decode_failed"] == "1"
    assert last["dropped_scans.too_few_points"] == "1"
    assert last["dropped_scans_total"] == "2"
    assert int(last["odometry_published"]) == NUM_SCANS - 1
    assert int(last["icp.iterations"]) >= 1 and 0.5 < float(last["icp.fitness"]) <= 1.0
    assert float(last["registration_cov_trace_translation_m2"]) > 0.0
    for stage in ("decode", "preprocess", "registration", "covariance", "publish", "total"):
        assert float(last[f"latency_ms.{stage}"]) >= 0.0
    malformed = diagnostics[MALFORMED_AFTER: MALFORMED_AFTER + 2]
    assert [d["last_drop_reason"] for d in malformed] == ["decode_failed", "too_few_points"]


@pytest.mark.ros
def test_node_exits_cleanly_on_sigterm(ros_env, tmp_path):
    process = start_node(ros_env, tmp_path / "node.log")
    probe = Probe("sigterm_probe")
    try:
        probe.spin_until(probe.discovered, DISCOVERY_TIMEOUT_S, process, "discovery")
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=15) == 0
    finally:
        stop(process)
        probe.close()
    assert "Traceback" not in (tmp_path / "node.log").read_text()


@pytest.mark.ros
@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGINT])
def test_node_exits_cleanly_when_stopped_during_start_up(ros_env, tmp_path, stop_signal):
    """A stop signal that lands while the node is still being built (its participant is in
    the graph, its executor may not exist yet) is a clean stop, not a traceback."""
    process = start_node(ros_env, tmp_path / "node.log")
    probe = Probe("startup_probe")
    try:
        probe.spin_until(lambda: "covariance_node" in probe.node.get_node_names(),
                         DISCOVERY_TIMEOUT_S, process, "the node in the graph")
        process.send_signal(stop_signal)
        assert process.wait(timeout=15) == 0
    finally:
        stop(process)
        probe.close()
    assert "Traceback" not in (tmp_path / "node.log").read_text()


def test_node_refuses_the_model_source_until_it_exists(ros_env, tmp_path):
    process = start_node(ros_env, tmp_path / "node.log", "covariance_source:=model")
    try:
        assert process.wait(timeout=30) == 2
    finally:
        stop(process)
    log = (tmp_path / "node.log").read_text()
    assert "covariance_source 'model' needs" in log and "Traceback" not in log
