"""The text of a replay report: the metrics tables (printed by `dbicp replay` and written to
report.md) from a metrics.json document (dbicp_ros.evaluation.replay_metrics).

Columns use the names of metrics.json: D_M is the RMS Mahalanobis distance per degree of
freedom (1 when calibrated, above 1 over-confident), cover95 / cover99 the share of errors
inside the 95% / 99% chi-square ellipsoid (t and r: 3 dof, full: 6 dof), NNE the normalised
norm error, NLL the mean Gaussian negative log-likelihood (nats), ANEES the average NEES per
degree of freedom with its two-sided 95% band for the number of pairs (inside: consistent).
`constant-fit` is the best constant covariance fitted on the replayed data itself.
"""
from __future__ import annotations

from typing import Mapping

PAIR_COLUMNS = (("dm_t", "D_M t"), ("dm_r", "D_M r"), ("dm_6", "D_M full"), ("cover95_t", "cover95 t"),
                ("cover95_r", "cover95 r"), ("cover95", "cover95 full"), ("cover99", "cover99 full"),
                ("nne_t", "NNE t"), ("nne_r", "NNE r"), ("nll", "NLL"), ("anees", "ANEES"))
TRAJECTORY_COLUMNS = (("dm_t", "D_M t end"), ("dm_r", "D_M r end"), ("dm_t_path", "D_M t path"),
                      ("dm_r_path", "D_M r path"), ("nees_window_1", "NEES 1"), ("nees_window_10", "NEES 10"),
                      ("nees_window_50", "NEES 50"))
SHARED_TRAJECTORY = (("drift_pct", "drift % of path"), ("ate_m", "ATE m (evo, RMSE)"),
                     ("rpe_m", "RPE m (evo, consecutive)"), ("path_m", "path m"))


def _number(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, int):
        return str(value)
    return f"{value:.3f}" if abs(value) < 1e4 else f"{value:.3g}"


# The keys of a metrics.json document that are not method rows.
NOT_METHODS = ("meta", "inputs", "failures")


def method_names(document: Mapping) -> list[str]:
    """The method rows of a metrics.json document, in its order (everything but meta, the
    failures block and the per-input table)."""
    return [key for key, value in document.items() if key not in NOT_METHODS and isinstance(value, dict)]


def pairs_table(document: Mapping) -> str:
    """Markdown table of the per-pair metrics of every method."""
    methods = method_names(document)
    lines = ["| method | " + " | ".join(label for _, label in PAIR_COLUMNS) + " | ANEES 95% band | n |",
             "|---" * (len(PAIR_COLUMNS) + 3) + "|"]
    for method in methods:
        row = document[method]
        band = row.get("anees_band95")
        band_text = "-" if not band else f"[{band[0]:.3f}, {band[1]:.3f}]"
        lines.append(f"| {method} | " + " | ".join(_number(row.get(key)) for key, _ in PAIR_COLUMNS)
                     + f" | {band_text} | {row.get('n', '-')} |")
    return "\n".join(lines)


def trajectory_table(document: Mapping) -> str | None:
    """Markdown table of the trajectory metrics (constant-velocity mode) or None. Drift,
    ATE and RPE do not depend on the covariance: they are given once, below the table."""
    methods = [m for m in method_names(document) if document[m].get("trajectory")]
    if not methods:
        return None
    lines = ["| method | " + " | ".join(label for _, label in TRAJECTORY_COLUMNS) + " |",
             "|---" * (len(TRAJECTORY_COLUMNS) + 1) + "|"]
    for method in methods:
        row = document[method]["trajectory"]
        lines.append(f"| {method} | " + " | ".join(_number(row.get(key)) for key, _ in TRAJECTORY_COLUMNS) + " |")
    shared = document[methods[0]]["trajectory"]
    lines.append("")
    lines.append("Same for every method (the estimate does not depend on the covariance): "
                 + ", ".join(f"{label} {_number(shared.get(key))}" for key, label in SHARED_TRAJECTORY) + ".")
    return "\n".join(lines)


def failures_table(document: Mapping) -> str | None:
    """The failed pairs (metrics.json's `failures`) and every method's D_M and coverage on
    the failed and the good pairs apart, or None when the document has no such block."""
    failures = document.get("failures")
    if not failures:
        return None
    head = (f"{failures['count']} of {failures['pairs']} pairs failed (error above {failures['threshold_m']:g} m "
            f"or {failures['threshold_deg']:g} deg)")
    head += f": scans {', '.join(str(i) for i in failures['indices'])}." if failures["count"] else "."
    lines = [head, "", "| method | failed D_M t | failed D_M r | failed cover95 | per-pair D_M median | "
             f"flagged (D_M <= {failures['flag_dm']:g}) | good D_M t | good D_M r | good cover95 |",
             "|---" * 9 + "|"]
    for method, entry in failures["methods"].items():
        bad, good = entry.get("failed") or {}, entry.get("good") or {}
        flagged = f"{entry['flagged']} of {failures['count']}" if "flagged" in entry else "-"
        lines.append(f"| {method} | {_number(bad.get('dm_t'))} | {_number(bad.get('dm_r'))} | "
                     f"{_number(bad.get('cover95'))} | {_number(entry.get('failed_dm_median'))} | {flagged} | "
                     f"{_number(good.get('dm_t'))} | {_number(good.get('dm_r'))} | {_number(good.get('cover95'))} |")
    return "\n".join(lines)


def summary_text(document: Mapping) -> str:
    """Both tables with one line on what the columns mean, for the terminal and report.md."""
    meta = document.get("meta", {})
    parts = [f"Replay of {meta.get('input', '?')}: {meta.get('pairs', '?')} pairs, init "
             f"{meta.get('init', '?')}, odometry covariance {meta.get('odometry_covariance_source', '?')}.",
             "",
             "Per registration (D_M 1 = calibrated, > 1 over-confident; cover95 ideal 0.95; constant-fit is "
             "fitted on these pairs themselves, the reference to beat):",
             "", pairs_table(document)]
    failures = failures_table(document)
    if failures:
        parts += ["", "Failed registrations, and each method on the failed and the good pairs apart (an EKF "
                      "needs to hear about a failed pair most):", "", failures]
    trajectory = trajectory_table(document)
    if trajectory:
        parts += ["", "Along the trajectory (4th-order compounding; NEES per dof over windows of 1, 10 and "
                      "50 scans, 1 = consistent):", "", trajectory]
    share = meta.get("epistemic_share")
    if share:
        parts += ["", "Epistemic share of the model's covariance (trace epistemic / trace total; the node "
                      "warns above epistemic_share_warn): translation median "
                      f"{_number(share['translation']['median'])}, p95 {_number(share['translation']['p95'])}, "
                      f"max {_number(share['translation']['max'])}; rotation median "
                      f"{_number(share['rotation']['median'])}, p95 {_number(share['rotation']['p95'])}, "
                      f"max {_number(share['rotation']['max'])}; {share['pairs_above_threshold']} of "
                      f"{meta.get('pairs', '?')} pairs above {_number(share['threshold'])}."]
    return "\n".join(parts)


def report_markdown(document: Mapping, images: Mapping[str, str]) -> str:
    """report.md: the tables and the images (names relative to the report's folder)."""
    meta = document.get("meta", {})
    lines = [f"# Replay report: {meta.get('input', '')}", "", summary_text(document), ""]
    captions = {"errors": "Registration error per degree of freedom with the +-3 sigma band of each method "
                          "(model: aleatoric and total shaded apart).",
                "trajectory": "Top view of the trajectory against the ground truth, 2-sigma position ellipses.",
                "nees": "NEES of each registration with the 95% chi-square(6) band.",
                "calibration": "Expected against observed coverage (calibrated: the diagonal)."}
    for key, name in images.items():
        lines += [f"## {key}", "", captions.get(key, ""), "", f"![{key}]({name})", ""]
    lines += ["## Run", "", "```", *(f"{key}: {value}" for key, value in meta.items()
                                     if key not in ("parameters",)), "```", ""]
    return "\n".join(lines)
