"""The pose graph of one covariance method, and its batch and incremental solutions.

X(i) is the Pose3 T_first_sensor of node i; a PriorFactorPose3 anchors X(0) at the ground
truth, a BetweenFactorPose3 per edge carries the edge's covariance reordered to GTSAM's
[omega; v], a GPSFactor per fix (isotropic std_m). Batch: Levenberg-Marquardt from the
odometry chain, then Marginals. iSAM2: one update per node in time order; the online
solution is each pose right after its own update. Covariances returned are of [rho; phi]
about the estimate (right perturbation, m, rad). Details: docs/fusion.md.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbicp_ros.fusion.conventions import from_gtsam_covariance, pose3, to_gtsam_covariance
from dbicp_ros.fusion.fixes import Fixes


@dataclass(frozen=True)
class GraphSettings:
    """anchor_std_m, anchor_std_rad: the prior on the first pose; lm_max_iterations,
    lm_relative_error_tol: Levenberg-Marquardt; isam2_relinearize_threshold (of the tangent
    update), isam2_relinearize_skip (updates between relinearisation checks) and
    isam2_extra_updates (updates without new factors after each node's, each one more
    relinearisation and Gauss-Newton step)."""

    anchor_std_m: float = 1e-4
    anchor_std_rad: float = 1e-4
    lm_max_iterations: int = 500
    lm_relative_error_tol: float = 1e-9
    isam2_relinearize_threshold: float = 0.01
    isam2_relinearize_skip: int = 10
    isam2_extra_updates: int = 0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Edges:
    """reference, reading (E,) node positions (each reading once, increasing), T_rel
    (E, 4, 4) T_ref_read, cov (E, 6, 6) of [rho; phi]."""

    reference: np.ndarray
    reading: np.ndarray
    T_rel: np.ndarray
    cov: np.ndarray


@dataclass(frozen=True)
class Solution:
    """poses (M, 4, 4) T_first_sensor, covs (M, 6, 6) their marginal covariances of
    [rho; phi] (right perturbation), iterations (LM iterations or iSAM2 updates), error
    (the graph's final nonlinear error, 0.5 sum of squared whitened residuals)."""

    poses: np.ndarray
    covs: np.ndarray
    iterations: int
    error: float


def key(i: int) -> int:
    """GTSAM key of node i."""
    import gtsam

    return gtsam.symbol_shorthand.X(int(i))


def odometry_chain(nodes: int, edges: Edges) -> np.ndarray:
    """(M, 4, 4): node 0 at the identity, every other node its reference's pose composed
    with the edge's motion."""
    poses = np.full((nodes, 4, 4), np.nan)
    poses[0] = np.eye(4)
    for ref, read, T in zip(edges.reference, edges.reading, edges.T_rel):
        poses[read] = poses[ref] @ T
    if np.isnan(poses).any():
        raise ValueError("the edges do not connect every node to node 0")
    return poses


def _anchor_factor(settings: GraphSettings):
    import gtsam

    sigmas = np.array([settings.anchor_std_rad] * 3 + [settings.anchor_std_m] * 3)
    return gtsam.PriorFactorPose3(key(0), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sigmas))


def between_factor(ref: int, read: int, T_rel: np.ndarray, cov: np.ndarray):
    """BetweenFactorPose3 of one edge: measurement T_ref_read, covariance of [rho; phi]."""
    import gtsam

    noise = gtsam.noiseModel.Gaussian.Covariance(to_gtsam_covariance(cov))
    return gtsam.BetweenFactorPose3(key(ref), key(read), pose3(T_rel), noise)


def _fix_factors(fixes: Fixes | None):
    import gtsam

    if fixes is None:
        return {}
    noise = gtsam.noiseModel.Isotropic.Sigma(3, fixes.std_m)
    return {int(n): gtsam.GPSFactor(key(n), gtsam.Point3(*p), noise) for n, p in zip(fixes.node, fixes.position)}


def build_graph(nodes: int, edges: Edges, fixes: Fixes | None, settings: GraphSettings = GraphSettings()):
    """(NonlinearFactorGraph, initial Values: the odometry chain) of one method."""
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    graph.add(_anchor_factor(settings))
    for ref, read, T, cov in zip(edges.reference, edges.reading, edges.T_rel, edges.cov):
        graph.add(between_factor(ref, read, T, cov))
    for factor in _fix_factors(fixes).values():
        graph.add(factor)
    initial = gtsam.Values()
    for i, T in enumerate(odometry_chain(nodes, edges)):
        initial.insert(key(i), pose3(T))
    return graph, initial


def solve_batch(nodes: int, edges: Edges, fixes: Fixes | None,
                settings: GraphSettings = GraphSettings()) -> Solution:
    """Levenberg-Marquardt and the Marginals of every pose (module docstring)."""
    import gtsam

    graph, initial = build_graph(nodes, edges, fixes, settings)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(settings.lm_max_iterations)
    params.setRelativeErrorTol(settings.lm_relative_error_tol)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    result = optimizer.optimize()
    marginals = gtsam.Marginals(graph, result)
    poses = np.stack([result.atPose3(key(i)).matrix() for i in range(nodes)])
    covs = np.stack([from_gtsam_covariance(marginals.marginalCovariance(key(i))) for i in range(nodes)])
    return Solution(poses=poses, covs=covs, iterations=int(optimizer.iterations()), error=float(graph.error(result)))


def solve_isam2(nodes: int, edges: Edges, fixes: Fixes | None,
                settings: GraphSettings = GraphSettings()) -> tuple[Solution, np.ndarray]:
    """iSAM2, one update per node in time order: (the online Solution, the final poses
    (M, 4, 4)) (module docstring)."""
    import gtsam

    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(settings.isam2_relinearize_threshold)
    params.relinearizeSkip = settings.isam2_relinearize_skip
    isam = gtsam.ISAM2(params)
    into: dict[int, list[int]] = {}
    for e, read in enumerate(edges.reading):
        into.setdefault(int(read), []).append(e)
    fix_factors = _fix_factors(fixes)
    poses = np.empty((nodes, 4, 4))
    covs = np.empty((nodes, 6, 6))
    full = gtsam.NonlinearFactorGraph()
    for i in range(nodes):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if i == 0:
            graph.add(_anchor_factor(settings))
            values.insert(key(0), gtsam.Pose3())
        else:
            incoming = into.get(i)
            if not incoming:
                raise ValueError(f"node {i} has no edge into it")
            for e in incoming:
                graph.add(between_factor(edges.reference[e], i, edges.T_rel[e], edges.cov[e]))
            first = incoming[0]
            values.insert(key(i), pose3(poses[edges.reference[first]] @ edges.T_rel[first]))
        if i in fix_factors:
            graph.add(fix_factors[i])
        isam.update(graph, values)
        for _ in range(settings.isam2_extra_updates):
            isam.update()
        full.push_back(graph)
        poses[i] = isam.calculateEstimatePose3(key(i)).matrix()
        covs[i] = from_gtsam_covariance(isam.marginalCovariance(key(i)))
    estimate = isam.calculateEstimate()
    final = np.stack([estimate.atPose3(key(i)).matrix() for i in range(nodes)])
    online = Solution(poses=poses, covs=covs, iterations=nodes, error=float(full.error(estimate)))
    return online, final
