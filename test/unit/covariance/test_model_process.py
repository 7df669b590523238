"""The learned model in a process of its own (dbicp_ros/covariance/model_process.py): a
model read through the initial guess predicts in a child process while ICP runs, with the
covariances the thread gives; a child that dies, hangs or cannot start is a counted
fallback or a clear error, never a crash or a lost scan. Real child processes, real
TorchScript files (a tiny network of the paper's topology)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from dbicp_ros.covariance.model_process import ModelProcess, ModelProcessFailed
from dbicp_ros.errors import ConfigError, ModelError
from dbicp_ros.odometry import LidarOdometry

from test_learned_covariance import ICP, T_BASE_SENSOR, TINY, export_tiny, model_estimator
from test_learned_covariance import result_from_a_guess, scans  # noqa: F401 - fixtures

pytestmark = [pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning"),
              pytest.mark.usefixtures("one_torch_thread")]


@pytest.fixture(scope="module")
def guess_model(tmp_path_factory):
    return export_tiny(tmp_path_factory.mktemp("process_models"), "initial_guess",
                       config=TINY.replace(input_alignment="initial_guess"))


@pytest.fixture(scope="module")
def plain_model(tmp_path_factory):
    return export_tiny(tmp_path_factory.mktemp("plain_models"), "tiny")


def _exited(pid: int, within_s: float = 10.0) -> bool:
    """Whether process `pid` has ended (reaped, or a zombie its parent has not reaped yet)
    within `within_s` seconds."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as stat:
                if stat.read().rsplit(")", 1)[1].split()[0] == "Z":
                    return True
        except FileNotFoundError:
            return True
        time.sleep(0.05)
    return False


def test_the_odometry_gets_the_covariances_of_the_thread_from_the_process(guess_model, scans):
    in_process = model_estimator(guess_model, seed=3, worker="process")
    assert in_process.worker == "process" and in_process.describe()["worker"] == "process"
    pid = in_process.worker_pid
    assert pid is not None and pid != os.getpid()
    assert f"in process {pid}" in in_process.worker_text()
    odometry = LidarOdometry(ICP, in_process, T_BASE_SENSOR)
    updates = [odometry.process(points, 0.1 * k) for k, points in enumerate(scans)]
    threaded = model_estimator(guess_model, seed=3, worker="thread")
    again = LidarOdometry(ICP, threaded, T_BASE_SENSOR)
    repeated = [again.process(points, 0.1 * k) for k, points in enumerate(scans)]
    odometry.close()
    again.close()
    assert in_process.pairs_prepared == threaded.pairs_prepared == len(scans) - 1
    assert in_process.worker_failures == 0 and in_process.last_worker_failure is None
    for first, second in zip(updates[1:], repeated[1:]):
        np.testing.assert_array_equal(first.covariance.cov, second.covariance.cov)
        np.testing.assert_array_equal(first.covariance.mean, second.covariance.mean)
        assert first.covariance.timings_ms["model_inference"] > 0.0  # measured in the child
    # close stops the child; the estimator goes on, predicting here
    assert _exited(pid) and in_process.worker_pid is None
    assert in_process(updates[1].result).cov.shape == (6, 6)


@pytest.mark.parametrize("when", ["before the pair is sent", "while it predicts"])
def test_a_killed_process_is_counted_and_its_pair_predicted_here(guess_model, result_from_a_guess, when):
    result = result_from_a_guess
    estimator = model_estimator(guess_model, seed=5, worker="process")
    reference = model_estimator(guess_model, seed=5, worker="thread")
    expected = [reference(result), reference(result)]
    pid = estimator.worker_pid
    if when == "before the pair is sent":
        os.kill(pid, signal.SIGKILL)
        assert _exited(pid)
    estimator.prepare_pair(result.reading_points, result.reference_points, result.T_init)
    if when == "while it predicts":
        os.kill(pid, signal.SIGKILL)
    got = estimator(result)
    # the pair the child held is predicted here with the seed drawn for it: the same covariance
    np.testing.assert_array_equal(got.cov, expected[0].cov)
    assert estimator.worker_failures == 1 and estimator.worker == "thread"
    assert str(pid) in estimator.last_worker_failure
    assert "process failed" in estimator.worker_text()
    # later pairs run on the thread, still beside ICP
    estimator.prepare_pair(result.reading_points, result.reference_points, result.T_init)
    np.testing.assert_array_equal(estimator(result).cov, expected[1].cov)
    assert estimator.worker_failures == 1 and estimator.pairs_prepared == 2
    estimator.close()
    reference.close()


def test_a_process_that_does_not_answer_is_stopped_and_reported(guess_model, result_from_a_guess):
    result = result_from_a_guess
    process = ModelProcess(guess_model, ICP, {"mc_samples": 3, "warmup": False})
    assert process.wait_ready() == "compiled" == process.runtime
    process.submit(result.reading_points, result.reference_points, result.T_init, 1)
    assert process.result().cov.shape == (6, 6)  # (TorchScript's first calls take a second)
    process.reply_timeout_s = 1.0
    os.kill(process.pid, signal.SIGSTOP)  # alive, but it never answers
    process.submit(result.reading_points, result.reference_points, result.T_init, 2)
    with pytest.raises(ModelProcessFailed, match=r"no prediction answer within 1 s"):
        process.result()
    assert _exited(process.pid) and not process.alive
    process.close()  # idempotent


def test_a_process_that_cannot_start_says_why(guess_model, tmp_path):
    missing = ModelProcess(tmp_path / "missing.pt", ICP, {"mc_samples": 3, "warmup": False})
    with pytest.raises(ModelProcessFailed, match=r"did not start: ModelError: model file not found"):
        missing.wait_ready()
    assert _exited(missing.pid)
    with pytest.raises(ConfigError, match="worker must be one of process, thread"):
        model_estimator(guess_model, worker="fork")


def test_a_model_whose_process_cannot_start_is_a_model_error(guess_model, monkeypatch):
    monkeypatch.setattr(sys, "executable", "/bin/false")  # the child's interpreter exits at once, code 1
    with pytest.raises(ModelError, match=r"did not start: model process \d+: it exited \(exit code 1\)"):
        model_estimator(guess_model, worker="process")


def test_a_model_process_that_ends_before_its_settings_arrive_is_a_model_error(guess_model, monkeypatch):
    """The child can end before the parent has sent it the model's settings: the same error."""
    start = subprocess.Popen

    def start_and_wait_for_the_end(*args, **kwargs):
        process = start(*args, **kwargs)
        process.wait()
        return process

    monkeypatch.setattr(sys, "executable", "/bin/false")
    monkeypatch.setattr(subprocess, "Popen", start_and_wait_for_the_end)
    with pytest.raises(ModelError, match=r"did not start: model process \d+: it exited \(exit code 1\)"):
        model_estimator(guess_model, worker="process")


def test_a_model_read_through_t_hat_starts_no_process(plain_model, result_from_a_guess):
    estimator = model_estimator(plain_model, seed=1, worker="process")
    assert estimator.worker == "none" and estimator.worker_pid is None
    assert estimator.worker_text() == "predicting after ICP"
    assert estimator(result_from_a_guess).cov.shape == (6, 6)
