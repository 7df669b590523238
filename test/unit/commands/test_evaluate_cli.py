"""`dbicp evaluate` and the library behind it (training.dataset_evaluation.evaluate_dataset,
evaluation.report): the table of every method, its JSON against evaluation.metrics computed
directly (the model rows through the model package's mc_dropout_predict), per-environment
rows with their own constant-fit, trajectories, the ICP-settings check and the exit codes
of bad arguments, bad models and unreadable data."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dbicp_ros.files import jsonable
from dbicp_ros import cli
from dbicp_ros.dataset import BuildSettings, SimulatedSource, build_dataset, load_dataset, make_strategy
from dbicp_ros.errors import ConfigError, InputError, ModelError
from dbicp_ros.evaluation import report
from dbicp_ros.training.dataset_evaluation import evaluate_dataset
from dbicp_ros.evaluation.metrics import evaluate, fit_constant_covariance, trajectory_mahalanobis
from dbicp_ros.model import build_model, export_model, load_model, mc_dropout_predict
from dbicp_ros.registration import ICPConfig

import tiny_network

pytestmark = [pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning"),
              pytest.mark.usefixtures("one_torch_thread")]

TINY = tiny_network.TINY
ICP = ICPConfig(num_samples=256)
MC = 3
ALL_METHODS = ("hessian", "censi", "constant-fit", "model", "model-aleatoric", "model-mean-corrected")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A two-environment data set, a tiny model exported with its ICP settings, and one
    exported with other ICP settings."""
    root = tmp_path_factory.mktemp("evaluate")
    settings = BuildSettings(
        icp_config=ICP, strategy=make_strategy("constant-velocity"), guesses=2, pairs_per_shard=3, seed=5,
        sources=(SimulatedSource(world="street", sensor="vlp16", num_scans=6, seed=3),
                 SimulatedSource(world="corridor", sensor="vlp16", num_scans=6, seed=4)))
    build_dataset(root / "data", settings, progress=False)
    torch.manual_seed(0)
    model = build_model(TINY)
    export_model(model, root / "models" / "tiny.pt", icp_config=ICP.to_dict(),
                 manifest_path=root / "models" / "manifest.json")
    export_model(model, root / "other" / "tiny.pt", icp_config=ICPConfig(num_samples=512).to_dict(),
                 manifest_path=root / "other" / "manifest.json")
    return {"root": root, "data": root / "data", "model": root / "models" / "tiny.pt",
            "other": root / "other" / "tiny.pt"}


def run_evaluate(files, *extra: str, json_name: str = "out.json"):
    out = files["root"] / json_name
    code = cli.main(["evaluate", "--data", str(files["data"]), "--threads", "1", "--no-progress",
                     "--json", str(out), *extra])
    return code, (json.loads(out.read_text()) if code == 0 else None)


def assert_row(actual: dict, expected: dict) -> None:
    assert actual.keys() == expected.keys()
    for key, value in expected.items():
        assert actual[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key


@pytest.fixture(scope="module")
def direct(files):
    """The model's prediction of every pair with the model package's mc_dropout_predict
    (pair i, seed i) and the data set arrays."""
    arrays = load_dataset(files["data"]).arrays()
    module, _ = load_model(files["model"])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    predictions = [mc_dropout_predict(module, arrays["reading_points"][i], arrays["reference_points"][i],
                                      arrays["T_hat"][i], num_samples=MC, seed=i) for i in range(len(arrays["xi"]))]
    torch.set_num_threads(threads)
    arrays["mean_xi"] = np.stack([p.mean_xi for p in predictions])
    arrays["cov_total"] = np.stack([p.cov_total for p in predictions])
    arrays["cov_aleatoric"] = np.stack([p.cov_aleatoric for p in predictions])
    arrays["cov_epistemic"] = np.stack([p.cov_epistemic for p in predictions])
    return arrays


def test_table_has_every_method_and_json_matches_metrics(files, direct, capsys):
    code, result = run_evaluate(files, "--model", str(files["model"]), "--mc-samples", str(MC),
                                "--mean-corrected")
    assert code == 0
    text = capsys.readouterr().out
    for method in ALL_METHODS:
        assert any(line.startswith(method + " ") for line in text.splitlines()), method
    header = text.splitlines()[1].split()
    assert header == ["method", "nne_t", "nne_r", "dm_t", "dm_r", "dm_6", "cover95", "cover95_t",
                      "cover95_r", "cover99", "nll", "anees", "n"]
    assert "constant-fit: the best constant covariance fitted on the registrations" in text
    for plain in ("aleatoric trace t [m^2]", "epistemic trace r [rad^2]", "epistemic share r"):
        assert plain in text
    xi = direct["xi"]
    constant = fit_constant_covariance(xi)
    expected = {
        "hessian": evaluate(xi, direct["cov_hessian"]),
        "censi": evaluate(xi, direct["cov_censi"]),
        "constant-fit": evaluate(xi, constant),
        "model": evaluate(xi, direct["cov_total"]),
        "model-aleatoric": evaluate(xi, direct["cov_aleatoric"]),
        "model-mean-corrected": evaluate(xi, direct["cov_total"], mean=direct["mean_xi"]),
    }
    assert list(result["methods"]) == list(ALL_METHODS)
    for method, row in expected.items():
        assert_row(result["methods"][method], row)
    assert set(result["by_environment"]) == {"corridor", "street"}
    for label, table in result["by_environment"].items():
        rows = direct["environment"] == label
        assert_row(table["hessian"], evaluate(xi[rows], direct["cov_hessian"][rows]))
        # Each environment gets its own best constant, fitted on its registrations alone.
        assert_row(table["constant-fit"], evaluate(xi[rows], fit_constant_covariance(xi[rows])))
        assert table["constant-fit"]["nll"] <= evaluate(xi[rows], constant)["nll"] + 1e-12
        assert_row(table["model-mean-corrected"],
                   evaluate(xi[rows], direct["cov_total"][rows], mean=direct["mean_xi"][rows]))
        assert f"environment {label}" in text
    parts = result["model"]["covariance_parts"]["all"]
    assert parts["trace_epistemic_t"] == pytest.approx(
        np.trace(direct["cov_epistemic"][:, :3, :3], axis1=1, axis2=2).mean(), rel=1e-9)
    assert parts["trace_epistemic_t"] > 0.0  # dropout on: the passes differ
    assert result["model"]["mc_samples"] == MC and result["model"]["kind"] == "exported"


def test_epistemic_ratio_of_an_environment(files, direct, capsys):
    code, result = run_evaluate(files, "--model", str(files["model"]), "--mc-samples", str(MC),
                                "--ood-environment", "corridor", json_name="ratio.json")
    assert code == 0
    assert "epistemic ratio, corridor over the mean of street" in capsys.readouterr().out
    ratio = result["model"]["epistemic_ratio"]
    for name, block in (("translation", slice(0, 3)), ("rotation", slice(3, 6))):
        traces = np.trace(direct["cov_epistemic"][:, block, block], axis1=1, axis2=2)
        expected = traces[direct["environment"] == "corridor"].mean() / traces[direct["environment"] == "street"].mean()
        assert ratio[name] == pytest.approx(expected, rel=1e-9)
    assert ratio["reference_environments"] == ["street"]
    assert run_evaluate(files, "--model", str(files["model"]), "--mc-samples", str(MC),
                        "--ood-environment", "desert", json_name="bad.json")[0] == 2
    assert "desert" in capsys.readouterr().err
    assert run_evaluate(files, "--ood-environment", "corridor", json_name="bad.json")[0] == 2


def test_analytic_methods_by_default_and_trajectories(files, direct, capsys):
    code, result = run_evaluate(files, "--trajectories")
    assert code == 0
    assert list(result["methods"]) == ["hessian", "censi", "constant-fit"]
    assert "model" not in result and "trajectories (guess 0" in capsys.readouterr().out
    chains = result["trajectories"]["chains"]
    assert [c["environment"] for c in chains] == ["street", "corridor"]
    # The first chain recomputed: source 0, guess 0, pairs in order.
    rows = np.flatnonzero((direct["source_index"] == 0) & (direct["guess_index"] == 0))
    rows = rows[np.argsort(direct["pair_index"][rows])]
    assert chains[0]["steps"] == rows.size == 5
    dm = trajectory_mahalanobis(list(direct["T_hat"][rows]), list(direct["cov_hessian"][rows]),
                                list(direct["T_gt"][rows]))
    assert chains[0]["methods"]["hessian"]["dm_t"] == pytest.approx(np.sqrt(np.mean(dm["translation"] ** 2)))
    assert chains[0]["methods"]["hessian"]["dm_full_last"] == pytest.approx(dm["full"][-1])
    # One final position error per chain (the composed T_hat), not one copy per method.
    T_hat_total, T_gt_total = np.eye(4), np.eye(4)
    for T_hat, T_gt in zip(direct["T_hat"][rows], direct["T_gt"][rows]):
        T_hat_total, T_gt_total = T_hat_total @ T_hat, T_gt_total @ T_gt
    assert chains[0]["final_position_error_m"] == pytest.approx(
        np.linalg.norm(T_hat_total[:3, 3] - T_gt_total[:3, 3]))
    assert all("final_position_error_m" not in row for row in chains[0]["methods"].values())
    assert result["trajectories"]["final_position_error_m"] == pytest.approx(
        np.mean([c["final_position_error_m"] for c in chains]))


def test_trajectories_of_a_mean_corrected_model_report_its_own_final_error(files):
    result = evaluate_dataset(files["data"], files["model"], mc_samples=1, methods=["hessian"],
                              mean_corrected=True, trajectories=True)
    pooled = result["trajectories"]["pooled"]
    assert "final_position_error_m" not in pooled["hessian"]
    own = pooled["model-mean-corrected"]["final_position_error_m"]
    chains = result["trajectories"]["chains"]
    assert own == pytest.approx(np.mean([c["methods"]["model-mean-corrected"]["final_position_error_m"]
                                         for c in chains]))
    assert own != result["trajectories"]["final_position_error_m"]  # T_hat exp(mean_xi) moved the poses
    text = report.format_evaluation(result)
    assert "final position error [m]" in text and f"{own:.3f}" in text


def test_registrations_beyond_a_rotation_error_are_left_out(files, direct, capsys):
    angles = np.degrees(np.linalg.norm(direct["xi"][:, 3:], axis=1))
    threshold = float(np.median(angles))
    code, result = run_evaluate(files, "--max-rotation-error-deg", str(threshold), json_name="kept.json")
    assert code == 0
    keep = angles <= threshold
    assert 0 < keep.sum() < len(keep)
    assert result["num_registrations"] == keep.sum() and result["num_left_out"] == (~keep).sum()
    assert f"{(~keep).sum()} of {len(keep)} left out" in capsys.readouterr().out
    assert_row(result["methods"]["hessian"], evaluate(direct["xi"][keep], direct["cov_hessian"][keep]))
    assert run_evaluate(files, "--max-rotation-error-deg", "0", json_name="bad.json")[0] == 2


def test_model_trained_with_other_icp_settings_is_refused(files, capsys):
    code, _ = run_evaluate(files, "--model", str(files["other"]), "--mc-samples", "1")
    assert code == 2
    assert "num_samples" in capsys.readouterr().err
    code, result = run_evaluate(files, "--model", str(files["other"]), "--mc-samples", "1",
                                "--allow-icp-mismatch")
    assert code == 0
    assert "warning" in capsys.readouterr().err and "num_samples" in result["warnings"][0]


def test_model_runtime_evaluates_the_form_the_node_runs(files, direct, capsys):
    """--model-runtime compiled scores the compiled form (runtime.compile_for_inference) with
    seed i for pair i, in pair order, exactly; the JSON says which form ran and keeps the
    paths as given. aot without an artefact, and a runtime on CUDA, exit 2."""
    from dbicp_ros.model.runtime import compile_for_inference

    code, result = run_evaluate(files, "--model", str(files["model"]), "--mc-samples", str(MC),
                                "--methods", "model", "--model-runtime", "compiled", json_name="compiled.json")
    assert code == 0
    assert result["model"]["runtime"] == "compiled" and result["model"]["path"] == str(files["model"])
    assert result["data"] == str(files["data"])
    compiled = compile_for_inference(*load_model(files["model"]))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    covs = np.stack([mc_dropout_predict(compiled, direct["reading_points"][i], direct["reference_points"][i],
                                        direct["T_hat"][i], num_samples=MC, seed=i).cov_total
                     for i in range(len(direct["xi"]))])
    torch.set_num_threads(threads)
    assert_row(result["methods"]["model"], evaluate(direct["xi"], covs))
    assert not np.array_equal(covs, direct["cov_total"])  # other masks than the file's: another form ran
    code, result = run_evaluate(files, "--model", str(files["model"]), "--mc-samples", str(MC),
                                "--methods", "model", json_name="file.json")
    assert code == 0 and result["model"]["runtime"] == "file"  # the default: the file as it is
    capsys.readouterr()
    code, _ = run_evaluate(files, "--model", str(files["model"]), "--mc-samples", str(MC),
                           "--model-runtime", "aot", json_name="aot.json")
    assert code == 2 and "no AOTInductor artefact" in capsys.readouterr().err
    code, _ = run_evaluate(files, "--model", str(files["model"]), "--model-runtime", "compiled",
                           "--device", "cuda", json_name="cuda.json")
    assert code == 2 and "cuda" in capsys.readouterr().err.lower()


def test_evaluate_dataset_is_what_the_command_prints(files, capsys):
    """The library call alone gives the command's JSON and printed table."""
    result = evaluate_dataset(files["data"], methods=["hessian", "constant-fit"],
                              max_rotation_error_deg=30.0)
    code, printed = run_evaluate(files, "--methods", "hessian", "constant-fit", "--max-rotation-error-deg", "30",
                                 json_name="same.json")
    assert code == 0 and printed == jsonable(result)  # non-finite numbers are null in JSON
    assert capsys.readouterr().out.rstrip("\n") == report.format_evaluation(result)
    assert result["by_environment"]["street"]["constant-fit"]["n"] == (
        load_dataset(files["data"]).arrays(["environment"])["environment"] == "street").sum()


def test_evaluate_dataset_raises_typed_errors(files):
    with pytest.raises(InputError, match="no such data set folder"):
        evaluate_dataset(files["root"] / "missing")
    with pytest.raises(ConfigError, match="need a model"):
        evaluate_dataset(files["data"], methods=["model"])
    with pytest.raises(ConfigError, match="mc-samples"):
        evaluate_dataset(files["data"], files["model"], mc_samples=0)
    with pytest.raises(ModelError, match="not found"):
        evaluate_dataset(files["data"], files["root"] / "no.pt")
    with pytest.raises(ModelError, match="num_samples"):
        evaluate_dataset(files["data"], files["other"], mc_samples=1)
    warnings = []
    result = evaluate_dataset(files["data"], files["other"], mc_samples=1, methods=["model"],
                              allow_icp_mismatch=True, on_warning=warnings.append)
    assert warnings == result["warnings"] and "num_samples" in warnings[0]


def test_environment_too_small_for_a_constant_fit_leaves_that_row_out():
    rng = np.random.default_rng(0)
    xi = rng.normal(size=(10, 6)) * 0.01
    estimates = {"constant-fit": (fit_constant_covariance(xi), None)}
    assert "constant-fit" not in report.evaluate_methods(xi, estimates, np.arange(5))
    assert_row(report.evaluate_methods(xi, estimates, np.arange(6))["constant-fit"],
               evaluate(xi[:6], fit_constant_covariance(xi[:6])))


def test_bad_arguments_exit_2_and_unreadable_data_exits_1(files, capsys):
    assert cli.main(["evaluate", "--data", str(files["root"] / "missing")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("dbicp evaluate: error: ") and "missing" in err and err.count("\n") == 1
    not_a_dataset = files["root"] / "empty_folder"
    not_a_dataset.mkdir()
    assert cli.main(["evaluate", "--data", str(not_a_dataset)]) == 1
    assert "no manifest" in capsys.readouterr().err
    assert cli.main(["evaluate", "--data", str(files["data"]), "--methods", "model"]) == 2
    assert "--model" in capsys.readouterr().err
    assert cli.main(["evaluate", "--data", str(files["data"]), "--model", str(files["model"]),
                     "--mc-samples", "0"]) == 2
    assert cli.main(["evaluate", "--data", str(files["data"]), "--model", str(files["root"] / "no.pt")]) == 2
    tampered = files["root"] / "tampered"
    tampered.mkdir()
    for name in ("tiny.pt", "tiny.json", "manifest.json"):
        (tampered / name).write_bytes((Path(files["model"]).parent / name).read_bytes())
    data = bytearray((tampered / "tiny.pt").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (tampered / "tiny.pt").write_bytes(bytes(data))
    assert cli.main(["evaluate", "--data", str(files["data"]), "--model", str(tampered / "tiny.pt")]) == 2
    assert "sha256" in capsys.readouterr().err
    # argparse rejects an unknown method: usage, then the one-line error
    assert cli.main(["evaluate", "--data", str(files["data"]), "--methods", "oracle"]) == 2
    assert "dbicp evaluate: error: argument --methods: invalid choice" in capsys.readouterr().err


def test_by_source_scores_each_sequence_alone_beside_its_true_motion(files, direct, capsys):
    code, result = run_evaluate(files, "--model", str(files["model"]), "--mc-samples", str(MC), "--by-source",
                                json_name="by_source.json")
    assert code == 0
    text = capsys.readouterr().out
    entries = result["by_source"]
    assert [e["source_index"] for e in entries] == [0, 1]
    assert [e["name"] for e in entries] == ["sim-street-vlp16-seed3", "sim-corridor-vlp16-seed4"]
    assert [e["environment"] for e in entries] == ["street", "corridor"]
    for entry in entries:
        rows = direct["source_index"] == entry["source_index"]
        assert entry["n"] == rows.sum()
        xi = direct["xi"][rows]
        assert_row(entry["methods"]["model"], evaluate(xi, direct["cov_total"][rows]))
        assert_row(entry["methods"]["hessian"], evaluate(xi, direct["cov_hessian"][rows]))
        assert_row(entry["methods"]["constant-fit"], evaluate(xi, fit_constant_covariance(xi)))
        # The true motion, recomputed: |t| and the rotation angle of T_gt over the pair's span.
        T_gt = direct["T_gt"][rows]
        dt = direct["stamp_reading"][rows] - direct["stamp_reference"][rows]
        angle = np.arccos(np.clip((np.trace(T_gt[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
        assert entry["speed_m_s"] == pytest.approx(np.median(np.linalg.norm(T_gt[:, :3, 3], axis=1) / dt))
        assert entry["rotation_rate_deg_s"] == pytest.approx(np.degrees(np.median(angle / dt)), rel=1e-6)
        assert entry["speed_m_s"] > 0.0
        assert f"{entry['source_index']} {entry['name']}" in text
    for method in ("hessian", "censi", "constant-fit", "model", "model-aleatoric"):
        assert f"{method} by source (speed and rotation" in text
    assert "by_source" not in run_evaluate(files, json_name="plain.json")[1]


def test_source_motion_without_a_time_span_is_unknown():
    T = np.stack([np.eye(4)] * 3)
    assert report.source_motion(T, np.zeros(3)) == {"speed_m_s": None, "rotation_rate_deg_s": None}
    T[:, 0, 3] = 2.0
    assert report.source_motion(T, np.array([0.0, 0.5, np.nan]))["speed_m_s"] == pytest.approx(4.0)

