"""Probe: a calibration factor that grows with the rotation of T_hat, fitted on val.

cov' = D cov D with D = diag(s_t I3, s_r I3), s_t = exp(a_t + b_t theta),
s_r = exp(a_r + b_r theta), theta = the rotation angle of T_hat in degrees (the motion
between the two scans), on top of the shipped calibration. Fitted by maximum likelihood on
the validation set's predictions only; every other set only evaluates.
usage (repository root; the sets as scripts/build_training_data_v2*.sh and
scripts/evaluate_real_v2.sh build them; the model runs as the file's module, N = 20, seed 0,
as `dbicp evaluate` does by default):
    PYTHONPATH=. .venv/bin/python docs/results/v2/experiments/forest_worlds/motion/motion_calibration_probe.py \
        OUT.json data_v2/val data_v2/test data_v2/test_worlds data_v2/heldout data_v2/test2 \
        data_v2/real/nuscenes data_v2/real/livox
"""
import json
import os
import sys

import numpy as np
from scipy.optimize import minimize
from dbicp_ros import se3
from dbicp_ros.dataset import load_dataset
from dbicp_ros.evaluation import metrics
from dbicp_ros.training.dataset_evaluation import load_evaluation_network
from dbicp_ros.training.predict import mc_predictions

CACHE = os.environ.get("PREDICTIONS_CACHE", "data_v2/predictions_cache")  # N = 20 predictions, reused
os.makedirs(CACHE, exist_ok=True)
net = None


def predictions(data_dir):
    global net
    path = f"{CACHE}/{data_dir.strip('/').replace('/', '_')}.npz"
    a = load_dataset(data_dir).arrays(["xi", "T_hat", "reading_points", "reference_points", "environment",
                                       "source_index", "T_gt", "stamp_reference", "stamp_reading"])
    if not os.path.exists(path):
        if net is None:
            net = load_evaluation_network("models/v2.pt", None, "cpu", "file", 20)
        p = mc_predictions(net.model, a["reading_points"], a["reference_points"], a["T_hat"], 20, seed=0)
        np.savez(path, cov=p["cov_aleatoric"] + p["cov_epistemic"])
    cov = np.load(path)["cov"]
    theta = np.degrees(np.linalg.norm(se3.log(a["T_hat"])[:, 3:], axis=1))
    T = a["T_gt"]; dt = a["stamp_reading"] - a["stamp_reference"]
    rate = np.degrees(np.linalg.norm(se3.log(T)[:, 3:], axis=1)) / dt
    return a["xi"], cov, theta, a["environment"], rate


def scaled(cov, theta, params):
    a_t, b_t, a_r, b_r = params
    s = np.ones((len(theta), 6))
    s[:, :3] = np.exp(a_t + b_t * theta)[:, None]
    s[:, 3:] = np.exp(a_r + b_r * theta)[:, None]
    return cov * s[:, :, None] * s[:, None, :]


def nll(params, xi, cov, theta):
    return metrics.gaussian_nll(xi, scaled(cov, theta, params))


out, val_dir, sets = sys.argv[1], sys.argv[2], sys.argv[3:]
xi, cov, theta, env, rate = predictions(val_dir)
fit = minimize(nll, np.zeros(4), args=(xi, cov, theta), method="Nelder-Mead", options={"xatol": 1e-5, "fatol": 1e-7, "maxiter": 4000})
params = fit.x.tolist()
const = minimize(lambda p: nll([p[0], 0.0, p[1], 0.0], xi, cov, theta), np.zeros(2), method="Nelder-Mead").x
print("fit on val:", dict(a_t=params[0], b_t=params[1], a_r=params[2], b_r=params[3]), "val NLL", fit.fun,
      "constant refit", const.tolist(), "theta deg median/max %.2f/%.2f" % (np.median(theta), theta.max()))
result = {"fit": {"a_t": params[0], "b_t_per_deg": params[1], "a_r": params[2], "b_r_per_deg": params[3],
                  "val_nll": fit.fun, "val": val_dir}, "sets": {}}


def row(x, c):
    e = metrics.evaluate(x, c)
    return {k: e[k] for k in ("dm_t", "dm_r", "coverage95_full", "coverage99_full", "nll", "n")}


for d in [val_dir] + sets:
    x, c, th, env, rate = predictions(d)
    c2 = scaled(c, th, params)
    entry = {"shipped": row(x, c), "motion": row(x, c2), "theta_deg_median": float(np.median(th)),
             "factor_t_median": float(np.median(np.exp(params[0] + params[1] * th))),
             "factor_t_max": float(np.max(np.exp(params[0] + params[1] * th)))}
    if "test_worlds" in d:
        for name, k in (("rate<60", rate < 60), ("rate>=60", rate >= 60)):
            entry[name] = {"shipped": row(x[k], c[k]), "motion": row(x[k], c2[k])}
    result["sets"][d] = entry
    s, m = entry["shipped"], entry["motion"]
    print(f"{d}: shipped D_M {s['dm_t']:.2f}/{s['dm_r']:.2f} cov95 {s['coverage95_full']:.3f} NLL {s['nll']:.2f} | "
          f"motion D_M {m['dm_t']:.2f}/{m['dm_r']:.2f} cov95 {m['coverage95_full']:.3f} NLL {m['nll']:.2f} | "
          f"theta median {entry['theta_deg_median']:.2f} factor_t median {entry['factor_t_median']:.2f} max {entry['factor_t_max']:.2f}")
json.dump(result, open(out, "w"), indent=1)
