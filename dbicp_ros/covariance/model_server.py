"""The child's side of ModelProcess: `python -m dbicp_ros.covariance.model_server FD` loads
the model as a LearnedCovariance and answers one pair at a time over the socket FD
(the protocol: docs/architecture.md)."""
from __future__ import annotations

import os
import signal
import sys
from multiprocessing.connection import Connection

from dbicp_ros.covariance.learned import LearnedCovariance
from dbicp_ros.errors import CovarianceInvalid


def _serve(connection: Connection) -> None:
    """The child: take (model_path, icp_config, options, cpus), load the model, say
    ("ready", runtime) or ("failed", why), then answer each (reading, reference, T_init,
    seed) with ("estimate", CovarianceEstimate) or ("invalid", message) until None arrives
    or the socket closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        model_path, icp_config, options, cpus = connection.recv()
    except (EOFError, OSError):
        return
    if cpus:
        os.sched_setaffinity(0, cpus)
    try:
        estimator = LearnedCovariance(model_path, icp_config, worker="thread", **options)
    except Exception as error:  # noqa: BLE001 - the parent reports why the child did not start
        _send(connection, ("failed", f"{type(error).__name__}: {error}"))
        return
    if not _send(connection, ("ready", estimator.runtime)):
        return
    while True:
        try:
            request = connection.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        reading_points, reference_points, T_init, seed = request
        try:
            reply = ("estimate", estimator.predict(reading_points, reference_points, T_init, seed))
        except CovarianceInvalid as error:
            reply = ("invalid", str(error))
        if not _send(connection, reply):
            return


def _send(connection: Connection, message) -> bool:
    """Send `message` to the parent; False when it is gone (the child then just ends)."""
    try:
        connection.send(message)
        return True
    except OSError:  # BrokenPipeError, ConnectionResetError: the parent ended
        return False


if __name__ == "__main__":
    _serve(Connection(int(sys.argv[1])))
    # Nothing is left to save: skip the interpreter's slow teardown of torch and its
    # libraries, so that the caller's close returns at once.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)

