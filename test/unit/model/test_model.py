"""The covariance network: LDL Gaussian, layers, MC dropout, combined covariance, export."""
from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import scipy.stats
import torch

from dbicp_ros.model import model_file as export_module
from dbicp_ros.model.loader import load_network
from dbicp_ros.model.model_file import ModelIntegrityError, export_model, load_model
from dbicp_ros.model.gaussian import (covariance_to_ldl, gaussian_nll_ldl, ldl_to_covariance,
                                      soft_clamp, unit_lower_triangular)
from dbicp_ros.model.inference import combine_mc_samples, mc_dropout_predict
from dbicp_ros.model.layers import MCDropout, SetConv
from dbicp_ros.model.neighbours import ball_query, gather, nearest_centre
from dbicp_ros.model.network import (MOTION_FEATURES, PAPER_CONFIG, REALTIME_CONFIG, STAGES,
                                     NetworkConfig, SetConvSpec, UpConvSpec, build_model,
                                     motion_features, network_config, network_from_weights,
                                     widen_for_motion)

import tiny_network

warnings.filterwarnings("ignore", message=".*torch.jit.*deprecated.*")
pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = tiny_network.TINY.replace(dropout_start="sa1")
# Every optional path: partition grouping, three upconvs, feature propagation, head
# reading features, a late dropout start.
TINY_FULL = TINY.replace(
    name="tiny_full",
    set_convs=(SetConvSpec(2.0, 0.5, 8, (8, 16), grouping="partition"),) + TINY.set_convs[1:],
    upconvs=TINY.upconvs + (UpConvSpec(2.4, 4, (16,), (16,)),),
    feature_propagation=(16,),
    head_reads_features=True,
    dropout_start="up2",
)


def make_pair(num_points=96, seed=0, extent=20.0):
    """A reference cloud, the reading (the same scene seen 1 m further along x, new noise)
    and the T_hat mapping the reading into the reference frame."""
    rng = np.random.default_rng(seed)
    scene = rng.uniform(-extent, extent, (num_points, 3)) * [1.0, 1.0, 0.1]
    T_hat = np.eye(4)
    T_hat[:3, 3] = [1.0, 0.0, 0.0]
    reference = scene + rng.normal(0, 0.01, scene.shape)
    reading = scene - T_hat[:3, 3] + rng.normal(0, 0.01, scene.shape)
    return (torch.tensor(reading, dtype=torch.float32), torch.tensor(reference, dtype=torch.float32),
            torch.tensor(T_hat))


def random_rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


# ------------------------------------------------------------------ gaussian.py
def test_ldl_round_trip_and_spd():
    torch.manual_seed(0)
    l_lower = torch.randn(50, 15, dtype=torch.float64)
    log_d = torch.empty(50, 6, dtype=torch.float64).uniform_(-12, 10)  # the network's range
    cov = ldl_to_covariance(l_lower, log_d)
    assert cov.shape == (50, 6, 6)
    assert torch.equal(cov, cov.transpose(1, 2))
    assert bool((torch.linalg.cholesky_ex(cov)[1] == 0).all())  # positive definite
    l_back, d_back = covariance_to_ldl(cov)
    assert torch.allclose(l_back, l_lower, atol=1e-6)
    assert torch.allclose(d_back, log_d, atol=1e-8)
    L = unit_lower_triangular(l_lower[0])
    assert torch.equal(torch.diagonal(L), torch.ones(6, dtype=torch.float64))
    assert torch.equal(torch.triu(L, 1), torch.zeros(6, 6, dtype=torch.float64))
    assert L[1, 0] == l_lower[0, 0] and L[5, 4] == l_lower[0, 14]  # documented order


def test_covariance_to_ldl_rejects_indefinite():
    with pytest.raises(ValueError, match="positive definite"):
        covariance_to_ldl(torch.diag(torch.tensor([1.0, 1, 1, 1, 1, -1])))


def test_nll_matches_scipy():
    rng = np.random.default_rng(1)
    l_lower = torch.tensor(rng.normal(size=(20, 15)))
    log_d = torch.tensor(rng.uniform(-5, 3, size=(20, 6)))
    mean = torch.tensor(rng.normal(size=(20, 6)))
    x = torch.tensor(rng.normal(size=(20, 6)) * 2)
    nll = gaussian_nll_ldl(x, mean, l_lower, log_d)
    cov = ldl_to_covariance(l_lower, log_d).numpy()
    expected = [-scipy.stats.multivariate_normal(mean[i].numpy(), cov[i]).logpdf(x[i].numpy())
                for i in range(20)]
    np.testing.assert_allclose(nll.numpy(), expected, rtol=1e-9, atol=1e-9)


def test_soft_clamp_bounds_and_identity():
    x = torch.linspace(-100, 100, 2001, requires_grad=True)
    y = soft_clamp(x, -12.0, 10.0)
    assert float(y.detach().min()) >= -12.0 and float(y.detach().max()) <= 10.0
    assert abs(float(soft_clamp(torch.tensor(-3.0), -12.0, 10.0)) + 3.0) < 1e-3
    y.sum().backward()
    assert bool((x.grad > 0).all())


# ------------------------------------------------------------------ layers and neighbours
def test_ball_query_returns_neighbours_within_radius():
    torch.manual_seed(0)
    points = torch.rand(1, 200, 3) * 10
    centres = points[:, :20]
    idx = ball_query(centres, points, radius=1.5, nsample=8)
    assert idx.shape == (1, 20, 8)
    distances = (gather(points, idx) - centres.unsqueeze(2)).norm(dim=-1)
    nearest = torch.cdist(centres, points).min(dim=-1)[0]
    assert bool(((distances <= 1.5 + 1e-6) | (distances == nearest.unsqueeze(-1))).all())
    assert bool((idx[0, :, 0] == torch.arange(20)).all())  # each centre is its own nearest
    assignment = nearest_centre(points, centres)
    assert assignment.shape == (1, 200) and bool((assignment[0, :20] == torch.arange(20)).all())


def test_mc_dropout_stays_on_in_eval_and_shares_masks():
    dropout = MCDropout(0.3).eval()
    x = torch.ones(4, 50, 8, 16)
    y = dropout(x, 2)
    assert bool((y == y[:, :, :1]).all())  # one mask per point, shared by its neighbours
    zero_fraction = float((y == 0).float().mean())
    assert 0.2 < zero_fraction < 0.4
    assert torch.allclose(y[y > 0], torch.full_like(y[y > 0], 1 / 0.7))
    assert not torch.equal(dropout(x), dropout(x))


def test_channel_masks_are_shared_by_the_points_of_a_cloud():
    """dropout_masks "channel": in the regression's and the head's point MLPs one mask per
    pass and channel, the same at every point (element masks differ from point to point);
    the config refuses other names, and the batched passes of the scripted module keep
    one mask per pass."""
    from dbicp_ros.model.layers import PointMLP

    torch.manual_seed(0)
    x = torch.ones(3, 40, 6)  # 3 passes, 40 points with the same features
    for channel_masks, shared in ((True, True), (False, False)):
        mlp = PointMLP(6, (12, 12), batch_norm=False, dropout_p=0.3, channel_masks=channel_masks).eval()
        y = mlp(x)
        assert bool((y == y[:, :1]).all()) == shared
        assert not torch.equal(y[0], y[1])  # each pass its own masks
    with pytest.raises(ValueError, match="dropout_masks"):
        TINY.replace(dropout_masks="points")
    model = build_model(TINY.replace(dropout_masks="channel")).eval()
    assert model.regression.mlp.mask_shared_dim == 1 and model.head.point_mlp.mask_shared_dim == 1
    assert build_model(TINY).regression.mlp.mask_shared_dim == -1
    scripted = torch.jit.script(model)
    pair = make_pair()
    mean_a, _, epistemic_a = scripted(*pair, 8, 5)
    mean_b, _, epistemic_b = model(*pair, 8, 5)
    assert torch.allclose(mean_a, mean_b) and torch.allclose(epistemic_a, epistemic_b)
    assert float(torch.trace(epistemic_a)) > 0.0


def test_set_conv_fused_first_layer_equals_concat_then_linear():
    torch.manual_seed(0)
    conv = SetConv(5, 4, (7, 6), offset_scale=2.0, batch_norm=False, dropout_p=0.0)
    src_xyz, src_f = torch.randn(2, 30, 3), torch.randn(2, 30, 5)
    centre_xyz, centre_f = src_xyz[:, :10], torch.randn(2, 10, 4)
    idx = ball_query(centre_xyz, src_xyz, 1.0, 6)
    grouped = torch.cat([gather(src_f, idx), (gather(src_xyz, idx) - centre_xyz.unsqueeze(2)) / 2.0,
                         centre_f.unsqueeze(2).expand(-1, -1, 6, -1)], dim=-1)
    h = torch.relu(conv.first(grouped))
    expected = torch.relu(conv.rest[0].linear(h)).amax(dim=2)
    assert torch.allclose(conv(src_xyz, src_f, centre_xyz, centre_f, idx), expected, atol=1e-5)


# ------------------------------------------------------------------ network
def test_shapes_and_spd_outputs():
    model = build_model(TINY).eval()
    reading, reference, T_hat = make_pair()
    batch = [torch.stack([t, t]) for t in (reading, reference, T_hat)]
    mu_scaled, l_lower, log_d = model.predict_scaled(*batch)
    assert mu_scaled.shape == (2, 6) and l_lower.shape == (2, 15) and log_d.shape == (2, 6)
    assert float(log_d.min()) > TINY.log_d_min and float(log_d.max()) < TINY.log_d_max
    mu, cov = model.sample(reading, reference, T_hat, 5, seed=0)
    assert mu.shape == (5, 6) and cov.shape == (5, 6, 6) and cov.dtype == torch.float64
    assert bool((torch.linalg.cholesky_ex(cov)[1] == 0).all())
    mean_xi, cov_aleatoric, cov_epistemic = model(reading, reference, T_hat, 5, 0)
    assert mean_xi.shape == (6,) and cov_aleatoric.shape == (6, 6) and cov_epistemic.shape == (6, 6)


def test_outputs_are_unscaled_by_xi_scale():
    model = build_model(TINY).eval()
    reading, reference, T_hat = make_pair()
    torch.manual_seed(3)
    mu_scaled, l_lower, log_d = model.predict_scaled(reading[None], reference[None], T_hat[None])
    mu, cov = model.sample(reading, reference, T_hat, 1, seed=3)
    scale = torch.tensor(TINY.xi_scale, dtype=torch.float64)
    assert torch.allclose(mu[0], mu_scaled[0].double() * scale)
    expected = ldl_to_covariance(l_lower.double(), log_d.double())[0] * torch.outer(scale, scale)
    assert torch.allclose(cov[0], expected)
    assert torch.allclose(model.scale_xi(mu[0].float()), mu_scaled[0])


@pytest.mark.parametrize("config", [TINY, TINY_FULL, TINY.replace(dropout_start="regression"),
                                    TINY.replace(head_reads_motion=True),
                                    TINY_FULL.replace(head_reads_motion=True)],
                         ids=["tiny", "tiny_full", "tiny_regression", "tiny_motion", "tiny_full_motion"])
def test_cached_backbone_equals_full_passes(config):
    """sample() runs the deterministic stages once; with the same seed its passes equal
    full forward passes drawing the same masks in the same order: one batch of 3 copies of
    the pair when the passes are batched (dropout from up3 on), else 3 passes in turn."""
    model = build_model(config).eval()
    reading, reference, T_hat = make_pair()
    mu, cov = model.sample(reading, reference, T_hat, 3, seed=11)
    torch.manual_seed(11)
    if model.batch_passes:
        batch = [x[None].expand(3, *x.shape) for x in (reading, reference, T_hat)]
        full_mu, full_cov = model.to_physical(*model.predict_scaled(*batch))
    else:
        passes = [model.to_physical(*model.predict_scaled(reading[None], reference[None], T_hat[None]))
                  for _ in range(3)]
        full_mu, full_cov = torch.cat([p[0] for p in passes]), torch.cat([p[1] for p in passes])
    assert model.batch_passes == (STAGES.index(config.dropout_start) >= STAGES.index("up3"))
    assert torch.allclose(mu, full_mu, atol=1e-9, rtol=1e-5)
    assert torch.allclose(cov, full_cov, atol=1e-14, rtol=1e-5)


def test_network_reads_reference_mapped_into_reading_frame():
    """Moving the reference cloud by G and T_hat to G T_hat leaves the pair the network
    reads unchanged, so the prediction is the same."""
    model = build_model(TINY_FULL).eval()
    reading, reference, T_hat = make_pair()
    rng = np.random.default_rng(4)
    G = np.eye(4)
    G[:3, :3], G[:3, 3] = random_rotation(rng), [3.0, -2.0, 0.5]
    moved = reference.double() @ torch.tensor(G[:3, :3]).T + torch.tensor(G[:3, 3])
    a = model(reading, reference, T_hat, 4, 5)
    b = model(reading, moved.float(), torch.tensor(G) @ T_hat, 4, 5)
    for x, y in zip(a, b):
        assert torch.allclose(x, y, rtol=1e-3, atol=1e-9)


def test_gradients_flow_to_every_parameter():
    torch.manual_seed(0)
    model = build_model(TINY_FULL.replace(head_reads_motion=True)).train()
    reading, reference, T_hat = make_pair()
    batch = [torch.stack([t, t, t]) for t in (reading, reference, T_hat)]
    mu, l_lower, log_d = model.predict_scaled(*batch)
    loss = gaussian_nll_ldl(torch.randn(3, 6), mu, l_lower, log_d).mean()
    loss.backward()
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None, name
        assert bool(torch.isfinite(parameter.grad).all()), name
    assert float(model.sa1.first.weight.grad.abs().sum()) > 0
    assert float(model.flow_embedding.first.weight.grad.abs().sum()) > 0
    assert float(model.head.out.weight.grad.abs().sum()) > 0
    assert float(model.head.context_map.weight.grad.abs().sum()) > 0


def test_dropout_active_after_eval_and_seeded_repeat():
    model = build_model(TINY).eval()
    pair = make_pair()
    mu_a, _ = model.sample(*pair, 2)
    mu_b, _ = model.sample(*pair, 2)
    assert not torch.equal(mu_a, mu_b)
    assert not torch.equal(mu_a[0], mu_a[1])
    seeded_a = model(*pair, 4, 123)
    seeded_b = model(*pair, 4, 123)
    for x, y in zip(seeded_a, seeded_b):
        assert torch.equal(x, y)


def test_config_round_trip_and_validation():
    for config in (PAPER_CONFIG, REALTIME_CONFIG, TINY_FULL,
                   TINY_FULL.replace(head_reads_motion=True, motion_scale=(2.0, 0.1))):
        assert NetworkConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    for bad in ((1.0,), (1.0, 0.0), (float("nan"), 0.05)):
        with pytest.raises(ValueError, match="motion_scale"):
            TINY.replace(motion_scale=bad)
    assert network_config("realtime") is REALTIME_CONFIG
    with pytest.raises(ValueError, match="unknown network config"):
        network_config("huge")
    with pytest.raises(ValueError, match="dropout_start"):
        TINY.replace(dropout_start="nowhere")
    with pytest.raises(ValueError, match="dropout_p"):
        TINY.replace(dropout_p=1.0)
    with pytest.raises(ValueError, match="feature_propagation needs 3 upconvs"):
        TINY.replace(feature_propagation=(8,))


def test_motion_features_of_known_transforms():
    """Translation over the metre scale, sin(angle) * axis over the radian scale, and both
    norms; the identity gives zeros."""
    angle = np.radians(20.0)
    transform = np.eye(4)
    transform[:3, :3] = [[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0], [-np.sin(angle), 0.0, np.cos(angle)]]
    transform[:3, 3] = [1.0, 2.0, -2.0]
    batch = torch.tensor(np.stack([np.eye(4), transform]))
    features = motion_features(batch, 2.0, 0.1).double().numpy()
    assert features.shape == (2, MOTION_FEATURES)
    np.testing.assert_array_equal(features[0], 0.0)
    s = np.sin(angle) / 0.1
    np.testing.assert_allclose(features[1], [0.5, 1.0, -1.0, 0.0, s, 0.0, 1.5, s], rtol=1e-6)


def test_a_parent_widened_for_the_motion_input_computes_what_it_did():
    """widen_for_motion gives the new inputs zero weights: the widened network (eager and
    scripted) returns the parent's prediction for the same seed; once those weights move,
    the prediction follows the motion. A state that is not such a parent is refused."""
    torch.manual_seed(3)
    parent = build_model(TINY).eval()
    config = TINY.replace(head_reads_motion=True)
    widened = network_from_weights(config, widen_for_motion(parent.state_dict(), config)).eval()
    pair = make_pair()
    expected = parent(*pair, 5, 9)
    for module in (widened, torch.jit.script(widened)):
        for x, y in zip(expected, module(*pair, 5, 9)):
            assert torch.equal(x, y)
    with torch.no_grad():
        widened.head.context_map.weight.normal_(0.0, 1.0)
    assert not torch.allclose(widened(*pair, 5, 9)[1], expected[1])
    with pytest.raises(ValueError, match="already holds"):
        widen_for_motion(widened.state_dict(), config)
    with pytest.raises(ValueError, match="head_reads_motion on"):
        widen_for_motion(parent.state_dict(), TINY)


def test_paper_config_runs_on_a_small_pair():
    model = build_model("paper").eval()
    assert model.up1 is not None and model.fp0 is not None
    pair = make_pair(num_points=256)
    mean_xi, cov_aleatoric, cov_epistemic = model(*pair, 2, 0)
    assert mean_xi.shape == (6,) and bool(torch.isfinite(cov_aleatoric).all())
    assert float(torch.trace(cov_epistemic)) > 0  # dropout from sa1 on


def test_realtime_config_runs_scripted():
    model = build_model("realtime").eval()
    scripted = torch.jit.script(model)
    pair = make_pair(num_points=512)
    for x, y in zip(model(*pair, 3, 7), scripted(*pair, 3, 7)):
        assert torch.allclose(x, y, rtol=1e-4, atol=1e-12)


# ------------------------------------------------------------------ inference.py
def test_mc_dropout_predict_is_the_paper_formula():
    model = build_model(TINY).eval()
    reading, reference, T_hat = make_pair()
    N = 7
    with torch.no_grad():
        mu, cov = model.sample(reading, reference, T_hat, N, seed=9)
    mu, cov = mu.numpy(), cov.numpy()
    prediction = mc_dropout_predict(model, reading.numpy(), reference.numpy(), T_hat.numpy(), N, seed=9)
    mean = mu.mean(axis=0)
    epistemic = sum(np.outer(m - mean, m - mean) for m in mu) / N
    aleatoric = cov.mean(axis=0)
    np.testing.assert_allclose(prediction.mean_xi, mean, rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(prediction.cov_epistemic, epistemic, rtol=1e-4, atol=1e-16)
    np.testing.assert_allclose(prediction.cov_aleatoric, aleatoric, rtol=1e-5, atol=1e-14)
    np.testing.assert_allclose(prediction.cov_total, aleatoric + epistemic, rtol=1e-4, atol=1e-14)
    assert prediction.num_samples == N and model.training is False


def test_combine_mc_samples_single_sample_has_zero_epistemic():
    mean, aleatoric, epistemic = combine_mc_samples(torch.ones(1, 6), torch.eye(6)[None])
    assert torch.equal(epistemic, torch.zeros(6, 6)) and torch.equal(aleatoric, torch.eye(6))


def test_mc_dropout_predict_restores_training_flag():
    model = build_model(TINY).train()
    mc_dropout_predict(model, *make_pair(), num_samples=2)
    assert model.training


@pytest.mark.parametrize("mutate, match", [
    (lambda p: (p[0][:, :2], p[1], p[2]), "reading_points must have shape"),
    (lambda p: (p[0], p[1].numpy().astype(int), p[2]), "floating point"),
    (lambda p: (p[0], torch.full_like(p[1], float("nan")), p[2]), "non-finite"),
    (lambda p: (p[0], p[1], 2 * p[2]), "last row"),
    (lambda p: (p[0], p[1], torch.diag(torch.tensor([2.0, 1, 1, 1], dtype=torch.float64))), "rotation"),
])
def test_mc_dropout_predict_rejects_bad_input(mutate, match):
    model = build_model(TINY).eval()
    with pytest.raises(ValueError, match=match):
        mc_dropout_predict(model, *mutate(make_pair()), num_samples=2)


def test_bad_sample_count_and_cloud_size():
    model = build_model(TINY).eval()
    with pytest.raises(ValueError, match="num_samples"):
        mc_dropout_predict(model, *make_pair(), num_samples=0)
    with pytest.raises(ValueError, match="points"):
        mc_dropout_predict(model, *make_pair(num_points=8), num_samples=2)


# ------------------------------------------------------------------ export.py
@pytest.fixture
def exported(tmp_path):
    model = build_model(TINY_FULL).eval()
    manifest = tmp_path / "manifest.json"
    record = export_model(model, tmp_path / "tiny.pt", icp_config={"num_samples": 2048},
                          initial_guess_strategy="constant_velocity", metrics={"nll": np.float64(1.5)},
                          manifest_path=manifest)
    return model, record, manifest


def test_export_load_round_trip(exported):
    model, record, manifest = exported
    module, metadata = load_model(record.model_path)
    assert metadata["format_version"] == export_module.METADATA_FORMAT_VERSION
    assert metadata["icp_config"] == {"num_samples": 2048}
    assert metadata["initial_guess_strategy"] == "constant_velocity"
    assert metadata["metrics"] == {"nll": 1.5} and metadata["training_data_manifest"] is None
    assert metadata["network_config"] == json.loads(json.dumps(TINY_FULL.to_dict()))
    entry = json.loads(manifest.read_text())["models"]["tiny.pt"]
    assert entry["sha256"] == record.sha256 and entry["metadata"] == "tiny.json"
    pair = make_pair()
    for x, y in zip(model(*pair, 5, 42), module(*pair, 5, 42)):
        assert torch.equal(x, y)
    a, b = module(*pair, 5, 1), module(*pair, 5, 2)
    assert not torch.equal(a[0], b[0])  # dropout on in the exported module
    prediction = mc_dropout_predict(module, *pair, num_samples=5, seed=42)
    np.testing.assert_allclose(prediction.mean_xi, model(*pair, 5, 42)[0].double().numpy(), rtol=1e-6)
    eager = load_network(record.model_path, eager=True).model
    for x, y in zip(eager.eval()(*pair, 3, 8), model(*pair, 3, 8)):
        assert torch.equal(x, y)


def test_tampered_model_fails_sha256(exported):
    _, record, manifest = exported
    data = bytearray(record.model_path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    record.model_path.write_bytes(bytes(data))
    with pytest.raises(ModelIntegrityError, match="sha256"):
        load_model(record.model_path)


def test_manifest_mismatch_and_unlisted_model(exported, tmp_path):
    _, record, manifest = exported
    # A replaced model whose metadata was rewritten to match still fails the manifest.
    metadata = json.loads(record.metadata_path.read_text())
    other = export_model(build_model(TINY), tmp_path / "other.pt")
    record.model_path.write_bytes(other.model_path.read_bytes())
    metadata["model_sha256"] = other.sha256
    record.metadata_path.write_text(json.dumps(metadata))
    with pytest.raises(ModelIntegrityError, match="manifest"):
        load_model(record.model_path)
    with pytest.raises(ModelIntegrityError, match="not listed"):
        load_model(other.model_path, manifest_path=manifest)


def test_metadata_format_version_is_checked(exported):
    _, record, manifest = exported
    metadata = json.loads(record.metadata_path.read_text())
    metadata["format_version"] = 99
    record.metadata_path.write_text(json.dumps(metadata))
    with pytest.raises(ValueError, match="format_version 99"):
        load_model(record.model_path, manifest_path=manifest)


def test_export_rejects_non_json_metadata(tmp_path):
    with pytest.raises(ValueError, match="JSON-serialisable"):
        export_model(build_model(TINY), tmp_path / "m.pt", metrics={"bad": object()})


# ------------------------------------------------------------------ learning
def test_tiny_model_learns_input_dependent_covariance():
    """xi ~ N(0, s^2 I) (scaled units) with s = 0.2 for a small scene and 2 for a large
    one; the network sees the scene's extent. Fresh samples every step, so the mean cannot
    be memorised: the loss can only fall below the best constant Gaussian's by learning
    the covariance from the input."""
    torch.manual_seed(0)
    config = TINY.replace(dropout_p=0.05, dropout_start="head")
    model = build_model(config).train()
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    stds = np.array([0.2, 2.0])

    def batch(size):
        which = rng.integers(0, 2, size)
        pairs = [make_pair(48, int(rng.integers(1 << 30)), extent=5.0 if w == 0 else 30.0) for w in which]
        stacked = [torch.stack([p[k] for p in pairs]) for k in range(3)]
        xi = torch.tensor(rng.normal(size=(size, 6)) * stds[which, None], dtype=torch.float32)
        return stacked, xi, which

    def loss_of(stacked, xi):
        mu, l_lower, log_d = model.predict_scaled(*stacked)
        return gaussian_nll_ldl(xi, mu, l_lower, log_d).mean()

    initial = float(loss_of(*batch(64)[:2]))
    for _ in range(250):
        stacked, xi, _ = batch(16)
        optimiser.zero_grad()
        loss_of(stacked, xi).backward()
        optimiser.step()
    model.eval()
    with torch.no_grad():
        stacked, xi, which = batch(64)
        final = float(loss_of(stacked, xi))
        _, _, log_d = model.predict_scaled(*stacked)
    best_constant = 0.5 * 6 + 3 * np.log(np.mean(stds ** 2)) + 3 * np.log(2 * np.pi)  # about 10.6
    assert final < initial - 3.0
    assert final < best_constant - 2.0
    variance_ratio = np.exp(log_d[which == 1].mean().item() - log_d[which == 0].mean().item())
    assert variance_ratio > 10.0  # the truth is 100


def test_calibration_scales_both_covariance_parts_in_the_exported_module(tmp_path):
    """forward multiplies both parts by s s^T and leaves the mean alone; the exported module
    and the eager rebuild keep the calibration; mean_corrected_rescale is the ratio."""
    scale = (1.5, 1.5, 1.5, 0.8, 0.8, 0.8)
    scale_mean_corrected = (1.2, 1.2, 1.2, 0.9, 0.9, 0.9)
    plain = build_model(TINY_FULL).eval()
    calibrated = build_model(TINY_FULL.replace(calibration_std_scale=scale,
                                               calibration_std_scale_mean_corrected=scale_mean_corrected)).eval()
    calibrated.load_state_dict(plain.state_dict())
    pair = make_pair()
    outer = torch.tensor(scale, dtype=torch.float64).outer(torch.tensor(scale, dtype=torch.float64))
    mean_a, aleatoric_a, epistemic_a = plain(*pair, 5, 3)
    mean_b, aleatoric_b, epistemic_b = calibrated(*pair, 5, 3)
    assert torch.equal(mean_a, mean_b)
    torch.testing.assert_close(aleatoric_b, aleatoric_a * outer, rtol=1e-12, atol=0.0)
    torch.testing.assert_close(epistemic_b, epistemic_a * outer, rtol=1e-12, atol=0.0)
    np.testing.assert_allclose(calibrated.mean_corrected_rescale().numpy(),
                               np.array(scale_mean_corrected) / np.array(scale))
    np.testing.assert_array_equal(plain.mean_corrected_rescale().numpy(), np.ones(6))
    record = export_model(calibrated, tmp_path / "calibrated.pt", manifest_path=tmp_path / "manifest.json")
    assert record.metadata["output"]["calibration_std_scale"] == list(scale)
    module, _ = load_model(record.model_path)
    for x, y in zip(module(*pair, 5, 3), calibrated(*pair, 5, 3)):
        assert torch.equal(x, y)
    torch.testing.assert_close(module.mean_corrected_rescale(), calibrated.mean_corrected_rescale())
    eager = load_network(record.model_path, eager=True).model
    for x, y in zip(eager.eval()(*pair, 5, 3), calibrated(*pair, 5, 3)):
        assert torch.equal(x, y)


@pytest.mark.parametrize("bad", [(1.0,) * 5, (1.0,) * 5 + (0.0,), (1.0,) * 5 + (float("nan"),)])
def test_calibration_factors_must_be_six_positive_numbers(bad):
    with pytest.raises(ValueError, match="calibration_std_scale"):
        TINY.replace(calibration_std_scale=bad)
