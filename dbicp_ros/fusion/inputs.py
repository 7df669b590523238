"""What `dbicp fuse` reads: a replay folder's pairs.npz as a `FusionInput`, the graph's nodes
(scans) and edges (published pairs, and identity edges where the node held its pose over
a re-anchoring, flagged `held`).

Node poses are T_first_sensor (metres, radians, seconds); an edge maps the reading scan into
the reference's frame, its covariance is that of xi = log(T_hat^-1 T)^vee in [rho; phi].
`fixed` is KISS-ICP's ROS node's fixed diagonal (0.1 m^2 and rad^2). Every problem with the
folder is a ConfigError (exit 2). Details: docs/fusion.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from dbicp_ros import se3
from dbicp_ros.errors import ConfigError

PAIRS_FILE = "pairs.npz"
FIXED = "fixed"
KISS_ICP_VARIANCE = (0.1, 0.1)  # KISS-ICP ROS node defaults: position (m^2), orientation (rad^2)
_REQUIRED = ("scan_index", "scan_stamp", "index", "reference_index", "T_hat", "methods")


@dataclass(frozen=True)
class FusionInput:
    """A replay's pairs as graph nodes and edges (module docstring).

    Nodes (M, in time order): scan_index (M,) positions in the recording, stamps (M,) s,
    truth (M, 4, 4) T_first_sensor. Edges (E, in the order of their reading node):
    reference, reading (E,) node positions, T_rel (E, 4, 4) the measured motion, covs
    method -> (E, 6, 6) [rho; phi], held (E,) bool (identity edge over a re-anchoring),
    converged (E,) bool (ICP's flag; True for holds). methods: the covariance methods in
    order. pairs: the replay's pair count. folder: the replay folder."""

    folder: Path
    scan_index: np.ndarray
    stamps: np.ndarray
    truth: np.ndarray
    reference: np.ndarray
    reading: np.ndarray
    T_rel: np.ndarray
    covs: dict[str, np.ndarray]
    held: np.ndarray
    converged: np.ndarray
    methods: tuple[str, ...]
    pairs: int

    @property
    def nodes(self) -> int:
        return len(self.stamps)


def fixed_covariance(position_variance: float, orientation_variance: float) -> np.ndarray:
    """The `fixed` method's covariance (6, 6): diag of the variances, [rho; phi] order."""
    for name, value in (("position", position_variance), ("orientation", orientation_variance)):
        if not (np.isfinite(value) and value > 0.0):
            raise ConfigError(f"--fixed-variance: the {name} variance must be a positive number, got {value}")
    return np.diag([position_variance] * 3 + [orientation_variance] * 3).astype(float)


def load_replay(folder: str | Path, methods: Sequence[str] | None = None,
                fixed_variance: tuple[float, float] = KISS_ICP_VARIANCE) -> FusionInput:
    """The FusionInput of a replay folder. `methods`: which covariance methods to fuse
    (None: every method of the replay, then `fixed`); ConfigError as in the module docstring."""
    folder = Path(folder)
    arrays = _read_arrays(folder)
    path = folder / PAIRS_FILE
    stored = [str(m) for m in arrays["methods"].reshape(-1)]
    wanted = list(stored) + [FIXED] if methods is None else list(methods)
    if not wanted:
        raise ConfigError("--methods: no covariance method selected")
    if len(set(wanted)) != len(wanted):
        raise ConfigError(f"--methods names a method twice: {','.join(wanted)}")
    if "scan_T_world_sensor" not in arrays:
        raise ConfigError(f"{path}: no ground truth (scan_T_world_sensor): fusion scores against it and "
                          "simulates the position fixes from it")
    scan_index = np.asarray(arrays["scan_index"]).reshape(-1).astype(np.int64)
    stamps = np.asarray(arrays["scan_stamp"], dtype=float).reshape(-1)
    world = np.asarray(arrays["scan_T_world_sensor"], dtype=float)
    index = np.asarray(arrays["index"]).reshape(-1).astype(np.int64)
    reference_index = np.asarray(arrays["reference_index"]).reshape(-1).astype(np.int64)
    T_hat = np.asarray(arrays["T_hat"], dtype=float)
    pairs = len(index)
    if pairs < 1:
        raise ConfigError(f"{path}: no registered pair")
    if world.shape != (len(scan_index), 4, 4) or stamps.shape != scan_index.shape:
        raise ConfigError(f"{path}: scan_T_world_sensor {world.shape} and scan_stamp {stamps.shape} do not "
                          f"match scan_index {scan_index.shape}")
    if not np.isfinite(world).all():
        raise ConfigError(f"{path}: the ground truth (scan_T_world_sensor) is not finite: no ground truth "
                          "for some scans")
    if T_hat.shape != (pairs, 4, 4) or reference_index.shape != (pairs,):
        raise ConfigError(f"{path}: T_hat {T_hat.shape} and reference_index {reference_index.shape} do not "
                          f"match the {pairs} pairs")
    if not (np.isfinite(stamps).all() and np.all(np.diff(stamps) > 0) and np.all(np.diff(scan_index) > 0)):
        raise ConfigError(f"{path}: the scans' indices and stamps must be finite and increasing")
    position = {int(s): k for k, s in enumerate(scan_index)}
    missing = sorted({int(s) for s in np.concatenate([index, reference_index])} - set(position))
    if missing:
        raise ConfigError(f"{path}: pairs name scans {missing[:5]} that scan_index lacks")
    reading = np.array([position[int(s)] for s in index])
    reference = np.array([position[int(s)] for s in reference_index])
    if not np.all(reading > reference) or len(set(reading.tolist())) != pairs or not np.all(np.diff(reading) > 0):
        raise ConfigError(f"{path}: each pair must read a later scan than its reference, each scan once, "
                          "in time order")
    if not np.isfinite(T_hat).all():
        raise ConfigError(f"{path}: T_hat is not finite")

    covs: dict[str, np.ndarray] = {}
    for method in wanted:
        if method == FIXED:
            covs[method] = np.broadcast_to(fixed_covariance(*fixed_variance), (pairs, 6, 6))
            continue
        key = f"cov_{method}"
        if method not in stored or key not in arrays:
            raise ConfigError(f"{path}: no covariances of method {method!r} (the replay has: "
                              f"{', '.join(m for m in stored if f'cov_{m}' in arrays) or 'none'}; "
                              f"and {FIXED!r} is always available)")
        covs[method] = _checked_covariances(np.asarray(arrays[key], dtype=float), pairs, method, path)

    converged = (np.asarray(arrays["converged"], dtype=bool).reshape(-1) if "converged" in arrays
                 else np.ones(pairs, dtype=bool))
    truth = se3.inverse(world[0])[None] @ world
    return _with_holds(folder, scan_index, stamps, truth, reference, reading, T_hat, covs, converged,
                       tuple(wanted), pairs)


def _read_arrays(folder: Path) -> dict[str, np.ndarray]:
    if not folder.is_dir():
        raise ConfigError(f"{folder}: not a replay folder (no such directory)")
    path = folder / PAIRS_FILE
    if not path.is_file():
        hint = (" (a replay with --init paper has none; an older replay neither: replay the recording again)"
                if (folder / "metrics.json").is_file() else "")
        raise ConfigError(f"{folder}: no {PAIRS_FILE}: not the output folder of `dbicp replay`{hint}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except Exception as error:  # a truncated or foreign file: numpy's and zipfile's own errors
        raise ConfigError(f"{path}: cannot read it: {type(error).__name__}: {error}") from None
    absent = [name for name in _REQUIRED if name not in arrays]
    if absent:
        raise ConfigError(f"{path}: lacks {', '.join(absent)}")
    return arrays


def _checked_covariances(covs: np.ndarray, pairs: int, method: str, path: Path) -> np.ndarray:
    if covs.shape != (pairs, 6, 6):
        raise ConfigError(f"{path}: cov_{method} has shape {covs.shape}, expected ({pairs}, 6, 6)")
    if not np.isfinite(covs).all():
        raise ConfigError(f"{path}: cov_{method} is not finite")
    asymmetry = np.abs(covs - np.swapaxes(covs, 1, 2)).max(axis=(1, 2))
    scale = np.abs(covs).max(axis=(1, 2))
    bad = np.flatnonzero(asymmetry > 1e-9 * np.maximum(scale, 1e-300))
    if bad.size:
        raise ConfigError(f"{path}: cov_{method} of pair {int(bad[0])} is not symmetric")
    covs = 0.5 * (covs + np.swapaxes(covs, 1, 2))
    for k, cov in enumerate(covs):
        try:
            np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            raise ConfigError(f"{path}: cov_{method} of pair {k} is not positive definite") from None
    return covs


def _with_holds(folder, scan_index, stamps, truth, reference, reading, T_hat, covs, converged, methods,
                pairs) -> FusionInput:
    """Insert an identity edge before each pair whose reference is not the reading of an
    earlier pair (nor the first node): the pose the node held over a re-anchoring."""
    read_so_far = {0}
    rows = []  # (reference, reading, T, pair index supplying the covariance, held)
    for k in range(pairs):
        ref = int(reference[k])
        if ref not in read_so_far:
            rows.append((ref - 1, ref, np.eye(4), k, True))
        rows.append((ref, int(reading[k]), T_hat[k], k, False))
        read_so_far.add(int(reading[k]))
    source = np.array([r[3] for r in rows])
    held = np.array([r[4] for r in rows], dtype=bool)
    return FusionInput(
        folder=Path(folder), scan_index=scan_index, stamps=stamps, truth=truth,
        reference=np.array([r[0] for r in rows], dtype=np.int64),
        reading=np.array([r[1] for r in rows], dtype=np.int64),
        T_rel=np.stack([r[2] for r in rows]).astype(float),
        covs={m: np.ascontiguousarray(c[source]) for m, c in covs.items()},
        held=held, converged=np.where(held, True, converged[source]), methods=methods, pairs=pairs)
