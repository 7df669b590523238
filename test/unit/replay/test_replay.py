"""`dbicp replay` and `dbicp calibrate` on real files: bags of each storage with each
ground-truth type, a KITTI folder, the shared nuScenes set; metrics.json schema, plots,
odometry.mcap; the paper protocol; several inputs; Ctrl-C; every error path; calibrate then
replay on a sequence whose noise the shipped model under-states."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

import replay_inputs
from dbicp_ros.cli import main as dbicp
from dbicp_ros.commands.exit_codes import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE
from dbicp_ros.settings import MonitoringSettings

pytestmark = [pytest.mark.usefixtures("one_torch_thread"),
              pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")]

REPO_ROOT = Path(__file__).resolve().parents[3]
CONFIG = REPO_ROOT / "config" / "covariance_node.yaml"
NUM_SCANS = 8
ANALYTIC = "hessian,censi,constant"
ROW_KEYS = {"nne_t", "nne_r", "dm_t", "dm_r", "dm_6", "cover95", "cover95_t", "cover95_r", "cover99", "nll",
            "anees", "n"}
TRAJECTORY_KEYS = {"dm_t", "dm_r", "drift_pct", "ate_m", "rpe_m"}


@pytest.fixture(scope="module")
def scans():
    return replay_inputs.simulate(NUM_SCANS)


@pytest.fixture(scope="module")
def inputs(scans, tmp_path_factory) -> dict[str, Path]:
    """One input per format: mcap + Odometry, sqlite3 + PoseStamped, ROS 1 +
    PoseWithCovarianceStamped, KITTI folder."""
    folder = tmp_path_factory.mktemp("inputs")
    odometry, pose, pose_cov = replay_inputs.GT_TYPES
    return {
        "mcap-odometry": replay_inputs.write_bag(folder / "drive_mcap", scans, "mcap", odometry),
        "sqlite3-posestamped": replay_inputs.write_bag(folder / "drive_sqlite3", scans, "sqlite3", pose),
        "ros1-posewithcovariancestamped": replay_inputs.write_bag(folder / "drive.bag", scans, "ros1", pose_cov),
        "kitti": replay_inputs.write_kitti(folder / "kitti", scans),
    }


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    """A tiny network (random weights) exported with the node's ICP settings and a manifest."""
    import torch

    import tiny_network
    from dbicp_ros.model import build_model, export_model
    from dbicp_ros.registration import ICPConfig

    folder = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    return export_model(build_model(tiny_network.TINY_2048), folder / "tiny.pt",
                        icp_config=ICPConfig.from_yaml(CONFIG), manifest_path=folder / "manifest.json").model_path


@pytest.fixture(scope="module")
def hessian_params(tmp_path_factory) -> Path:
    """The node's parameter file with covariance_source hessian (the odometry then runs no
    model: fast); every other parameter the shipped defaults."""
    path = tmp_path_factory.mktemp("params") / "hessian.yaml"
    path.write_text("covariance_node:\n  ros__parameters:\n    covariance_source: hessian\n")
    return path


def files_under(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*")}


# ----------------------------------------------------------------------------- formats

@pytest.mark.parametrize("name", ["mcap-odometry", "sqlite3-posestamped", "ros1-posewithcovariancestamped", "kitti"])
def test_replay_reads_every_format_and_ground_truth_type(inputs, hessian_params, tmp_path, name, capsys):
    out = tmp_path / "out"
    code = dbicp(["replay", str(inputs[name]), "--out", str(out), "--methods", ANALYTIC, "--no-progress",
                  "--no-plots", "--params", str(hessian_params)])
    printed = capsys.readouterr()
    assert code == EXIT_OK, printed.err
    document = json.loads((out / "metrics.json").read_text())
    assert set(document) == {"hessian", "censi", "constant", "constant-fit", "failures", "meta"}
    assert document["failures"]["count"] == 0 and document["failures"]["pairs"] == NUM_SCANS - 1
    assert document["hessian"]["n"] == NUM_SCANS - 1
    assert "| hessian |" in printed.out and str(out / "report.md") in printed.out
    # the odometry follows the ground truth: the trajectories of the report agree to decimetres
    assert document["hessian"]["trajectory"]["ate_m"] < 0.2
    estimate = np.loadtxt(out / "estimate.tum")
    truth = np.loadtxt(out / "ground_truth.tum")
    assert estimate.shape == truth.shape == (NUM_SCANS, 8)
    np.testing.assert_allclose(estimate[:, 0], truth[:, 0])
    assert np.abs(estimate[:, 1:4] - truth[:, 1:4]).max() < 0.3


@pytest.mark.parametrize("pose_format", ["tum", "kitti"])
def test_ground_truth_from_a_pose_file(scans, hessian_params, tmp_path, pose_format):
    """--gt-file: a TUM file (interpolated to the scan stamps) for a bag without ground
    truth, a KITTI file (one pose per scan) for a KITTI folder; same pairs as the source's
    own ground truth."""
    from dbicp_ros.readers import write_kitti_poses, write_tum_poses

    poses = np.stack([scan.T_world_sensor for scan in scans])
    if pose_format == "tum":
        source = replay_inputs.write_bag(tmp_path / "bare", scans, "mcap", gt_topic=None)
        gt_file = tmp_path / "gt.tum"
        write_tum_poses(gt_file, np.array([scan.stamp for scan in scans]), poses)
    else:
        source = replay_inputs.write_kitti(tmp_path / "kitti", scans)
        (source / "poses.txt").unlink()  # only the pose file given on the command line
        gt_file = tmp_path / "gt_lidar.txt"
        write_kitti_poses(gt_file, poses)
    out = tmp_path / "out"
    assert dbicp(["replay", str(source), "--out", str(out), "--gt-file", str(gt_file), "--methods", "hessian",
                  "--params", str(hessian_params), "--no-progress", "--no-plots"]) == EXIT_OK
    document = json.loads((out / "metrics.json").read_text())
    assert document["hessian"]["n"] == NUM_SCANS - 1 and document["hessian"]["trajectory"]["ate_m"] < 0.2


def test_metrics_schema_plots_and_odometry_mcap_match_the_records(inputs, tiny_model, tmp_path):
    from rosbags.highlevel import AnyReader

    from dbicp_ros.replay.run import ReplayOptions, run_replay, write_replay_outputs
    from dbicp_ros.ros.conversions import covariance_to_ros_pose, covariance_to_ros_twist

    before = files_under(tmp_path)
    out = tmp_path / "out"
    options = ReplayOptions(params_files=(CONFIG,), overrides={"model_path": str(tiny_model), "mc_samples": 3},
                            progress=False)
    run = run_replay(inputs["mcap-odometry"], options)
    written, document = write_replay_outputs(run, out)
    assert files_under(tmp_path) - before == files_under(out) | {out}  # nothing outside --out

    loaded = json.loads((out / "metrics.json").read_text())
    assert loaded["model"] == json.loads(json.dumps(document["model"]))
    assert loaded["meta"]["parameters"]["icp.normal_max_radius"] is None  # .inf: JSON has no infinity
    methods = ["model", "model-aleatoric", "hessian", "censi", "constant", "constant-fit"]
    assert [key for key in document if key not in ("meta", "failures")] == methods
    assert set(document["failures"]["methods"]) == set(methods)
    for method in methods:
        row = document[method]
        assert ROW_KEYS <= set(row) and row["n"] == NUM_SCANS - 1
        assert 0.0 <= row["cover95"] <= 1.0 and row["dm_6"] > 0.0
        assert np.isclose(row["anees"], row["dm_6"] ** 2)
        low, high = row["anees_band95"]
        assert low < 1.0 < high
        assert TRAJECTORY_KEYS <= set(row["trajectory"])
    assert document["constant-fit"]["dm_6"] == pytest.approx(1.0)
    meta = document["meta"]
    assert meta["odometry_covariance_source"] == "model" and meta["pairs"] == NUM_SCANS - 1
    assert meta["model_sha256"] == run.estimators.model_info["sha256"]
    assert meta["input_identity"]["sha256"] and meta["parameters"]["icp.num_samples"] == 2048
    assert not meta["interrupted"]
    # the model's parts come from one estimate: total = aleatoric + epistemic, both grown
    # alike by the chain's failure model (p times the failure covariance)
    for record in run.records:
        grown = record.covs["model-aleatoric"] - record.cov_aleatoric
        np.testing.assert_allclose(record.covs["model"] - record.covs["model-aleatoric"], record.cov_epistemic,
                                   rtol=1e-6, atol=1e-15)
        assert np.linalg.eigvalsh(grown).min() >= -1e-15 and 0.0 <= record.failure_probability < 1.0
        if record.failure_probability == 0.0:
            np.testing.assert_array_equal(grown, np.zeros((6, 6)))

    for name in ("errors.png", "trajectory.png", "nees.png", "calibration.png"):
        image = out / name
        assert image.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        import matplotlib.image

        pixels = matplotlib.image.imread(image)
        assert pixels.shape[0] > 200 and pixels.shape[1] > 200 and pixels.std() > 0.01  # not blank
        assert f"]({name})" in (out / "report.md").read_text()
    csv_lines = (out / "per_pair.csv").read_text().splitlines()
    assert len(csv_lines) == NUM_SCANS and "model_std_x" in csv_lines[0] and "icp_fitness" in csv_lines[0]
    # the model's epistemic share per pair and its summary (covariance.estimate.epistemic_shares)
    header = csv_lines[0].split(",")
    share_t = [float(line.split(",")[header.index("model_epistemic_share_t")]) for line in csv_lines[1:]]
    expected = [np.trace(r.cov_epistemic[:3, :3]) / np.trace((r.cov_aleatoric + r.cov_epistemic)[:3, :3])
                for r in run.records]  # the model's own parts, before the failure model grew them
    np.testing.assert_allclose(share_t, expected, rtol=1e-5)
    share = meta["epistemic_share"]
    assert share["translation"]["max"] == pytest.approx(max(expected), rel=1e-9)
    assert share["threshold"] == MonitoringSettings().epistemic_share_warn  # the node's default
    assert "Epistemic share" in (out / "report.md").read_text()

    with AnyReader([out / "odometry.mcap"]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics == {"/covariance_node/odom": "nav_msgs/msg/Odometry",
                          "/covariance_node/pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
                          "/covariance_node/path": "nav_msgs/msg/Path",
                          "/covariance_node/pose_covariance": "visualization_msgs/msg/Marker",
                          "/tf": "tf2_msgs/msg/TFMessage"}
        messages: dict[str, list] = {}
        for c, _, raw in reader.messages():
            messages.setdefault(c.topic, []).append(reader.deserialize(raw, c.msgtype))
    odometry = messages["/covariance_node/odom"]
    assert len(odometry) == NUM_SCANS - 1
    # the live topics, as the node publishes them: /tf and the ellipsoid per scan, the path at 1 Hz
    transforms = [m.transforms[0] for m in messages["/tf"]]
    assert len(transforms) == len(messages["/covariance_node/pose_covariance"]) == NUM_SCANS - 1
    for transform, record in zip(transforms, run.records):
        assert (transform.header.frame_id, transform.child_frame_id) == ("odom", "base_link")
        t = transform.transform.translation
        np.testing.assert_allclose([t.x, t.y, t.z], record.T_odom_base[:3, 3], atol=1e-12)
    paths = messages["/covariance_node/path"]
    assert 1 <= len(paths) < NUM_SCANS - 1 and len(paths[-1].poses) == NUM_SCANS - 1
    last = paths[-1].poses[-1].pose.position
    np.testing.assert_allclose([last.x, last.y, last.z], run.records[-1].T_odom_base[:3, 3], atol=1e-12)
    for msg, record in zip(odometry, run.records):
        assert msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9 == pytest.approx(record.stamp, abs=1e-9)
        assert msg.header.frame_id == "odom" and msg.child_frame_id == "base_link"
        position = [msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z]
        np.testing.assert_allclose(position, record.T_odom_base[:3, 3], atol=1e-12)
        np.testing.assert_allclose(msg.pose.covariance, covariance_to_ros_pose(record.T_odom_base,
                                                                                record.cov_odom_base), atol=0)
        np.testing.assert_allclose(msg.twist.covariance, covariance_to_ros_twist(record.cov_twist), atol=0)


def test_paper_protocol_registers_k_guesses_per_pair(inputs, hessian_params, tmp_path):
    out = tmp_path / "out"
    assert dbicp(["replay", str(inputs["mcap-odometry"]), "--out", str(out), "--methods", "hessian,constant",
                  "--params", str(hessian_params),
                  "--init", "paper", "--inits", "2", "--no-progress", "--no-plots"]) == EXIT_OK
    document = json.loads((out / "metrics.json").read_text())
    assert document["hessian"]["n"] == 2 * (NUM_SCANS - 1)
    assert document["hessian"]["trajectory"] is None and document["meta"]["init"] == "paper"
    assert not (out / "odometry.mcap").exists() and not (out / "estimate.tum").exists()


def test_replay_deskews_with_the_time_field_or_the_azimuths(scans, inputs, tmp_path, capsys):
    """deskew.mode field on a bag with the simulator's per-point `time`, azimuth on a KITTI
    folder (no time field); both keep the odometry on the ground truth, and the deskewed
    registrations differ from the plain ones. A bag without the field is refused at start,
    naming the fields it has (exit 1)."""
    bag = replay_inputs.write_bag(tmp_path / "timed", scans, "mcap", time_field="time")
    results = {}
    for name, source, mode in (("plain", bag, "none"), ("field", bag, "field"),
                               ("azimuth", inputs["kitti"], "azimuth")):
        params = tmp_path / f"{name}.yaml"
        params.write_text("covariance_node:\n  ros__parameters:\n    covariance_source: hessian\n"
                          f"    deskew:\n      mode: {mode}\n      time_field: time\n")
        out = tmp_path / name
        assert dbicp(["replay", str(source), "--out", str(out), "--methods", "hessian", "--no-progress",
                      "--no-plots", "--params", str(params)]) == EXIT_OK, capsys.readouterr().err
        document = json.loads((out / "metrics.json").read_text())
        assert document["meta"]["parameters"]["deskew.mode"] == mode
        assert document["hessian"]["n"] == NUM_SCANS - 1 and document["meta"]["dropped"] == {}
        assert document["hessian"]["trajectory"]["ate_m"] < 0.2
        results[name] = np.loadtxt(out / "estimate.tum")
    assert np.abs(results["field"][:, 1:4] - results["plain"][:, 1:4]).max() > 1e-4
    params = tmp_path / "field.yaml"
    assert dbicp(["replay", str(inputs["mcap-odometry"]), "--out", str(tmp_path / "missing"), "--methods",
                  "hessian", "--no-progress", "--no-plots", "--params", str(params)]) == EXIT_FAILURE
    err = capsys.readouterr().err
    assert "no per-point field 'time' (fields: x, y, z, intensity)" in err and "deskew.mode azimuth" in err
    assert not (tmp_path / "missing" / "metrics.json").exists()
    # the paper protocol deskews too (under the ground-truth motion of the scans before)
    out = tmp_path / "paper"
    assert dbicp(["replay", str(bag), "--out", str(out), "--methods", "hessian", "--params", str(params),
                  "--init", "paper", "--inits", "1", "--no-progress", "--no-plots"]) == EXIT_OK
    assert json.loads((out / "metrics.json").read_text())["hessian"]["n"] == NUM_SCANS - 1


def test_several_inputs_pool_their_pairs_and_shard(inputs, hessian_params, tmp_path):
    from dbicp_ros.replay.fleet import parse_shard, shard_inputs

    out = tmp_path / "fleet"
    chosen = [str(inputs["mcap-odometry"]), str(inputs["kitti"])]
    assert dbicp(["replay", *chosen, "--out", str(out), "--methods", "hessian", "--no-progress", "--workers", "2",
                  "--no-plots", "--params", str(hessian_params)]) == EXIT_OK
    document = json.loads((out / "metrics.json").read_text())
    assert document["hessian"]["n"] == 2 * (NUM_SCANS - 1)
    assert [row["folder"] for row in document["inputs"]] == ["drive_mcap", "kitti"]
    for row in document["inputs"]:
        assert (out / row["folder"] / "metrics.json").is_file() and row["pairs"] == NUM_SCANS - 1
    paths = [Path(p) for p in ("d", "a", "c", "b", "e")]
    assert shard_inputs(paths, parse_shard("1/2")) == [Path("b"), Path("d")]
    assert shard_inputs(paths, parse_shard(None)) == sorted(paths)
    with pytest.raises(ValueError, match="need 0 <= i < n"):
        parse_shard("2/2")


def test_ctrl_c_leaves_a_valid_partial_report(inputs, hessian_params, tmp_path, monkeypatch, capsys):
    from dbicp_ros.replay import run as replay_run

    real_replay = replay_run.replay

    def interrupted_after_three(*args, **kwargs):
        for count, record in enumerate(real_replay(*args, **kwargs)):
            if count == 4:
                raise KeyboardInterrupt
            yield record

    monkeypatch.setattr(replay_run, "replay", interrupted_after_three)
    out = tmp_path / "out"
    code = dbicp(["replay", str(inputs["mcap-odometry"]), "--out", str(out), "--methods", "hessian",
                  "--no-progress", "--no-plots", "--params", str(hessian_params)])
    assert code == EXIT_INTERRUPTED
    document = json.loads((out / "metrics.json").read_text())
    assert document["hessian"]["n"] == 3 and document["meta"]["interrupted"] is True
    assert "interrupted" in capsys.readouterr().err
    assert len(np.loadtxt(out / "estimate.tum")) == 4


def test_replay_of_the_shared_nuscenes_set(nuscenes_dir, hessian_params, tmp_path):
    out = tmp_path / "out"
    assert dbicp(["replay", str(nuscenes_dir), "--out", str(out), "--end", "8", "--methods", "hessian,constant",
                  "--params", str(hessian_params),
                  "--no-progress", "--no-plots"]) == EXIT_OK
    document = json.loads((out / "metrics.json").read_text())
    assert document["hessian"]["n"] == 7 and document["constant-fit"]["dm_6"] == pytest.approx(1.0)


# ----------------------------------------------------------------------------- errors

@pytest.fixture
def replay_cli(hessian_params, capsys):
    """`dbicp replay ARGS` (hessian odometry unless --params or --model is given) -> (exit
    code, stderr)."""
    def run(args: list[str]) -> tuple[int, str]:
        extra = [] if ("--params" in args or "--model" in args) else ["--params", str(hessian_params)]
        code = dbicp(["replay", *args, "--no-progress", "--no-plots", *extra])
        return code, capsys.readouterr().err
    return run


def test_missing_topic_lists_the_topics(inputs, tmp_path, replay_cli):
    code, err = replay_cli([str(inputs["mcap-odometry"]), "--out", str(tmp_path / "o"), "--methods", "hessian",
                             "--points-topic", "/velodyne_points"])
    assert code == EXIT_FAILURE
    assert "'/velodyne_points' is not in the bag" in err and "/points (sensor_msgs/msg/PointCloud2)" in err
    assert "/ground_truth (nav_msgs/msg/Odometry)" in err
    assert not (tmp_path / "o").exists()


def test_no_ground_truth_for_calibrate_and_uncovered_ground_truth(scans, tmp_path, replay_cli, capsys):
    bare = replay_inputs.write_bag(tmp_path / "bare", scans, "mcap", gt_topic=None)
    assert dbicp(["calibrate", str(bare), "--out", str(tmp_path / "m.pt"), "--model", "realtime.pt"]) == EXIT_FAILURE
    err = capsys.readouterr().err
    assert "no ground truth" in err and "--gt-file" in err and err.count("\n") == 1
    late = replay_inputs.write_bag(tmp_path / "late", scans, "mcap", gt_stamps_from=3)
    code, err = replay_cli([str(late), "--out", str(tmp_path / "o2"), "--methods", "hessian"])
    assert code == EXIT_FAILURE and "outside the ground-truth time range" in err and "--drop-uncovered" in err
    code, err = replay_cli([str(late), "--out", str(tmp_path / "o3"), "--methods", "hessian",
                             "--drop-uncovered"])
    assert code == EXIT_OK, err
    assert json.loads((tmp_path / "o3" / "metrics.json").read_text())["hessian"]["n"] == NUM_SCANS - 4


def test_corrupt_bag(inputs, tmp_path, replay_cli):
    (source,) = Path(inputs["mcap-odometry"]).glob("*.mcap")
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(source.read_bytes()[: source.stat().st_size // 3])
    code, err = replay_cli([str(broken), "--out", str(tmp_path / "o"), "--methods", "hessian"])
    assert code == EXIT_FAILURE and "broken.mcap" in err and "Traceback" not in err
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not a bag at all" * 100)
    code, err = replay_cli([str(garbage), "--out", str(tmp_path / "o"), "--methods", "hessian"])
    assert code == EXIT_FAILURE and "garbage.mcap" in err


def test_truncated_kitti_file(inputs, tmp_path, replay_cli):
    """A truncated KITTI .bin: a clear error naming the file, exit 1, no traceback."""
    import shutil

    kitti = tmp_path / "kitti"
    shutil.copytree(inputs["kitti"], kitti)
    bins = sorted(kitti.rglob("*.bin"))
    with open(bins[2], "r+b") as handle:
        handle.truncate(1001)
    code, err = replay_cli([str(kitti), "--out", str(tmp_path / "o"), "--methods", "hessian"])
    assert code == EXIT_FAILURE and bins[2].name in err and "truncated" in err and "Traceback" not in err


def test_truncated_pcd_file(tmp_path, replay_cli, nuscenes_dir):
    """A truncated PCD cloud of the shared nuScenes layout: the same (skipped without ../shared)."""
    import shutil

    pcd = tmp_path / "pcd"
    for part in ("clouds", "poses"):
        (pcd / part).mkdir(parents=True)
    for k in range(3):
        shutil.copy(nuscenes_dir / "clouds" / f"{k}.pcd", pcd / "clouds" / f"{k}.pcd")
        shutil.copy(nuscenes_dir / "poses" / f"{k}.txt", pcd / "poses" / f"{k}.txt")
    (pcd / "clouds" / "1.pcd").chmod(0o644)
    with open(pcd / "clouds" / "1.pcd", "r+b") as handle:
        handle.truncate(5000)
    code, err = replay_cli([str(pcd), "--out", str(tmp_path / "o2"), "--methods", "hessian"])
    assert code == EXIT_FAILURE and "1.pcd" in err and "truncated" in err and "Traceback" not in err


def test_unreadable_or_tampered_model(inputs, tiny_model, tmp_path, replay_cli):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00" * 64)
    code, err = replay_cli([str(inputs["mcap-odometry"]), "--out", str(tmp_path / "o"), "--model", str(garbage)],
                            )
    assert code == EXIT_USAGE and "garbage" in err
    tampered = tmp_path / "models"
    tampered.mkdir()
    for name in ("tiny.pt", "tiny.json", "manifest.json"):
        (tampered / name).write_bytes((tiny_model.parent / name).read_bytes())
    with open(tampered / "tiny.pt", "ab") as stream:
        stream.write(b"\x00")
    code, err = replay_cli([str(inputs["mcap-odometry"]), "--out", str(tmp_path / "o"), "--model",
                             str(tampered / "tiny.pt")])
    assert code == EXIT_USAGE and "sha256" in err
    assert not (tmp_path / "o").exists()


def test_bad_arguments_and_parameter_files(inputs, tmp_path, replay_cli):
    bag = str(inputs["mcap-odometry"])
    code, err = replay_cli([bag, "--out", str(tmp_path / "o"), "--methods", "hessian", "--start", "20"])
    assert code == EXIT_USAGE and "--start 20" in err
    code, err = replay_cli([bag, "--out", str(tmp_path / "o"), "--methods", "magic"])
    assert code == EXIT_USAGE and "magic" in err
    params = tmp_path / "params.yaml"
    params.write_text("covariance_node:\n  ros__parameters:\n    covariance_source: hessian\n    icp:\n"
                      "      max_rnge: 5.0\n")
    # the node's verdict: a warning, the run goes on (strict_parameters false, the default) ...
    code, err = replay_cli([bag, "--out", str(tmp_path / "w"), "--methods", "hessian", "--params", str(params),
                            "--end", "3"])
    assert code == EXIT_OK and err == ("dbicp replay: warning: unknown parameter icp.max_rnge (did you mean "
                                       "icp.max_range?): ignored (strict_parameters: true makes this an error)\n")
    # ... or exit 2 with --strict or the file's own strict_parameters, before anything loads
    code, err = replay_cli([bag, "--out", str(tmp_path / "o"), "--methods", "hessian", "--params", str(params),
                            "--strict"])
    assert code == EXIT_USAGE and "icp.max_rnge (did you mean icp.max_range?) (strict_parameters: true)" in err
    params.write_text(params.read_text() + "    strict_parameters: true\n")
    code, err = replay_cli([bag, "--out", str(tmp_path / "o"), "--methods", "hessian", "--params", str(params)])
    assert code == EXIT_USAGE and "icp.max_rnge" in err and err.count("\n") == 1
    other = tmp_path / "other.yaml"
    other.write_text("ekf_node:\n  ros__parameters:\n    frequency: 30.0\n")
    code, err = replay_cli([bag, "--out", str(tmp_path / "o"), "--methods", "hessian", "--params", str(other),
                            "--strict"])
    assert code == EXIT_USAGE and "has no parameters for covariance_node" in err
    code, err = replay_cli([str(tmp_path / "absent.mcap"), "--out", str(tmp_path / "o")])
    assert code == EXIT_FAILURE and "does not exist" in err


# ----------------------------------------------------------------------------- calibrate

@pytest.fixture(scope="module")
def over_confident_model(tmp_path_factory) -> Path:
    """The shipped model with its standard deviations divided by 4 (exported with a
    manifest): a model that under-states the noise of every sequence by a factor of 4."""
    from dbicp_ros.model import build_model, export_model
    from dbicp_ros.model.loader import load_network

    loaded = load_network(REPO_ROOT / "models" / "realtime.pt", eager=True)
    base, metadata = loaded.model, loaded.metadata
    config = base.config
    shrunk = build_model(config.replace(
        calibration_std_scale=tuple(v / 4.0 for v in config.calibration_std_scale),
        calibration_std_scale_mean_corrected=tuple(v / 4.0 for v in config.calibration_std_scale_mean_corrected)))
    shrunk.load_state_dict(base.state_dict())
    folder = tmp_path_factory.mktemp("over_confident")
    return export_model(shrunk, folder / "over_confident.pt", icp_config=metadata["icp_config"],
                        manifest_path=folder / "manifest.json").model_path


def test_calibrate_then_replay_brings_dm_towards_one(over_confident_model, tmp_path, capsys):
    """A model that under-states the noise of the sequence (4x too small standard
    deviations): calibrated on the first scans, its D_M on the later ones comes near 1."""
    from dbicp_ros.covariance.learned import LearnedCovariance
    from dbicp_ros.files import file_sha256 as sha256_file
    from dbicp_ros.model import load_model
    from dbicp_ros.registration import ICPConfig

    drive = replay_inputs.simulate(16, seed=5)
    bag = replay_inputs.write_bag(tmp_path / "drive", drive, "mcap")
    # realtime.pt's chain: the node's parameters with normals from 10 neighbours and one pass
    params = tmp_path / "params_nn10.yaml"
    # and the failure model off: the D_M compared below is the model's own
    text = re.sub(r"normal_neighbours: \d+", "normal_neighbours: 10", CONFIG.read_text())
    text = re.sub(r"fine_correspondence_distance: [0-9.]+", "fine_correspondence_distance: 0.0", text)
    params.write_text(re.sub(r"(    outcome:\n      enabled: )true", r"\1false", text))
    assert "enabled: false" in params.read_text()
    new_model = tmp_path / "models" / "mine.pt"
    code = dbicp(["calibrate", str(bag), "--out", str(new_model), "--end", "10", "--mc-samples", "4",
                  "--model", str(over_confident_model), "--params", str(params), "--no-progress"])
    assert code == EXIT_OK, capsys.readouterr().err
    metadata = json.loads(new_model.with_suffix(".json").read_text())
    fit = metadata["metrics"]["calibration"]
    assert fit["recordings"][0]["sha256"] and fit["num_pairs"] == 9 and fit["scan_range"]["end"] == 10
    assert fit["base_model"]["sha256"] == sha256_file(over_confident_model)
    assert json.loads((new_model.parent / "manifest.json").read_text())["models"]["mine.pt"]["sha256"] == \
        sha256_file(new_model)
    load_model(new_model)  # verified against the manifest beside it
    LearnedCovariance(new_model, ICPConfig.from_yaml(params), mc_samples=2)
    assert fit["excluded_pairs"]["reading_indices"] == [] and not fit["failure_growth_included"]
    # several recordings are replayed one after the other and fitted together, pair by pair
    other_bag = replay_inputs.write_bag(tmp_path / "other_drive", replay_inputs.simulate(12, seed=6), "mcap")
    code = dbicp(["calibrate", str(bag), str(other_bag), "--out", str(tmp_path / "both.pt"), "--end", "10",
                  "--mc-samples", "4", "--model", str(over_confident_model), "--params", str(params), "--no-progress"])
    assert code == EXIT_OK, capsys.readouterr().err
    both = json.loads((tmp_path / "both.json").read_text())["metrics"]["calibration"]
    assert [r["pairs"] for r in both["recordings"]] == [9, 9] and both["num_pairs"] == 18
    assert [r["path"] for r in both["recordings"]] == [str(bag), str(other_bag)]
    assert both["std_scale"] != fit["std_scale"]  # the second drive's pairs are in the fit
    assert fit["calibration"] == "raw" and metadata["output"]["calibration_deskewed"] is None  # deskew.mode none
    # replays of sweeps compensated upstream fit the calibration for deskewed sweeps: the module keeps
    # its raw one, and the estimator applies the new one to deskewed sweeps only
    upstream_params = tmp_path / "params_upstream.yaml"
    upstream_params.write_text(params.read_text().replace("      mode: none", "      mode: upstream", 1))
    capsys.readouterr()
    code = dbicp(["calibrate", str(bag), "--out", str(tmp_path / "deskewed.pt"), "--end", "10", "--mc-samples", "4",
                  "--model", str(over_confident_model), "--params", str(upstream_params), "--no-progress"])
    assert code == EXIT_OK, capsys.readouterr().err
    deskewed = json.loads((tmp_path / "deskewed.json").read_text())
    assert sha256_file(tmp_path / "deskewed.pt") == sha256_file(over_confident_model) == deskewed["model_sha256"]
    base_output = json.loads(over_confident_model.with_suffix(".json").read_text())["output"]
    assert deskewed["output"]["calibration_std_scale"] == base_output["calibration_std_scale"]
    assert deskewed["output"]["calibration_deskewed"]["std_scale"] == deskewed["metrics"]["calibration_deskewed"][
        "std_scale"] == fit["std_scale"]  # the same pairs, so the same factors as the raw fit above
    icp_config = ICPConfig.from_yaml(params)
    raw = LearnedCovariance(tmp_path / "deskewed.pt", icp_config, mc_samples=2, deskewed_sweeps=False)
    compensated = LearnedCovariance(tmp_path / "deskewed.pt", icp_config, mc_samples=2, deskewed_sweeps=True)
    assert (raw.calibration, compensated.calibration) == ("raw", "deskewed")
    points = np.random.default_rng(3).uniform(-20.0, 20.0, size=(2, 2048, 3))
    cov_raw = raw.predict(points[0], points[1], np.eye(4), seed=1).cov
    cov_compensated = compensated.predict(points[0], points[1], np.eye(4), seed=1).cov
    rescale = np.array(fit["std_scale"]) / np.array(base_output["calibration_std_scale"])
    np.testing.assert_allclose(cov_compensated, cov_raw * np.outer(rescale, rescale), rtol=1e-9)
    raw.close()
    compensated.close()
    # a replay of deskewed sweeps (the preset given after the chain's file: later files win) notes a
    # model without a calibration for them, and only that one
    preset = REPO_ROOT / "config" / "presets" / "motion_compensated.yaml"
    for model, noted in ((over_confident_model, True), (tmp_path / "deskewed.pt", False)):
        capsys.readouterr()
        code = dbicp(["replay", str(bag), "--out", str(tmp_path / f"note_{noted}"), "--end", "3", "--mc-samples", "1",
                      "--model", str(model), "--params", str(params), "--params", str(preset), "--methods", "model",
                      "--no-progress", "--no-plots"])
        err = capsys.readouterr().err
        assert code == EXIT_OK and ("has no calibration for deskewed sweeps (deskew.mode upstream)" in err) == noted
        meta = json.loads((tmp_path / f"note_{noted}" / "metrics.json").read_text())["meta"]
        assert meta["params_files"] == [str(params), str(preset)]
        assert meta["model"]["calibration"] == ("raw" if noted else "deskewed")
    # one ground-truth file cannot be the truth of two recordings
    code = dbicp(["calibrate", str(bag), str(other_bag), "--out", str(tmp_path / "gt.pt"),
                  "--gt-file", str(tmp_path / "poses.txt"), "--model", str(over_confident_model)])
    assert code == EXIT_USAGE and "ground truth of one recording" in capsys.readouterr().err
    assert not (tmp_path / "gt.pt").exists()
    # with the failure model on, the fit holds its growth fixed and scales the model's part
    grown_params = tmp_path / "params_nn10_outcome.yaml"
    grown_params.write_text(params.read_text().replace("enabled: false", "enabled: true", 1))
    code = dbicp(["calibrate", str(bag), "--out", str(tmp_path / "grown.pt"), "--end", "10", "--mc-samples", "4",
                  "--model", str(over_confident_model), "--params", str(grown_params), "--no-progress"])
    assert code == EXIT_OK, capsys.readouterr().err
    grown = json.loads((tmp_path / "grown.json").read_text())["metrics"]["calibration"]
    assert grown["failure_growth_included"]
    # on these nine pairs the growth alone covers the mean-corrected residual's translation: that
    # variant, which the node does not use here, keeps the base model's factors, and says so
    assert list(grown["unfitted"]) == ["std_scale_mean_corrected"]
    assert grown["std_scale_mean_corrected"] == json.loads(over_confident_model.with_suffix(".json").read_text())[
        "output"]["calibration_std_scale_mean_corrected"]
    assert grown["metrics_after"]["nll"] < grown["metrics_before"]["nll"]
    # the growth covers part of the errors, so the model's part needs smaller factors
    assert np.all(np.array(grown["std_scale"]) < np.array(fit["std_scale"]))
    # failed registrations can be left out of the fit; leaving out all but a few is refused
    code = dbicp(["calibrate", str(bag), "--out", str(tmp_path / "none.pt"), "--end", "10", "--mc-samples", "1",
                  "--model", str(over_confident_model), "--params", str(params), "--max-error-m", "1e-6",
                  "--no-progress"])
    assert code == EXIT_FAILURE and "at least 6" in capsys.readouterr().err
    assert not (tmp_path / "none.pt").exists()

    dm = {}
    for name, model in (("base", str(over_confident_model)), ("calibrated", str(new_model))):
        out = tmp_path / name
        assert dbicp(["replay", str(bag), "--out", str(out), "--start", "9", "--model", model, "--mc-samples", "4",
                      "--params", str(params), "--methods", "model", "--no-progress", "--no-plots"]) == EXIT_OK
        dm[name] = json.loads((out / "metrics.json").read_text())["model"]["dm_6"]
    assert dm["base"] > 1.5, dm
    assert abs(np.log(dm["calibrated"])) < 0.5 * abs(np.log(dm["base"])), dm


def test_pipeline_and_evaluation_modules_do_not_import_rclpy():
    import subprocess
    import sys

    code = ("import sys, dbicp_ros.pipeline, dbicp_ros.evaluation.replay_metrics, dbicp_ros.evaluation.plots, "
            "dbicp_ros.evaluation.replay_report, dbicp_ros.replay.run, dbicp_ros.replay.calibrate; "
            "assert 'rclpy' not in sys.modules, 'rclpy imported'")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_default_methods_include_the_model_named_from_the_working_directory(tmp_path, monkeypatch):
    """--model models/NAME.pt (a path from the working directory, as the model card's
    commands give it) scores the model rows by default, as the replay runs that file; a
    --model that names no file is an error (exit 2), never a silent Hessian run."""
    import argparse

    from dbicp_ros.commands.replay import model_argument, resolve_methods
    from dbicp_ros.errors import ConfigError
    from dbicp_ros.pipeline import MODEL_METHODS
    from dbicp_ros.settings import load_settings

    monkeypatch.chdir(REPO_ROOT)
    args = argparse.Namespace(methods=None, model="models/realtime.pt", params=None)
    assert model_argument(args.model) == str(REPO_ROOT / "models" / "realtime.pt")
    settings = load_settings(None, {"model_path": model_argument(args.model)})
    assert set(MODEL_METHODS) <= set(resolve_methods(args, settings))
    monkeypatch.chdir(tmp_path)
    settings = load_settings(None, {"model_path": model_argument(args.model)})
    with pytest.raises(ConfigError, match="--model models/realtime.pt: .* does not exist"):
        resolve_methods(args, settings)
