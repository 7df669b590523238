"""`dbicp fit-outcome`: the failure model fitted on replay folders (their per_pair.csv), the
parameters printed as node parameter YAML that load_settings reads back."""
from __future__ import annotations

import csv
import json

import numpy as np
import yaml

from dbicp_ros import cli
from dbicp_ros.commands.exit_codes import EXIT_FAILURE, EXIT_OK
from dbicp_ros.replay.outcome_fit import auroc
from dbicp_ros.settings import load_settings

COLUMNS = ["index", "xi_x", "xi_y", "xi_z", "xi_roll", "xi_pitch", "xi_yaw", "fitness_ratio", "rmse_ratio",
           "disagreement_m"]


def replay_folder(path, rng, n=300, failures=True):
    """A replay folder whose failed pairs fit worse than the recent ones (lower fitness)."""
    path.mkdir()
    (path / "metrics.json").write_text(json.dumps({"meta": {"parameters": {"icp.max_correspondence_distance": 1.0}}}))
    with (path / "per_pair.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(COLUMNS)
        for k in range(n):
            failed = failures and rng.random() < 0.1
            xi = rng.normal(size=6) * [0.02, 0.02, 0.01, 0.002, 0.002, 0.002] + (0.8 if failed else 0.0)
            fitness_ratio = rng.normal(0.75 if failed else 1.0, 0.05)
            writer.writerow([k, *xi, fitness_ratio, rng.normal(1.0, 0.1), 0.0])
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


def test_fit_outcome_refuses_folders_it_cannot_fit_on(tmp_path, capsys):
    rng = np.random.default_rng(1)
    good_only = replay_folder(tmp_path / "good", rng, failures=False)
    assert cli.main(["fit-outcome", str(good_only)]) == EXIT_FAILURE
    assert "fitting needs failed and good pairs" in capsys.readouterr().err
    assert cli.main(["fit-outcome", str(tmp_path / "missing")]) == EXIT_FAILURE
    err = capsys.readouterr().err
    assert "not a replay folder" in err and "Traceback" not in err


def test_auroc():
    assert auroc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([False, False, True, True])) == 0.75
    assert auroc(np.array([1.0, 2.0]), np.array([True, True])) is None
