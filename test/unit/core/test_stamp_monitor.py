"""StampMonitor: the sensor period, scans missing upstream and the input rate."""
from __future__ import annotations

import pytest

from dbicp_ros.stamp_monitor import StampMonitor


def test_a_steady_stream_has_its_period_and_no_missing_scans():
    monitor = StampMonitor()
    for k in range(30):
        assert monitor.observe(10.0 + 0.1 * k, now=0.1 * k) == 0
    assert monitor.period_s == pytest.approx(0.1)
    assert monitor.missing_total == 0 and monitor.received_total == 30
    assert monitor.input_rate_hz(now=2.9) == pytest.approx(10.0)


def test_lost_scans_are_counted_from_the_stamp_steps():
    """13 of 30 scans arrive (the README's DDS symptom): 17 missing, counted where they were lost."""
    monitor = StampMonitor()
    arrived = [0, 1, 2, 3, 5, 8, 9, 12, 16, 20, 21, 25, 29]
    missing = [monitor.observe(0.2 * k, now=0.2 * k) for k in arrived]
    assert sum(missing) == monitor.missing_total == 30 - len(arrived)
    assert missing[4] == 1 and missing[5] == 2 and missing[8] == 3
    assert monitor.period_s == pytest.approx(0.2)
    assert monitor.missing_recent(now=29 * 0.2) == 17
    assert monitor.missing_recent(now=29 * 0.2 + 10.1) == 0  # out of the 10 s window


def test_a_stall_counts_the_scans_it_swallowed_and_does_not_change_the_period():
    monitor = StampMonitor()
    for k in range(10):
        monitor.observe(0.1 * k, now=0.1 * k)
    assert monitor.observe(0.9 + 30.0, now=31.0) == 299
    assert monitor.period_s == pytest.approx(0.1)


def test_stamps_going_back_are_not_steps():
    monitor = StampMonitor()
    for stamp in (5.0, 5.1, 5.2, 5.2, 0.0, 0.1, 0.2, float("nan"), 0.3):
        assert monitor.observe(stamp, now=stamp) == 0
    assert monitor.non_increasing_total == 2 and monitor.missing_total == 0


def test_bad_arguments_are_refused():
    for kwargs in ({"window": 0}, {"gap_factor": 1.0}, {"rate_window_s": 0.0}):
        with pytest.raises(ValueError, match="StampMonitor"):
            StampMonitor(**kwargs)
