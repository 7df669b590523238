"""The pose graph (dbicp_ros.fusion.graph) on synthetic chains: exact fixes reproduce the
ground truth, no fixes reproduce the odometry chain, a held pose over a re-anchoring goes
in as an identity edge, and covariances that are the true ones give a fused NEES near 1."""
from __future__ import annotations

import numpy as np
import pytest

from dbicp_ros import se3
from dbicp_ros.fusion.fixes import FixOptions, parse_outage, simulate_fixes
from dbicp_ros.fusion.graph import Edges, GraphSettings, odometry_chain, solve_batch, solve_isam2
from dbicp_ros.fusion.inputs import load_replay
from dbicp_ros.fusion.run import edges_of
from dbicp_ros.fusion.scoring import solution_scores

import fusion_synthetic

pytest.importorskip("gtsam")


def chain_edges(chain: fusion_synthetic.Chain, covs: np.ndarray | None = None) -> Edges:
    n = len(chain.T_hat)
    return Edges(reference=np.arange(n), reading=np.arange(1, n + 1), T_rel=chain.T_hat,
                 cov=chain.covs if covs is None else covs)


def truth_of(chain: fusion_synthetic.Chain) -> np.ndarray:
    return se3.inverse(chain.world[0])[None] @ chain.world


def test_exact_fixes_reproduce_the_ground_truth():
    chain = fusion_synthetic.make_chain(40, seed=1)
    truth = truth_of(chain)
    fixes = simulate_fixes(chain.stamps, truth[:, :3, 3], FixOptions(std_m=1e-6, rate_hz=10.0, outages=()))
    assert len(fixes.node) == 40  # one fix per scan
    edges = chain_edges(chain)
    odometry = odometry_chain(40, edges)
    assert np.max(np.linalg.norm(odometry[:, :3, 3] - truth[:, :3, 3], axis=1)) > 0.05  # there is something to fix

    def worst(poses):
        return np.max(np.linalg.norm(poses[:, :3, 3] - truth[:, :3, 3], axis=1))

    assert worst(solve_batch(40, edges, fixes).poses) < 1e-5
    # iSAM2 takes one Gauss-Newton step per update: within a millimetre, and one more
    # relinearising update per node brings it to the fixes' scale
    online, final = solve_isam2(40, edges, fixes)
    assert worst(online.poses) < 2e-3 and worst(final) < 2e-3
    online, final = solve_isam2(40, edges, fixes, GraphSettings(isam2_extra_updates=1, isam2_relinearize_threshold=1e-6,
                                                                isam2_relinearize_skip=1))
    assert worst(online.poses) < 1e-5 and worst(final) < 1e-5


def test_no_fixes_reproduce_the_odometry_chain():
    chain = fusion_synthetic.make_chain(40, seed=2)
    truth = truth_of(chain)
    fixes = simulate_fixes(chain.stamps, truth[:, :3, 3], FixOptions(outages=(parse_outage("0,1"),)))
    assert len(fixes.node) == 0 and fixes.in_outage.all()
    edges = chain_edges(chain)
    expected = odometry_chain(40, edges)
    np.testing.assert_allclose(expected[1], chain.T_hat[0], atol=1e-15)
    for fx in (fixes, None):
        batch = solve_batch(40, edges, fx)
        online, final = solve_isam2(40, edges, fx)
        for poses in (batch.poses, online.poses, final):
            np.testing.assert_allclose(poses, expected, atol=1e-9)
        assert batch.error < 1e-12
        # no fixes: the marginals compound the edges' covariances, as the odometry does
        _, cov = se3.compose_uncertain(np.eye(4), batch.covs[38], chain.T_hat[38], chain.covs[38], order=2)
        np.testing.assert_allclose(batch.covs[39], cov, rtol=1e-6, atol=1e-14)


def test_fused_nees_is_near_one_when_the_covariances_are_the_true_ones():
    """Errors drawn from the stated covariances and fixes from their std: the fused poses'
    NEES per dof under their marginals averages 1 (batch and online), and a covariance 10 x
    too small is visibly over-confident."""
    nees, nees_online, small = [], [], []
    for seed in range(6):
        chain = fusion_synthetic.make_chain(60, seed=10 + seed)
        truth = truth_of(chain)
        fixes = simulate_fixes(chain.stamps, truth[:, :3, 3], FixOptions(std_m=0.05, rate_hz=2.0, seed=seed))
        batch = solve_batch(60, chain_edges(chain), fixes)
        online, _ = solve_isam2(60, chain_edges(chain), fixes)
        nees.append(solution_scores(batch.poses, batch.covs, truth, fixes.in_outage)["nees"])
        nees_online.append(solution_scores(online.poses, online.covs, truth, fixes.in_outage)["nees"])
        over = solve_batch(60, chain_edges(chain, chain.covs / 10.0), fixes)
        small.append(solution_scores(over.poses, over.covs, truth, fixes.in_outage)["nees"])
    assert 0.7 < np.mean(nees) < 1.3
    assert 0.7 < np.mean(nees_online) < 1.3
    assert np.mean(small) > 3.0


def test_a_re_anchoring_goes_in_as_an_identity_edge(tmp_path):
    """Pairs 0->1, 1->2, then the node re-anchored at scan 3 (no pair reads it): the graph
    holds the pose from scan 2 to 3, then 3->4, 4->5."""
    chain = fusion_synthetic.make_chain(6, seed=3)
    methods = fusion_synthetic.default_methods(chain)
    records = fusion_synthetic.records(chain, methods)
    from dbicp_ros.replay.outputs import pairs_arrays, write_npz

    kept = [records[0], records[1], records[3], records[4]]  # pair 2->3 failed: 3 became the reference
    scan_truth = {"scan_index": np.arange(6), "stamp": chain.stamps, "T_world_sensor": chain.world}
    write_npz(tmp_path / "pairs.npz", pairs_arrays(kept, list(methods), scan_truth, np.eye(4)))
    data = load_replay(tmp_path)
    assert data.pairs == 4 and data.nodes == 6
    np.testing.assert_array_equal(data.reference, [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(data.reading, [1, 2, 3, 4, 5])
    np.testing.assert_array_equal(data.held, [False, False, True, False, False])
    np.testing.assert_array_equal(data.T_rel[2], np.eye(4))
    np.testing.assert_array_equal(data.covs["model"][2], chain.covs[3])  # the next pair's covariance
    poses = solve_batch(data.nodes, edges_of(data, "model"), None).poses
    np.testing.assert_allclose(poses[3], poses[2], atol=1e-9)
