"""The exit-code convention of every `dbicp` command (dbicp_ros.cli, commands.exit_codes):
typed errors to codes with a one-line message, Ctrl-C to 130, anything else surfacing as a
bug; real invocations of each command for the codes their inputs give; `dbicp info` on the
shipped model, a tampered copy and a missing one."""
from __future__ import annotations

import importlib
import json
import shutil
from pathlib import Path

import pytest
import yaml

from dbicp_ros import cli
from dbicp_ros.commands import info
from dbicp_ros.commands.exit_codes import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, run_command
from dbicp_ros.errors import ConfigError, InputError, ModelError

pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")

REPO = Path(__file__).resolve().parents[3]


def raising(error: BaseException):
    def func(args):
        raise error
    return func


@pytest.mark.parametrize("error, code", [
    (ConfigError("bad option --x"), EXIT_USAGE),
    (ModelError("model.pt: sha256 mismatch"), EXIT_USAGE),
    (InputError("bag.mcap: corrupt\n  chunk 3"), EXIT_FAILURE),
    (FileNotFoundError("out/x: no such folder"), EXIT_FAILURE),
    (KeyboardInterrupt(), EXIT_INTERRUPTED),
])
def test_typed_errors_become_exit_codes_with_one_line(error, code, capsys):
    assert run_command(raising(error), None, "dbicp demo") == code
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    expected = "dbicp demo: interrupted" if code == EXIT_INTERRUPTED else "dbicp demo: error: "
    assert err.startswith(expected)
    if isinstance(error, InputError):
        assert err.strip() == "dbicp demo: error: bag.mcap: corrupt chunk 3"


@pytest.mark.parametrize("bug", [ValueError("a bug"), TypeError("a bug"), KeyError("a bug")])
def test_any_other_exception_is_a_bug_and_surfaces(bug):
    with pytest.raises(type(bug)):
        run_command(raising(bug), None, "dbicp demo")


def test_return_values_pass_through():
    assert run_command(lambda args: None, None, "dbicp demo") == EXIT_OK
    assert run_command(lambda args: 3, None, "dbicp demo") == 3


@pytest.mark.parametrize("command, argv", [
    ("info", []),
    ("sim", ["--out", "unused"]),
    ("dataset", ["--output", "unused"]),
    ("train", ["--data", "d", "--val", "v", "--out", "o"]),
    ("export", ["--checkpoint", "c.pt", "--out", "m.pt"]),
    ("evaluate", ["--data", "d"]),
])
def test_every_command_follows_the_convention(command, argv, monkeypatch, capsys):
    """cli.main applies the same mapping whatever the command: each module's run replaced
    by one that raises (cli.main builds its parser after the patch)."""
    module = importlib.import_module(f"dbicp_ros.commands.{command}")
    for error, code in ((ConfigError("bad"), EXIT_USAGE), (InputError("unusable"), EXIT_FAILURE),
                        (KeyboardInterrupt(), EXIT_INTERRUPTED)):
        monkeypatch.setattr(module, "run", raising(error))
        assert cli.main([command, *argv]) == code
        assert capsys.readouterr().err.startswith(f"dbicp {command}: ")
    assert cli.main([command, *argv, "--no-such-option"]) == EXIT_USAGE
    assert f"dbicp {command}: error: unrecognized arguments" in capsys.readouterr().err
    assert cli.main([command, "--help"]) == EXIT_OK
    assert "usage: dbicp " + command in capsys.readouterr().out


def test_dbicp_help_names_the_exit_codes(capsys):
    assert cli.main(["--help"]) == EXIT_OK
    text = " ".join(capsys.readouterr().out.split())
    assert "exit codes: 0 done; 1 unusable input data" in text and "130 interrupted" in text


def test_dataset_codes(tmp_path, capsys):
    assert cli.main(["dataset", "--output", str(tmp_path / "a")]) == EXIT_USAGE
    assert "no sources" in capsys.readouterr().err
    assert cli.main(["dataset", "--output", str(tmp_path / "a"), "--sim-world", "street",
                     "--guesses", "0"]) == EXIT_USAGE
    assert cli.main(["dataset", "--output", str(tmp_path / "a"), "--sim-world", "street",
                     "--strategy-params", "{not json"]) == EXIT_USAGE
    assert cli.main(["dataset", "--output", str(tmp_path / "a"), "--source", str(tmp_path / "nowhere"),
                     "--no-progress"]) == EXIT_FAILURE
    assert "nowhere does not exist" in capsys.readouterr().err
    assert cli.main(["dataset", "--output", str(tmp_path / "b"), "--merge-manifests"]) == EXIT_FAILURE
    assert "No such file or directory" in capsys.readouterr().err  # an OSError: exit 1 as well
    (tmp_path / "b").mkdir()
    assert cli.main(["dataset", "--output", str(tmp_path / "b"), "--merge-manifests"]) == EXIT_FAILURE
    assert "no manifest-i-of-n.json files" in capsys.readouterr().err


def test_train_and_export_codes(tmp_path, capsys):
    assert cli.main(["train", "--data", str(tmp_path / "nowhere"), "--val", str(tmp_path / "nowhere"),
                     "--out", str(tmp_path / "run"), "--nproc", "0"]) == EXIT_USAGE
    assert cli.main(["train", "--data", str(tmp_path / "nowhere"), "--val", str(tmp_path / "nowhere"),
                     "--out", str(tmp_path / "run")]) == EXIT_FAILURE
    assert "nowhere" in capsys.readouterr().err
    assert cli.main(["export", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "m.pt")]) == EXIT_USAGE
    assert "checkpoint not found" in capsys.readouterr().err
    assert cli.main(["export", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "m.pt"),
                     "--threads", "0"]) == EXIT_USAGE


@pytest.mark.shipped_model
def test_info_reports_the_shipped_model_verified(capsys):
    assert cli.main(["info"]) == EXIT_OK
    printed = json.loads(capsys.readouterr().out)
    model = printed["model"]
    manifest = json.loads((REPO / "models" / "manifest.json").read_text())
    metadata = json.loads((REPO / "models" / "v2_4.json").read_text())
    assert model["found"] and model["verified"] and model["error"] is None
    assert Path(model["path"]).name == "v2_4.pt" and model["config"] == "fast"
    assert model["sha256"] == manifest["models"]["v2_4.pt"]["sha256"]
    assert model["calibration_std_scale"] == metadata["network_config"]["calibration_std_scale"]
    assert len(model["calibration_std_scale_mean_corrected"]) == 6
    assert model["calibration_deskewed"] == metadata["output"]["calibration_deskewed"] is not None
    assert printed["dbicp_ros"] and "torch" in printed


def test_info_default_is_the_nodes_model_path():
    parameters = yaml.safe_load((REPO / "config" / "covariance_node.yaml").read_text())
    assert info.DEFAULT_MODEL == parameters["covariance_node"]["ros__parameters"]["model_path"]


@pytest.mark.shipped_model
def test_info_reports_a_tampered_or_missing_model(tmp_path, capsys):
    for name in ("realtime.pt", "realtime.json", "manifest.json"):
        shutil.copy(REPO / "models" / name, tmp_path / name)
    data = bytearray((tmp_path / "realtime.pt").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (tmp_path / "realtime.pt").write_bytes(bytes(data))
    assert cli.main(["info", "--model", str(tmp_path / "realtime.pt")]) == EXIT_USAGE
    captured = capsys.readouterr()
    model = json.loads(captured.out)["model"]
    assert model["found"] and not model["verified"] and "sha256" in model["error"]
    assert captured.err.startswith("dbicp info: error: model ") and captured.err.count("\n") == 1
    # a model named on the command line that is not there: an error, not a fallback
    assert cli.main(["info", "--model", str(tmp_path / "absent.pt")]) == EXIT_USAGE
    captured = capsys.readouterr()
    model = json.loads(captured.out)["model"]
    assert not model["found"] and not model["verified"] and model["error"] == "no such file"
    assert captured.err == f"dbicp info: error: model {tmp_path / 'absent.pt'}: no such file\n"
