"""Fault injection over real DDS: the installed covariance_node recovers from every event a
robot or a bag throws at it, and /diagnostics counts each one.

One publisher sends, in this order: good scans with malformed clouds, a duplicate stamp and
a reordered stamp among them; a 30 s gap in the stamps; a loop restart (the stamps and the
drive start again, as `ros2 bag play --loop` does); finally a burst faster than the node
processes. After each event at least 90% of the good scans must be answered with valid
odometry (finite, symmetric positive definite covariances), the drop counters must match
what was sent, and in the burst the newest scan wins.
"""
from __future__ import annotations


import numpy as np
import pytest

from test_node_e2e import (DISCOVERY_TIMEOUT_S, NUM_SCANS, SCAN_TIMEOUT_S, Probe, clean_log, cloud, cloud_without_z,
                           drive, node_log, start_node, stop, stop_cleanly)

GAP_S = 30.0
BURST = 12

__all__ = ["drive"]  # the module-scoped fixture of test_node_e2e, used here too


def check_message(msg) -> None:
    """Every covariance that leaves the node: finite, symmetric, positive definite."""
    for flat in (msg.pose.covariance, msg.twist.covariance):
        cov = np.reshape(np.asarray(flat), (6, 6))
        assert np.isfinite(cov).all()
        np.testing.assert_array_equal(cov, cov.T)
        np.linalg.cholesky(cov)
    p = msg.pose.pose.position
    assert np.isfinite([p.x, p.y, p.z]).all()


@pytest.mark.ros
def test_node_recovers_from_every_fault(ros_env, tmp_path, drive):
    from dbicp_ros.ros.conversions import stamp_to_seconds

    stamps, scans, _ = drive
    process = start_node(ros_env, tmp_path / "node.log", "covariance_source:=hessian",
                         "points_qos.reliability:=reliable", "points_qos.depth:=50")
    probe = Probe("fault_probe")
    sent = 0

    def send(msg, wait: bool = True):
        nonlocal sent
        probe.points.publish(msg)
        sent += 1
        if wait:
            probe.spin_until(lambda: len(probe.diagnostics) >= sent, SCAN_TIMEOUT_S, process,
                             f"diagnostics of message {sent}")

    def answered(stamp_list) -> int:
        published = {round(stamp_to_seconds(m.header.stamp), 6) for m in probe.odom}
        return sum(round(s, 6) in published for s in stamp_list)

    try:
        probe.spin_until(probe.discovered, DISCOVERY_TIMEOUT_S, process, "discovery")
        # 1. good scans with malformed clouds, a duplicate and a reordered stamp among them.
        first_pass = []
        for k in range(6):
            send(cloud(scans[k], stamps[k]))
            first_pass.append(stamps[k])
            if k == 2:
                nan_cloud = np.full((5000, 3), np.nan)
                for bad in (cloud_without_z(stamps[k] + 0.01), cloud(np.zeros((0, 3)), stamps[k] + 0.02),
                            cloud(nan_cloud, stamps[k] + 0.03), cloud(scans[k][:10], stamps[k] + 0.04)):
                    send(bad)
            if k == 3:
                send(cloud(scans[k], stamps[k]))                           # duplicate stamp
                send(cloud(scans[k - 1], 0.5 * (stamps[k - 1] + stamps[k])))  # reordered, older
        assert answered(first_pass[1:]) >= 0.9 * 5, node_log(process)
        # 2. a 30 s gap in the stamps (a sensor that stalls, a paused bag).
        after_gap = [stamps[k] + GAP_S for k in range(6, NUM_SCANS)]
        for k, stamp in zip(range(6, NUM_SCANS), after_gap):
            send(cloud(scans[k], stamp))
        assert answered(after_gap) >= 0.9 * len(after_gap), node_log(process)
        # 3. a loop restart: the stamps jump back to the first scan's, the drive restarts.
        for k in range(NUM_SCANS):
            send(cloud(scans[k], stamps[k]))
        assert answered(stamps[1:]) >= 0.9 * NUM_SCANS, node_log(process)
        status = probe.diagnostics[-1]
        assert status["resets"] == "1" and status["dropped_scans.decode_failed"] == "1"
        assert status["dropped_scans.too_few_points"] == "3"
        assert status["dropped_scans.stamp_not_increasing"] == "2"
        assert status["dropped_scans.registration_failed"] == "0"
        assert status["dropped_scans.registration_diverged"] == "0"
        assert int(status["scans_missing_upstream_total"]) > 100  # the 30 s gap, at 10 Hz
        # 4. a burst faster than the node processes: the newest scan wins, stale ones count.
        burst_stamps = [stamps[-1] + 0.1 * (k + 1) for k in range(BURST)]
        burst = [cloud(scans[-1], stamp) for stamp in burst_stamps]  # built first: sent back to back
        for msg in burst:
            send(msg, wait=False)

        def settled() -> bool:
            last = probe.diagnostics[-1] if probe.diagnostics else {}
            return (int(last.get("scans_received", 0)) == sent
                    and int(last["scans_processed"]) + int(last["dropped_scans.stale"]) == sent)

        probe.spin_until(settled, 3 * SCAN_TIMEOUT_S, process, "every burst scan processed or counted stale")
        last = probe.diagnostics[-1]
        assert int(last["dropped_scans.stale"]) >= 1, last
        assert answered(burst_stamps[-1:]) == 1, node_log(process)  # the newest is never stale
        for msg in probe.odom:
            check_message(msg)
        stop_cleanly(process)
    finally:
        stop(process)
        probe.close()
    log = clean_log(tmp_path / "node.log")
    assert "time jump back" in log and "shutting down:" in log
