"""Bird's-eye-view PNG of a scan, coloured by height (matplotlib, Agg backend)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def save_preview(points: np.ndarray, path: str | Path, *, extent: float = 60.0,
                 title: str | None = None, trajectory_xy: np.ndarray | None = None) -> Path:
    """Write a top view of `points` (N, 3), sensor frame, metres, to the PNG `path`.

    Points are drawn within +-`extent` metres of the sensor (x up the image, y to the left,
    as seen from above), coloured by z (1st-99th percentile colour range).
    `trajectory_xy` (K, 2), in the same frame, is drawn as a line when given.
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    if not extent > 0:
        raise ValueError(f"extent must be positive (metres), got {extent}")
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    inside = (np.abs(points[:, 0]) <= extent) & (np.abs(points[:, 1]) <= extent)
    shown = points[inside]
    figure = Figure(figsize=(8, 8), dpi=100)
    axes = figure.add_subplot(1, 1, 1)
    if len(shown):
        low, high = np.percentile(shown[:, 2], [1, 99])
        order = np.argsort(shown[:, 2])  # draw high points last
        scatter = axes.scatter(-shown[order, 1], shown[order, 0], c=shown[order, 2], s=0.3,
                               cmap="viridis", vmin=low, vmax=max(high, low + 1e-3), linewidths=0)
        figure.colorbar(scatter, ax=axes, label="z (m, sensor frame)", shrink=0.8)
    if trajectory_xy is not None:
        trajectory_xy = np.asarray(trajectory_xy, dtype=float)
        axes.plot(-trajectory_xy[:, 1], trajectory_xy[:, 0], color="red", linewidth=1.0)
    axes.plot([0], [0], marker="^", color="red", markersize=8)
    axes.set_xlim(-extent, extent)
    axes.set_ylim(-extent, extent)
    axes.set_aspect("equal")
    axes.set_xlabel("-y (m, right of the sensor)")
    axes.set_ylabel("x (m, forward)")
    axes.set_title(title or f"{len(points)} points")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    return path
