"""The replay runs the node's own pipeline: the same scans through the installed
covariance_node over DDS and through `dbicp replay` give the same poses, twists and
covariances (to 1e-9).

The scans are a short simulated drive written to an mcap bag (test/replay_inputs.py); the
test publishes each cloud of that bag (as the bag reader decodes it) to the real node with a
non-trivial extrinsic, records its Odometry, and compares them with the Odometry messages of
the replay's odometry.mcap for the same bag and the same parameter file, once with the
hessian covariance and once with a tiny learned model (random weights, MC dropout: the
dropout masks are seeded alike in both, so the covariances must agree too).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import replay_inputs
from test_node_e2e import DISCOVERY_TIMEOUT_S, SCAN_TIMEOUT_S, Probe, cloud, start_node, stop, stop_cleanly

NUM_SCANS = 6
MC_SAMPLES = 3
PARAMETERS = """covariance_node:
  ros__parameters:
    points_qos:
      reliability: reliable
      depth: 50
    base_to_sensor:
      xyz: [0.4, -0.1, 1.73]
      rpy: [0.0, 0.02, 0.15]
"""


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    """A tiny network (random weights) exported with the node's ICP settings and a manifest."""
    import torch

    import tiny_network
    from dbicp_ros.model import build_model, export_model
    from dbicp_ros.registration import ICPConfig

    folder = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    config = Path(__file__).resolve().parents[2] / "config" / "covariance_node.yaml"
    return export_model(build_model(tiny_network.TINY_2048), folder / "tiny.pt", icp_config=ICPConfig.from_yaml(config),
                        manifest_path=folder / "manifest.json").model_path


@pytest.mark.ros
@pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")
@pytest.mark.parametrize("source", ["hessian", "model"])
def test_node_over_dds_and_replay_publish_the_same_odometry(ros_env, tmp_path, source, request):
    from rosbags.highlevel import AnyReader

    from dbicp_ros.cli import main as dbicp
    from dbicp_ros.readers import open_sequence

    bag = replay_inputs.write_bag(tmp_path / "drive", replay_inputs.simulate(NUM_SCANS), "mcap")
    params = tmp_path / "params.yaml"
    overrides = [f"covariance_source:={source}"]
    text = PARAMETERS + f"    covariance_source: {source}\n"
    if source == "model":
        model = request.getfixturevalue("tiny_model")
        overrides += [f"model_path:={model}", f"mc_samples:={MC_SAMPLES}"]
        text += f"    model_path: {model}\n    mc_samples: {MC_SAMPLES}\n"
    params.write_text(text)

    out = tmp_path / "replay"
    assert dbicp(["replay", str(bag), "--out", str(out), "--params", str(params), "--methods", source,
                  "--no-progress", "--no-plots"]) == 0
    with AnyReader([out / "odometry.mcap"]) as reader:
        replayed = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()
                    if c.topic == "/covariance_node/odom"]

    process = start_node(ros_env, tmp_path / "node.log", *overrides,
                         "points_qos.reliability:=reliable", "points_qos.depth:=50",
                         "base_to_sensor.xyz:=[0.4,-0.1,1.73]", "base_to_sensor.rpy:=[0.0,0.02,0.15]")
    probe = Probe("replay_equality_probe")
    try:
        probe.spin_until(probe.discovered, DISCOVERY_TIMEOUT_S, process, "discovery")
        with open_sequence(bag, gt_topic="/ground_truth") as seq:
            for k in range(len(seq)):
                scan = seq[k]
                probe.points.publish(cloud(scan.points, scan.stamp, frame_id=seq.frame_id))
                probe.spin_until(lambda: len(probe.diagnostics) > k, SCAN_TIMEOUT_S, process,
                                 f"diagnostics of scan {k}")
        probe.spin_until(lambda: len(probe.odom) >= NUM_SCANS - 1, SCAN_TIMEOUT_S, process, "the last odometry")
        stop_cleanly(process)
    finally:
        stop(process)
        probe.close()

    assert len(probe.odom) == len(replayed) == NUM_SCANS - 1
    for live, offline in zip(probe.odom, replayed):
        assert (live.header.stamp.sec, live.header.stamp.nanosec) == (offline.header.stamp.sec,
                                                                      offline.header.stamp.nanosec)
        for get in (lambda m: m.pose.pose.position, lambda m: m.pose.pose.orientation):
            a, b = get(live), get(offline)
            np.testing.assert_allclose([getattr(a, f) for f in "xyz"], [getattr(b, f) for f in "xyz"], atol=1e-9)
        np.testing.assert_allclose(np.asarray(live.pose.covariance), np.asarray(offline.pose.covariance),
                                   rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(np.asarray(live.twist.covariance), np.asarray(offline.twist.covariance),
                                   rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose([live.twist.twist.linear.x, live.twist.twist.angular.z],
                                   [offline.twist.twist.linear.x, offline.twist.twist.angular.z], atol=1e-9)
    assert np.linalg.norm([replayed[-1].pose.pose.position.x, replayed[-1].pose.pose.position.y]) > 0.5
