"""`dbicp fit-outcome`: the failure model fitted on replay folders (their per_pair.csv; the
failure covariance's factors on the failed pairs and the prior's spread of pairs.npz), the
parameters printed as node parameter YAML that load_settings reads back."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import yaml

from dbicp_ros import cli
from dbicp_ros.commands.exit_codes import EXIT_FAILURE, EXIT_OK
from dbicp_ros.replay.outcome_fit import auroc
from dbicp_ros.settings import load_settings

COLUMNS = ["index", "xi_x", "xi_y", "xi_z", "xi_roll", "xi_pitch", "xi_yaw", "fitness_ratio", "rmse_ratio",
           "disagreement_m"]


FLOOR = [0.1, 0.1, 0.05, 0.01, 0.01, 0.02]


def replay_folder(path, rng, n=300, failures=True, spread_factors=None):
    """A replay folder whose failed pairs fit worse than the recent ones (lower fitness).
    With `spread_factors` (k_t, k_r) it also holds pairs.npz with the prior's spread per pair,
    and a failed pair's error is drawn from the failure covariance of those factors."""
    path.mkdir()
    parameters = {"icp.max_correspondence_distance": 1.0, "outcome.failure_floor_std": FLOOR}
    (path / "metrics.json").write_text(json.dumps({"meta": {"parameters": parameters}}))
    errors, spreads = [], []
    with (path / "per_pair.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(COLUMNS)
        for k in range(n):
            failed = failures and rng.random() < 0.1
            spread = rng.uniform(0.5, 2.0, 6) * np.array([0.04] * 3 + [1e-3] * 3)
            xi = rng.normal(size=6) * [0.02, 0.02, 0.01, 0.002, 0.002, 0.002]
            if failed and spread_factors is None:
                xi = xi + 0.8
            elif failed:
                k = np.array([spread_factors[0]] * 3 + [spread_factors[1]] * 3)
                xi = rng.normal(size=6) * np.sqrt(k ** 2 * spread + np.square(FLOOR)) + [0.4, 0, 0, 0, 0, 0]
            fitness_ratio = rng.normal(0.75 if failed else 1.0, 0.05)
            writer.writerow([k, *xi, fitness_ratio, rng.normal(1.0, 0.1), 0.0])
            errors.append(xi)
            spreads.append(spread)
    if spread_factors is not None:
        np.savez(path / "pairs.npz", xi=np.array(errors), prior_spread=np.array(spreads))
    return path


def test_fit_outcome_prints_parameters_that_load_and_separate_the_failures(tmp_path, capsys):
    rng = np.random.default_rng(0)
    folders = [replay_folder(tmp_path / name, rng) for name in ("a", "b")]
    assert cli.main(["fit-outcome", *map(str, folders)]) == EXIT_OK
    captured = capsys.readouterr()
    fit = json.loads(captured.err)
    assert fit["pairs"] == 600 and 30 < fit["failed"] < 90 and fit["auroc"] > 0.95
    assert fit["parameters"]["outcome.weights"][0] < 0  # a lower fitness ratio: more likely failed
    parameters = tmp_path / "outcome.yaml"
    parameters.write_text(captured.out)
    settings = load_settings(parameters)
    assert settings.outcome.bias == fit["parameters"]["outcome.bias"]
    assert list(settings.outcome.weights) == fit["parameters"]["outcome.weights"]
    assert yaml.safe_load(captured.out)["/**"]["ros__parameters"]["outcome"]["bias"] == settings.outcome.bias


def test_fit_outcome_fits_the_failure_covariance_factors_where_replays_hold_the_spread(tmp_path, capsys):
    rng = np.random.default_rng(2)
    folders = [replay_folder(tmp_path / name, rng, n=1500, spread_factors=(4.0, 0.6)) for name in ("a", "b")]
    without = replay_folder(tmp_path / "c", rng)  # no pairs.npz: read for the logistic model only
    assert cli.main(["fit-outcome", *map(str, folders), str(without)]) == EXIT_OK
    captured = capsys.readouterr()
    fit = json.loads(captured.err)
    k_t, k_r = fit["parameters"]["outcome.prior_spread_factor"]
    failed = fit["failure_spread_fit"]["pairs"]
    assert 200 < failed < 400 and failed < fit["failed"]
    # the 0.4 m offset that makes every drawn pair a failure adds to k_t (4.0 alone)
    assert 4.0 < k_t < 5.0 and k_r == pytest.approx(0.6, rel=0.15)
    parameters = tmp_path / "outcome.yaml"
    parameters.write_text(captured.out)
    assert list(load_settings(parameters).outcome.prior_spread_factor) == [k_t, k_r]
    assert cli.main(["fit-outcome", str(without)]) == EXIT_OK
    fit = json.loads(capsys.readouterr().err)
    assert "outcome.prior_spread_factor" not in fit["parameters"] and fit["failure_spread_fit"]["pairs"] == 0


def test_fit_outcome_refuses_folders_it_cannot_fit_on(tmp_path, capsys):
    rng = np.random.default_rng(1)
    good_only = replay_folder(tmp_path / "good", rng, failures=False)
    assert cli.main(["fit-outcome", str(good_only)]) == EXIT_FAILURE
    assert "fitting needs failed and good pairs" in capsys.readouterr().err
    assert cli.main(["fit-outcome", str(tmp_path / "missing")]) == EXIT_FAILURE
    err = capsys.readouterr().err
    assert "not a replay folder" in err and "Traceback" not in err
    old = replay_folder(tmp_path / "old", rng, spread_factors=(2.0, 2.0))
    with np.load(old / "pairs.npz") as arrays:  # a full 6 x 6 spread per pair, as no replay writes it
        np.savez(old / "pairs.npz", xi=arrays["xi"], prior_spread=np.zeros((len(arrays["xi"]), 6, 6)))
    assert cli.main(["fit-outcome", str(old)]) == EXIT_FAILURE
    err = capsys.readouterr().err
    assert "prior_spread has shape" in err and "Traceback" not in err


def test_auroc():
    assert auroc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([False, False, True, True])) == 0.75
    assert auroc(np.array([1.0, 2.0]), np.array([True, True])) is None
