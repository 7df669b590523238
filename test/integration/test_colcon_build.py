"""The `ros2 run` layout: `colcon build` of the package in a fresh workspace installs the
executable into lib/dbicp_ros, the ament index marker, package.xml, config, launch and models
into share/dbicp_ros; the installed covariance_node starts, joins the ROS graph and stops
cleanly on SIGINT."""
from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REPO_ROOT

PACKAGE = "dbicp_ros"
# What the package tree consists of; the build sees only these (no .venv, no .git).
PACKAGE_ENTRIES = ("package.xml", "setup.py", "setup.cfg", "requirements", "resource", PACKAGE, "config",
                   "launch", "models")


def _colcon() -> str:
    colcon = Path(sys.executable).with_name("colcon")
    if not colcon.exists():
        pytest.skip("colcon is not installed in this environment")
    return str(colcon)


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory) -> Path:
    """Build the package with colcon in a temporary workspace; return its install/ prefix."""
    workspace = tmp_path_factory.mktemp("colcon_ws")
    source = workspace / "src" / PACKAGE
    source.mkdir(parents=True)
    for entry in PACKAGE_ENTRIES:
        origin = REPO_ROOT / entry
        if origin.is_dir():
            shutil.copytree(origin, source / entry,
                            ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        elif origin.exists():
            shutil.copy2(origin, source / entry)
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    completed = subprocess.run(
        [_colcon(), "build", "--packages-select", PACKAGE, "--event-handlers", "console_direct-"],
        cwd=workspace, env=env, capture_output=True, text=True, timeout=240)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    return workspace / "install" / PACKAGE


def test_installed_tree_has_ros2_run_layout(colcon_install: Path):
    executable = colcon_install / "lib" / PACKAGE / "covariance_node"
    assert executable.is_file() and os.access(executable, os.X_OK)
    assert (colcon_install / "lib" / PACKAGE / "dbicp").is_file()
    share = colcon_install / "share" / PACKAGE
    assert (colcon_install / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file()
    assert (share / "package.xml").is_file()
    assert (share / "config" / "covariance_node.yaml").is_file()
    assert (share / "config" / "fastdds_shm.xml").is_file()
    for name in ("covariance_node.rviz", "foxglove_layout.json", "presets/ouster_64.yaml", "presets/README.md"):
        assert (share / "config" / name).is_file(), name  # the viewers' layouts and the sensor presets
    assert (share / "launch" / "covariance_node.launch.py").is_file()
    shipped_models = sorted(p.name for p in (REPO_ROOT / "models").glob("*.*"))
    assert shipped_models, "models/ ships nothing"
    assert sorted(p.name for p in (share / "models").iterdir()) == shipped_models


def test_installed_covariance_node_starts_and_stops_cleanly(colcon_install: Path, ros_env, tmp_path):
    """The installed executable with the installed parameter file: it joins the graph, loads
    the shipped model (read through the initial guess: predicted in a process of its own,
    started from the installed package), subscribes, and stops on SIGINT with exit 0."""
    import rclpy

    env = dict(ros_env)
    site = next((colcon_install / "lib").glob("python3*/site-packages"))
    env["PYTHONPATH"] = f"{site}{os.pathsep}{env.get('PYTHONPATH', '')}"
    env["AMENT_PREFIX_PATH"] = f"{colcon_install}{os.pathsep}{env.get('AMENT_PREFIX_PATH', '')}"
    executable = colcon_install / "lib" / PACKAGE / "covariance_node"
    params = colcon_install / "share" / PACKAGE / "config" / "covariance_node.yaml"
    log_path = tmp_path / "node.log"
    with open(log_path, "w") as log:
        process = subprocess.Popen([str(executable), "--ros-args", "--params-file", str(params)],
                                   env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
    rclpy.init()
    observer = rclpy.create_node("colcon_test_observer")
    try:
        deadline = time.monotonic() + 30.0
        seen = False
        while time.monotonic() < deadline and process.poll() is None:
            if "covariance_node" in observer.get_node_names():
                seen = True
                break
            rclpy.spin_once(observer, timeout_sec=0.1)
        assert seen, "installed covariance_node did not join the ROS graph"
        deadline = time.monotonic() + 120.0  # the model's load and warm-up, here and in its process
        while "subscribed to" not in log_path.read_text() and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        process.send_signal(signal.SIGINT)
        process.wait(timeout=20)
        output = log_path.read_text()
        assert process.returncode == 0, output
        assert "Traceback" not in output, output
        started = re.search(r"predicting beside ICP in process (\d+)", output)
        assert started, output
        child_cmdline = Path(f"/proc/{started.group(1)}/cmdline")
        assert not child_cmdline.exists() or b"model_process" not in child_cmdline.read_bytes()  # stopped
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        observer.destroy_node()
        rclpy.shutdown()
