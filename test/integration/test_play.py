"""`dbicp play` feeds the installed covariance_node over real DDS, and the node's live topics
appear when switched on: a bag played with sensor-data QoS, then a KITTI folder, into one
node publishing its path, registered scans and covariance ellipsoid; odometry comes out for
both. publish_tf without tf2_msgs (no ROS installation here) is said once in the log."""
from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

import replay_inputs
from test_node_e2e import DISCOVERY_TIMEOUT_S, clean_log, node_log, start_node, stop, stop_cleanly

REPO_ROOT = Path(__file__).resolve().parents[2]
DBICP = REPO_ROOT / ".venv" / "bin" / "dbicp"
NUM_SCANS = 8
PLAY_TIMEOUT_S = 60.0
MESSAGE_DEPTH = 50  # the probe spins only after each player ends: it keeps everything until then


class LiveProbe:
    """A node in the test process recording the odometry and the live topics."""

    def __init__(self):
        import rclpy
        from nav_msgs.msg import Odometry, Path as PathMsg
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import PointCloud2
        from diagnostic_msgs.msg import DiagnosticArray
        from visualization_msgs.msg import Marker

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("play_probe", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.received: dict[str, list] = {"odom": [], "path": [], "scan": [], "marker": []}
        for key, msg_type, topic in (("odom", Odometry, "/covariance_node/odom"),
                                     ("path", PathMsg, "/covariance_node/path"),
                                     ("scan", PointCloud2, "/covariance_node/registered_scan"),
                                     ("marker", Marker, "/covariance_node/pose_covariance")):
            self.node.create_subscription(msg_type, topic, self.received[key].append, MESSAGE_DEPTH)
        self.counts: dict[str, int] = {}
        self.last_diagnostics = -float("inf")
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._record_counts, MESSAGE_DEPTH)

    def wait_for_publishers(self, timeout: float, process) -> None:
        """Spin until the node publishes every topic this probe records: what it publishes
        before this probe is matched would not reach it (volatile durability)."""
        topics = ("/covariance_node/odom", "/covariance_node/path", "/covariance_node/registered_scan",
                  "/covariance_node/pose_covariance", "/diagnostics")
        self.spin_until(lambda: all(self.node.count_publishers(topic) for topic in topics), timeout, process,
                        "the node's publishers")

    def _record_counts(self, msg) -> None:
        """The node's own counters, from its latest /diagnostics message."""
        for status in msg.status:
            for item in status.values:
                if item.key in ("scans_received", "scans_processed", "odometry_published", "dropped_scans.stale"):
                    self.counts[item.key] = int(item.value)
        self.last_diagnostics = time.monotonic()

    def all_scans_accounted(self, since: float, quiet_s: float = 2.0) -> bool:
        """True once the node has taken every scan it received (processed it, or replaced it in
        its mailbox by a newer one: the real-time rule on a loaded machine), its odometry has
        all arrived here, and nothing new came for `quiet_s` after a diagnostics message
        received after `since` (time.monotonic() once the player ended: a scan lost on the
        way, best effort, never comes)."""
        counts = self.counts
        return (bool(counts) and self.last_diagnostics > since and time.monotonic() - self.last_diagnostics >= quiet_s
                and counts["scans_processed"] + counts["dropped_scans.stale"] == counts["scans_received"]
                and counts["odometry_published"] == len(self.received["odom"]))

    def spin_until(self, predicate, timeout: float, process, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            assert process.poll() is None, f"covariance_node exited ({process.returncode}) while waiting for {what}"
            assert time.monotonic() < deadline, (f"timed out after {timeout} s waiting for {what} (the node's "
                                                 f"counts {self.counts}, {len(self.received['odom'])} odometry here)")
            self.executor.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def play(env: dict, recording: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([str(DBICP), "play", str(recording), "--no-progress", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO_ROOT)


@pytest.mark.ros
def test_dbicp_play_feeds_the_node_and_the_live_topics_appear(ros_env, tmp_path):
    scans = replay_inputs.simulate(NUM_SCANS)
    bag = replay_inputs.write_bag(tmp_path / "drive", scans, "mcap")
    kitti = replay_inputs.write_kitti(tmp_path / "kitti", scans)
    process = start_node(ros_env, tmp_path / "node.log", "covariance_source:=hessian", "publish_path:=true",
                         "publish_registered_scan:=true", "publish_covariance_marker:=true", "publish_tf:=true")
    probe = LiveProbe()
    try:
        probe.wait_for_publishers(DISCOVERY_TIMEOUT_S, process)
        # the player waits for the node's subscription, then plays at a quarter speed (best effort)
        player = play(ros_env, bag, "--rate", "0.25")
        stdout, stderr = player.communicate(timeout=DISCOVERY_TIMEOUT_S + PLAY_TIMEOUT_S)
        assert player.returncode == 0, stderr
        assert f"{NUM_SCANS} scans published" in stderr and "Traceback" not in stderr
        ended = time.monotonic()
        probe.spin_until(lambda: probe.all_scans_accounted(ended), 30.0, process, "odometry of the bag")
        from_bag = len(probe.received["odom"])
        assert from_bag >= NUM_SCANS // 2, probe.counts  # a few lost or replaced at most, on a loaded machine
        # a KITTI folder of the same drive: the stamps start again, the node resets and goes on
        player = play(ros_env, kitti, "--rate", "0.25", "--start", "1")
        stdout, stderr = player.communicate(timeout=PLAY_TIMEOUT_S)
        assert player.returncode == 0 and f"{NUM_SCANS - 1} scans published" in stderr, stderr
        ended = time.monotonic()
        probe.spin_until(lambda: probe.all_scans_accounted(ended), 30.0, process, "odometry of the KITTI folder")
        assert len(probe.received["odom"]) >= from_bag + (NUM_SCANS - 1) // 2, probe.counts
        probe.spin_until(lambda: all(len(v) >= len(probe.received["odom"]) for v in probe.received.values()),
                         10.0, process, "every live topic")
        stop_cleanly(process)
    finally:
        stop(process)
        probe.close()
    received = probe.received
    odom, path, scan, marker = received["odom"], received["path"], received["scan"], received["marker"]
    for message in (*path, *scan, *marker):
        assert message.header.frame_id == "odom"
    # the path grows with each message, and is cleared by the reset of the second recording
    lengths = [len(p.poses) for p in path]
    reset = next(k for k in range(1, len(lengths)) if lengths[k] < lengths[k - 1])
    assert reset >= from_bag and lengths[:reset] == list(range(1, reset + 1)), lengths
    assert lengths[reset:] == list(range(1, len(lengths) - reset + 1)), lengths
    last = path[-1].poses[-1].pose.position
    position = odom[-1].pose.pose.position
    assert (last.x, last.y, last.z) == (position.x, position.y, position.z)
    # the ellipsoid: at the pose, its diameters from the position covariance (95%)
    covariance = np.reshape(np.asarray(odom[-1].pose.covariance), (6, 6))[:3, :3]
    expected = 2.0 * np.sqrt(7.814727903251178 * np.linalg.eigvalsh(covariance))
    scale = marker[-1].scale
    np.testing.assert_allclose(sorted([scale.x, scale.y, scale.z]), sorted(expected), rtol=1e-6)
    assert (marker[-1].pose.position.x, marker[-1].pose.position.y) == (position.x, position.y)
    assert scan[-1].width > 1000  # the whole scan, in odom
    log = clean_log(tmp_path / "node.log")
    assert "publishing /covariance_node/path (nav_msgs/Path)" in log
    assert "publish_tf is on, but tf2_msgs is not installed" in log and log.count("tf2_msgs is not installed") == 1
    assert "time jump back" in log, node_log(process)


def test_dbicp_play_refuses_what_it_cannot_play(tmp_path):
    """One line and the exit code, before any DDS participant: a bag without PointCloud2,
    --frame-id on a bag, a start beyond the recording."""
    scans = replay_inputs.simulate(3)
    bag = replay_inputs.write_bag(tmp_path / "drive", scans, "mcap")
    empty = replay_inputs.write_bag(tmp_path / "poses_only", scans, "mcap", points_topic=None)
    for args, code, message in (
            ([str(empty)], 1, "0 PointCloud2 topics (PointCloud2 topics: none); pass --points-topic"),
            ([str(bag), "--frame-id", "lidar"], 2, "is a bag: its messages are published as recorded"),
            ([str(bag), "--start", "5"], 2, "--start 5 is outside the 3 scans"),
            ([str(bag), "--points-topic", "/ground_truth"], 1, "'/ground_truth' is not a PointCloud2 topic")):
        result = subprocess.run([str(DBICP), "play", *args], capture_output=True, text=True, timeout=60,
                                env={"PYTHONPATH": str(REPO_ROOT), "PATH": "/usr/bin:/bin"})
        assert result.returncode == code, (args, result.stderr)
        assert message in result.stderr and result.stderr.count("\n") == 1, (args, result.stderr)


@pytest.mark.ros
def test_the_live_topics_cost_nothing_while_off(ros_env, capsys):
    """benchmarks/bench_live_topics.py on a real rclpy node: under 1 ms per scan when off."""
    import json
    import sys

    sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
    try:
        import bench_live_topics
    finally:
        sys.path.pop(0)
    assert bench_live_topics.main(["--scans", "30", "--warmup", "5", "--points", "2000", "--path-poses", "50"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["off_under_target"] and result["per_scan"]["off"]["p95_ms"] < 1.0
    assert result["per_scan"]["all"]["median_ms"] > result["per_scan"]["off"]["median_ms"]


@pytest.mark.ros
def test_a_looping_player_stops_cleanly_on_sigterm(ros_env, tmp_path):
    """--loop plays until stopped; SIGTERM (what launch and systemd send) ends it with exit 0
    and the count of what it published."""
    import re
    import signal

    bag = replay_inputs.write_bag(tmp_path / "drive", replay_inputs.simulate(3), "mcap")
    player = play(ros_env, bag, "--loop", "--no-wait", "--rate", "4")
    try:
        deadline = time.monotonic() + PLAY_TIMEOUT_S
        seen = ""
        while "loop 2 done" not in seen:
            assert player.poll() is None and time.monotonic() < deadline, seen
            seen += player.stderr.readline()
        player.send_signal(signal.SIGTERM)
        stdout, stderr = player.communicate(timeout=30)
    finally:
        if player.poll() is None:
            player.kill()
    assert player.returncode == 0, seen + stderr
    published = int(re.search(r"(\d+) scans published", stderr).group(1))
    assert published >= 6 and "Traceback" not in seen + stderr
