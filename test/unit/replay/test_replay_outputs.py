"""What a replay leaves for a new user: odometry from a recording without ground truth (a
trajectory evo reads, odometry.mcap with the live topics, a report that says so in one
line), the registered scans in odometry.mcap when asked, a SIGTERM that writes the partial
report as Ctrl-C does, and report.md's verdict per method with no absolute path."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import replay_inputs
from dbicp_ros import se3
from dbicp_ros.cli import main as dbicp
from dbicp_ros.commands.exit_codes import EXIT_OK, EXIT_TERMINATED

REPO_ROOT = Path(__file__).resolve().parents[3]
NUM_SCANS = 8
ABSOLUTE_PATH = re.compile(r"(?<![\w.])/(?:work|root|tmp|home|usr|var)/")


@pytest.fixture(scope="module")
def scans():
    return replay_inputs.simulate(NUM_SCANS)


@pytest.fixture(scope="module")
def bare_bag(scans, tmp_path_factory) -> Path:
    """A bag with /points only: no pose topic."""
    return replay_inputs.write_bag(tmp_path_factory.mktemp("bare") / "no_poses", scans, "mcap", gt_topic=None)


def params_file(folder: Path, **values) -> Path:
    path = folder / "params.yaml"
    lines = ["covariance_node:", "  ros__parameters:", "    covariance_source: hessian"]
    lines += [f"    {name}: {str(value).lower() if isinstance(value, bool) else value}" for name, value in values.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_recording_without_ground_truth_gives_its_odometry(scans, bare_bag, tmp_path, capsys):
    from evo.tools import file_interface
    from rosbags.highlevel import AnyReader

    out = tmp_path / "out"
    code = dbicp(["replay", str(bare_bag), "--out", str(out), "--params", str(params_file(tmp_path)),
                  "--no-progress", "--methods", "hessian"])
    printed = capsys.readouterr()
    assert code == EXIT_OK, printed.err
    assert printed.err == ""
    no_truth = [line for line in printed.out.splitlines() if line.startswith("No ground truth")]
    assert len(no_truth) == 1 and "estimate.tum" in no_truth[0] and "--gt-file" in no_truth[0]
    assert sorted(p.name for p in out.iterdir()) == ["estimate.tum", "metrics.json", "odometry.mcap", "per_pair.csv",
                                                    "report.md", "trajectory.png"]
    document = json.loads((out / "metrics.json").read_text())
    assert set(document) == {"meta"} and document["meta"]["ground_truth"] is False
    assert document["meta"]["pairs"] == NUM_SCANS - 1 and document["meta"]["path_m"] > 1.0

    # evo reads the trajectory; it follows the true motion of the sensor (base_link = sensor here)
    trajectory = file_interface.read_tum_trajectory_file(str(out / "estimate.tum"))
    assert trajectory.num_poses == NUM_SCANS
    np.testing.assert_allclose(trajectory.timestamps, [scan.stamp for scan in scans], atol=1e-6)
    truth = [se3.inverse(scans[0].T_world_sensor) @ scan.T_world_sensor for scan in scans]
    errors = [np.linalg.norm(T[:3, 3] - T_true[:3, 3]) for T, T_true in zip(trajectory.poses_se3, truth)]
    assert max(errors) < 0.3, errors

    with AnyReader([out / "odometry.mcap"]) as reader:
        counts: dict[str, int] = {}
        for connection, _, _ in reader.messages():
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
    assert counts["/covariance_node/odom"] == counts["/tf"] == NUM_SCANS - 1
    assert counts["/covariance_node/pose_covariance"] == NUM_SCANS - 1 and counts["/covariance_node/path"] >= 1

    report = (out / "report.md").read_text()
    lines = report.splitlines()
    assert lines[0] == "# Replay report: no_poses" and lines[2].startswith("No ground truth")
    assert "## trajectory" in report and "## errors" not in report and "Per registration" not in report
    assert not ABSOLUTE_PATH.search(report), report


def test_registered_scans_go_into_odometry_mcap_when_switched_on(scans, bare_bag, tmp_path):
    from rosbags.highlevel import AnyReader

    from dbicp_ros.pointcloud2 import read_xyz

    out = tmp_path / "out"
    params = params_file(tmp_path, publish_registered_scan=True, path_max_poses=3)
    assert dbicp(["replay", str(bare_bag), "--out", str(out), "--params", str(params), "--no-progress",
                  "--no-plots", "--methods", "hessian"]) == EXIT_OK
    estimate = np.loadtxt(out / "estimate.tum")
    with AnyReader([out / "odometry.mcap"]) as reader:
        clouds = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()
                  if c.topic == "/covariance_node/registered_scan"]
        paths = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()
                 if c.topic == "/covariance_node/path"]
    assert len(clouds) == NUM_SCANS - 1
    assert max(len(p.poses) for p in paths) == 3  # path_max_poses: the newest poses
    last = clouds[-1]
    assert last.header.frame_id == "odom"
    points = read_xyz(last)
    expected = scans[-1].points  # the scan's own points, moved by the published pose
    T = se3.pose_from_quaternion(estimate[-1, 1:4], estimate[-1, 4:8], "estimate")
    assert len(points) == len(expected)
    np.testing.assert_allclose(points, expected @ T[:3, :3].T + T[:3, 3], atol=1e-3)


def test_sigterm_writes_the_partial_report_as_ctrl_c_does(tmp_path):
    """A real SIGTERM to `dbicp replay` once it has replayed a few scans: exit 143, and the
    report folder of the scans so far."""
    drive = replay_inputs.simulate(40, seed=6)
    bag = replay_inputs.write_bag(tmp_path / "long", drive, "mcap")
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    process = subprocess.Popen([sys.executable, "-m", "dbicp_ros.cli", "replay", str(bag), "--out", str(out),
                                "--params", str(params_file(tmp_path)), "--no-plots", "--methods", "hessian"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=tmp_path)
    progress = b""
    deadline = time.monotonic() + 120
    os.set_blocking(process.stderr.fileno(), False)
    while not re.search(rb"\b([3-9]|\d\d)/40\b", progress):  # tqdm: 3 scans or more replayed
        assert process.poll() is None and time.monotonic() < deadline, progress.decode(errors="replace")
        progress += process.stderr.read() or b""
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    stdout, stderr = process.communicate(timeout=60)
    stderr = (progress + stderr).decode(errors="replace")
    assert process.returncode == EXIT_TERMINATED, stderr
    assert "Traceback" not in stderr and "interrupted; the report covers the scans replayed so far" in stderr
    document = json.loads((out / "metrics.json").read_text())
    assert document["meta"]["interrupted"] is True and 2 <= document["hessian"]["n"] < 39
    assert "interrupted: yes" in (out / "report.md").read_text()


def test_the_report_opens_with_a_verdict_per_method_and_holds_no_absolute_path(tmp_path):
    from dbicp_ros.evaluation.replay_report import report_markdown, verdict_lines

    def row(dm_t, dm_r, cover95):
        return {"dm_t": dm_t, "dm_r": dm_r, "dm_6": (dm_t + dm_r) / 2, "cover95": cover95, "n": 99}

    document = {"model": row(0.4, 0.5, 1.0), "hessian": row(6.0, 3.1, 0.2), "censi": row(0.95, 2.0, 0.8),
                "constant-fit": row(1.0, 1.0, 0.95),
                "meta": {"input": str(tmp_path / "drive.mcap"), "pairs": 99, "ground_truth": True,
                         "odometry_covariance_source": "model",
                         "odometry_covariance_reason": f"auto: model file {tmp_path}/models/v2_4.pt is present",
                         "model": {"path": str(tmp_path / "models" / "v2_4.pt"), "sha256": "ab", "config": "fast",
                                   "mc_samples": 20, "calibration_std_scale": [1.0] * 6},
                         "params_files": [str(tmp_path / "robot.yaml"), str(tmp_path / "ouster_64.yaml")],
                         "input_identity": {"sha256": "cd"}}}
    assert verdict_lines(document) == [
        "- **model**: 2.5 x under-confident in translation, 2.0 x under-confident in rotation (D_M 0.400 / 0.500, "
        "100 % of the errors inside the 95 % ellipsoid)",
        "- **hessian**: 6.0 x over-confident in translation, 3.1 x over-confident in rotation (D_M 6.000 / 3.100, "
        "20 % of the errors inside the 95 % ellipsoid)",
        "- **censi**: calibrated in translation, 2.0 x over-confident in rotation (D_M 0.950 / 2.000, 80 % of the "
        "errors inside the 95 % ellipsoid)",
        "- **constant-fit** (fitted on these pairs: the reference to beat): calibrated in translation and rotation "
        "(D_M 1.000 / 1.000, 95 % of the errors inside the 95 % ellipsoid)"]
    report = report_markdown(document, {}, "drive.mcap")
    lines = report.splitlines()
    assert lines[0] == "# Replay report: drive.mcap" and lines[2:6] == verdict_lines(document)
    assert str(tmp_path) not in report and not ABSOLUTE_PATH.search(report)
    assert "- model: v2_4.pt (config fast" in report and "- parameter files: robot.yaml, ouster_64.yaml" in report
    assert "(auto: model file v2_4.pt is present)" in report


def test_error_panels_show_the_width_of_every_band():
    """The y range of an error panel holds the errors and each method's band (98th
    percentiles), so a band wider than the errors shows its edges, and a narrow one its width."""
    from dbicp_ros.evaluation.plots import _error_axis_limit

    errors = np.linspace(-1.0, 1.0, 101)
    wide, narrow = np.full(101, 8.0), np.full(101, 0.1)
    limit = _error_axis_limit(errors, [wide, narrow])
    assert 8.0 < limit < 10.0  # the wide band's edge in view, not beyond it
    assert 1.0 < _error_axis_limit(errors, [narrow]) < 1.2
