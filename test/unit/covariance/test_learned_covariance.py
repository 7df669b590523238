"""The learned covariance source (dbicp_ros/covariance/learned.py) and its use by the node's
core: a tiny network built and exported with the model package (a real TorchScript file, its
metadata and the sha256 manifest in tmp_path), real registrations of a structured scene.

Checked: the estimate is the paper's combination of the module's own MC-dropout samples for
the same seed; aleatoric and epistemic parts; SPD; the ICP-settings, integrity and size
checks; 'auto' resolution (the file, the share directory of an installed package); the
mean correction moves T_rel by exp(mean) exactly; a non-finite output is a counted drop."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from dbicp_ros import se3
from dbicp_ros.covariance.outcome import with_failure
from dbicp_ros.covariance.estimators import make_covariance_estimator
from dbicp_ros.model_paths import models_directory, resolve_covariance_source, resolve_model_path
from dbicp_ros.files import file_sha256
from dbicp_ros.model import build_model, combine_mc_samples, export_model, load_model
from dbicp_ros.odometry import DROP_COVARIANCE_INVALID, LidarOdometry
from dbicp_ros.registration import ICPConfig, prepare_scan, register

import tiny_network
from structured_scene import pose, scan_from_pose, structured_scene

pytestmark = [pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning"),
              pytest.mark.usefixtures("one_torch_thread")]

REPO_ROOT = Path(__file__).resolve().parents[3]
CONFIG = REPO_ROOT / "config" / "covariance_node.yaml"
T_BASE_SENSOR = se3.transform_from_xyz_rpy((0.4, -0.1, 1.73), (0.0, 0.02, 0.15))
ICP = ICPConfig()
MC_SAMPLES = 5
# A tiny network of the paper's topology (set convs, flow embedding, upconvs, head; dropout
# from the regression layer on) that takes the node's 2048-point clouds.
TINY = tiny_network.TINY_2048


CALIBRATION = (1.4,) * 3 + (0.9,) * 3
CALIBRATION_MEAN_CORRECTED = (1.1,) * 3 + (0.8,) * 3


def export_tiny(folder: Path, name: str = "tiny", icp_config=ICP, weight_seed: int = 0,
                non_finite: bool = False, config=TINY) -> Path:
    """A freshly initialised tiny network exported to folder/NAME.pt with the manifest."""
    torch.manual_seed(weight_seed)
    model = build_model(config)
    if non_finite:
        with torch.no_grad():
            for parameter in model.head.parameters():
                parameter.fill_(float("nan"))
    exported = export_model(model, folder / f"{name}.pt", icp_config=icp_config,
                            initial_guess_strategy={"name": "constant-velocity"},
                            manifest_path=folder / "manifest.json")
    return exported.model_path


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("models")
    return {"tiny": export_tiny(folder),
            "other_icp": export_tiny(folder, "other_icp", ICPConfig(num_samples=1024, max_iterations=30)),
            "no_icp": export_tiny(folder, "no_icp", icp_config=None),
            "5000_points": export_tiny(folder, "5000_points", ICPConfig(num_samples=5000)),
            "nan": export_tiny(folder, "nan", non_finite=True),
            "calibrated": export_tiny(folder, "calibrated", config=TINY.replace(
                calibration_std_scale=CALIBRATION,
                calibration_std_scale_mean_corrected=CALIBRATION_MEAN_CORRECTED)),
            "initial_guess": export_tiny(folder, "initial_guess", config=TINY.replace(
                input_alignment="initial_guess"))}


@pytest.fixture(scope="module")
def scans() -> list[np.ndarray]:
    """Four scans of a walled yard, 0.4 m apart along x with a small yaw (sensor frame)."""
    scene, rng = structured_scene(), np.random.default_rng(7)
    return [scan_from_pose(scene, pose(x=0.4 * k, z=1.5, yaw=0.01 * k), 20000, 0.01, rng) for k in range(4)]


@pytest.fixture(scope="module")
def result(scans):
    reference = prepare_scan(scans[0], ICP, np.random.default_rng(0))
    reading = prepare_scan(scans[1], ICP, np.random.default_rng(1))
    return register(reading, reference, np.eye(4), ICP)


@pytest.fixture(scope="module")
def result_from_a_guess(scans):
    """A registration started 0.3 m and 0.02 rad away from the identity: T_init and T_hat
    differ by centimetres or more."""
    reference = prepare_scan(scans[0], ICP, np.random.default_rng(0))
    reading = prepare_scan(scans[1], ICP, np.random.default_rng(1))
    result = register(reading, reference, se3.transform_from_xyz_rpy((0.3, 0.0, 0.0), (0.0, 0.0, 0.02)), ICP)
    assert np.abs(result.T_init - result.T_hat).max() > 0.01
    return result


def model_estimator(path, mc_samples=MC_SAMPLES, **options):
    return make_covariance_estimator("model", model_path=str(path), icp_config=options.pop("icp_config", ICP),
                                     mc_samples=mc_samples, warmup=options.pop("warmup", False), **options)


# ----------------------------------------------------------------------------- the estimate

def test_estimate_is_the_papers_combination_of_the_modules_own_samples(models, result):
    estimator = model_estimator(models["tiny"], seed=3)
    estimate = estimator(result)
    seed = estimator.last_seed
    assert seed is not None

    pair = (torch.from_numpy(result.reading_points.astype(np.float32)),
            torch.from_numpy(result.reference_points.astype(np.float32)), torch.from_numpy(result.T_hat))
    module, _ = load_model(models["tiny"])  # a second, independent load of the same file
    with torch.no_grad():
        mu_file, cov_file = module.sample(*pair, MC_SAMPLES, seed)
        # What runs is the file's compiled form (dbicp_ros/model/runtime.py): BatchNorm
        # folded, so the file's samples to float rounding.
        mu, cov = estimator.module.compiled.sample(*pair, MC_SAMPLES, seed)
    np.testing.assert_allclose(mu.numpy(), mu_file.numpy(), rtol=1e-5, atol=1e-6 * float(mu_file.abs().max()))
    np.testing.assert_allclose(cov.numpy(), cov_file.numpy(), rtol=1e-5, atol=1e-6 * float(cov_file.abs().max()))
    mean, aleatoric, epistemic = (t.numpy() for t in combine_mc_samples(mu, cov))
    np.testing.assert_allclose(estimate.cov, aleatoric + epistemic, rtol=1e-12, atol=0)
    np.testing.assert_allclose(estimate.cov_aleatoric, aleatoric, rtol=1e-12, atol=0)
    np.testing.assert_allclose(estimate.cov_epistemic, epistemic, rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(estimate.mean, mean, rtol=1e-12, atol=0)
    # ... which is cov(mu_1..N) (1/N) + mean(Sigma_1..N), written out here once more.
    mu_np, cov_np = mu.numpy(), cov.numpy()
    deviation = mu_np - mu_np.mean(axis=0)
    np.testing.assert_allclose(estimate.cov, deviation.T @ deviation / MC_SAMPLES + cov_np.mean(axis=0),
                               rtol=1e-9, atol=0)
    assert np.ptp(mu_np, axis=0).max() > 0.0  # the samples differ: dropout is on
    assert estimate.timings_ms["model_inference"] > 0.0

    # A new scan gets new masks; the same seed replays the same sequence of estimates.
    second = estimator(result)
    assert estimator.last_seed != seed and not np.array_equal(second.cov, estimate.cov)
    replay = model_estimator(models["tiny"], seed=3)
    np.testing.assert_array_equal(replay(result).cov, estimate.cov)
    np.testing.assert_array_equal(replay(result).cov, second.cov)


def test_parts_are_reported_and_the_covariance_is_spd(models, result):
    estimate = model_estimator(models["tiny"])(result)
    for cov in (estimate.cov, estimate.cov_aleatoric):
        np.testing.assert_array_equal(cov, cov.T)
        np.linalg.cholesky(cov)
    assert np.linalg.eigvalsh(estimate.cov_epistemic).min() > -1e-18
    assert np.trace(estimate.cov_epistemic) > 0.0 and np.trace(estimate.cov_aleatoric) > 0.0
    np.testing.assert_allclose(estimate.cov, estimate.cov_aleatoric + estimate.cov_epistemic, rtol=1e-12)
    assert estimate.mean.shape == (6,) and np.isfinite(estimate.mean).all()

    single = model_estimator(models["tiny"], mc_samples=1)(result)  # one pass: no epistemic part
    np.testing.assert_array_equal(single.cov_epistemic, np.zeros((6, 6)))
    np.testing.assert_array_equal(single.cov, single.cov_aleatoric)


def test_warm_up_and_threads_do_not_change_the_estimate(models, result):
    cold = model_estimator(models["tiny"], seed=11)
    warm = model_estimator(models["tiny"], seed=11, warmup=True, num_threads=1)
    assert torch.get_num_threads() == 1
    np.testing.assert_array_equal(warm(result).cov, cold(result).cov)
    info = warm.describe()
    assert info["sha256"] == file_sha256(models["tiny"]) and info["name"] == "tiny"
    assert info["config"] == "tiny" and info["mc_samples"] == MC_SAMPLES


def test_a_pair_the_model_cannot_take_is_a_value_error(models, result):
    estimator = model_estimator(models["tiny"])
    with pytest.raises(ValueError, match="reading_points has 5 points"):
        estimator.predict(result.reading_points[:5], result.reference_points, result.T_hat, 0)


def test_a_non_finite_model_output_is_a_counted_drop_never_published(models, scans):
    odometry = LidarOdometry(ICP, model_estimator(models["nan"]), T_BASE_SENSOR)
    assert odometry.process(scans[0], 0.0) is None
    assert odometry.process(scans[1], 0.1) is None
    assert odometry.drop_counts[DROP_COVARIANCE_INVALID] == 1
    assert "non-finite" in odometry.last_drop_detail
    np.testing.assert_array_equal(odometry.T_odom_base, np.eye(4))


# ----------------------------------------------------------------------------- load-time checks

def test_icp_settings_must_match_the_models(models):
    differences = r"icp.num_samples: node 2048, model 1024; icp.max_iterations: node 50, model 30\)"
    with pytest.raises(ValueError, match=differences):
        model_estimator(models["other_icp"])
    with pytest.raises(ValueError, match="records no ICP settings"):
        model_estimator(models["no_icp"])
    # The sampling seed and the Censi noise do not change what the model learned.
    model_estimator(models["tiny"], icp_config=ICPConfig(seed=9, sensor_noise_std=0.05))
    # A model that takes fewer points than the registrations sample is refused.
    with pytest.raises(ValueError, match="takes at most 4096 points per cloud, but icp.num_samples is 5000"):
        model_estimator(models["5000_points"], icp_config=ICPConfig(num_samples=5000))


def test_tampered_or_unlisted_files_are_refused(models, tmp_path):
    folder = tmp_path / "copy"
    shutil.copytree(models["tiny"].parent, folder)
    model_estimator(folder / "tiny.pt")  # an intact copy loads

    with open(folder / "tiny.pt", "ab") as f:
        f.write(b"\0")
    with pytest.raises(ValueError, match="sha256"):
        model_estimator(folder / "tiny.pt")

    shutil.copy2(models["tiny"], folder / "tiny.pt")
    metadata = json.loads((folder / "tiny.json").read_text())
    metadata["icp_config"]["num_samples"] = 1024  # edited to pass the ICP check
    (folder / "tiny.json").write_text(json.dumps(metadata))
    with pytest.raises(ValueError, match="tiny.json: sha256"):
        model_estimator(folder / "tiny.pt")

    shutil.copy2(models["tiny"].with_suffix(".json"), folder / "tiny.json")
    (folder / "manifest.json").unlink()
    with pytest.raises(ValueError, match="no manifest.json beside it"):
        model_estimator(folder / "tiny.pt")


def test_missing_file_and_unknown_parameters(models, tmp_path):
    with pytest.raises(ValueError, match="covariance_source 'model' needs.*does not exist"):
        model_estimator(tmp_path / "absent.pt")
    with pytest.raises(ValueError, match="model_path is empty"):
        make_covariance_estimator("model", model_path="", icp_config=ICP)
    with pytest.raises(ValueError, match="needs the parameter 'icp_config'"):
        make_covariance_estimator("model", model_path=str(models["tiny"]))
    with pytest.raises(ValueError, match="no parameter"):
        model_estimator(models["tiny"], dropout=0.5)
    with pytest.raises(ValueError, match="mc_samples"):
        model_estimator(models["tiny"], mc_samples=0)


# ----------------------------------------------------------------------------- auto and paths

def test_auto_resolves_to_the_model_when_its_file_is_present(models, tmp_path):
    assert resolve_covariance_source("auto", str(models["tiny"]))[0] == "model"
    # A model the user named that is missing is an error; only the default model falls back.
    with pytest.raises(ValueError, match="falls back to hessian only for the default model"):
        resolve_covariance_source("auto", str(tmp_path / "absent.pt"))
    source, reason = resolve_covariance_source("auto", str(tmp_path / "absent.pt"), model_named=False)
    assert source == "hessian" and "not there" in reason
    assert resolve_covariance_source("auto", "")[0] == "hessian"
    assert resolve_covariance_source("censi", str(models["tiny"]))[0] == "censi"
    with pytest.raises(ValueError, match="unknown covariance source"):
        resolve_covariance_source("guess", "")


def test_relative_model_paths_resolve_in_the_installed_share_directory(models, tmp_path, monkeypatch):
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    assert models_directory() == REPO_ROOT / "models"
    assert resolve_model_path("realtime.pt") == REPO_ROOT / "models" / "realtime.pt"
    assert resolve_model_path(str(models["tiny"])) == models["tiny"]

    prefix = tmp_path / "install"  # an ament prefix that knows dbicp_ros
    (prefix / "share" / "ament_index" / "resource_index" / "packages").mkdir(parents=True)
    (prefix / "share" / "ament_index" / "resource_index" / "packages" / "dbicp_ros").write_text("")
    shutil.copytree(models["tiny"].parent, prefix / "share" / "dbicp_ros" / "models")
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    assert models_directory() == prefix / "share" / "dbicp_ros" / "models"
    assert resolve_covariance_source("auto", "tiny.pt") == (
        "model", f"auto: model file {prefix / 'share' / 'dbicp_ros' / 'models' / 'tiny.pt'} is present")
    estimator = make_covariance_estimator("model", model_path=resolve_model_path("tiny.pt"), icp_config=ICP,
                                          warmup=False)
    assert estimator.path == prefix / "share" / "dbicp_ros" / "models" / "tiny.pt"


def node_settings(**overrides):
    from dbicp_ros.settings import load_settings

    return load_settings(CONFIG, overrides)


def test_node_resolution_of_the_covariance_source(models, tmp_path):
    from dbicp_ros.errors import ModelError
    from dbicp_ros.pipeline import resolve_covariance as resolve_node_estimator

    resolved = resolve_node_estimator(node_settings(model_path=str(models["tiny"]), mc_samples=3))
    assert resolved.source == "model" and resolved.estimator.mc_samples == 3
    assert torch.get_num_threads() == 1  # model_threads default

    with pytest.raises(ValueError, match="does not exist"):  # named and missing: no fallback
        resolve_node_estimator(node_settings(model_path=str(tmp_path / "absent.pt")))
    with pytest.raises(ValueError, match="does not exist"):
        resolve_node_estimator(node_settings(covariance_source="model", model_path=str(tmp_path / "absent.pt")))
    with pytest.raises(ValueError, match="icp.num_samples: node 2048, model 1024"):
        resolve_node_estimator(node_settings(covariance_source="model", model_path=str(models["other_icp"])))
    with pytest.raises(ValueError, match="model_mean_correction needs the learned model"):
        resolve_node_estimator(node_settings(covariance_source="hessian", model_mean_correction=True))
    # A named model that cannot serve the icp.* settings is refused under auto too (the
    # fallback is only for the default model); covariance_source model refuses it as well.
    with pytest.raises(ModelError, match="icp.num_samples"):
        resolve_node_estimator(node_settings(model_path=str(models["other_icp"])))
    with pytest.raises(ModelError):
        resolve_node_estimator(node_settings(covariance_source="model", model_path=str(models["other_icp"])))
    for name, bad in [("model_threads", 0), ("model_mean_correction", "yes")]:
        with pytest.raises(ValueError, match=name):
            node_settings(**{name: bad})


# ----------------------------------------------------------------------------- mean correction

def test_mean_correction_moves_the_relative_motion_by_exp_of_the_mean(models, scans):
    plain = LidarOdometry(ICP, model_estimator(models["tiny"], seed=5), T_BASE_SENSOR)
    corrected = LidarOdometry(ICP, model_estimator(models["tiny"], seed=5, mean_correction=True), T_BASE_SENSOR,
                              mean_correction=True)
    for odometry in (plain, corrected):
        assert odometry.process(scans[0], 0.0) is None
    off, on = plain.process(scans[1], 0.1), corrected.process(scans[1], 0.1)

    np.testing.assert_array_equal(on.result.T_hat, off.result.T_hat)  # same registration
    np.testing.assert_array_equal(on.covariance.mean, off.covariance.mean)
    np.testing.assert_array_equal(off.T_rel_sensor, off.result.T_hat)
    np.testing.assert_allclose(on.T_rel_sensor, on.result.T_hat @ se3.exp(on.covariance.mean), rtol=0, atol=1e-14)
    assert np.abs(on.T_rel_sensor - on.result.T_hat).max() > 1e-8  # the mean is not zero
    np.testing.assert_allclose(on.T_rel_base, T_BASE_SENSOR @ on.T_rel_sensor @ se3.inverse(T_BASE_SENSOR),
                               rtol=0, atol=1e-14)
    np.testing.assert_allclose(on.T_odom_base, on.T_rel_base, rtol=0, atol=1e-14)
    # The covariance about the corrected estimate is the same combined covariance (this
    # model is uncalibrated: its mean-corrected calibration is ones), grown alike by the
    # failure model (the same registration, the same probability).
    assert on.failure_probability == off.failure_probability
    np.testing.assert_array_equal(on.cov_rel_sensor,
                                  with_failure(on.covariance.cov, on.failure_probability, on.cov_failure))
    np.testing.assert_array_equal(on.cov_rel_sensor, off.cov_rel_sensor)

    with pytest.raises(ValueError, match="mean_correction needs"):
        LidarOdometry(ICP, make_covariance_estimator("hessian"), mean_correction=True)
    for odometry_flag in (True, False):  # the estimator's calibration must match
        with pytest.raises(ValueError, match="calibration must match"):
            LidarOdometry(ICP, model_estimator(models["tiny"], mean_correction=not odometry_flag),
                          mean_correction=odometry_flag)


# ----------------------------------------------------------------- alignment by the initial guess

def test_an_initial_guess_model_reads_the_pair_through_t_init(models, result_from_a_guess):
    result = result_from_a_guess
    estimator = model_estimator(models["initial_guess"], seed=4)
    assert estimator.input_alignment == "initial_guess"
    assert estimator.describe()["input_alignment"] == "initial_guess"
    assert load_model(models["initial_guess"])[1]["input"]["alignment"] == "initial_guess"
    estimate = estimator(result)
    seed = estimator.last_seed
    through_init = estimator.predict(result.reading_points, result.reference_points, result.T_init, seed)
    through_hat = estimator.predict(result.reading_points, result.reference_points, result.T_hat, seed)
    np.testing.assert_allclose(estimate.cov, through_init.cov, rtol=1e-12, atol=0)  # checked: symmetrised
    # (a random tiny network hardly reads the alignment: 1e-7 relative here, against 1e-16 of rounding)
    assert np.abs(estimate.cov - through_hat.cov).max() > 1e-9 * np.abs(estimate.cov).max()
    # A model of the paper's alignment (every file exported before the option) reads T_hat.
    plain = model_estimator(models["tiny"], seed=4)
    assert plain.input_alignment == "estimate"
    np.testing.assert_allclose(
        plain(result).cov, plain.predict(result.reading_points, result.reference_points, result.T_hat,
                                         plain.last_seed).cov, rtol=1e-12, atol=0)


def test_a_prediction_prepared_beside_icp_is_the_one_made_after_it(models, result_from_a_guess):
    result = result_from_a_guess
    after = model_estimator(models["initial_guess"], seed=9)
    expected = after(result)
    beside = model_estimator(models["initial_guess"], seed=9)
    beside.prepare_pair(result.reading_points, result.reference_points, result.T_init)
    got = beside(result)
    assert beside.pairs_prepared == 1 and beside.last_seed == after.last_seed
    np.testing.assert_array_equal(got.cov, expected.cov)
    np.testing.assert_array_equal(got.mean, expected.mean)
    # Prepared for another pair (other points, or another guess): waited for, dropped, and
    # the call predicts its own pair.
    for other in ((result.reading_points.copy(), result.reference_points, result.T_init),
                  (result.reading_points, result.reference_points, np.eye(4))):
        beside.prepare_pair(*other)
        fallback = beside(result)
        assert beside.pairs_prepared == 1
        np.testing.assert_allclose(
            fallback.cov, beside.predict(result.reading_points, result.reference_points, result.T_init,
                                         beside.last_seed).cov, rtol=1e-12, atol=0)
    beside.close()


def test_the_odometry_runs_an_initial_guess_model_beside_icp(models, scans):
    estimator = model_estimator(models["initial_guess"], seed=2)
    odometry = LidarOdometry(ICP, estimator, T_BASE_SENSOR)
    updates = [odometry.process(points, 0.1 * k) for k, points in enumerate(scans)]
    odometry.close()
    assert updates[0] is None and all(update is not None for update in updates[1:])
    assert estimator.pairs_prepared == len(scans) - 1
    for update in updates[1:]:
        assert np.all(np.linalg.eigvalsh(update.cov_rel_sensor) > 0.0)
    # The same scans with the prediction made after ICP give the same covariances: the
    # estimator's seed stream and inputs are the same either way.
    sequential = model_estimator(models["initial_guess"], seed=2)
    sequential.prepare_pair = None  # no preparation: LidarOdometry then calls prepare_reading
    again = LidarOdometry(ICP, sequential, T_BASE_SENSOR)
    repeated = [again.process(points, 0.1 * k) for k, points in enumerate(scans)]
    assert sequential.pairs_prepared == 0
    for first, second in zip(updates[1:], repeated[1:]):
        np.testing.assert_array_equal(first.covariance.cov, second.covariance.cov)


def test_mean_correction_uses_the_calibration_fitted_for_the_residual(models, result):
    """A calibrated model: the estimate is the combination times s s^T; with mean correction
    on, the parts are rescaled to the mean-corrected calibration (r = s_mc / s)."""
    uncalibrated = model_estimator(models["tiny"], seed=5)(result)
    off = model_estimator(models["calibrated"], seed=5)(result)
    on = model_estimator(models["calibrated"], seed=5, mean_correction=True)(result)
    s, s_mc = np.array(CALIBRATION), np.array(CALIBRATION_MEAN_CORRECTED)
    np.testing.assert_allclose(off.cov_aleatoric, uncalibrated.cov_aleatoric * np.outer(s, s), rtol=1e-12)
    np.testing.assert_allclose(off.cov_epistemic, uncalibrated.cov_epistemic * np.outer(s, s), rtol=1e-12, atol=1e-300)
    np.testing.assert_array_equal(on.mean, off.mean)
    np.testing.assert_allclose(on.cov, uncalibrated.cov * np.outer(s_mc, s_mc), rtol=1e-12)
    np.testing.assert_allclose(on.cov, on.cov_aleatoric + on.cov_epistemic, rtol=1e-15)


# ----------------------------------------------------------------------------- layering

def test_the_nodes_runtime_path_imports_neither_evaluation_nor_scipy_optimize(models):
    """Building the node's odometry with the learned estimator (and importing the node
    module) must not pull in the offline evaluation code or scipy.optimize."""
    import subprocess
    import sys

    script = (
        "import sys\n"
        "from pathlib import Path\n"
        "import dbicp_ros.ros.node\n"
        "from dbicp_ros.covariance.estimators import make_covariance_estimator\n"
        "from dbicp_ros.model_paths import existing_model_file\n"
        "from dbicp_ros.odometry import LidarOdometry\n"
        "from dbicp_ros.registration import ICPConfig\n"
        "estimator = make_covariance_estimator('model', model_path=existing_model_file(sys.argv[1]),\n"
        "                                      icp_config=ICPConfig(), mc_samples=2, warmup=False)\n"
        "LidarOdometry(ICPConfig(), estimator)\n"
        "loaded = sorted(m for m in sys.modules if m.startswith(('dbicp_ros.evaluation', 'scipy.optimize')))\n"
        "print('LOADED', loaded)\n")
    done = subprocess.run([sys.executable, "-c", script, str(models["tiny"])], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "LOADED []" in done.stdout, done.stdout


def test_every_source_is_a_covariance_estimator(models):
    from dbicp_ros.covariance.estimators import CovarianceEstimator

    learned = model_estimator(models["tiny"], mean_correction=True)
    assert isinstance(learned, CovarianceEstimator)
    assert (learned.source, learned.predicts_mean, learned.mean_correction) == ("model", True, True)
    for source, params in (("hessian", {}), ("censi", {"sensor_noise_std": 0.02}),
                           ("constant", {"std": [0.1] * 6})):
        estimator = make_covariance_estimator(source, **params)
        assert isinstance(estimator, CovarianceEstimator)
        assert (estimator.source, estimator.predicts_mean, estimator.mean_correction) == (source, False, False)


def test_load_time_failures_are_typed(models, tmp_path):
    from dbicp_ros.errors import ConfigError, ModelError
    from dbicp_ros.model_paths import existing_model_file

    with pytest.raises(ModelError, match="icp.num_samples"):
        model_estimator(models["other_icp"])
    with pytest.raises(ModelError, match="records no ICP settings"):
        model_estimator(models["no_icp"])
    with pytest.raises(ConfigError, match="mc_samples"):
        model_estimator(models["tiny"], mc_samples=0)
    with pytest.raises(ConfigError, match="resolves to .*absent.pt, which does not exist"):
        existing_model_file(tmp_path / "absent.pt")
    with pytest.raises(ConfigError, match="model_path is empty"):
        existing_model_file("")


def test_epistemic_shares_are_the_trace_fractions_the_tools_report():
    from dbicp_ros.covariance.estimate import CovarianceEstimate, epistemic_shares, estimate_epistemic_shares
    from dbicp_ros.training.predict import covariance_parts_summary

    rng = np.random.default_rng(0)
    aleatoric = np.stack([np.diag(rng.uniform(1e-4, 1e-2, 6)) for _ in range(5)])
    epistemic = np.stack([np.diag(rng.uniform(0.0, 1e-2, 6)) for _ in range(5)])
    shares = epistemic_shares(aleatoric, epistemic)
    assert shares.shape == (5, 2)
    for k in range(5):
        for column, block in enumerate((slice(0, 3), slice(3, 6))):
            expected = np.trace(epistemic[k][block, block]) / np.trace(aleatoric[k][block, block] + epistemic[k][block, block])
            assert shares[k, column] == pytest.approx(expected, rel=1e-12)
    assert np.all((shares >= 0.0) & (shares < 1.0))
    np.testing.assert_array_equal(epistemic_shares(aleatoric[0], np.zeros((6, 6))), [0.0, 0.0])
    summary = covariance_parts_summary({"cov_aleatoric": aleatoric, "cov_epistemic": epistemic})
    assert summary["epistemic_share_t"] == pytest.approx(shares[:, 0].mean())
    assert summary["epistemic_share_r"] == pytest.approx(shares[:, 1].mean())
    assert estimate_epistemic_shares(CovarianceEstimate(cov=aleatoric[0])) is None  # analytic sources
    np.testing.assert_allclose(estimate_epistemic_shares(
        CovarianceEstimate(cov=aleatoric[1] + epistemic[1], cov_aleatoric=aleatoric[1], cov_epistemic=epistemic[1])),
        shares[1])
    with pytest.raises(ValueError, match="6, 6"):
        epistemic_shares(np.eye(3), np.eye(3))
