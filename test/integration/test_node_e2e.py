"""covariance_node end to end: the installed executable, real PointCloud2 over DDS.

The node runs as its own process (`.venv/bin/covariance_node --ros-args --params-file
config/covariance_node.yaml` plus overrides); this test process holds a publisher node that
sends simulated scans of a street (dbicp_ros.sim, Ouster OS1-64, about 58k points) seen from a
sensor mounted on a moving base with a non-trivial extrinsic, and subscribers for the
odometry, the pose and /diagnostics. Every DDS participant uses the `ros_env` fixture.
The learned covariance runs with a tiny network exported by the model package into
tmp_path (random weights: what is checked is the plumbing, not the covariance's accuracy).
"""
from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from dbicp_ros import se3
from dbicp_ros.registration import ICPConfig

REPO_ROOT = Path(__file__).resolve().parents[2]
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
DISCOVERY_TIMEOUT_S = 90.0  # the node verifies, compiles and warms the model up before it subscribes
SCAN_TIMEOUT_S = 10.0
CPUS = sorted(os.sched_getaffinity(0))  # the CPUs the node may be pinned to


# ----------------------------------------------------------------------------- launch file

def test_launch_file_compiles():
    import py_compile

    py_compile.compile(str(LAUNCH_FILE), doraise=True)
    source = LAUNCH_FILE.read_text()
    assert "generate_launch_description" in source and 'executable="covariance_node"' in source
    # bag:=PATH starts `dbicp play` beside the node, on the node's input topic, with the same profile
    import ast

    tree = ast.parse(source)
    declared = [node.args[0].value for node in ast.walk(tree) if isinstance(node, ast.Call)
                and getattr(node.func, "id", "") == "DeclareLaunchArgument"]
    assert declared == ["params_file", "points_topic", "fastdds_profile", "bag", "bag_rate", "bag_loop"]
    assert 'executable="dbicp"' in source and '"play", bag, "--topic", points_topic' in source
    assert "condition=IfCondition" in source and source.count("additional_env=profile_env") == 2
    from dbicp_ros import cli

    parser = cli.build_parser()  # the player's arguments as the launch file passes them
    for loop in ("--loop", "--no-loop"):
        args = parser.parse_args(["play", "x.mcap", "--topic", "points", "--rate", "1.0", "--no-progress", loop])
        assert args.loop is (loop == "--loop")


# ----------------------------------------------------------------------------- helpers

def start_node(env: dict, log_path: Path, *overrides: str) -> subprocess.Popen:
    command = [str(EXECUTABLE), "--ros-args", "--params-file", str(CONFIG)]
    for override in overrides:
        command += ["-p", override]
    log = open(log_path, "w")
    process = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT)
    process.log_path = log_path
    return process


def node_log(process: subprocess.Popen) -> str:
    """The node's log, for assertion messages."""
    return Path(process.log_path).read_text(errors="replace")[-4000:]


def stop_cleanly(process: subprocess.Popen) -> None:
    """SIGINT, after which the node must exit with code 0 (its log in the message)."""
    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=15) == 0, node_log(process)


def clean_log(path: Path) -> str:
    """The node's log at `path`, which must hold no traceback."""
    log = Path(path).read_text()
    assert "Traceback" not in log, log
    return log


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
                values = {kv.key: kv.value for kv in status.values}
                values["_level"], values["_message"] = int.from_bytes(status.level, "little"), status.message
                self.diagnostics.append(values)

    def spin_until(self, predicate, timeout: float, process: subprocess.Popen, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            assert process.poll() is None, f"covariance_node exited ({process.returncode}) while waiting for {what}"
            assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {what}"
            self.executor.spin_once(timeout_sec=0.02)

    def play_one_by_one(self, stamps, scans, count: int, process: subprocess.Popen) -> None:
        """Publish the first `count` scans, each after the node's diagnostics of the one before."""
        for k in range(count):
            self.points.publish(cloud(scans[k], stamps[k]))
            self.spin_until(lambda: len(self.diagnostics) > k, SCAN_TIMEOUT_S, process, f"diagnostics of scan {k}")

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
    from dbicp_ros.ros.conversions import seconds_to_stamp

    return create_cloud(Header(stamp=seconds_to_stamp(stamp), frame_id=frame_id), points,
                        {"intensity": np.linspace(0.0, 1.0, len(points), dtype=np.float32)})


def cloud_without_z(stamp: float):
    """A PointCloud2 with x and y fields only: undecodable as a scan."""
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header

    from dbicp_ros.ros.conversions import seconds_to_stamp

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
    T_base_sensor = se3.transform_from_xyz_rpy(MOUNT_XYZ, MOUNT_RPY)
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

        stop_cleanly(process)
    finally:
        stop(process)
        probe.close()
    log = clean_log(tmp_path / "node.log")
    assert "decode_failed" in log and "too_few_points" in log  # drops are logged


def check_odometry(odom, stamps, T_odom_base_true) -> None:
    from dbicp_ros.ros.conversions import msg_to_pose, stamp_to_seconds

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
    from dbicp_ros.model_paths import resolve_covariance_source

    assert len(diagnostics) == NUM_SCANS + 2
    last = diagnostics[-1]
    # The default `auto`: the shipped model when models/v2_4.pt is present, else hessian.
    assert last["covariance_source_requested"] == "auto"
    assert last["covariance_source"] == resolve_covariance_source("auto", "v2_4.pt")[0]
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


def describe_node_parameters(probe: Probe, process: subprocess.Popen, names: list[str]) -> list:
    """The node's ParameterDescriptors of `names`, through its describe_parameters service."""
    from rcl_interfaces.srv import DescribeParameters

    client = probe.node.create_client(DescribeParameters, "/covariance_node/describe_parameters")
    probe.spin_until(client.service_is_ready, DISCOVERY_TIMEOUT_S, process, "describe_parameters")
    future = client.call_async(DescribeParameters.Request(names=names))
    probe.spin_until(future.done, SCAN_TIMEOUT_S, process, "the parameter descriptors")
    return list(future.result().descriptors)


@pytest.mark.ros
def test_node_exits_cleanly_on_sigterm(ros_env, tmp_path):
    """The installed node declares every parameter of dbicp_ros.settings with its metadata
    (read over DDS), and SIGTERM stops it with exit code 0."""
    from dbicp_ros.settings import parameter_specs

    process = start_node(ros_env, tmp_path / "node.log")
    probe = Probe("sigterm_probe")
    try:
        probe.spin_until(probe.discovered, DISCOVERY_TIMEOUT_S, process, "discovery")
        specs = parameter_specs()
        descriptors = describe_node_parameters(probe, process, [spec.name for spec in specs])
        assert [d.name for d in descriptors] == [spec.name for spec in specs]
        for spec, descriptor in zip(specs, descriptors):
            assert descriptor.description.startswith(spec.description), spec.name
            assert spec.unit in descriptor.description and descriptor.read_only, spec.name
            assert descriptor.additional_constraints == spec.bounds, spec.name
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=15) == 0, node_log(process)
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
        assert process.wait(timeout=15) == 0, node_log(process)
    finally:
        stop(process)
        probe.close()
    assert "Traceback" not in (tmp_path / "node.log").read_text()


@pytest.mark.ros
def test_a_stop_during_the_model_load_ends_the_start_up_at_once(ros_env, tmp_path):
    """SIGTERM while the node loads and compiles the shipped model (seconds inside torch,
    where no signal handler runs) stops the start-up without waiting for the load: exit 0,
    the stop said in the log, no traceback."""
    process = start_node(ros_env, tmp_path / "node.log", "model_runtime:=compiled")
    try:
        deadline = time.monotonic() + DISCOVERY_TIMEOUT_S
        while "loading the covariance source" not in node_log(process):
            assert process.poll() is None and time.monotonic() < deadline, node_log(process)
            time.sleep(0.02)
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=15) == 0, node_log(process)
    finally:
        stop(process)
    log = clean_log(tmp_path / "node.log")
    assert "stopped during start-up, while running resolve_covariance" in log, log
    assert "subscribed to" not in log  # the start-up did not go on to subscribe


# ----------------------------------------------------------------------------- learned covariance

MODEL_SCANS = 5
MODEL_MC_SAMPLES = 4


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    """A tiny network (random weights) exported with the node's ICP settings and a manifest,
    uncalibrated for raw sweeps and with factors of 2 for deskewed ones."""
    import torch

    from dbicp_ros.model import build_model, export_model
    import tiny_network

    config = tiny_network.TINY_2048
    folder = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    return export_model(build_model(config), folder / "tiny.pt", icp_config=ICPConfig.from_yaml(CONFIG),
                        manifest_path=folder / "manifest.json",
                        deskewed_calibration={"std_scale": [2.0] * 6, "std_scale_mean_corrected": [2.0] * 6}
                        ).model_path


@pytest.mark.ros
@pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")
def test_node_publishes_the_learned_covariance(ros_env, tmp_path, drive, tiny_model):
    from dbicp_ros.files import file_sha256

    stamps, scans, _ = drive
    processing_cpu, worker_cpu = CPUS[0], CPUS[-1]  # pinned apart (cpu_affinity.*)
    process = start_node(ros_env, tmp_path / "node.log", "points_qos.reliability:=reliable",
                         "points_qos.depth:=50", "covariance_source:=model", f"model_path:={tiny_model}",
                         f"mc_samples:={MODEL_MC_SAMPLES}", "model_mean_correction:=true", "model_runtime:=auto",
                         f"cpu_affinity.processing:={processing_cpu}", f"cpu_affinity.workers:={worker_cpu}",
                         "deskew.mode:=upstream")  # the sweeps arrive deskewed: the calibration for them
    probe = Probe("model_probe")
    try:
        probe.spin_until(probe.discovered, DISCOVERY_TIMEOUT_S, process, "discovery")
        probe.play_one_by_one(stamps, scans, MODEL_SCANS, process)
        probe.spin_until(lambda: len(probe.odom) >= MODEL_SCANS - 1, SCAN_TIMEOUT_S, process, "the last odometry")
        thread_masks = [os.sched_getaffinity(int(task.name)) for task in Path(f"/proc/{process.pid}/task").iterdir()]
        stop_cleanly(process)
    finally:
        stop(process)
        probe.close()

    assert len(probe.odom) == MODEL_SCANS - 1
    for msg in probe.odom:
        for flat in (msg.pose.covariance, msg.twist.covariance):
            cov = np.reshape(np.asarray(flat), (6, 6))
            np.testing.assert_array_equal(cov, cov.T)
            np.linalg.cholesky(cov)  # positive definite, else LinAlgError
    first, last = probe.diagnostics[0], probe.diagnostics[-1]
    for values in (first, last):  # the model's identity is in every status, the first scan's too
        assert values["covariance_source"] == "model" and values["covariance_source_requested"] == "model"
        assert values["model.sha256"] == file_sha256(tiny_model) and values["model.name"] == "tiny"
        assert values["model.mc_samples"] == str(MODEL_MC_SAMPLES) and values["model.threads"] == "1"
        assert values["model.mean_correction"] == "True"
        assert values["model.calibration"] == "deskewed"  # deskew.mode upstream
        assert values["model.calibration_std_scale"] == " ".join(["2"] * 6)  # not the raw one (uncalibrated)
        # auto without an artefact built for this model: the compiled form, and why
        assert values["model.runtime"].startswith("compiled (AOTInductor artefact not used: no AOTInductor artefact")
        assert values["cpu_affinity"] == f"processing on CPU {processing_cpu}, workers on CPU {worker_cpu}"
        assert values["library_threads"] == "1 thread per OpenMP and BLAS pool"  # the default
        assert "model.aot_fallbacks" not in values  # only while an artefact runs
    # The processing thread on its CPU; the normals and grouping workers (started by it) on theirs.
    assert thread_masks.count({processing_cpu}) >= 1
    assert thread_masks.count({worker_cpu}) >= (1 if worker_cpu == processing_cpu else 2)
    assert last["dropped_scans_total"] == "0" and int(last["odometry_published"]) == MODEL_SCANS - 1
    aleatoric = float(last["aleatoric_cov_trace_translation_m2"]), float(last["aleatoric_cov_trace_rotation_rad2"])
    epistemic = float(last["epistemic_cov_trace_translation_m2"]), float(last["epistemic_cov_trace_rotation_rad2"])
    assert min(aleatoric) > 0.0 and min(epistemic) > 0.0  # dropout on: the samples differ
    # the published covariance is the model's own, grown by the chain's failure model
    published = float(last["registration_cov_trace_translation_m2"])
    assert published >= (aleatoric[0] + epistemic[0]) * (1 - 1e-4) and 0.0 <= float(last["failure_probability"]) < 1
    if float(last["failure_probability"]) == 0.0:
        np.testing.assert_allclose(aleatoric[0] + epistemic[0], published, rtol=1e-4)
    assert len(last["model_mean_xi"].split()) == 6
    assert 0.0 < float(last["latency_ms.model_inference"]) <= float(last["latency_ms.covariance"])
    # epistemic share = epistemic trace / total trace, far below the default epistemic_share_warn
    # for this network (about 1e-5): every scan OK, none counted
    share = float(last["epistemic_share_translation"])
    assert 0.0 < share < 1.0 and share == pytest.approx(epistemic[0] / (aleatoric[0] + epistemic[0]), rel=1e-3)
    assert 0.0 < float(last["epistemic_share_rotation"]) < 1.0
    assert all(d["_level"] == 0 and d["epistemic_warnings"] == "0" for d in probe.diagnostics)
    log = (tmp_path / "node.log").read_text()
    assert "Traceback" not in log and "model tiny (config " in log and ", verified): 4 MC-dropout samples" in log
    assert ", calibration for deskewed sweeps" in log
    startup = [line for line in log.splitlines() if "]: " in line and "shutting down" not in line
               and "scans in" not in line]
    assert max(len(line.split("]: ", 1)[1]) for line in startup) < 200, startup  # one line per topic
    assert "(0 epistemic warnings)" in log  # the shutdown summary


def _model_processes(node_pid: int) -> list[int]:
    """Process ids of the children of `node_pid` that run the model process (dbicp_ros.covariance.model_server)."""
    children = []
    for task in Path(f"/proc/{node_pid}/task").iterdir():
        children += [int(pid) for pid in (task / "children").read_text().split()]
    return [pid for pid in children
            if b"dbicp_ros.covariance.model_server" in Path(f"/proc/{pid}/cmdline").read_bytes()]


@pytest.mark.ros
@pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")
def test_node_runs_an_initial_guess_model_in_its_own_process_and_survives_its_loss(ros_env, tmp_path, drive,
                                                                                   tiny_model):
    """A model read through the initial guess predicts in a child process of the node
    (model_worker process, the default), pinned to the workers' CPU. Killed mid-run, the
    node goes on, predicting on a thread (no new process): every scan published with an SPD
    covariance, the loss logged once, counted and WARN on /diagnostics."""
    import torch

    from dbicp_ros.model import build_model, export_model
    import tiny_network

    stamps, scans, _ = drive
    folder = tmp_path / "models"
    torch.manual_seed(1)
    model = export_model(build_model(tiny_network.TINY_2048.replace(input_alignment="initial_guess")),
                         folder / "guess.pt", icp_config=ICPConfig.from_yaml(CONFIG),
                         manifest_path=folder / "manifest.json").model_path
    worker_cpu = CPUS[-1]
    process = start_node(ros_env, tmp_path / "node.log", "points_qos.reliability:=reliable",
                         "points_qos.depth:=50", "covariance_source:=model", f"model_path:={model}",
                         f"mc_samples:={MODEL_MC_SAMPLES}", f"cpu_affinity.workers:={worker_cpu}")
    probe = Probe("model_process_probe")
    try:
        probe.spin_until(probe.discovered, DISCOVERY_TIMEOUT_S, process, "discovery")
        probe.play_one_by_one(stamps, scans, 3, process)
        children = _model_processes(process.pid)
        assert len(children) == 1, children
        assert os.sched_getaffinity(children[0]) == {worker_cpu}
        os.kill(children[0], signal.SIGKILL)
        for k in (3, 4):
            probe.points.publish(cloud(scans[k], stamps[k]))
            probe.spin_until(lambda: len(probe.diagnostics) > k, SCAN_TIMEOUT_S, process, f"diagnostics of scan {k}")
        assert _model_processes(process.pid) == []  # reaped, and none started again
        stop_cleanly(process)
    finally:
        stop(process)
        probe.close()
    assert len(probe.odom) == 4
    for msg in probe.odom:
        np.linalg.cholesky(np.reshape(np.asarray(msg.pose.covariance), (6, 6)))
    before, after = probe.diagnostics[1:3], probe.diagnostics[3:]
    for values in before:
        assert values["_level"] == 0 and values["model.worker"] == "process"
        assert values["model.input_alignment"] == "initial_guess" and values["model.worker_failures"] == "0"
    assert before[-1]["model.pairs_predicted_beside_icp"] == "2"
    for values in after:
        assert values["_level"] == 1 and "the learned model's process failed" in values["_message"]
        assert values["model.worker"] == "thread" and values["model.worker_failures"] == "1"
        assert str(children[0]) in values["model.last_worker_failure"]
        assert values["dropped_scans_total"] == "0"
    assert after[-1]["model.pairs_predicted_beside_icp"] == "4"  # still beside ICP, on a thread
    log = clean_log(tmp_path / "node.log")
    assert f"predicting beside ICP in process {children[0]}" in log
    assert log.count("the learned model's process failed") == 1 and "Traceback" not in log


@pytest.mark.ros
@pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")
def test_node_warns_when_the_epistemic_share_is_high(ros_env, tmp_path, drive, tiny_model):
    """A threshold below the share of every scan (the tiny network's dropout always gives a
    non-zero epistemic part): each published scan is WARN, out of distribution, counted."""
    stamps, scans, _ = drive
    process = start_node(ros_env, tmp_path / "node.log", "points_qos.reliability:=reliable",
                         "points_qos.depth:=50", "covariance_source:=model", f"model_path:={tiny_model}",
                         f"mc_samples:={MODEL_MC_SAMPLES}", "epistemic_share_warn:=1.0e-9")
    probe = Probe("epistemic_probe")
    try:
        probe.spin_until(probe.discovered, DISCOVERY_TIMEOUT_S, process, "discovery")
        probe.play_one_by_one(stamps, scans, 3, process)
        stop_cleanly(process)
    finally:
        stop(process)
        probe.close()
    first, *published = probe.diagnostics
    assert first["_level"] == 0 and first["epistemic_warnings"] == "0"  # the reference: no covariance yet
    assert [d["epistemic_warnings"] for d in published] == ["1", "2"]
    for values in published:
        assert values["_level"] == 1  # WARN
        assert "outside what the covariance model was trained on" in values["_message"]
        assert float(values["epistemic_share_translation"]) > 1e-9
    log = clean_log(tmp_path / "node.log")
    assert "outside what the covariance model was trained on" in log and "(2 epistemic warnings)" in log


@pytest.mark.parametrize("override, message", [
    ("model_path:=/nonexistent/absent.pt", "covariance_source 'model' needs an exported model file"),
    ("icp.num_samples:=1024", "icp.num_samples: node 1024, model 2048"),
    ("model_runtime:=aot", "model_runtime aot: no AOTInductor artefact"),
    (f"cpu_affinity.workers:={max(os.sched_getaffinity(0)) + 1}", "may run only on CPUs"),
    ("library_threads:=-1", "library_threads must be >= 0"),
], ids=["missing_file", "icp_mismatch", "aot_without_artefact", "cpu_not_allowed", "negative_library_threads"])
def test_node_refuses_a_model_it_cannot_use(ros_env, tmp_path, tiny_model, override, message):
    process = start_node(ros_env, tmp_path / "node.log", "covariance_source:=model",
                         f"model_path:={tiny_model}", override)
    try:
        assert process.wait(timeout=30) == 2
    finally:
        stop(process)
    log = (tmp_path / "node.log").read_text()
    assert "invalid configuration" in log and message in log and "Traceback" not in log


@pytest.mark.ros
def test_auto_falls_back_to_hessian_only_for_the_default_model(ros_env, tmp_path, drive):
    """covariance_source auto (the default) with the default model, which was trained for
    other icp.* settings: the node runs with the Hessian, warns, and says why on
    /diagnostics. (A model the user named is an error instead: test_node_bad_input.)"""
    stamps, scans, _ = drive
    process = start_node(ros_env, tmp_path / "node.log", "icp.num_samples:=1024", "points_qos.reliability:=reliable")
    probe = Probe("fallback_probe")
    try:
        probe.spin_until(probe.discovered, DISCOVERY_TIMEOUT_S, process, "discovery")
        probe.play_one_by_one(stamps, scans, 2, process)
        stop_cleanly(process)
    finally:
        stop(process)
        probe.close()
    last = probe.diagnostics[-1]
    assert last["covariance_source_requested"] == "auto" and last["covariance_source"] == "hessian"
    assert "falling back to hessian" in last["covariance_source_reason"]
    assert "icp.num_samples: node 1024, model 2048" in last["covariance_source_reason"]
    log = (tmp_path / "node.log").read_text()
    assert "[WARN]" in log and "falling back to hessian" in log and "Traceback" not in log
    assert "[covariance_node]: shutting down:" in log  # the summary under the node's one logger name
    assert "Failed to publish log message" not in log and "[dbicp_ros]" not in log


# ----------------------------------------------------------------------------- deskewing

DESKEW_SCANS = 8


@pytest.fixture(scope="module")
def distorted_drive():
    """Motion-distorted scans of a street (each column cast from the pose at its own time)
    with the simulator's per-point `time` (float32 seconds from the stamp), and the true
    base_link poses at the stamps."""
    from dbicp_ros.sim import SENSORS, make_trajectory, make_world, simulate_sweep

    world = make_world("street", seed=4, length=120.0)
    rng = np.random.default_rng(4)
    trajectory = make_trajectory(world, DESKEW_SCANS, rng, speed_range=(4.0, 6.0), start_time=100.0)
    T_base_sensor = se3.transform_from_xyz_rpy(MOUNT_XYZ, MOUNT_RPY)
    T_world_base = trajectory.poses @ se3.inverse(T_base_sensor)
    sweeps = [simulate_sweep(world, SENSORS["os1_64"], T, rng, trajectory.pose_at, stamp)
              for T, stamp in zip(trajectory.poses, trajectory.stamps)]
    return trajectory.stamps, sweeps, se3.inverse(T_world_base[0]) @ T_world_base


@pytest.mark.ros
def test_node_deskews_with_the_point_time_field(ros_env, tmp_path, distorted_drive):
    """deskew.mode field over DDS: the odometry of distorted scans stays within the e2e
    tolerances, and a scan without the time field is dropped, counted and logged."""
    from std_msgs.msg import Header

    from dbicp_ros.pointcloud2 import create_cloud
    from dbicp_ros.ros.conversions import seconds_to_stamp

    stamps, sweeps, T_odom_base_true = distorted_drive
    xyz = ",".join(str(v) for v in MOUNT_XYZ)
    rpy = ",".join(str(v) for v in MOUNT_RPY)
    process = start_node(ros_env, tmp_path / "node.log", "points_qos.reliability:=reliable",
                         "points_qos.depth:=50", f"base_to_sensor.xyz:=[{xyz}]", f"base_to_sensor.rpy:=[{rpy}]",
                         "covariance_source:=hessian", "deskew.mode:=field", "deskew.time_field:=time")
    probe = Probe("deskew_probe")
    try:
        probe.spin_until(probe.discovered, DISCOVERY_TIMEOUT_S, process, "discovery")
        sent = 0
        for k, (stamp, sweep) in enumerate(zip(stamps, sweeps)):
            if k == 3:  # a driver that forgot its time field: dropped, the reference kept
                probe.points.publish(cloud(sweep.points, stamp - 0.01))
                sent += 1
                probe.spin_until(lambda: len(probe.diagnostics) >= sent, SCAN_TIMEOUT_S, process, "diagnostics")
            header = Header(stamp=seconds_to_stamp(stamp), frame_id="velodyne")
            probe.points.publish(create_cloud(header, sweep.points, {"intensity": sweep.intensity,
                                                                     "time": sweep.time}))
            sent += 1
            probe.spin_until(lambda: len(probe.diagnostics) >= sent, SCAN_TIMEOUT_S, process, f"scan {k}")
        probe.spin_until(lambda: len(probe.odom) >= DESKEW_SCANS - 1, SCAN_TIMEOUT_S, process, "the last odometry")
        check_odometry(probe.odom, stamps, T_odom_base_true)
        last = probe.diagnostics[-1]
        assert last["dropped_scans.missing_point_times"] == "1" and last["dropped_scans_total"] == "1"
        assert probe.diagnostics[3]["last_drop_reason"] == "missing_point_times"
        assert float(last["latency_ms.deskew"]) >= 0.0
        stop_cleanly(process)
    finally:
        stop(process)
        probe.close()
    log = clean_log(tmp_path / "node.log")
    assert "deskewing with the per-point field time (s, from the stamp)" in log
    assert "missing_point_times" in log and "no field 'time'" in log
