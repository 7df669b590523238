"""What `dbicp replay` adds for fusion: pairs.npz (dbicp_ros.replay.outputs.pairs_arrays),
its arrays against the records, and a tiny real replay whose pairs.npz `dbicp fuse` reads."""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from dbicp_ros import se3
from dbicp_ros.replay.outputs import pairs_arrays, write_npz
from dbicp_ros.replay.run import scan_ground_truth

import fusion_synthetic


def test_pairs_arrays_hold_every_method_the_fit_and_the_ground_truth(tmp_path):
    chain = fusion_synthetic.make_chain(12, seed=5)
    methods = fusion_synthetic.default_methods(chain)
    records = fusion_synthetic.records(chain, methods)
    seq = SimpleNamespace(stamps=chain.stamps, gt_poses=chain.world)
    truth = scan_ground_truth(seq, records[2:])  # from scan 2 on
    np.testing.assert_array_equal(truth["scan_index"], np.arange(2, 12))
    np.testing.assert_array_equal(truth["T_world_sensor"], chain.world[2:])
    assert scan_ground_truth(SimpleNamespace(stamps=chain.stamps, gt_poses=None), records) is None
    assert scan_ground_truth(seq, []) is None

    T_bs = se3.exp(np.array([0.1, 0.0, 1.5, 0.0, 0.0, 0.3]))
    write_npz(tmp_path / "pairs.npz", pairs_arrays(records, list(methods), scan_ground_truth(seq, records), T_bs))
    with np.load(tmp_path / "pairs.npz", allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    assert list(arrays["methods"]) == ["model", "hessian", "constant", "constant-fit"]
    assert arrays["T_hat"].shape == (11, 4, 4) and arrays["scan_T_world_sensor"].shape == (12, 4, 4)
    np.testing.assert_array_equal(arrays["index"], np.arange(1, 12))
    np.testing.assert_array_equal(arrays["reference_index"], np.arange(11))
    np.testing.assert_array_equal(arrays["T_hat"], chain.T_hat)
    np.testing.assert_array_equal(arrays["cov_model"], chain.covs)
    np.testing.assert_allclose(arrays["xi"], chain.xi, atol=1e-9)
    fit = arrays["cov_constant-fit"]
    np.testing.assert_allclose(fit[0], chain.xi.T @ chain.xi / 11, rtol=1e-6)  # metrics.fit_constant_covariance
    np.testing.assert_array_equal(fit[0], fit[-1])
    np.testing.assert_array_equal(arrays["T_base_sensor"], T_bs)
    assert arrays["converged"].dtype == bool and arrays["stamp"][0] == chain.stamps[1]
    assert not list(tmp_path.glob(".pairs.npz*"))  # the temporary file was renamed


@pytest.mark.usefixtures("one_torch_thread")
def test_a_replay_writes_pairs_npz_that_fuse_reads(tmp_path, capsys):
    pytest.importorskip("gtsam")
    import replay_inputs
    from dbicp_ros.cli import main as dbicp
    from dbicp_ros.replay.run import ReplayOptions, run_replay, write_replay_outputs

    scans = replay_inputs.simulate(6)
    kitti = replay_inputs.write_kitti(tmp_path / "kitti", scans)
    options = ReplayOptions(overrides={"covariance_source": "hessian"}, methods=("hessian", "constant"),
                            progress=False, plots=False)
    run = run_replay(kitti, options)
    written, _ = write_replay_outputs(run, tmp_path / "replay")
    assert written["pairs.npz"] == tmp_path / "replay" / "pairs.npz"
    with np.load(written["pairs.npz"]) as data:
        assert len(data["index"]) == len(run.records)
        for k, record in enumerate(run.records):
            np.testing.assert_array_equal(data["T_hat"][k], record.T_hat)
            np.testing.assert_array_equal(data["cov_hessian"][k], record.covs["hessian"])
            i, j = (list(data["scan_index"]).index(s) for s in (record.reference_index, record.index))
            T_gt = se3.inverse(data["scan_T_world_sensor"][i]) @ data["scan_T_world_sensor"][j]
            np.testing.assert_allclose(T_gt, record.T_gt, atol=1e-12)
            assert data["stamp"][k] == record.stamp == data["scan_stamp"][j]
            # the prior's spread the failure covariance grew from (outcome model on by default)
            np.testing.assert_array_equal(data["prior_spread"][k], record.prior_spread)
        assert data["prior_spread"].shape == (len(run.records), 6) and np.all(data["prior_spread"] >= 0)
        assert np.any(data["prior_spread"][-1] > 0)  # the later pairs have innovations behind them
        np.testing.assert_array_equal(data["prior_spread"][0], np.zeros(6))  # the first pair has none
    code = dbicp(["fuse", str(tmp_path / "replay"), "--out", str(tmp_path / "fusion"), "--fix-rate", "5",
                  "--no-plots", "--no-progress"])
    assert code == 0, capsys.readouterr().err
    document = json.loads((tmp_path / "fusion" / "fusion.json").read_text())
    assert document["meta"]["pairs"] == len(run.records)
    assert [k for k in document if k != "meta"] == ["hessian", "constant", "fixed"]  # 5 pairs: no constant-fit
