"""The files of a fusion report: fusion.json (per method the batch scores, the online iSAM2
scores under `isam2`, and `meta`), fixes.csv (one line per fix: measured and true
position), report.md and fusion.png (top view with the outages marked, and each method's
position error over time). The schema is in docs/fusion.md.
"""
from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from dbicp_ros import __version__ as PACKAGE_VERSION
from dbicp_ros.files import utc_now
from dbicp_ros.fusion.conventions import gtsam_version
from dbicp_ros.fusion.inputs import KISS_ICP_VARIANCE

PLOT_FILE = "fusion.png"
ROW_COLUMNS = (("ate_m", "ATE m"), ("ate_outage_m", "ATE outage m"), ("nees", "NEES/dof"),
               ("nees_outage", "NEES/dof outage"), ("cover95", "cover95"))
EXTRA_COLOURS = {"fixed": "tab:purple"}


def fusion_document(result) -> dict:
    """The fusion.json document of a FusionResult (module docstring)."""
    data, fixes, options = result.input, result.fixes, result.options
    document: dict = {method: r.row for method, r in result.methods.items()}
    document["meta"] = {
        "replay": str(data.folder),
        "frame": "T_first_sensor: the LiDAR's pose in the frame of the first scan's LiDAR",
        "methods": list(data.methods),
        "nodes": data.nodes, "pairs": data.pairs, "held": int(np.sum(data.held)),
        "unconverged_pairs": int(np.sum(~data.converged)),
        "duration_s": float(data.stamps[-1] - data.stamps[0]),
        "fixes": {"std_m": options.fixes.std_m, "rate_hz": options.fixes.rate_hz, "seed": options.fixes.seed,
                  "outages": [o.text for o in options.fixes.outages],
                  "outage_intervals_s": [list(i) for i in fixes.intervals],
                  "count": int(len(fixes.node)), "nodes_in_outage": int(np.sum(fixes.in_outage))},
        "fixed_variance": {"position_m2": options.fixed_variance[0], "orientation_rad2": options.fixed_variance[1],
                           "source": ("KISS-ICP ROS node defaults position_covariance, orientation_covariance"
                                      if tuple(options.fixed_variance) == KISS_ICP_VARIANCE else "--fixed-variance")},
        "graph": options.graph.as_dict(),
        "odometry": result.odometry_scores,
        "gtsam_version": gtsam_version(),
        "package_version": PACKAGE_VERSION,
        "solve_time_s": {m: round(r.solve_time_s, 3) for m, r in result.methods.items()},
        "run_time_s": round(result.run_time_s, 3),
        "created_utc": utc_now(),
    }
    return document


def fixes_csv(result) -> str:
    """The text of fixes.csv (module docstring)."""
    fixes, data = result.fixes, result.input
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["scan", "stamp_s", "x_m", "y_m", "z_m", "true_x_m", "true_y_m", "true_z_m"])
    for node, stamp, p, t in zip(fixes.node, fixes.stamp, fixes.position, fixes.truth):
        writer.writerow([int(data.scan_index[node]), f"{stamp:.9f}"] + [f"{v:.6f}" for v in (*p, *t)])
    return buffer.getvalue()


def _number(value) -> str:
    if value is None:
        return "-"
    return f"{value:.3f}" if abs(value) < 1e4 else f"{value:.3g}"


def results_table(document: dict) -> str:
    """Markdown table: per method the batch and the online iSAM2 columns."""
    methods = [k for k, v in document.items() if k != "meta" and isinstance(v, dict)]
    header = ["method"] + [name for _, name in ROW_COLUMNS] + [f"iSAM2 {name}" for _, name in ROW_COLUMNS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method in methods:
        row, online = document[method], document[method]["isam2"]
        cells = [method] + [_number(row[k]) for k, _ in ROW_COLUMNS] + [_number(online[k]) for k, _ in ROW_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report_markdown(document: dict, image: str | None) -> str:
    """report.md of a fusion.json document."""
    meta = document["meta"]
    fixes = meta["fixes"]
    intervals = ", ".join(f"{a:.1f}-{b:.1f} s" for a, b in fixes["outage_intervals_s"]) or "none"
    odometry = meta["odometry"]
    text = [
        f"# Fusion of {meta['replay']}",
        "",
        f"{meta['nodes']} poses ({meta['pairs']} pairs, {meta['held']} held over re-anchorings, "
        f"{meta['unconverged_pairs']} unconverged), {meta['duration_s']:.1f} s. Position fixes: "
        f"{fixes['count']}, std {fixes['std_m']} m, {fixes['rate_hz']} Hz, seed {fixes['seed']}; "
        f"outages {intervals} ({fixes['nodes_in_outage']} poses). GTSAM {meta['gtsam_version']}.",
        "",
        "Batch: Levenberg-Marquardt and Marginals. iSAM2: each pose as estimated online, right after "
        "its update. ATE: RMSE of the positions, no alignment; NEES per dof of the poses under their "
        "marginal covariances (1 = consistent, > 1 over-confident); cover95: share inside the 95 % "
        "chi-square(6) ellipsoid.",
        "",
        results_table(document),
        "",
        f"Odometry alone (no fixes): ATE {_number(odometry['ate_m'])} m, in the outages "
        f"{_number(odometry['ate_outage_m'])} m. `fixed`: variances {meta['fixed_variance']['position_m2']} m^2, "
        f"{meta['fixed_variance']['orientation_rad2']} rad^2 per pair ({meta['fixed_variance']['source']}).",
        "",
        f"Run time {meta['run_time_s']} s.",
    ]
    if image:
        text += ["", f"![fused trajectories]({image})"]
    return "\n".join(text) + "\n"


def plot_fusion(path: Path, result) -> Path:
    """fusion.png (module docstring)."""
    from dbicp_ros.evaluation.plots import COLOURS, _pyplot, _save
    from dbicp_ros.fusion.scoring import position_errors

    plt = _pyplot()
    data, fixes = result.input, result.fixes
    truth = data.truth[:, :3, 3]
    t = data.stamps - data.stamps[0]
    figure, (top, errors) = plt.subplots(1, 2, figsize=(15, 6.5), gridspec_kw={"width_ratios": [1.1, 1]})
    top.plot(truth[:, 0], truth[:, 1], color="black", lw=2.0, label="ground truth", zorder=3)
    outage = np.where(fixes.in_outage, truth[:, 1], np.nan)
    top.plot(truth[:, 0], outage, color="gold", lw=7.0, alpha=0.5, label="outage", zorder=1)
    top.scatter(fixes.position[:, 0], fixes.position[:, 1], s=10, color="black", marker="x", label="fixes", zorder=4)
    for method, r in result.methods.items():
        colour = COLOURS.get(method) or EXTRA_COLOURS.get(method)
        p = r.batch.poses[:, :3, 3]
        width, order = (2.2, 5) if method == "model" else (1.2, 2)
        top.plot(p[:, 0], p[:, 1], lw=width, color=colour, label=method, zorder=order)
        errors.plot(t, position_errors(r.batch.poses, data.truth), lw=width, color=colour, label=f"{method} batch",
                    zorder=order)
    top.plot(result.odometry[:, 0, 3], result.odometry[:, 1, 3], lw=1.0, ls=":", color="tab:brown",
             label="odometry alone")
    top.set_xlabel("x [m]")
    top.set_ylabel("y [m]")
    top.set_aspect("equal", adjustable="datalim")
    top.legend(fontsize=8, loc="best")
    top.set_title("top view, frame of the first scan")
    for start, end in fixes.intervals:
        errors.axvspan(start, min(end, t[-1]), color="gold", alpha=0.3)
    errors.set_xlabel("time from the first scan [s]")
    errors.set_ylabel("fused position error [m] (outages shaded)")
    errors.set_ylim(bottom=0.0)
    errors.legend(fontsize=8, loc="best")
    errors.grid(alpha=0.3)
    figure.suptitle(f"{data.folder.name}: {data.nodes} poses, {len(fixes.node)} fixes "
                    f"(std {fixes.std_m} m)")
    return _save(figure, path)
