"""The installed covariance_node on a bad command line, parameter file or model: a real
help, exit code 2 with one error line and no traceback, and no Fast DDS shared-memory
segment left in /dev/shm by a start that failed (counted before and after). The same
parameter file judged as `dbicp replay` judges it (strict_parameters)."""
from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import pytest

import shm_segments
from dbicp_ros.registration import ICPConfig

REPO_ROOT = Path(__file__).resolve().parents[2]
EXECUTABLE = REPO_ROOT / ".venv" / "bin" / "covariance_node"
CONFIG = REPO_ROOT / "config" / "covariance_node.yaml"
START_TIMEOUT_S = 90.0


def run_node(env: dict, *args: str, timeout: float = START_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([str(EXECUTABLE), *args], env=env, capture_output=True, text=True, timeout=timeout,
                          cwd=REPO_ROOT)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    """A tiny network (random weights) exported with the node's ICP settings."""
    import torch

    import tiny_network
    from dbicp_ros.model import build_model, export_model

    folder = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    return export_model(build_model(tiny_network.TINY_2048), folder / "tiny.pt", icp_config=ICPConfig.from_yaml(CONFIG),
                        manifest_path=folder / "manifest.json").model_path


@pytest.mark.parametrize("args", [["--help"], ["--ros-args", "--help"], ["-h"]], ids=["help", "ros_args_help", "h"])
def test_help_prints_the_usage_and_starts_nothing(ros_env, args):
    before = shm_segments.segments()
    result = run_node(ros_env, *args, timeout=30)
    assert result.returncode == 0 and result.stderr == ""
    assert result.stdout.startswith("usage: covariance_node") and "publish_path = false" in result.stdout
    assert "exit codes:" in result.stdout
    assert shm_segments.segments() - before == set()  # not even a participant was made


def bad_command_lines(tmp_path: Path, tiny_model: Path) -> list[tuple[list[str], str]]:
    """(arguments, the one error line's start) of the command lines a new user gets wrong."""
    broken = tmp_path / "broken.yaml"
    broken.write_text("covariance_node:\n  ros__parameters:\n    mc_samples: [1, 2\n")
    mixed = tmp_path / "mixed.yaml"
    mixed.write_text("covariance_node:\n  ros__parameters:\n    base_to_sensor:\n      xyz: [0, 0, 1.73]\n")
    return [
        (["--ros-args", "--params-file", str(tmp_path / "missing.yaml")],
         f"covariance_node: error: cannot read parameter file {tmp_path / 'missing.yaml'}: No such file or directory"),
        (["--ros-args", "--params-file", str(broken)],
         f"covariance_node: error: cannot read parameter file {broken}: not valid YAML:"),
        (["--ros-args", "--params-file", str(mixed)],
         f"covariance_node: error: parameter file {mixed}: covariance_node: base_to_sensor.xyz: [0, 0, 1.73] mixes"),
        (["--ros-args", "--no-such-flag"], "covariance_node: error: unknown ROS argument '--no-such-flag'"),
        (["--ros-args", "-p", "mc_samples"], "covariance_node: error: --ros-args -p mc_samples: expected NAME:=VALUE"),
        (["points:=/velodyne_points"], "covariance_node: error: unrecognized argument 'points:=/velodyne_points'"),
    ]


def test_a_bad_command_line_is_one_line_and_exit_2(ros_env, tmp_path, tiny_model):
    for args, message in bad_command_lines(tmp_path, tiny_model):
        before = shm_segments.segments()
        result = run_node(ros_env, *args, timeout=30)
        assert result.returncode == 2, (args, result.stderr)
        assert result.stderr.startswith(message) and result.stderr.count("\n") == 1, (args, result.stderr)
        assert "Traceback" not in result.stderr and result.stdout == ""
        assert shm_segments.left_behind(before) == set(), args


@pytest.mark.parametrize("override, message", [
    ("model_path:=/nonexistent/absent.pt", "model '/nonexistent/absent.pt' resolves to /nonexistent/absent.pt, "
                                           "which does not exist"),
    ("model_path:=v9.pt", "model 'v9.pt' resolves to"),
    ("icp.num_samples:=1024", "icp.num_samples: node 1024, model 2048"),
    ("mc_sample:=5", "unknown parameter mc_sample (did you mean mc_samples?) (strict_parameters: true)"),
], ids=["missing_model", "missing_relative_model", "model_for_other_icp_settings", "strict_typo"])
def test_a_start_that_fails_is_exit_2_and_leaves_no_shared_memory(ros_env, tiny_model, override, message):
    """covariance_source auto (the default) with a model the user named: no fallback. Each
    failed start releases its participant: no /dev/shm segment is left."""
    before = shm_segments.segments()
    model = [] if override.startswith("model_path") else ["-p", f"model_path:={tiny_model}"]
    result = run_node(ros_env, "--ros-args", "--params-file", str(CONFIG), *model, "-p", override,
                      "-p", "strict_parameters:=true")
    assert result.returncode == 2, result.stderr
    fatal = [line for line in result.stderr.splitlines() if "[FATAL]" in line]
    assert len(fatal) == 1 and message in fatal[0] and "invalid configuration" in fatal[0], result.stderr
    assert "Traceback" not in result.stderr and "[ERROR]" not in result.stderr
    time.sleep(0.5)
    assert shm_segments.left_behind(before) == set()


def test_a_parameter_file_is_judged_as_replay_judges_it(ros_env, tmp_path):
    """strict_parameters false (the default): a typo and a file keyed under another node are
    warnings, word for word those of `dbicp replay`, and the node runs."""
    from dbicp_ros.settings import load_settings

    other = tmp_path / "ekf.yaml"
    other.write_text("ekf_node:\n  ros__parameters:\n    frequency: 30.0\n")
    typo = tmp_path / "typo.yaml"
    typo.write_text("covariance_node:\n  ros__parameters:\n    covariance_source: hessian\n    mc_sample: 5\n")
    replay_warnings: list[str] = []
    load_settings(other, on_warning=replay_warnings.append)
    load_settings(typo, on_warning=replay_warnings.append)
    process = subprocess.Popen([str(EXECUTABLE), "--ros-args", "--params-file", str(other), "--params-file",
                                str(typo)], env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               cwd=REPO_ROOT)
    log = ""
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while "subscribed to" not in log:
            assert process.poll() is None and time.monotonic() < deadline, log
            log += process.stdout.readline()
        process.send_signal(signal.SIGINT)
        log += process.communicate(timeout=30)[0]
        assert process.returncode == 0, log
    finally:
        if process.poll() is None:
            process.kill()
    warnings = [line.split("]: ", 1)[1] for line in log.splitlines() if line.startswith("[WARN]")]
    assert warnings == replay_warnings, log
    assert "Traceback" not in log
