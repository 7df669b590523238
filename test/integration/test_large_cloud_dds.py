"""Large PointCloud2 scans over real DDS between two processes, with config/fastdds_shm.xml.

With the Fast DDS defaults (512 KB shared-memory segment) a 2 MB best-effort cloud from
another process is mostly lost (benchmarks/large_cloud_dds.py measures it); with the shipped
profile (32 MB segment) nearly every cloud must arrive and decode exactly.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from large_cloud_peer import CloudCounter

TEST_DIR = Path(__file__).resolve().parents[1]
PEER = TEST_DIR / "fixtures" / "large_cloud_peer.py"
FASTDDS_PROFILE = TEST_DIR.parent / "config" / "fastdds_shm.xml"
NUM_CLOUDS = 10
NUM_POINTS = 100_000  # x, y, z, intensity float32 + 4 padding bytes: 2.0 MB per cloud

# A child process that creates one participant (with a publisher, so that its transports are
# set up) and reports the Fast DDS shared-memory segments it has mapped.
_SEGMENT_PROBE = """
import json, os, rclpy
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2
rclpy.init()
node = rclpy.create_node("segment_probe")
node.create_publisher(PointCloud2, "segment_probe/points", qos_profile_sensor_data)
segments = set()
with open("/proc/self/maps") as maps:
    for line in maps:
        path = line.split()[-1]
        name = os.path.basename(path)
        if path.startswith("/dev/shm/fastrtps_") and "port" not in name and not name.endswith("_el"):
            segments.add(path)
print(json.dumps(sorted(os.path.getsize(path) for path in segments)))
node.destroy_node()
rclpy.shutdown()
"""


def _probe_segments(env: dict) -> tuple[list[int], str]:
    """Sizes (bytes) of the segments a fresh participant maps, and its whole output (Fast DDS
    2.14 logs XML parser errors to stdout, other versions to stderr)."""
    done = subprocess.run([sys.executable, "-c", _SEGMENT_PROBE], env=env, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1]), done.stdout + done.stderr


@pytest.mark.ros
def test_profile_is_accepted_and_gives_a_32mb_segment(ros_env, tmp_path):
    assert ros_env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(FASTDDS_PROFILE)
    segment_sizes, output = _probe_segments(ros_env)
    assert "XMLPARSER" not in output and "Error" not in output, output
    assert max(segment_sizes) >= 32 * 1024 * 1024, segment_sizes

    # Control: the same profile with a misspelt element is reported in the output and no 32 MB
    # segment is made, so the checks above can tell an accepted profile from a rejected one.
    broken = tmp_path / "broken.xml"
    broken.write_text(FASTDDS_PROFILE.read_text().replace("segment_size>", "segment_sise>"))
    broken_env = dict(ros_env, FASTRTPS_DEFAULT_PROFILES_FILE=str(broken), FASTDDS_DEFAULT_PROFILES_FILE=str(broken))
    broken_sizes, broken_output = _probe_segments(broken_env)
    assert "XMLPARSER" in broken_output
    assert max(broken_sizes, default=0) < 32 * 1024 * 1024


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(90)
def test_large_best_effort_clouds_arrive_from_another_process(ros_env):
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    topic = "/dbicp_test/large_points"
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("large_cloud_test_subscriber", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    publisher = None
    try:
        counter = CloudCounter(node, topic, NUM_POINTS)
        publisher = subprocess.Popen(
            [sys.executable, str(PEER), "publish", "--topic", topic, "--count", str(NUM_CLOUDS),
             "--points", str(NUM_POINTS), "--rate", "5", "--linger", "1.0"],
            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        deadline = time.monotonic() + 40.0
        while publisher.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        drain_until = time.monotonic() + 0.5
        while time.monotonic() < drain_until:
            executor.spin_once(timeout_sec=0.05)
        assert publisher.poll() is not None, "publisher did not finish in time"
        stdout, stderr = publisher.communicate(timeout=10)
        assert publisher.returncode == 0, stderr
        assert "XMLPARSER" not in stdout + stderr, stdout + stderr
        assert json.loads(stdout.strip().splitlines()[-1])["published"] == NUM_CLOUDS
    finally:
        if publisher is not None and publisher.poll() is None:
            publisher.kill()
            publisher.communicate()
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)

    summary = counter.summary()
    assert summary["received"] >= 8, summary
    assert summary["exact"] == summary["received"], counter.mismatched
    assert set(summary["indices"]) <= set(range(NUM_CLOUDS))
