"""What arrives at the node's input: the scan rate and the scans lost before they arrive.

ROS-free, fed one call per received scan message (before it is decoded), so that scans lost
upstream (a DDS transport that drops large messages, a stalled driver) are visible even
though the node never saw them: `period_s` (median step between stamps), `missing_total`
and `missing_recent` (a step of k periods counts k - 1 missing scans), `input_rate_hz`
(arrivals per second of the observer's clock). Stamps that do not increase count in
`non_increasing_total` and restart the step history.
"""
from __future__ import annotations

import math
from collections import deque

DEFAULT_WINDOW = 50
DEFAULT_GAP_FACTOR = 1.5
DEFAULT_RATE_WINDOW_S = 10.0


class StampMonitor:
    """Input statistics of a scan stream (module docstring). Times in seconds.

    Args:
        window: stamp steps whose median is the period [steps], >= 1.
        gap_factor: a step of at least this many periods is a gap with missing scans [-], > 1.
        rate_window_s: the sliding window of `input_rate_hz` and `missing_recent` [s], > 0.
    """

    def __init__(self, window: int = DEFAULT_WINDOW, gap_factor: float = DEFAULT_GAP_FACTOR,
                 rate_window_s: float = DEFAULT_RATE_WINDOW_S):
        if int(window) < 1 or not gap_factor > 1.0 or not rate_window_s > 0.0:
            raise ValueError(f"StampMonitor needs window >= 1, gap_factor > 1 and rate_window_s > 0, got "
                             f"{window}, {gap_factor}, {rate_window_s}")
        self.gap_factor = float(gap_factor)
        self.rate_window_s = float(rate_window_s)
        self._steps: deque[float] = deque(maxlen=int(window))
        self._arrivals: deque[float] = deque()
        self._missing_events: deque[tuple[float, int]] = deque()
        self._last_stamp: float | None = None
        self.received_total = 0
        self.missing_total = 0
        self.non_increasing_total = 0

    @property
    def period_s(self) -> float | None:
        """Median step between consecutive stamps [s], or None before the first step."""
        if not self._steps:
            return None
        ordered = sorted(self._steps)
        middle = len(ordered) // 2
        return ordered[middle] if len(ordered) % 2 else 0.5 * (ordered[middle - 1] + ordered[middle])

    def observe(self, stamp: float, now: float) -> int:
        """Record a message stamped `stamp` [s] that arrived at `now` [s, any monotonic
        clock]; returns how many scans its step from the previous stamp says are missing."""
        self.received_total += 1
        self._arrivals.append(now)
        self._expire(now)
        if not math.isfinite(stamp):
            return 0
        previous, self._last_stamp = self._last_stamp, stamp
        if previous is None:
            return 0
        step = stamp - previous
        if not step > 0.0:
            self.non_increasing_total += 1
            self._steps.clear()
            return 0
        period = self.period_s
        missing = 0
        if period is not None and step >= self.gap_factor * period:
            missing = max(int(round(step / period)) - 1, 0)
        if missing:
            self.missing_total += missing
            self._missing_events.append((now, missing))
        else:
            self._steps.append(step)  # gaps do not enter the period estimate
        return missing

    def input_rate_hz(self, now: float) -> float:
        """Messages received per second over the last rate_window_s seconds."""
        self._expire(now)
        if len(self._arrivals) < 2:
            return 0.0
        span = max(now - self._arrivals[0], self._arrivals[-1] - self._arrivals[0])
        return (len(self._arrivals) - 1) / span if span > 0.0 else 0.0

    def missing_recent(self, now: float) -> int:
        """Missing scans counted in the last rate_window_s seconds."""
        self._expire(now)
        return sum(count for _, count in self._missing_events)

    def _expire(self, now: float) -> None:
        horizon = now - self.rate_window_s
        while self._arrivals and self._arrivals[0] < horizon:
            self._arrivals.popleft()
        while self._missing_events and self._missing_events[0][0] < horizon:
            self._missing_events.popleft()
