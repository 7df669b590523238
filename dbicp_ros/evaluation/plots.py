"""The figures of a replay report (PNG, matplotlib's Agg backend, no display needed).

`plot_errors` (per-dof error xi with each method's +-3 sigma band, the paper's Fig. 3),
`plot_trajectory` (top view of the base_link trajectory in the odom frame against the
ground truth with 2-sigma position ellipses, the paper's Fig. 4), `plot_nees` (NEES per
pair with the 95% chi-square(6) bounds) and `plot_calibration` (expected against observed
coverage of the chi-square(6) ellipsoids). Each writes one file atomically and returns its
path; `title` names the recording under each figure's subject; legends sit beside the
data; colours are fixed per method. Units and details: docs/architecture.md.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Mapping

import numpy as np

COLOURS = {"model": "tab:blue", "model-aleatoric": "tab:cyan", "hessian": "tab:red", "censi": "tab:orange",
           "constant": "tab:grey", "constant-fit": "tab:green"}
DOF_LABELS = ("x [cm]", "y [cm]", "z [cm]", "roll [deg]", "pitch [deg]", "yaw [deg]")
DOF_SCALE = np.array([100.0] * 3 + [180.0 / np.pi] * 3)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(figure, path: Path) -> Path:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".png")
    os.close(fd)
    try:
        figure.savefig(tmp, dpi=110, bbox_inches="tight")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
        _pyplot().close(figure)
    return path


def plot_errors(path: Path, index: np.ndarray, xi: np.ndarray, covs: Mapping[str, np.ndarray],
                cov_aleatoric: np.ndarray | None = None, title: str = "") -> Path:
    """Per-dof error with +-3 sigma bands (module docstring). index (N,), xi (N, 6),
    covs: method -> (N, 6, 6); cov_aleatoric (N, 6, 6) of the model, shaded apart."""
    plt = _pyplot()
    figure, axes = plt.subplots(6, 1, figsize=(10, 12), sharex=True)
    index = np.asarray(index)
    for d, axis in enumerate(axes):
        for method, cov in covs.items():
            sigma3 = 3.0 * np.sqrt(np.asarray(cov)[:, d, d]) * DOF_SCALE[d]
            colour = COLOURS.get(method, None)
            if method == "model" and cov_aleatoric is not None:
                sigma3_al = 3.0 * np.sqrt(np.asarray(cov_aleatoric)[:, d, d]) * DOF_SCALE[d]
                axis.fill_between(index, -sigma3, sigma3, color=colour, alpha=0.15, lw=0,
                                  label="model +-3 sigma (aleatoric + epistemic)" if d == 0 else None)
                axis.fill_between(index, -sigma3_al, sigma3_al, color=colour, alpha=0.3, lw=0,
                                  label="model +-3 sigma (aleatoric)" if d == 0 else None)
            elif method != "model-aleatoric":
                axis.plot(index, sigma3, color=colour, lw=1, label=f"{method} +-3 sigma" if d == 0 else None)
                axis.plot(index, -sigma3, color=colour, lw=1)
        axis.plot(index, np.asarray(xi)[:, d] * DOF_SCALE[d], "k.", ms=3, label="error xi" if d == 0 else None)
        axis.set_ylabel(DOF_LABELS[d])
        axis.grid(alpha=0.3)
        limit = _error_axis_limit(np.asarray(xi)[:, d] * DOF_SCALE[d],
                                  [3.0 * np.sqrt(np.asarray(c)[:, d, d]) * DOF_SCALE[d] for c in covs.values()])
        axis.set_ylim(-limit, limit)
    handles, labels = axes[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.0), fontsize=8, ncol=3)
    axes[-1].set_xlabel("scan index")
    axes[0].set_title(_title("registration error xi and +-3 sigma of each method", title))
    return _save(figure, path)


def _error_axis_limit(errors: np.ndarray, bands: list[np.ndarray]) -> float:
    """Half-height of an error panel: room for the larger of the errors and of every band
    (their 98th percentiles), so that each band's edges, and so its width, are in view."""
    extents = [np.percentile(np.abs(errors), 98)] if errors.size else []
    extents += [np.percentile(band, 98) for band in bands if band.size]
    finite = [e for e in extents if np.isfinite(e)]
    return 1.15 * max(max(finite, default=0.0), 1e-6)


def _title(subject: str, recording: str) -> str:
    """A figure's title: what it shows, then the recording (name and pairs)."""
    return f"{subject}\n{recording}" if recording else subject


def _ellipse_xy(mean_xy: np.ndarray, cov_xy: np.ndarray, sigmas: float = 2.0, points: int = 40) -> np.ndarray:
    values, vectors = np.linalg.eigh(0.5 * (cov_xy + cov_xy.T))
    values = np.clip(values, 0.0, None)
    angle = np.linspace(0.0, 2.0 * np.pi, points)
    circle = np.stack([np.cos(angle), np.sin(angle)])
    return (mean_xy[:, None] + vectors @ (sigmas * np.sqrt(values)[:, None] * circle)).T


def plot_trajectory(path: Path, estimate: np.ndarray, ground_truth: np.ndarray | None,
                    cov_pose: np.ndarray | None, method: str = "", ellipses: int = 15, title: str = "") -> Path:
    """Top view with 2-sigma ellipses (module docstring). estimate, ground_truth (N, 4, 4)
    base_link poses in odom (ground_truth None: the estimate alone); cov_pose (N, 6, 6)
    right-perturbation covariances of the estimate (base frame; the position block is
    rotated into odom by R) or None."""
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(8, 8))
    if ground_truth is not None:
        axis.plot(ground_truth[:, 0, 3], ground_truth[:, 1, 3], "k-", lw=1.5, label="ground truth")
    axis.plot(estimate[:, 0, 3], estimate[:, 1, 3], "-", color=COLOURS.get(method, "tab:blue"), lw=1.2,
              label=f"estimate ({method})" if method else "estimate")
    if cov_pose is not None and len(cov_pose) > 1:
        steps = np.unique(np.linspace(1, len(cov_pose) - 1, min(ellipses, len(cov_pose) - 1)).astype(int))
        for n, k in enumerate(steps):
            R = estimate[k, :3, :3]
            cov_position = R @ cov_pose[k, :3, :3] @ R.T
            outline = _ellipse_xy(estimate[k, :2, 3], cov_position[:2, :2])
            axis.plot(outline[:, 0], outline[:, 1], color=COLOURS.get(method, "tab:blue"), lw=0.8, alpha=0.8,
                      label="2 sigma" if n == 0 else None)
    axis.set_aspect("equal", adjustable="datalim")
    axis.set_xlabel("x [m] (odom)")
    axis.set_ylabel("y [m] (odom)")
    axis.grid(alpha=0.3)
    axis.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    axis.set_title(_title("trajectory, top view, with 2-sigma position ellipses", title))
    return _save(figure, path)


def plot_nees(path: Path, index: np.ndarray, nees: Mapping[str, np.ndarray], title: str = "") -> Path:
    """NEES per pair (6 dof) with the 95% chi-square(6) bounds (module docstring)."""
    from scipy.stats import chi2

    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(10, 4.5))
    for method, values in nees.items():
        axis.plot(index, np.maximum(values, 1e-6), ".-", ms=3, lw=0.7, color=COLOURS.get(method), label=method)
    low, high = chi2.ppf(0.025, 6), chi2.ppf(0.975, 6)
    axis.axhline(6.0, color="k", lw=1, label="E[NEES] = 6")
    axis.axhspan(low, high, color="k", alpha=0.08, label=f"95% chi-square(6) [{low:.2f}, {high:.2f}]")
    axis.set_yscale("log")
    axis.set_xlabel("scan index")
    axis.set_ylabel("NEES (6 dof)")
    axis.grid(alpha=0.3, which="both")
    axis.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    axis.set_title(_title("NEES of each registration (6 dof)", title))
    return _save(figure, path)


def plot_calibration(path: Path, curves: Mapping[str, Mapping[str, list]], title: str = "") -> Path:
    """Expected against observed coverage per method; curves: method -> {"expected",
    "observed"} (metrics.calibration_curve)."""
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(6, 6))
    axis.plot([0, 1], [0, 1], "k--", lw=1, label="calibrated")
    for method, curve in curves.items():
        axis.plot(curve["expected"], curve["observed"], "o-", ms=3, color=COLOURS.get(method), label=method)
    axis.set_xlim(0, 1)
    axis.set_ylim(0, 1)
    axis.set_xlabel("expected coverage (confidence level)")
    axis.set_ylabel("observed coverage")
    axis.grid(alpha=0.3)
    axis.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    axis.set_title(_title("calibration: chi-square(6) ellipsoid coverage", title))
    return _save(figure, path)
