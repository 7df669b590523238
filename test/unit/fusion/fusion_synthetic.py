"""Synthetic odometry chains for the fusion tests: a curving 3-D drive with exact poses, per
pair heteroscedastic covariances of xi = log(T_hat^-1 T)^vee [rho; phi], registrations
T_hat whose errors are drawn from them, and replay folders holding them as pairs.npz
(written by the replay's own writer, dbicp_ros.replay.outputs)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbicp_ros import se3
from dbicp_ros.pipeline import PairRecord


@dataclass
class Chain:
    stamps: np.ndarray       # (M,) s
    world: np.ndarray        # (M, 4, 4) T_world_sensor ground truth
    T_gt: np.ndarray         # (N, 4, 4) true reading -> reference motions
    T_hat: np.ndarray        # (N, 4, 4) registrations
    xi: np.ndarray           # (N, 6) their errors
    covs: np.ndarray         # (N, 6, 6) the covariances the errors were drawn from


def random_covariances(rng: np.random.Generator, n: int, std_t: float = 0.02, std_r: float = 0.004) -> np.ndarray:
    """(n, 6, 6) SPD covariances of [rho; phi] with correlations, scale varying per pair."""
    scale = np.array([std_t] * 3 + [std_r] * 3)
    covs = np.empty((n, 6, 6))
    for k in range(n):
        A = rng.normal(size=(6, 6)) * 0.4 + np.eye(6)
        L = np.diag(scale * rng.uniform(0.5, 2.0)) @ A
        covs[k] = L @ L.T + np.diag((0.1 * scale) ** 2)
    return covs


def make_chain(nodes: int = 40, seed: int = 0, dt: float = 0.1, std_t: float = 0.02, std_r: float = 0.004) -> Chain:
    rng = np.random.default_rng(seed)
    stamps = 50.0 + dt * np.arange(nodes)
    T_gt = []
    for k in range(nodes - 1):
        twist = np.array([1.5 * dt, 0.1 * dt * np.sin(k / 5), 0.05 * dt,
                          0.02 * np.sin(k / 3), 0.01 * np.cos(k / 4), 0.15 * np.sin(k / 10)])
        T_gt.append(se3.exp(twist))
    T_gt = np.stack(T_gt)
    world = [se3.exp(np.array([5.0, -3.0, 1.0, 0.1, -0.2, 0.7]))]  # the world frame is not the first scan's
    for T in T_gt:
        world.append(world[-1] @ T)
    covs = random_covariances(rng, nodes - 1, std_t, std_r)
    xi = np.stack([rng.multivariate_normal(np.zeros(6), c) for c in covs])
    T_hat = np.stack([T @ se3.inverse(se3.exp(e)) for T, e in zip(T_gt, xi)])  # T = T_hat exp(xi)
    return Chain(stamps=stamps, world=np.stack(world), T_gt=T_gt, T_hat=T_hat, xi=xi, covs=covs)


def records(chain: Chain, methods: dict[str, np.ndarray]) -> list[PairRecord]:
    """PairRecords of consecutive pairs with method -> (N, 6, 6) covariances."""
    out = []
    for k in range(len(chain.T_hat)):
        stamp, dt = float(chain.stamps[k + 1]), float(chain.stamps[k + 1] - chain.stamps[k])
        out.append(PairRecord(
            index=k + 1, reference_index=k, stamp=stamp, dt=dt,
            T_hat=chain.T_hat[k], T_gt=chain.T_gt[k], xi=se3.xi_error(chain.T_hat[k], chain.T_gt[k]),
            covs={m: c[k] for m, c in methods.items()}, cov_aleatoric=None, cov_epistemic=None, mean_xi=None,
            T_rel_base=chain.T_hat[k], T_odom_base=None, cov_odom_base=None, twist=None, cov_twist=None,
            guess=0, fitness=0.9, inlier_rmse=0.01, iterations=5, converged=True))
    return out


def default_methods(chain: Chain) -> dict[str, np.ndarray]:
    """model: the true covariances; hessian: 10 x too small; constant: one fixed covariance."""
    constant = np.broadcast_to(np.diag([0.03 ** 2] * 3 + [0.006 ** 2] * 3), chain.covs.shape)
    return {"model": chain.covs, "hessian": chain.covs / 10.0, "constant": constant}


def write_replay_folder(folder: Path, chain: Chain, methods: dict[str, np.ndarray] | None = None,
                        drop: tuple[str, ...] = ()) -> Path:
    """A replay folder with the chain's pairs.npz (keys in `drop` left out)."""
    from dbicp_ros.replay.outputs import pairs_arrays, write_npz

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    methods = default_methods(chain) if methods is None else methods
    scan_truth = {"scan_index": np.arange(len(chain.stamps)), "stamp": chain.stamps, "T_world_sensor": chain.world}
    arrays = pairs_arrays(records(chain, methods), list(methods), scan_truth, np.eye(4))
    write_npz(folder / "pairs.npz", {k: v for k, v in arrays.items() if k not in drop})
    return folder
