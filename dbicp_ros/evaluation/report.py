"""The evaluation table of `dbicp evaluate`: every covariance method over one data set,
scored with dbicp_ros.evaluation.metrics (one `evaluate` row per method), and the plain-text
tables it prints (`format_table`, `format_evaluation`).

Methods (covariances of xi = log(T_hat^-1 T_gt)^vee [rho; phi], right perturbation, frame
of the reading scan; metres and radians): hessian, censi, constant-fit, model,
model-aleatoric and model-mean-corrected. Columns are those of the replay tool's
metrics.json (METRIC_KEYS). `--by-source` scores each source alone; trajectories compound
the registrations of one guess index per source (4th order). Methods, columns and the
trajectory metrics: docs/architecture.md.
"""
from __future__ import annotations

import math

import numpy as np

from dbicp_ros import se3
from dbicp_ros.errors import ConfigError, InputError
from dbicp_ros.covariance.calibration import apply_std_scale
from dbicp_ros.evaluation.metrics import evaluate, fit_constant_covariance, trajectory_mahalanobis

ANALYTIC_METHODS = ("hessian", "censi", "constant-fit")
MODEL_METHODS = ("model", "model-aleatoric", "model-mean-corrected")
METHODS = ANALYTIC_METHODS + MODEL_METHODS
CONSTANT_FIT = "constant-fit"
# metrics.json column name -> key of dbicp_ros.evaluation.metrics.evaluate (the one mapping
# between the two vocabularies; "anees" is the key's own name).
METRIC_KEYS = {"nne_t": "nne_t", "nne_r": "nne_r", "dm_t": "dm_t", "dm_r": "dm_r", "dm_6": "dm_full",
               "cover95": "coverage95_full", "cover95_t": "coverage95_t", "cover95_r": "coverage95_r",
               "cover99": "coverage99_full", "nll": "nll", "anees": "anees", "n": "n"}
TABLE_COLUMNS = tuple((name, key) for name, key in METRIC_KEYS.items())
TRAJECTORY_COLUMNS = (("dm_t", "dm_t"), ("dm_r", "dm_r"), ("dm_6", "dm_full"),
                      ("final position error [m]", "final_position_error_m"), ("steps", "steps"))
COVARIANCE_PART_COLUMNS = (("aleatoric trace t [m^2]", "trace_aleatoric_t"),
                           ("epistemic trace t [m^2]", "trace_epistemic_t"),
                           ("epistemic share t", "epistemic_share_t"),
                           ("aleatoric trace r [rad^2]", "trace_aleatoric_r"),
                           ("epistemic trace r [rad^2]", "trace_epistemic_r"),
                           ("epistemic share r", "epistemic_share_r"))
SOURCE_COLUMNS = (("speed [m/s]", "speed_m_s"), ("rotation [deg/s]", "rotation_rate_deg_s"),
                  ("dm_t", "dm_t"), ("dm_r", "dm_r"), ("dm_6", "dm_full"), ("cover95", "coverage95_full"),
                  ("cover99", "coverage99_full"), ("nll", "nll"), ("n", "n"))
CONSTANT_FIT_NOTE = ("constant-fit: the best constant covariance fitted on the registrations of "
                     "each table itself (a reference, not a predictor)")


def method_estimates(arrays: dict, methods, prediction: dict | None = None) -> dict:
    """{method: (cov (n,6,6) or (6,6), mean (n,6) or None)} of the requested methods.

    arrays: data set fields (xi, cov_hessian, cov_censi); prediction: mc_predictions output
    (mean_xi, cov_aleatoric, cov_epistemic), needed by the model methods."""
    estimates = {}
    for method in methods:
        if method not in METHODS:
            raise ConfigError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
        if method in MODEL_METHODS and prediction is None:
            raise ConfigError(f"method {method!r} needs a model (--model)")
        if method == "hessian":
            estimates[method] = (arrays["cov_hessian"], None)
        elif method == "censi":
            estimates[method] = (arrays["cov_censi"], None)
        elif method == CONSTANT_FIT:
            estimates[method] = (fit_constant_covariance(arrays["xi"]), None)
        elif method == "model":
            estimates[method] = (prediction["cov_aleatoric"] + prediction["cov_epistemic"], None)
        elif method == "model-aleatoric":
            estimates[method] = (prediction["cov_aleatoric"], None)
        else:
            estimates[method] = (apply_std_scale(prediction["cov_aleatoric"] + prediction["cov_epistemic"],
                                                 prediction["mean_corrected_rescale"]), prediction["mean_xi"])
    return estimates


def _rows(cov, mean, rows):
    cov = cov if cov.ndim == 2 else cov[rows]
    return cov, (None if mean is None else mean[rows])


def evaluate_methods(xi: np.ndarray, estimates: dict, rows=None) -> dict:
    """{method: metrics.evaluate row} over all registrations or the index array `rows`.

    constant-fit is fitted again on the selected registrations (each subset gets its own
    best constant); with fewer than 6 of them it cannot be fitted and its row is left out."""
    select = np.arange(len(xi)) if rows is None else np.asarray(rows)
    table = {}
    for method, (cov, mean) in estimates.items():
        if method == CONSTANT_FIT:
            if select.size < 6:
                continue
            cov = fit_constant_covariance(xi[select])
        cov_rows, mean_rows = _rows(cov, mean, select)
        table[method] = evaluate(xi[select], cov_rows, mean=mean_rows)
    return table


def environment_rows(environment: np.ndarray) -> dict:
    """{label: row indices} of every environment label, in sorted label order."""
    return {str(label): np.flatnonzero(environment == label) for label in sorted(set(environment.tolist()))}


def source_motion(T_gt: np.ndarray, dt: np.ndarray) -> dict:
    """The median speed (m/s, |translation| of T_gt over dt) and rotation rate (deg/s, the
    angle of T_gt over dt) of true relative motions T_gt (n, 4, 4) spanning dt (n,) seconds
    each; None where no pair spans a positive time."""
    dt = np.asarray(dt, dtype=float)
    moving = np.isfinite(dt) & (dt > 0.0)
    if not moving.any():
        return {"speed_m_s": None, "rotation_rate_deg_s": None}
    T_gt, dt = np.asarray(T_gt)[moving], dt[moving]
    angle = np.linalg.norm(se3.log(T_gt)[:, 3:], axis=1)
    return {"speed_m_s": float(np.median(np.linalg.norm(T_gt[:, :3, 3], axis=1) / dt)),
            "rotation_rate_deg_s": float(np.degrees(np.median(angle / dt)))}


def evaluate_sources(arrays: dict, estimates: dict, names: dict) -> list[dict]:
    """One entry per source (sequence) that has registrations, in source order:
    source_index, name (names[index], else "source INDEX"), environment, n, its true motion
    (source_motion: speed_m_s, rotation_rate_deg_s) and methods {method: metrics.evaluate
    row} (constant-fit fitted on the source's registrations alone). arrays: xi,
    environment, source_index, T_gt, stamp_reference, stamp_reading."""
    entries = []
    for index in sorted(set(arrays["source_index"].tolist())):
        rows = np.flatnonzero(arrays["source_index"] == index)
        dt = arrays["stamp_reading"][rows] - arrays["stamp_reference"][rows]
        entries.append({"source_index": int(index), "name": names.get(int(index), f"source {index}"),
                        "environment": str(arrays["environment"][rows[0]]), "n": int(rows.size),
                        **source_motion(arrays["T_gt"][rows], dt),
                        "methods": evaluate_methods(arrays["xi"], estimates, rows)})
    return entries


def trajectory_chains(source_index: np.ndarray, pair_index: np.ndarray, guess_index: np.ndarray,
                      guess: int = 0, stride: int = 1) -> list[np.ndarray]:
    """Row indices of each chain of consecutive pairs (one source, guess index `guess`,
    pairs in order; a missing pair starts a new chain). Chains shorter than 2 are dropped.
    With a data set's pair stride s (pairs (i, i+s)), a chain links pairs i, i+s, i+2s, ...:
    one chain per residue of i modulo s."""
    chains = []
    for source in sorted(set(source_index.tolist())):
        for residue in range(int(stride)):
            rows = np.flatnonzero((source_index == source) & (guess_index == guess)
                                  & (pair_index % int(stride) == residue))
            rows = rows[np.argsort(pair_index[rows], kind="stable")]
            if rows.size == 0:
                continue
            breaks = np.flatnonzero(np.diff(pair_index[rows]) != int(stride)) + 1
            chains.extend(chain for chain in np.split(rows, breaks) if chain.size >= 2)
    return chains


def _final_position_error(T_hats: np.ndarray, T_gts: np.ndarray) -> float:
    T_hat_total, T_gt_total = np.eye(4), np.eye(4)
    for T_hat, T_gt in zip(T_hats, T_gts):
        T_hat_total = T_hat_total @ T_hat
        T_gt_total = T_gt_total @ T_gt
    return float(np.linalg.norm(T_hat_total[:3, 3] - T_gt_total[:3, 3]))


def evaluate_trajectories(arrays: dict, estimates: dict, guess: int = 0, stride: int = 1) -> dict:
    """Trajectory D_M per chain and pooled (see the module docstring). For a method with a
    mean (model-mean-corrected) each T_hat is first corrected to T_hat exp(mean_xi).

    Returns {"guess_index", "final_position_error_m" (mean over chains, metres, of the
    composed T_hat), "chains": [{source_index, environment, first_pair, steps,
    final_position_error_m, methods: {method: {dm_t, dm_r, dm_full, dm_t_last, dm_r_last,
    dm_full_last[, final_position_error_m]}}}], "pooled": {method: {dm_t, dm_r, dm_full,
    steps[, final_position_error_m]}}}; a method's own final_position_error_m is there only
    for a method with a mean (the others keep T_hat, so theirs is the chain's)."""
    chains = trajectory_chains(arrays["source_index"], arrays["pair_index"], arrays["guess_index"], guess,
                               stride)
    if not chains:
        raise InputError(f"no chain of two or more consecutive pairs with guess index {guess}")
    out_chains = []
    pooled: dict[str, dict[str, list]] = {m: {"t": [], "r": [], "full": [], "final": []} for m in estimates}
    shared_final = []
    for rows in chains:
        T_gts = arrays["T_gt"][rows]
        chain_final = _final_position_error(arrays["T_hat"][rows], T_gts)
        shared_final.append(chain_final)
        entry = {"source_index": int(arrays["source_index"][rows[0]]),
                 "environment": str(arrays["environment"][rows[0]]),
                 "first_pair": int(arrays["pair_index"][rows[0]]), "steps": int(rows.size),
                 "final_position_error_m": chain_final, "methods": {}}
        for method, (cov, mean) in estimates.items():
            T_hats = arrays["T_hat"][rows]
            if mean is not None:
                T_hats = T_hats @ se3.exp(mean[rows])
            covs = [cov] * rows.size if cov.ndim == 2 else list(cov[rows])
            result = trajectory_mahalanobis(list(T_hats), covs, list(T_gts))
            entry["methods"][method] = {
                "dm_t": _rms(result["translation"]), "dm_r": _rms(result["rotation"]),
                "dm_full": _rms(result["full"]), "dm_t_last": float(result["translation"][-1]),
                "dm_r_last": float(result["rotation"][-1]), "dm_full_last": float(result["full"][-1])}
            if mean is not None:
                final_error = _final_position_error(T_hats, T_gts)
                entry["methods"][method]["final_position_error_m"] = final_error
                pooled[method]["final"].append(final_error)
            pooled[method]["t"].append(result["translation"])
            pooled[method]["r"].append(result["rotation"])
            pooled[method]["full"].append(result["full"])
        out_chains.append(entry)
    summary = {}
    for method, p in pooled.items():
        summary[method] = {"dm_t": _rms(np.concatenate(p["t"])), "dm_r": _rms(np.concatenate(p["r"])),
                           "dm_full": _rms(np.concatenate(p["full"])),
                           "steps": int(sum(len(x) for x in p["t"]))}
        if p["final"]:
            summary[method]["final_position_error_m"] = float(np.mean(p["final"]))
    return {"guess_index": int(guess), "final_position_error_m": float(np.mean(shared_final)),
            "chains": out_chains, "pooled": summary}


def epistemic_ratio(parts: dict, environment: str) -> dict:
    """The paper's Fig. 3 check: the mean epistemic trace on `environment` (one the model
    never trained on) over the mean of the other environments' mean epistemic traces, for
    translation and rotation; > 1 when the epistemic part grows out of distribution.

    parts: {label: training.predict.covariance_parts_summary}, with "all" ignored.
    ConfigError when `environment` is missing or there is no other environment."""
    labels = [label for label in parts if label != "all"]
    if environment not in labels:
        raise ConfigError(f"environment {environment!r} is not in the data set (labels: {', '.join(labels)})")
    others = [label for label in labels if label != environment]
    if not others:
        raise ConfigError(f"the data set holds no environment besides {environment!r} to compare with")
    out = {"environment": environment, "reference_environments": others}
    for name, key in (("translation", "trace_epistemic_t"), ("rotation", "trace_epistemic_r")):
        out[name] = float(parts[environment][key] / np.mean([parts[label][key] for label in others]))
    return out


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def format_table(rows: dict, columns=TABLE_COLUMNS, title: str | None = None,
                 row_label: str = "method") -> str:
    """A plain-text table: one line per entry of `rows`, the given (header, key) columns."""
    name_width = max([len(row_label)] + [len(name) for name in rows])
    widths = [max(11, len(label)) + 1 for label, _ in columns]
    header = row_label.ljust(name_width) + "".join(f"{label:>{w}}" for (label, _), w in zip(columns, widths))
    lines = ([title] if title else []) + [header, "-" * len(header)]
    for name, row in rows.items():
        cells = []
        for (_, key), width in zip(columns, widths):
            value = row.get(key)
            if value is None:
                cells.append(f"{'-':>{width}}")
            elif isinstance(value, (int, np.integer)):
                cells.append(f"{int(value):>{width}d}")
            elif not math.isfinite(value) or abs(value) >= 1e4 or (value != 0 and abs(value) < 1e-3):
                cells.append(f"{value:>{width}.3g}")
            else:
                cells.append(f"{value:>{width}.3f}")
        lines.append(name.ljust(name_width) + "".join(cells))
    return "\n".join(lines)


def format_evaluation(result: dict) -> str:
    """The printed text of `dbicp evaluate` from the result of
    dbicp_ros.training.dataset_evaluation.evaluate_dataset: the method table, one table
    per environment (each with its own constant-fit), the model's covariance parts, the
    epistemic ratio, the tables by source and the trajectory tables, with the note on
    constant-fit."""
    heading = f"{result['data']}: {result['num_registrations']} registrations"
    total = result["num_registrations"] + result["num_left_out"]
    if result["max_rotation_error_deg"] is not None:
        heading += (f" ({result['num_left_out']} of {total} left out: true rotation error above "
                    f"{result['max_rotation_error_deg']:g} deg)")
    lines = [heading, format_table(result["methods"])]
    if CONSTANT_FIT in result["methods"]:
        lines.append(CONSTANT_FIT_NOTE)
    environments = result["by_environment"]
    if len(environments) > 1:
        for label, rows in environments.items():
            title = f"environment {label}"
            if CONSTANT_FIT in result["methods"] and CONSTANT_FIT not in rows:
                title += " (constant-fit left out: fewer than 6 registrations to fit it on)"
            lines += ["", format_table(rows, title=title)]
    model = result.get("model")
    if model is not None:
        lines += ["", format_table(model["covariance_parts"], COVARIANCE_PART_COLUMNS, row_label="environment",
                                   title=f"model covariance parts (mean traces, N = {model['mc_samples']} "
                                         "MC-dropout samples)")]
        ratio = model.get("epistemic_ratio")
        if ratio is not None:
            lines += ["", f"epistemic ratio, {ratio['environment']} over the mean of "
                          f"{', '.join(ratio['reference_environments'])}: translation "
                          f"{ratio['translation']:.3g}, rotation {ratio['rotation']:.3g}"]
    if "by_source" in result:
        for method in result["methods"]:
            per_source = {f"{entry['source_index']} {entry['name']}": {**entry, **entry["methods"][method]}
                          for entry in result["by_source"] if method in entry["methods"]}
            lines += ["", format_table(per_source, SOURCE_COLUMNS, row_label="source",
                                       title=f"{method} by source (speed and rotation: medians of the "
                                             "true motion between the two scans)")]
    trajectories = result.get("trajectories")
    if trajectories is not None:
        chains = trajectories["chains"]
        lines += ["", format_table(trajectories["pooled"], TRAJECTORY_COLUMNS,
                                   title=f"trajectories (guess {trajectories['guess_index']}, {len(chains)} "
                                         "chains; D_M: RMS over steps; final position error: only where "
                                         "a method moves the poses)"),
                  f"final position error of the composed registrations (every method without a "
                  f"mean), mean over chains: {trajectories['final_position_error_m']:.3f} m"]
        methods = list(trajectories["pooled"])
        per_chain = {f"source {c['source_index']} {c['environment']} pairs {c['first_pair']}-"
                     f"{c['first_pair'] + c['steps'] - 1}":
                     {"steps": c["steps"], "final_position_error_m": c["final_position_error_m"],
                      **{m: v["dm_full"] for m, v in c["methods"].items()}}
                     for c in chains}
        columns = [("steps", "steps"), ("final position error [m]", "final_position_error_m")]
        lines += ["", format_table(per_chain, columns + [(m, m) for m in methods],
                                   title="trajectory dm_6 per chain", row_label="chain")]
    return "\n".join(lines)
