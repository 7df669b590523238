"""The parent's side of a learned model in a process of its own, so that the model predicts
beside ICP without sharing Python's interpreter lock with it.

`ModelProcess(model_path, icp_config, options, cpus)` starts
`python -m dbicp_ros.covariance.model_server FD` (a fresh interpreter, not a fork: forking
a process that runs DDS threads is unsafe) and talks to it over a socket pair:
`submit(reading_points, reference_points, T_init, seed)` returns at once, `result()` waits
for the CovarianceEstimate. A child that dies, hangs or does not start raises
ModelProcessFailed; the caller then predicts in its own process. docs/architecture.md has
the protocol and the life cycle.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from dbicp_ros.errors import CovarianceInvalid

START_TIMEOUT_S = 180.0  # import torch, load and compile the model, warm-up passes
REPLY_TIMEOUT_S = 10.0   # one prediction takes milliseconds; this is a stuck or dead child
STOP_TIMEOUT_S = 5.0
SERVER_MODULE = "dbicp_ros.covariance.model_server"  # the child's entry point
NOT_STARTED = "the model's process did not start"  # how every failure to start begins


class ModelProcessFailed(RuntimeError):
    """The model's process is gone, did not start or did not answer."""


class ModelProcess:
    """A child process holding a LearnedCovariance of `model_path` (module docstring).

    Args:
        model_path: the model file (verified again in the child).
        icp_config: the ICPConfig of the registrations (checked against the model's).
        options: LearnedCovariance keyword arguments for the child (mc_samples,
            num_threads, mean_correction, model_runtime, warmup); its seed is not used
            (each request carries one).
        cpus: CPUs for the child, or None to leave it where the parent's mask puts it.
        reply_timeout_s: longest wait for one answer before the child counts as failed.

    Attributes: pid, runtime (the child's `LearnedCovariance.runtime`, after `wait_ready`).
    """

    def __init__(self, model_path, icp_config, options: Mapping[str, Any], cpus: frozenset[int] | None = None,
                 reply_timeout_s: float = REPLY_TIMEOUT_S):
        parent_end, child_end = socket.socketpair()
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-m", SERVER_MODULE, str(child_end.fileno())], pass_fds=(child_end.fileno(),),
                env=_child_environment(), stdin=subprocess.DEVNULL)
        finally:
            child_end.close()
        self._connection = Connection(parent_end.detach())
        self.pid = self._process.pid
        self.runtime: str | None = None
        self.reply_timeout_s = float(reply_timeout_s)
        self._awaiting = False
        self._closed = False
        try:
            self._connection.send((str(model_path), icp_config, dict(options),
                                   None if cpus is None else sorted(cpus)))
        except (OSError, ValueError) as error:  # the child ended before it read them
            code = self._wait_exit_code()
            self._fail_to_start(f"it exited (exit code {code})" if code is not None
                                else f"sending the model's settings failed: {error}")

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> str:
        """Wait until the child has loaded its model; returns its runtime. ModelProcessFailed
        (with the child's error when it sent one) when it did not start."""
        try:
            kind, detail = self._receive(timeout_s, "start")
        except ModelProcessFailed as failure:  # it exited or never answered
            raise ModelProcessFailed(f"{NOT_STARTED}: {failure}") from None
        if kind != "ready":
            self.close(force=True)
            raise ModelProcessFailed(f"{NOT_STARTED}: {detail}")
        self.runtime = str(detail)
        return self.runtime

    def submit(self, reading_points: np.ndarray, reference_points: np.ndarray, T_init: np.ndarray,
               seed: int | None) -> None:
        """Send one pair; the answer is taken by `result`. At most one request is in
        flight: a second `submit` first waits for the first's answer (and drops it)."""
        if self._awaiting:
            self.result()
        try:
            self._connection.send((reading_points, reference_points, T_init, seed))
        except (OSError, ValueError) as error:  # BrokenPipeError, a closed connection
            self._fail(f"sending the pair failed: {error}")
        self._awaiting = True

    def result(self):
        """The CovarianceEstimate of the last submitted pair (unchecked); CovarianceInvalid
        when the child's model refused the pair, ModelProcessFailed when the child failed."""
        if not self._awaiting:
            raise RuntimeError("ModelProcess.result called without a submitted pair")
        self._awaiting = False
        kind, detail = self._receive(self.reply_timeout_s, "prediction")
        if kind == "estimate":
            return detail
        if kind == "invalid":
            raise CovarianceInvalid(detail)
        self._fail(f"unexpected answer {kind!r}")

    @property
    def alive(self) -> bool:
        return not self._closed and self._process.poll() is None

    def close(self, force: bool = False) -> None:
        """Stop the child: ask it to exit, then terminate and kill it if it does not (with
        `force`, kill it at once: a child that failed). Idempotent."""
        if self._closed:
            return
        self._closed = True
        if not force:
            try:
                self._connection.send(None)
            except (OSError, ValueError):
                pass
        for stop in ((self._process.kill,) if force else (None, self._process.terminate, self._process.kill)):
            if stop is not None:
                stop()
            try:
                self._process.wait(STOP_TIMEOUT_S)
                break
            except subprocess.TimeoutExpired:
                continue
        self._connection.close()

    def _receive(self, timeout_s: float, what: str):
        """The child's next (kind, detail) message; ModelProcessFailed when none comes."""
        try:
            if not self._connection.poll(timeout_s):
                self._fail(f"no {what} answer within {timeout_s:g} s")
            message = self._connection.recv()
        except (EOFError, OSError, ValueError) as error:
            code = self._wait_exit_code()
            self._fail(f"it exited (exit code {code})" if code is not None else f"the pipe failed: {error!r}")
        if not (isinstance(message, tuple) and len(message) == 2):
            self._fail(f"unexpected message {type(message).__name__}")
        return message

    def _wait_exit_code(self) -> int | None:
        """The child's exit code once it has ended (a moment after its end of the socket
        closed), None while it runs."""
        try:
            return self._process.wait(0.5)
        except subprocess.TimeoutExpired:
            return None

    def _fail(self, reason: str):
        self.close(force=True)
        raise ModelProcessFailed(f"model process {self.pid}: {reason}")

    def _fail_to_start(self, reason: str):
        self.close(force=True)
        raise ModelProcessFailed(f"{NOT_STARTED}: model process {self.pid}: {reason}")


def _child_environment() -> dict[str, str]:
    """This environment with the folder holding this dbicp_ros package first on PYTHONPATH,
    so that the child imports the same code however this process found it."""
    environment = dict(os.environ)
    package_root = str(Path(__file__).resolve().parents[2])
    paths = [package_root] + [p for p in environment.get("PYTHONPATH", "").split(os.pathsep) if p]
    environment["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))
    return environment
