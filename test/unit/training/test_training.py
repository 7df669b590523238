"""`dbicp train` and `dbicp export`: NLL training, validation with the project's metrics,
exact resume, time budget, fine-tuning, two gloo processes, export round trip, bad
arguments. Tiny simulated data sets (the project's builder) and a tiny network config."""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dbicp_ros import cli
from dbicp_ros.dataset import BuildSettings, SimulatedSource, build_dataset, load_dataset, make_strategy
from dbicp_ros.files import file_sha256
from dbicp_ros.evaluation.metrics import evaluate
from dbicp_ros.model import build_model, load_model
from dbicp_ros.registration import ICPConfig
from dbicp_ros.model.checkpoint import load_checkpoint
from dbicp_ros.training.predict import mc_predictions
from dbicp_ros.model.loader import load_network

import tiny_network

pytestmark = [pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning"),
              pytest.mark.usefixtures("one_torch_thread")]

NUM_POINTS = 256
TINY = tiny_network.TINY.replace(dropout_p=0.1)
VAL_MC = 3


def build(folder: Path, sources, guesses: int, num_samples: int = NUM_POINTS, seed: int = 1) -> Path:
    settings = BuildSettings(icp_config=ICPConfig(num_samples=num_samples),
                             strategy=make_strategy("constant-velocity"), sources=tuple(sources),
                             guesses=guesses, pairs_per_shard=3, seed=seed)
    build_dataset(folder, settings, progress=False)
    return folder


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Training and validation data sets, one built with other ICP settings, the tiny config."""
    root = tmp_path_factory.mktemp("training")
    train = build(root / "train", [SimulatedSource(world="street", sensor="vlp16", num_scans=6, seed=3),
                                   SimulatedSource(world="corridor", sensor="vlp16", num_scans=6, seed=4)], 4)
    val = build(root / "val", [SimulatedSource(world="street", sensor="vlp16", num_scans=5, seed=8)], 2, seed=2)
    other = build(root / "other_icp", [SimulatedSource(world="street", sensor="vlp16", num_scans=3, seed=3)], 1,
                  num_samples=200)
    config = root / "tiny.json"
    config.write_text(json.dumps(TINY.to_dict()))
    return {"root": root, "train": train, "val": val, "other": other, "config": config}


def train_args(files, out: Path, *extra: str, epochs: int = 3) -> list[str]:
    return ["train", "--data", str(files["train"]), "--val", str(files["val"]), "--config", str(files["config"]),
            "--out", str(out), "--epochs", str(epochs), "--batch-size", "4", "--lr", "3e-3",
            "--val-mc-samples", str(VAL_MC), "--threads", "1", "--log-every", "1", "--no-progress", *extra]


def records(run_dir: Path, kind: str) -> list[dict]:
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["type"] == kind]


def summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


@pytest.fixture(scope="module")
def reference_run(files):
    """Three uninterrupted epochs."""
    out = files["root"] / "reference"
    assert cli.main(train_args(files, out)) == 0
    return out


def test_training_reduces_nll_and_writes_the_run(files, reference_run):
    epochs = records(reference_run, "epoch")
    assert [r["epoch"] for r in epochs] == [0, 1, 2]
    assert epochs[-1]["train_nll"] < epochs[0]["train_nll"] - 50.0
    assert epochs[-1]["val"]["nll"] < epochs[0]["val"]["nll"] - 25.0  # 35 nats with normals from 30 neighbours
    steps = records(reference_run, "step")
    assert np.mean([s["nll"] for s in steps[-5:]]) < np.mean([s["nll"] for s in steps[:5]])
    assert (reference_run / "loss_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    run = summary(reference_run)
    assert run["state"] == "finished" and run["epochs_done"] == 3
    assert run["global_step"] == len(steps) == 3 * 10  # 39 registrations, batches of 4
    best = min(epochs, key=lambda r: r["val"]["nll"])
    assert run["best"]["epoch"] == best["epoch"]
    assert load_checkpoint(reference_run / "best.pt")["best"]["epoch"] == best["epoch"]


def test_validation_is_metrics_evaluate_of_the_mc_dropout_prediction(files, reference_run):
    """The recorded validation row is evaluation.metrics.evaluate of the combined MC-dropout
    covariance of best.pt's network (pair i seeded with i), recomputed here."""
    state = load_checkpoint(reference_run / "best.pt")
    recorded = next(r for r in state["history"] if r["epoch"] == state["best"]["epoch"])
    network = load_network(reference_run / "best.pt")
    val = load_dataset(files["val"]).arrays(["reading_points", "reference_points", "T_hat", "xi"])
    torch.set_num_threads(1)
    prediction = mc_predictions(network.model, val["reading_points"], val["reference_points"], val["T_hat"], VAL_MC)
    cov = prediction["cov_aleatoric"] + prediction["cov_epistemic"]
    expected = evaluate(val["xi"], cov)
    assert recorded["val"].keys() == expected.keys()
    for key, value in expected.items():
        assert recorded["val"][key] == pytest.approx(value, rel=1e-9), key
    assert recorded["val_mean_corrected"]["nll"] == pytest.approx(
        evaluate(val["xi"], cov, mean=prediction["mean_xi"])["nll"], rel=1e-9)


def test_resume_continues_exactly(files, reference_run):
    """One epoch, then one step past a zero time budget (exit 3), then the rest: the same
    steps, losses and final weights as the uninterrupted run."""
    out = files["root"] / "chunked"
    assert cli.main(train_args(files, out, epochs=1)) == 0
    assert cli.main(train_args(files, out, "--resume", "--max-minutes", "0")) == 3
    stopped = summary(out)
    assert stopped["state"] == "stopped" and stopped["global_step"] == 11
    checkpoint = load_checkpoint(out / "last.pt")
    assert (checkpoint["epoch"], checkpoint["batch_in_epoch"], checkpoint["global_step"]) == (1, 1, 11)
    assert cli.main(train_args(files, out, "--resume")) == 0
    final = summary(out)
    reference = summary(reference_run)
    assert final["global_step"] == reference["global_step"] and final["sessions"] == 3
    assert final["rank_state_sha256"] == reference["rank_state_sha256"]
    assert [s["nll"] for s in records(out, "step")] == [s["nll"] for s in records(reference_run, "step")]
    assert ([r["val"]["nll"] for r in records(out, "epoch")]
            == [r["val"]["nll"] for r in records(reference_run, "epoch")])


def test_finetuning_starts_from_the_given_weights(files, reference_run):
    """--init-from an exported model and a checkpoint: after one Adam step every parameter is
    within lr of the parent's (Adam's first step moves each by at most lr), far from a fresh
    initialisation; the export records the parent."""
    parent = files["root"] / "models" / "parent.pt"
    assert cli.main(["export", "--checkpoint", str(reference_run / "best.pt"), "--out", str(parent)]) == 0
    lr = 1e-4
    for source, kind in ((parent, "exported"), (reference_run / "best.pt", "checkpoint")):
        out = files["root"] / f"finetune-{kind}"
        args = train_args(files, out, "--init-from", str(source), "--max-minutes", "0")
        args[args.index("--lr") + 1] = str(lr)
        args.remove("--config")
        args.remove(str(files["config"]))
        assert cli.main(args) == 3
        tuned = load_checkpoint(out / "last.pt")
        assert tuned["parent_model"]["kind"] == kind
        assert tuned["parent_model"]["sha256"] == file_sha256(source)
        parent_state = load_checkpoint(reference_run / "best.pt")["model_state"]
        torch.manual_seed(0)
        fresh = build_model(TINY).state_dict()
        names = [name for name, _ in build_model(TINY).named_parameters()]
        step = max(float((tuned["model_state"][n] - parent_state[n]).abs().max()) for n in names)
        distance = max(float((fresh[n] - parent_state[n]).abs().max()) for n in names)
        assert 0.0 < step <= lr * 1.001
        assert distance > 100 * lr
    exported = files["root"] / "models" / "tuned.pt"
    assert cli.main(["export", "--checkpoint", str(out / "last.pt"), "--out", str(exported)]) == 0
    metadata = json.loads(exported.with_suffix(".json").read_text())
    assert metadata["notes"]["training"]["parent_model"]["sha256"] == file_sha256(reference_run / "best.pt")
    assert metadata["notes"]["training"]["parent_model"]["training_data"]["train"][0]["path"] == str(files["train"])


def test_finetuning_adds_the_motion_input_with_zero_weights(files, reference_run):
    """--head-reads-motion from a parent without it: the head gets its motion weights
    (context_map) starting at zero (network.widen_for_motion); in the first Adam step every
    weight moves by at most lr, the new ones by up to 10 lr (--motion-lr-factor 10); the
    export reads the motion and a --resume without the option is refused."""
    from dbicp_ros.model.network import MOTION_FEATURES

    lr = 1e-4
    out = files["root"] / "finetune-motion"
    args = train_args(files, out, "--init-from", str(reference_run / "best.pt"), "--head-reads-motion",
                      "--motion-lr-factor", "10", "--max-minutes", "0")
    args[args.index("--lr") + 1] = str(lr)
    args.remove("--config")
    args.remove(str(files["config"]))
    assert cli.main(args) == 3
    tuned = load_checkpoint(out / "last.pt")
    assert tuned["network_config"]["head_reads_motion"] is True
    parent_state = load_checkpoint(reference_run / "best.pt")["model_state"]
    grown = tuned["model_state"]["head.context_map.weight"]
    assert "head.context_map.weight" not in parent_state and grown.shape[1] == MOTION_FEATURES
    assert 1.5 * lr < float(grown.abs().max()) <= 10 * lr * 1.001  # --motion-lr-factor 10
    key = "head.fc.0.linear.weight"
    assert float((tuned["model_state"][key] - parent_state[key]).abs().max()) <= lr * 1.001
    exported = files["root"] / "models" / "motion.pt"
    assert cli.main(["export", "--checkpoint", str(out / "last.pt"), "--out", str(exported)]) == 0
    assert json.loads(exported.with_suffix(".json").read_text())["network_config"]["head_reads_motion"] is True
    args.remove("--head-reads-motion")
    assert cli.main(args + ["--resume"]) == 2


def test_two_gloo_processes_end_with_identical_weights(files):
    out = files["root"] / "ddp"
    args = train_args(files, out, "--nproc", "2", "--backend", "gloo", epochs=1)
    assert cli.main(args) == 0
    run = summary(out)
    assert run["world_size"] == 2 and run["state"] == "finished"
    assert len(run["rank_state_sha256"]) == 2 and len(set(run["rank_state_sha256"])) == 1
    checkpoint = load_checkpoint(out / "last.pt")
    assert checkpoint["world_size"] == 2 and len(checkpoint["rank_states"]) == 2
    assert checkpoint["global_step"] == 5  # 39 registrations over 2 ranks, batches of 4
    assert (out / "loss_curve.png").is_file() and (out / "best.pt").is_file()
    network = load_network(out / "last.pt")
    from dbicp_ros.training.trainer import state_digest

    assert state_digest(network.model) == run["rank_state_sha256"][0]


def test_torchrun_launch(files):
    """The documented launcher: torchrun runs dbicp_ros.commands.train on every rank."""
    out = files["root"] / "torchrun"
    # --standalone: a rendezvous on a free local port (the default static one is 29500,
    # which anything else on the machine may hold).
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               "-m", "dbicp_ros.commands.train", *train_args(files, out, epochs=1)[1:]]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, result.stderr[-8000:]
    run = summary(out)
    assert run["world_size"] == 2 and len(set(run["rank_state_sha256"])) == 1
    assert json.loads(result.stdout)["global_step"] == 5


def test_export_round_trip_and_metadata(files, reference_run):
    out = files["root"] / "models" / "tiny.pt"
    assert cli.main(["export", "--checkpoint", str(reference_run / "best.pt"), "--out", str(out)]) == 0
    module, metadata = load_model(out)
    eager = load_network(reference_run / "best.pt").model.eval()
    dataset = load_dataset(files["val"])
    pair = dataset[0]
    inputs = (torch.from_numpy(pair["reading_points"]), torch.from_numpy(pair["reference_points"]),
              torch.from_numpy(pair["T_hat"]))
    for a, b in zip(module(*inputs, 5, 7), eager(*inputs, 5, 7)):
        assert torch.equal(a, b)
    train = load_dataset(files["train"])
    assert metadata["icp_config"] == train.icp_config.to_dict()
    assert metadata["initial_guess_strategy"] == train.settings["strategy"]
    state = load_checkpoint(reference_run / "best.pt")
    # The metadata carries a compact reference to the training data: the sha256 of the
    # checkpoint's full references (every shard's sha256 among them) and each set's manifest.
    compact = metadata["training_data_manifest"]
    full = json.dumps(state["training_data"], sort_keys=True, separators=(",", ":"), default=str)
    assert compact["sha256"] == hashlib.sha256(full.encode()).hexdigest()
    assert [s["sha256"] for s in state["training_data"]["train"][0]["shards"]] == [s["sha256"] for s in train.shards]
    reference = compact["splits"]["train"][0]
    assert reference["manifest_sha256"] == file_sha256(files["train"] / "manifest.json")
    assert reference["name"] == Path(files["train"]).name and reference["num_registrations"] == len(train)
    assert len(json.dumps(metadata)) < 20 * 1024
    assert metadata["metrics"]["val"]["nll"] == pytest.approx(state["best"]["value"])
    assert metadata["notes"]["training"]["training_seconds"] > 0.0
    assert metadata["notes"]["training"]["run_total"]["epochs"] == 3
    manifest = json.loads((out.parent / "manifest.json").read_text())
    assert manifest["models"]["tiny.pt"]["sha256"] == file_sha256(out)
    # dbicp evaluate reads the checkpoint and the exported model alike.
    rows = []
    for model in (reference_run / "best.pt", out):
        json_path = files["root"] / f"eval-{model.name}.json"
        assert cli.main(["evaluate", "--data", str(files["val"]), "--model", str(model), "--mc-samples", "2",
                         "--threads", "1", "--no-progress", "--json", str(json_path)]) == 0
        rows.append(json.loads(json_path.read_text())["methods"]["model"])
    assert rows[0] == rows[1]


def test_export_moves_the_dropout_start_and_keeps_the_weights(files, reference_run, capsys):
    """`dbicp export --dropout-start head`: the checkpoint's weights with MC dropout from the
    head on (the tiny network trained with it from the regression layer), recorded in the
    metadata; a stage that does not exist is a usage error."""
    from dbicp_ros.model import NetworkConfig, network_from_weights

    out = files["root"] / "models" / "moved.pt"
    assert cli.main(["export", "--checkpoint", str(reference_run / "best.pt"), "--out", str(out),
                     "--dropout-start", "head"]) == 0
    module, metadata = load_model(out)
    assert metadata["network_config"]["dropout_start"] == "head"
    assert metadata["dropout"]["stochastic_stages"] == ["head"]
    assert metadata["notes"]["training"]["dropout_start_moved"] == {"trained": "regression", "exported": "head"}
    state = load_checkpoint(reference_run / "best.pt")
    config = NetworkConfig.from_dict(state["network_config"])
    moved = network_from_weights(config.replace(dropout_start="head"), state["model_state"]).eval()
    trained = network_from_weights(config, state["model_state"]).eval()
    pair = load_dataset(files["val"])[0]
    inputs = (torch.from_numpy(pair["reading_points"]), torch.from_numpy(pair["reference_points"]),
              torch.from_numpy(pair["T_hat"]))
    for a, b in zip(module(*inputs, 5, 7), moved(*inputs, 5, 7)):
        assert torch.equal(a, b)
    # the same weights, other masks: the spread of the N means differs from the trained placement
    assert not torch.equal(module(*inputs, 5, 7)[2], trained(*inputs, 5, 7)[2])
    capsys.readouterr()
    assert cli.main(["export", "--checkpoint", str(reference_run / "best.pt"), "--out", str(out),
                     "--dropout-start", "nowhere"]) == 2
    assert "dropout_start" in capsys.readouterr().err


def test_bad_arguments_exit_2_and_missing_data_1(files, reference_run, capsys):
    missing = files["root"] / "nowhere"
    assert cli.main(train_args(files, files["root"] / "x", "--val", str(missing))) == 1
    assert "nowhere" in capsys.readouterr().err
    mismatch = train_args(files, files["root"] / "y")
    mismatch[mismatch.index("--val") + 1] = str(files["other"])
    assert cli.main(mismatch) == 2
    assert "num_samples" in capsys.readouterr().err
    assert cli.main(train_args(files, reference_run)) == 2  # existing run without --resume
    assert "--resume" in capsys.readouterr().err
    changed = train_args(files, reference_run, "--resume")
    changed[changed.index("--lr") + 1] = "1e-2"
    assert cli.main(changed) == 2
    assert "lr" in capsys.readouterr().err
    assert cli.main(train_args(files, files["root"] / "z", "--config", "huge")) == 2
    assert cli.main(["export", "--checkpoint", str(files["config"]), "--out", str(files["root"] / "m.pt")]) == 2
    assert "checkpoint" in capsys.readouterr().err


def test_excluded_environments_leave_the_training_set(files):
    from dbicp_ros.training.data import PairDataset

    data = load_dataset(files["train"])
    environment = data.arrays(("environment",))["environment"].astype(str)
    assert set(environment) == {"street", "corridor"}
    every = PairDataset([data])
    without_corridor = PairDataset([data], exclude_environments=("corridor",))
    assert len(every) == len(environment)
    assert len(without_corridor) == int((environment == "street").sum())
    street_rows = np.flatnonzero(environment == "street")
    np.testing.assert_array_equal(without_corridor.xi, every.xi[street_rows])


def test_resume_of_a_run_saved_before_a_setting_existed(files, reference_run, tmp_path):
    """A checkpoint that does not record exclude_environments resumes as if it were ()."""
    import shutil

    from dbicp_ros.model.checkpoint import save_checkpoint

    run = tmp_path / "old_run"
    shutil.copytree(reference_run, run)
    state = load_checkpoint(run / "last.pt")
    del state["settings"]["exclude_environments"]
    save_checkpoint(state, run / "last.pt")
    assert cli.main(train_args(files, run, "--resume", epochs=4)) == 0
    assert cli.main(train_args(files, tmp_path / "old_run", "--resume", "--exclude-environment",
                               "corridor", epochs=5)) == 2


def test_resume_follows_the_data_content_not_its_folder(files, reference_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(reference_run, run)
    moved = dict(files, train=tmp_path / "train_copy", val=tmp_path / "val_copy")
    shutil.copytree(files["train"], moved["train"])
    shutil.copytree(files["val"], moved["val"])
    assert cli.main(train_args(moved, run, "--resume", epochs=4)) == 0
    other = dict(files, train=files["val"])
    assert cli.main(train_args(other, run, "--resume", epochs=5)) == 2


def test_export_calibrated_on_validation_data(files, reference_run, capsys):
    """--calibrate-on: the factors are fit_block_std_scale of the uncalibrated MC-dropout
    prediction on that data (recomputed here), the exported module applies them, the fit
    lowers the NLL on its own data, `dbicp evaluate` scores the mean-corrected row with the
    mean-corrected factors, and fine-tuning from it starts uncalibrated."""
    from dbicp_ros.covariance.calibration import apply_std_scale, fit_block_std_scale

    out = files["root"] / "models" / "calibrated.pt"
    assert cli.main(["export", "--checkpoint", str(reference_run / "best.pt"), "--out", str(out),
                     "--calibrate-on", str(files["val"]), "--calibration-mc-samples", "4",
                     "--threads", "1"]) == 0
    summary_printed = json.loads(capsys.readouterr().out)
    module, metadata = load_model(out)
    calibration = metadata["metrics"]["calibration"]
    torch.set_num_threads(1)
    val = load_dataset(files["val"]).arrays(["reading_points", "reference_points", "T_hat", "xi"])
    raw = mc_predictions(load_network(reference_run / "best.pt").model, val["reading_points"],
                         val["reference_points"], val["T_hat"], 4)
    cov = raw["cov_aleatoric"] + raw["cov_epistemic"]
    scale = fit_block_std_scale(val["xi"], cov)
    scale_mean_corrected = fit_block_std_scale(val["xi"], cov, raw["mean_xi"])
    np.testing.assert_allclose(calibration["std_scale"], scale, rtol=1e-9)
    np.testing.assert_allclose(calibration["std_scale_mean_corrected"], scale_mean_corrected, rtol=1e-9)
    assert summary_printed["calibration_std_scale"] == calibration["std_scale"]
    assert metadata["network_config"]["calibration_std_scale"] == calibration["std_scale"]
    assert calibration["data"]["num_pairs"] == len(val["xi"])
    assert calibration["metrics_after"]["model"]["nll"] <= calibration["metrics_before"]["model"]["nll"]
    # At the likelihood optimum the two stationarity conditions add up to mean D^2 = 6.
    assert calibration["metrics_after"]["model"]["dm_full"] == pytest.approx(1.0, abs=1e-4)
    calibrated = mc_predictions(module, val["reading_points"], val["reference_points"], val["T_hat"], 4)
    np.testing.assert_allclose(calibrated["cov_aleatoric"], apply_std_scale(raw["cov_aleatoric"], scale), rtol=1e-9)
    np.testing.assert_allclose(calibrated["mean_corrected_rescale"], scale_mean_corrected / scale, rtol=1e-9)
    json_path = files["root"] / "eval-calibrated.json"
    assert cli.main(["evaluate", "--data", str(files["val"]), "--model", str(out), "--mc-samples", "4",
                     "--mean-corrected", "--threads", "1", "--no-progress", "--json", str(json_path)]) == 0
    rows = json.loads(json_path.read_text())["methods"]
    expected = evaluate(val["xi"], apply_std_scale(cov, scale_mean_corrected), mean=raw["mean_xi"])
    assert rows["model-mean-corrected"]["nll"] == pytest.approx(expected["nll"], rel=1e-9)
    assert rows["model"]["nll"] == pytest.approx(evaluate(val["xi"], apply_std_scale(cov, scale))["nll"], rel=1e-9)
    tuned = files["root"] / "finetune-calibrated"
    args = train_args(files, tuned, "--init-from", str(out), "--max-minutes", "0")
    args.remove("--config")
    args.remove(str(files["config"]))
    assert cli.main(args) == 3
    assert list(load_checkpoint(tuned / "last.pt")["network_config"]["calibration_std_scale"]) == [1.0] * 6
    subset = files["root"] / "models" / "calibrated_subset.pt"
    assert cli.main(["export", "--checkpoint", str(reference_run / "best.pt"), "--out", str(subset),
                     "--calibrate-on", str(files["val"]), "--calibration-mc-samples", "2",
                     "--calibration-max-pairs", "3", "--threads", "1"]) == 0
    capsys.readouterr()
    assert json.loads(subset.with_suffix(".json").read_text())["metrics"]["calibration"]["data"]["num_pairs"] == 3
    # Calibrating on data of other ICP settings, or an already calibrated network, is refused.
    assert cli.main(["export", "--checkpoint", str(reference_run / "best.pt"), "--out",
                     str(files["root"] / "models" / "bad.pt"), "--calibrate-on", str(files["other"])]) == 2
    assert "ICP settings" in capsys.readouterr().err
    assert cli.main(["export", "--checkpoint", str(reference_run / "best.pt"), "--out",
                     str(files["root"] / "models" / "bad.pt"), "--calibrate-on", str(files["root"] / "none")]) == 1
    assert "no such data set folder" in capsys.readouterr().err


def test_export_checkpoint_library_call(files, reference_run, tmp_path):
    """training.export: the library behind `dbicp export` writes a verified model whose
    network equals the checkpoint's, and raises typed errors."""
    from dbicp_ros.errors import ConfigError, InputError, ModelError
    from dbicp_ros.training.export import default_manifest_path, export_checkpoint, fit_calibration

    out = tmp_path / "models" / "plain.pt"
    summary = export_checkpoint(reference_run / "best.pt", out, default_manifest_path(out), note="library")
    assert default_manifest_path(out) == tmp_path / "models" / "manifest.json"
    module, metadata = load_model(out)  # verified against the manifest beside it
    assert summary["sha256"] == metadata["model_sha256"] == file_sha256(out)
    assert summary["calibration_std_scale"] is None and metadata["notes"]["text"] == "library"
    assert metadata["notes"]["training"]["checkpoint_epoch"] == load_checkpoint(reference_run / "best.pt")["epoch"]
    network = load_network(reference_run / "best.pt").model
    val = load_dataset(files["val"]).arrays(["reading_points", "reference_points", "T_hat"])
    torch.set_num_threads(1)
    ours = mc_predictions(module, val["reading_points"][:2], val["reference_points"][:2], val["T_hat"][:2], 2)
    theirs = mc_predictions(network, val["reading_points"][:2], val["reference_points"][:2], val["T_hat"][:2], 2)
    np.testing.assert_allclose(ours["cov_aleatoric"], theirs["cov_aleatoric"], rtol=1e-6)
    state = load_checkpoint(reference_run / "best.pt")
    fit = fit_calibration(network, files["val"], state["icp_config"], mc_samples=2, max_pairs=2)
    assert fit["data"]["num_pairs"] == 2 and len(fit["std_scale"]) == 6 and "data_sets" not in fit
    # several data sets are fitted together: the registrations of both, each listed
    one = fit_calibration(network, files["val"], state["icp_config"], mc_samples=2, seed=5)
    both = fit_calibration(network, [files["val"], files["train"]], state["icp_config"], mc_samples=2, seed=5)
    sizes = [len(load_dataset(folder)) for folder in (files["val"], files["train"])]
    assert [d["num_pairs"] for d in both["data_sets"]] == sizes and both["data"]["num_pairs"] == sum(sizes)
    assert [d["path"] for d in both["data_sets"]] == [str(Path(f).resolve()) for f in (files["val"], files["train"])]
    assert both["metrics_before"]["model"]["n"] == sum(sizes) and one["metrics_before"]["model"]["n"] == sizes[0]
    assert both["std_scale"] != one["std_scale"]
    with pytest.raises(ConfigError):
        fit_calibration(network, files["val"], state["icp_config"], mc_samples=0)
    with pytest.raises(InputError):
        fit_calibration(network, tmp_path / "none", state["icp_config"])
    with pytest.raises(ModelError, match="ICP settings"):
        fit_calibration(network, files["other"], state["icp_config"], mc_samples=1)
    with pytest.raises(ModelError, match="not a readable dbicp training checkpoint"):
        export_checkpoint(files["config"], tmp_path / "m.pt")


def test_a_network_trained_through_the_initial_guess_is_validated_calibrated_and_evaluated_so(files, reference_run):
    """--input-alignment initial_guess: the network reads each pair through its T_init in
    training, validation, the export's calibration and `dbicp evaluate`; the metadata says so."""
    from dbicp_ros.training.dataset_evaluation import evaluate_dataset
    from dbicp_ros.training.data import PairDataset

    dataset = load_dataset(files["val"])
    stored = dataset.arrays(["T_hat", "T_init"])
    assert np.abs(stored["T_hat"] - stored["T_init"]).max() > 1e-3  # ICP moved every guess
    np.testing.assert_array_equal(PairDataset([dataset], input_alignment="initial_guess").T_input, stored["T_init"])
    np.testing.assert_array_equal(PairDataset([dataset]).T_input, stored["T_hat"])

    out = files["root"] / "through-the-guess"
    args = train_args(files, out, "--init-from", str(reference_run / "best.pt"), "--input-alignment",
                      "initial_guess", epochs=1)
    args.remove("--config")
    args.remove(str(files["config"]))
    assert cli.main(args) == 0
    state = load_checkpoint(out / "best.pt")
    assert state["network_config"]["input_alignment"] == "initial_guess"
    network = load_network(out / "best.pt")
    val = dataset.arrays(["reading_points", "reference_points", "T_init", "xi"])
    torch.set_num_threads(1)
    prediction = mc_predictions(network.model, val["reading_points"], val["reference_points"], val["T_init"], VAL_MC)
    recorded = next(r for r in state["history"] if r["epoch"] == state["best"]["epoch"])
    expected = evaluate(val["xi"], prediction["cov_aleatoric"] + prediction["cov_epistemic"])
    assert recorded["val"]["nll"] == pytest.approx(expected["nll"], rel=1e-9)

    exported = files["root"] / "models" / "through_the_guess.pt"
    assert cli.main(["export", "--checkpoint", str(out / "best.pt"), "--out", str(exported),
                     "--calibrate-on", str(files["val"]), "--calibration-mc-samples", str(VAL_MC)]) == 0
    metadata = json.loads(exported.with_suffix(".json").read_text())
    assert metadata["network_config"]["input_alignment"] == "initial_guess"
    assert metadata["input"]["alignment"] == "initial_guess"
    assert metadata["metrics"]["calibration"]["metrics_before"]["model"]["nll"] == pytest.approx(expected["nll"],
                                                                                                 rel=1e-9)
    report = evaluate_dataset(files["val"], exported, mc_samples=VAL_MC, methods=["model"])
    module, _ = load_model(exported)
    through_guess = mc_predictions(module, val["reading_points"], val["reference_points"], val["T_init"], VAL_MC)
    scored = evaluate(val["xi"], through_guess["cov_aleatoric"] + through_guess["cov_epistemic"])
    assert report["methods"]["model"]["nll"] == pytest.approx(scored["nll"], rel=1e-9)


def test_an_export_names_its_parent_without_the_parents_split_list():
    """Fine-tuning from an exported model: notes.training keeps the parent's name, sha256,
    training-data sha256 and recipe, not its per-set list (the parent's own metadata has it),
    so that a chain of fine-tunings stays within the metadata limit."""
    from dbicp_ros.training.export import _parent_reference

    splits = {"train": [{"name": f"set{k}", "manifest_sha256": "ab" * 32, "num_registrations": 928}
                        for k in range(20)]}
    parent = {"kind": "exported", "path": "models/v2_3.pt", "sha256": "cd" * 32, "config_name": "fast",
              "training_data": {"sha256": "ef" * 32, "recipe": "scripts/recipes/v2_3.yaml", "splits": splits}}
    named = _parent_reference(parent)
    assert named == {**parent, "training_data": {"sha256": "ef" * 32, "recipe": "scripts/recipes/v2_3.yaml"}}
    assert "splits" in parent["training_data"]  # the checkpoint's own record is left as it was
    checkpoint_parent = {"kind": "checkpoint", "sha256": "12" * 32, "training_data": {"train": [{"path": "d"}]}}
    assert _parent_reference(checkpoint_parent) == checkpoint_parent
    assert _parent_reference(None) is None
