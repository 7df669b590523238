"""The inference form of a model (dbicp_ros/model/runtime.py) and the network changes it
relies on: BatchNorm folding, the MC passes as one batch, a cloud's levels reused."""
from __future__ import annotations

import copy
import json
import warnings

import numpy as np
import pytest
import torch

from dbicp_ros.covariance.learned import LearnedCovariance
from dbicp_ros.errors import ModelError
from dbicp_ros.model import build_model, combine_mc_samples, export_model, load_model, mc_dropout_predict
from dbicp_ros.model.model_file import update_manifest
from dbicp_ros.model.layers import fold_batch_norm
from dbicp_ros.model.runtime import InferenceNetwork, check_pair, compile_for_inference
from dbicp_ros.registration import ICPConfig
from tiny_network import TINY

warnings.filterwarnings("ignore", message=".*torch.jit.*deprecated.*")


def _pair(n=300, seed=0, shift=0.3):
    rng = np.random.default_rng(seed)
    reference = rng.uniform(-15.0, 15.0, (n, 3)).astype(np.float32)
    reading = (reference + rng.normal(0.0, 0.05, (n, 3)) - [shift, 0.0, 0.0]).astype(np.float32)
    T_hat = np.eye(4)
    T_hat[0, 3] = shift
    return torch.from_numpy(reading), torch.from_numpy(reference), torch.from_numpy(T_hat)


def _trained_like(config=TINY, seed=0):
    """A network in eval mode with non-trivial BatchNorm statistics (as after training)."""
    torch.manual_seed(seed)
    model = build_model(config)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm1d):
                module.running_mean.uniform_(-0.5, 0.5)
                module.running_var.uniform_(0.5, 2.0)
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.2, 0.2)
    return model.eval()


def _close(a, b, rtol=1e-5):
    return all(torch.allclose(x, y, rtol=rtol, atol=rtol * float(x.abs().max()) + 1e-30) for x, y in zip(a, b))


def test_fold_batch_norm_computes_the_same_function():
    model = _trained_like()
    folded = fold_batch_norm(copy.deepcopy(model))
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in folded.modules())
    pair = _pair()
    with torch.no_grad():
        expected = model(*pair, 1, 3)
        got = folded(*pair, 1, 3)
    assert _close(expected, got)
    # BatchNorm in training mode has no fixed affine map to fold.
    with pytest.raises(ValueError, match="eval mode"):
        fold_batch_norm(build_model(TINY).train())


def test_batched_passes_equal_the_loop_without_dropout_and_are_independent_with_it():
    model = _trained_like(TINY.replace(dropout_p=0.0))
    assert model.batch_passes
    pair = _pair()
    with torch.no_grad():
        mu, cov = model.sample(*pair, 5)
        mu_1, cov_1 = model.sample(*pair, 1)
    # No dropout: every pass of the batch is the one deterministic pass.
    assert _close((mu, cov), (mu_1.expand_as(mu), cov_1.expand_as(cov)))
    stochastic = _trained_like()
    with torch.no_grad():
        mu, cov = stochastic.sample(*pair, 8, 11)
        again = stochastic.sample(*pair, 8, 11)
        mean_xi, cov_aleatoric, cov_epistemic = stochastic(*pair, 8, 11)
    assert torch.equal(mu, again[0]) and torch.equal(cov, again[1])  # same seed, same masks
    assert len({tuple(row.tolist()) for row in mu}) == 8  # each pass has its own masks
    # forward is the paper's combination of the batched passes, times the calibration.
    expected = combine_mc_samples(mu, cov)
    outer = stochastic.calibration_std_scale.unsqueeze(1) * stochastic.calibration_std_scale.unsqueeze(0)
    assert torch.allclose(mean_xi, expected[0])
    assert torch.allclose(cov_aleatoric, expected[1] * outer)
    assert torch.allclose(cov_epistemic, expected[2] * outer)


def test_early_dropout_runs_one_pass_per_sample():
    model = _trained_like(TINY.replace(dropout_start="sa1"))
    assert not model.batch_passes
    with torch.no_grad():
        mu, _ = model.sample(*_pair(), 4, 2)
    assert mu.shape == (4, 6) and len({tuple(row.tolist()) for row in mu}) == 4


def test_given_levels_give_the_same_prediction_in_any_frame():
    model = torch.jit.script(_trained_like())
    reading, reference, T_hat = _pair()
    with torch.no_grad():
        expected = model(reading, reference, T_hat, 6, 5)
        levels_reading = model.cloud_levels(reading)
        levels_reference = model.cloud_levels(reference)
        got = model.predict_with_levels(reading, reference, T_hat, levels_reading, levels_reference, 6, 5)
        # The levels of a cloud moved rigidly are the cloud's own (distances only).
        R = torch.from_numpy(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32))
        moved = model.cloud_levels(reference @ R.T + torch.tensor([3.0, -2.0, 0.5]))
    for name in ("order1", "idx_sa1", "idx_sa2"):
        assert torch.equal(moved[name], levels_reference[name])
    assert all(torch.equal(a, b) for a, b in zip(expected, got))


def _export(tmp_path, model, name="net"):
    manifest = tmp_path / "manifest.json"
    exported = export_model(model, tmp_path / f"{name}.pt", icp_config=ICPConfig(num_samples=300),
                            manifest_path=manifest)
    return exported.model_path


def test_compiled_form_reproduces_the_file_and_reuses_the_reference_levels(tmp_path):
    path = _export(tmp_path, _trained_like())
    module, metadata = load_model(path)
    runtime = compile_for_inference(module, metadata)
    assert isinstance(runtime, InferenceNetwork)
    a, b, c = _pair(seed=1), _pair(seed=2), _pair(seed=3)
    with torch.no_grad():
        # One pass, same seed: the same masks, so the file's output to rounding.
        assert _close(module(*a, 1, 7), runtime(*a, 1, 7))
        first = runtime(b[0], a[0], a[2], 10, 4)  # reference a[0] was the last reading
        assert runtime.levels_reused == 1
        second = runtime(c[0], b[0], b[2], 10, 4)
        assert runtime.levels_reused == 2
        runtime(c[0], a[0], a[2], 10, 4)  # a[0] is not the last reading: computed
        assert runtime.levels_reused == 2
        fresh = compile_for_inference(module, metadata)
        assert all(torch.equal(x, y) for x, y in zip(fresh(b[0], a[0], a[2], 10, 4), first))
        assert all(torch.equal(x, y) for x, y in zip(fresh(c[0], b[0], b[2], 10, 4), second))
    assert torch.equal(runtime.mean_corrected_rescale(), module.mean_corrected_rescale())


def test_a_network_reading_the_motion_compiles_and_is_checked_on_a_moving_pair(tmp_path):
    """The check pair moves (check_pair's T_hat is not the identity), so a compiled form
    whose motion input differed from the file's would be refused; this one reproduces it."""
    model = _trained_like(TINY.replace(head_reads_motion=True))
    with torch.no_grad():
        model.head.context_map.weight.normal_(0.0, 1.0)
    path = _export(tmp_path, model)
    module, metadata = load_model(path)
    reading, reference, T_hat = check_pair(metadata)
    assert float(torch.linalg.norm(T_hat[:3, 3])) > 0.1
    runtime = compile_for_inference(module, metadata)
    pair = _pair(seed=4, shift=1.5)
    with torch.no_grad():
        assert _close(module(*pair, 1, 7), runtime(*pair, 1, 7))
    # Metadata claiming other motion scales than the file computes with.
    metadata_path = path.with_suffix(".json")
    stored = json.loads(metadata_path.read_text())
    stored["network_config"]["motion_scale"] = [2.0, 0.1]
    metadata_path.write_text(json.dumps(stored))
    update_manifest(tmp_path / "manifest.json", path, metadata_path, "tiny", stored["exported_utc"])
    module, metadata = load_model(path)
    with pytest.raises(ModelError, match="does not reproduce"):
        compile_for_inference(module, metadata)


def test_a_file_its_metadata_does_not_describe_runs_as_it_is(tmp_path):
    path = _export(tmp_path, _trained_like())
    metadata_path = path.with_suffix(".json")
    metadata = json.loads(metadata_path.read_text())
    # Metadata claiming another calibration than the file computes with.
    metadata["network_config"]["calibration_std_scale"] = [2.0] * 6
    metadata_path.write_text(json.dumps(metadata))
    update_manifest(tmp_path / "manifest.json", path, metadata_path, "tiny", metadata["exported_utc"])
    module, metadata = load_model(path)
    with pytest.raises(ModelError, match="does not reproduce"):
        compile_for_inference(module, metadata)
    estimator = LearnedCovariance(path, ICPConfig(num_samples=300), mc_samples=4, warmup=False)
    assert estimator.runtime.startswith("file (") and estimator.module is estimator.file_module


def test_learned_covariance_compiled_against_the_file(tmp_path):
    source = _export(tmp_path, _trained_like())
    config = ICPConfig(num_samples=300)
    compiled = LearnedCovariance(source, config, mc_samples=1, warmup=False)
    as_file = LearnedCovariance(source, config, mc_samples=1, warmup=False, model_runtime="file")
    assert compiled.runtime == "compiled" and as_file.runtime == "file"
    assert compiled.describe()["runtime"] == "compiled"
    reading, reference, T_hat = (x.numpy().astype(np.float64) for x in _pair(seed=4))
    one = compiled.predict(reading, reference, T_hat, 9)
    two = as_file.predict(reading, reference, T_hat, 9)
    np.testing.assert_allclose(one.cov, two.cov, rtol=1e-4)
    np.testing.assert_allclose(one.mean, two.mean, rtol=1e-4, atol=1e-9)
    # Same seed, same output from the compiled form; the numpy front end runs it unchanged.
    compiled.mc_samples = 12
    np.testing.assert_array_equal(compiled.predict(reading, reference, T_hat, 3).cov,
                                  compiled.predict(reading, reference, T_hat, 3).cov)
    prediction = mc_dropout_predict(compiled.module, reading, reference, T_hat, 12, 3)
    assert prediction.cov_total.shape == (6, 6) and prediction.num_samples == 12


def test_passes_from_the_regression_layer_equal_the_batched_stages():
    """The shipped config's shortcut (deterministic parts of the regression and head's first
    layers computed once) is the batched stages' function with the same masks."""
    for config in (TINY, TINY.replace(head_reads_features=True, regression_mlp=(16, 8)),
                   TINY.replace(head_reads_motion=True)):
        model = _trained_like(config)
        pair = _pair()
        with torch.no_grad():
            mu, cov = model.sample(*pair, 6, 21)
            torch.manual_seed(21)
            batch = [x[None].expand(6, *x.shape) for x in pair]
            full_mu, full_cov = model.to_physical(*model.predict_scaled(*batch))
        assert _close((mu, cov), (full_mu, full_cov))
        scripted = torch.jit.script(model)
        with torch.no_grad():
            assert _close(scripted.sample(*pair, 6, 21), (mu, cov))


def test_masks_keep_units_with_the_effective_probability_and_repeat_with_the_seed():
    from dbicp_ros.model.layers import MCDropout, effective_keep, keep_mask

    assert abs(effective_keep(0.1) - 0.9) <= 2.0 ** -17
    torch.manual_seed(5)
    mask = keep_mask([400, 1000], effective_keep(0.1), torch.device("cpu"))
    sigma = (0.9 * 0.1 / mask.numel()) ** 0.5
    assert mask.shape == (400, 1000) and abs(float(mask.float().mean()) - effective_keep(0.1)) < 5 * sigma
    torch.manual_seed(5)
    assert torch.equal(mask, keep_mask([400, 1000], effective_keep(0.1), torch.device("cpu")))
    dropout = MCDropout(0.3)
    out = dropout(torch.ones(2000, 50))
    values = torch.unique(out).tolist()
    assert len(values) == 2 and values[0] == 0.0 and values[1] == pytest.approx(1.0 / effective_keep(0.3), rel=1e-7)
    shared = dropout(torch.ones(4, 6, 5, 3), 2)  # one mask per (4, 6, 3), shared along dim 2
    assert bool((shared == shared[:, :, :1]).all())
    with pytest.raises(ValueError):
        MCDropout(1.0 - 2.0 ** -18)


def test_the_shipped_model_compiles_and_keeps_its_covariance_in_distribution():
    """models/realtime.pt passes the check; its covariance from another mask stream is the
    file's to the sampling noise of N = 100 passes (seed to seed about 10-20% per variance)."""
    from dbicp_ros.model_paths import existing_model_file

    path = existing_model_file("realtime.pt")
    config = ICPConfig(normal_neighbours=10, fine_correspondence_distance=0.0)  # realtime.pt's chain: one pass
    compiled = LearnedCovariance(path, config, mc_samples=100, warmup=False)
    as_file = LearnedCovariance(path, config, mc_samples=100, warmup=False, model_runtime="file")
    assert compiled.runtime == "compiled"
    rng = np.random.default_rng(8)
    reference = np.c_[rng.uniform(-30, 30, (2048, 2)), rng.uniform(-1.7, 3.0, 2048)]
    reference[:1024, 2] = -1.7  # ground
    reading = reference + rng.normal(0.0, 0.02, reference.shape)
    one = compiled.predict(reading, reference, np.eye(4), 1)
    two = as_file.predict(reading, reference, np.eye(4), 1)
    np.testing.assert_allclose(np.diag(one.cov_aleatoric), np.diag(two.cov_aleatoric), rtol=0.25)
    assert np.all(np.abs(one.mean - two.mean) <= 0.5 * np.sqrt(np.diag(two.cov)))


def test_prepared_reading_levels_are_used_and_give_the_same_output(tmp_path):
    path = _export(tmp_path, _trained_like())
    module, metadata = load_model(path)
    runtime, plain = compile_for_inference(module, metadata), compile_for_inference(module, metadata)
    a, b = _pair(seed=5), _pair(seed=6)
    with torch.no_grad():
        runtime.prepare_reading(a[0].clone())
        got = runtime(*a, 8, 2)
        assert runtime.levels_prepared == 1
        assert all(torch.equal(x, y) for x, y in zip(got, plain(*a, 8, 2)))
        runtime.prepare_reading(a[1])  # announced another cloud: computed inline
        runtime(*b, 8, 2)
        assert runtime.levels_prepared == 1
        runtime.prepare_reading(torch.zeros(5000, 3))  # too many points: the preparation fails,
        with pytest.raises((RuntimeError, torch.jit.Error), match="max_points"):  # the call reports it
            runtime(torch.zeros(5000, 3), b[1], b[2], 8, 2)


def test_odometry_announces_the_reading_before_registration(tmp_path):
    from dbicp_ros.odometry import LidarOdometry

    import threading

    before = set(threading.enumerate())  # other tests' workers are not this odometry's
    path = _export(tmp_path, _trained_like())
    config = ICPConfig(num_samples=300)
    estimator = LearnedCovariance(path, config, mc_samples=4, warmup=False)
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-20, 20, (6000, 2)), np.full(6000, -1.5)]
    walls = np.c_[rng.uniform(-20, 20, 3000), np.full(3000, 6.0), rng.uniform(-1.5, 3.0, 3000)]
    side = np.c_[np.full(3000, 15.0), rng.uniform(-20, 20, 3000), rng.uniform(-1.5, 3.0, 3000)]
    scene = np.r_[ground, walls, side]
    odometry = LidarOdometry(config, estimator)
    for k in range(3):
        odometry.process(scene - [0.3 * k, 0.0, 0.0] + rng.normal(0, 0.01, scene.shape), 0.1 * k)
    assert odometry.dropped_total == 0
    assert estimator.module.levels_prepared == 2 and estimator.module.levels_reused == 1
    # close() stops the levels worker with the normals worker; the next scan starts it again.
    odometry.close()
    assert not any(t.name.startswith(("dbicp-levels", "dbicp-normals")) and t.is_alive()
                   for t in set(threading.enumerate()) - before)
    assert odometry.process(scene - [0.9, 0.0, 0.0] + rng.normal(0, 0.01, scene.shape), 0.3) is not None
    assert estimator.module.levels_prepared == 3
    odometry.close()
