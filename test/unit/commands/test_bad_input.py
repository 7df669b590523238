"""One rule for bad input in every `dbicp` command: an explicitly named model that is
missing is exit 2 (replay, calibrate, info), a missing input exit 1, a scan range beyond the
recording exit 2, each with one line on stderr, no traceback, and all of it decided before
torch or the model loads (each case runs in a fresh interpreter that must not have imported
torch). Then the help: each default stated once, and the flags the commands share."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

import replay_inputs
from dbicp_ros import cli
from dbicp_ros.commands.exit_codes import EXIT_FAILURE, EXIT_OK, EXIT_USAGE

REPO_ROOT = Path(__file__).resolve().parents[3]
RUN_WITHOUT_TORCH = ("import json, sys\n"
                     "from dbicp_ros.cli import main\n"
                     "code = main(sys.argv[1:])\n"
                     "print(json.dumps({'code': code, 'torch': 'torch' in sys.modules}))\n")


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return replay_inputs.write_bag(tmp_path_factory.mktemp("bag") / "drive", replay_inputs.simulate(4), "mcap")


def dbicp_fresh(*args: str, cwd: Path) -> tuple[int, bool, str]:
    """(exit code, whether torch was imported, stderr) of `dbicp ARGS` in a new interpreter."""
    result = subprocess.run([sys.executable, "-c", RUN_WITHOUT_TORCH, *args], capture_output=True, text=True,
                            cwd=cwd, env={"PYTHONPATH": str(REPO_ROOT), "PATH": "/usr/bin:/bin"}, timeout=120)
    outcome = json.loads(result.stdout.strip().splitlines()[-1])
    return outcome["code"], outcome["torch"], result.stderr


def cases(bag: Path, out: Path) -> list[tuple[list[str], int, str]]:
    """(arguments, exit code, what stderr says): the bad inputs a new user meets first."""
    return [
        (["replay", "/no/such", "--out", str(out)], EXIT_FAILURE, "dbicp replay: error: /no/such does not exist"),
        (["replay", str(bag), "--out", str(out), "--model", "/no/such.pt"], EXIT_USAGE,
         "dbicp replay: error: --model /no/such.pt: model_path '/no/such.pt' resolves to /no/such.pt, which does "
         "not exist"),
        (["replay", str(bag), "--out", str(out), "--model", "v9.pt"], EXIT_USAGE,
         "dbicp replay: error: --model v9.pt: model_path 'v9.pt' resolves to"),
        (["replay", str(bag), "--out", str(out), "--end", "300"], EXIT_USAGE,
         "dbicp replay: error: --end 300 must lie in (0, 4]"),
        (["replay", str(bag), "--out", str(out), "--methods", "magic"], EXIT_USAGE,
         "dbicp replay: error: --methods: unknown method(s) ['magic']"),
        (["calibrate", "/no/such", "--out", str(out / "m.pt")], EXIT_FAILURE,
         "dbicp calibrate: error: /no/such does not exist"),
        (["calibrate", str(bag), "--out", str(out / "m.pt"), "--model", "/no/such.pt"], EXIT_USAGE,
         "dbicp calibrate: error: --model /no/such.pt:"),
        (["info", "--model", "/no/such.pt"], EXIT_USAGE, "dbicp info: error: model /no/such.pt: no such file"),
        (["play", "/no/such"], EXIT_FAILURE, "dbicp play: error: /no/such does not exist"),
        (["play", str(bag), "--rate", "0"], EXIT_USAGE, "dbicp play: error: --rate must be > 0"),
    ]


def test_bad_input_is_one_line_and_decided_before_the_model_loads(bag, tmp_path):
    for args, code, message in cases(bag, tmp_path / "out"):
        got, torch_loaded, stderr = dbicp_fresh(*args, cwd=tmp_path)
        assert (got, torch_loaded) == (code, False), (args, stderr)
        assert stderr.startswith(message) and stderr.count("\n") == 1 and "Traceback" not in stderr, (args, stderr)
    assert not (tmp_path / "out").exists()


def test_the_default_model_missing_is_no_error_for_info(tmp_path, monkeypatch, capsys):
    """Only a model the user named is an error; the default one missing is reported, exit 0."""
    from dbicp_ros import model_paths

    monkeypatch.setattr(model_paths, "SOURCE_TREE_MODELS", tmp_path)
    assert cli.main(["info"]) == EXIT_OK
    model = json.loads(capsys.readouterr().out)["model"]
    assert not model["found"] and "falls back to hessian" in model["error"]


def subcommand_parsers():
    return cli.build_parser()._subparsers._group_actions[0].choices


@pytest.mark.parametrize("name", list(cli.COMMANDS))
def test_each_default_is_stated_once_and_the_real_one(name, capsys):
    parser = subcommand_parsers()[name.replace("_", "-")]
    help_text = " ".join(parser.format_help().split())
    assert "(default: None)" not in help_text
    for action in parser._actions:
        text = parser._get_formatter()._expand_help(action) if action.help else ""
        assert len(re.findall(r"\bdefault:", text)) <= 1, (name, action.option_strings, text)
        if action.required:
            assert "default:" not in text, (name, action.option_strings)


def test_the_real_defaults_of_the_replay_options():
    from dbicp_ros.settings import CovarianceSettings

    parser = subcommand_parsers()["replay"]
    helps = {a.option_strings[0]: parser._get_formatter()._expand_help(a) for a in parser._actions if a.option_strings}
    assert f"else {CovarianceSettings().mc_samples})" in helps["--mc-samples"]
    assert f"else {CovarianceSettings().model_path})" in helps["--model"]
    assert "default:" not in helps["--out"]


def test_common_flags_are_the_same_across_subcommands():
    """--no-progress wherever a command draws a progress bar, --out for the output everywhere."""
    parsers = subcommand_parsers()
    for name in ("sim", "dataset", "train", "evaluate", "replay", "calibrate", "fuse", "play"):
        assert "--no-progress" in parsers[name]._option_string_actions, name
    for name in ("sim", "dataset", "train", "export", "replay", "calibrate", "fuse"):
        assert "--out" in parsers[name]._option_string_actions, name
    args = cli.build_parser().parse_args(["sim", "--out", "x", "--no-progress"])
    assert args.no_progress is True
    assert cli.build_parser().parse_args(["dataset", "--out", "d"]).output == "d"
