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

import re
from pathlib import Path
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


CALIBRATED_DM = (0.8, 1.25)  # D_M inside this range: the covariance is about right


def _confidence(dm) -> str:
    """A part's verdict from its D_M: "calibrated", "2.3 x under-confident" (D_M < 0.8: the
    standard deviations 1/D_M too large), "1.8 x over-confident" (D_M > 1.25)."""
    if dm is None:
        return "not scored"
    if dm <= 0.0:
        return "under-confident (every error 0)"
    if CALIBRATED_DM[0] <= dm <= CALIBRATED_DM[1]:
        return "calibrated"
    return f"{1.0 / dm:.1f} x under-confident" if dm < 1.0 else f"{dm:.1f} x over-confident"


def verdict_lines(document: Mapping) -> list[str]:
    """One line per method saying how honest its covariance is on these pairs, computed
    from its D_M in translation and rotation and its 95% coverage; a document without
    ground truth gives one line saying so."""
    meta = document.get("meta", {})
    methods = method_names(document)
    if meta.get("ground_truth") is False or not methods:
        return [f"No ground truth: the odometry ran on {meta.get('scans', '?')} scans ({meta.get('pairs', '?')} "
                f"pairs, {_number(meta.get('path_m'))} m), written as estimate.tum and odometry.mcap; scoring the "
                "covariances needs ground truth (--gt-file, or a pose topic with --gt-topic)."]
    lines = []
    for method in methods:
        row = document[method]
        t, r = _confidence(row.get("dm_t")), _confidence(row.get("dm_r"))
        verdict = f"{t} in translation and rotation" if t == r else f"{t} in translation, {r} in rotation"
        cover = row.get("cover95")
        fitted = " (fitted on these pairs: the reference to beat)" if method == "constant-fit" else ""
        inside = f", {100 * cover:.0f} % of the errors inside the 95 % ellipsoid" if cover is not None else ""
        lines.append(f"- **{method}**{fitted}: {verdict} "
                     f"(D_M {_number(row.get('dm_t'))} / {_number(row.get('dm_r'))}{inside})")
    return lines


def summary_text(document: Mapping) -> str:
    """Both tables with one line on what the columns mean, for the terminal and report.md."""
    meta = document.get("meta", {})
    name = Path(str(meta.get("input", "?"))).name
    if meta.get("ground_truth") is False:
        return "\n".join([f"Replay of {name}: {meta.get('pairs', '?')} pairs, odometry covariance "
                          f"{meta.get('odometry_covariance_source', '?')}.", "", *verdict_lines(document)])
    parts = [f"Replay of {name}: {meta.get('pairs', '?')} pairs, init "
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


def report_markdown(document: Mapping, images: Mapping[str, str], recording: str | None = None) -> str:
    """report.md: the verdict per method, the tables and the images (names relative to the
    report's folder), and the run's settings; no absolute path (files by their names)."""
    meta = document.get("meta", {})
    recording = recording or Path(str(meta.get("input", ""))).name
    lines = [f"# Replay report: {recording}", "", *verdict_lines(document), "", summary_text(document), ""]
    captions = {"errors": "Registration error per degree of freedom with the +-3 sigma band of each method "
                          "(model: aleatoric and total shaded apart).",
                "trajectory": "Top view of the trajectory (against the ground truth, where there is one), 2-sigma "
                              "position ellipses.",
                "nees": "NEES of each registration with the 95% chi-square(6) band.",
                "calibration": "Expected against observed coverage (calibrated: the diagonal)."}
    for key, name in images.items():
        lines += [f"## {key}", "", captions.get(key, ""), "", f"![{key}]({name})", ""]
    lines += ["## Run", "", *_run_lines(meta), ""]
    return "\n".join(lines)


def _without_paths(text) -> str:
    """`text` with every absolute path replaced by its last component."""
    return re.sub(r"(?<![\w.])/(?:[^\s/,;()'\"]+/)*([^\s/,;()'\"]+)", r"\1", str(text))


def _run_lines(meta: Mapping) -> list[str]:
    """The Run section: what was replayed and how, one item per line."""
    model = meta.get("model") or {}
    identity = meta.get("input_identity") or {}
    scan_range = meta.get("scan_range") or {}
    items = [("input", f"{Path(str(meta.get('input', ''))).name} (sha256 {identity.get('sha256') or '-'}, "
                       f"{identity.get('size_bytes', '-')} bytes)"),
             ("scans", f"{meta.get('scans', '-')} (start {scan_range.get('start', 0)}, end "
                       f"{scan_range.get('end') if scan_range.get('end') is not None else 'last'}, stride "
                       f"{scan_range.get('stride', 1)}), {meta.get('pairs', '-')} pairs"),
             ("dropped", ", ".join(f"{k} {v}" for k, v in (meta.get("dropped") or {}).items() if v) or "none"),
             ("init", meta.get("init")),
             ("odometry covariance", f"{meta.get('odometry_covariance_source')} "
                                     f"({_without_paths(meta.get('odometry_covariance_reason', ''))})"),
             ("methods", ", ".join(meta.get("methods") or [])),
             ("model", "none" if not model else
              f"{Path(str(model.get('path', ''))).name} (config {model.get('config')}, sha256 {model.get('sha256')}, "
              f"{model.get('mc_samples')} MC-dropout samples, calibration for {model.get('calibration', 'raw')} sweeps "
              f"{model.get('calibration_std_scale')})"),
             ("parameter files", ", ".join(Path(str(path)).name for path in meta.get("params_files") or [])
              or "none (defaults)"),
             ("interrupted", "yes: the scans replayed so far" if meta.get("interrupted") else "no"),
             ("dbicp_ros", f"{meta.get('package_version')}, {meta.get('run_time_s')} s, {meta.get('created_utc')}")]
    return [f"- {key}: {value}" for key, value in items]
