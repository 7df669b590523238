"""Position fixes simulated from the ground truth, with outages (stretches without fixes).

Fix times t0 + k / rate_hz go to the first scan at or after them; a fix is that scan's true
LiDAR position plus N(0, std_m^2 I3). One generator draws one 3-vector per scheduled time,
in or out of an outage, so the fixes are the same for every method and run with the same
seed. `parse_outage("START,END")`: fractions of the duration, or seconds with suffix `s`;
`none` for no outage. Details: docs/fusion.md ("Implementation notes").
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dbicp_ros.errors import ConfigError

DEFAULT_OUTAGE = "0.25,0.75"  # the middle half of the recording


@dataclass(frozen=True)
class Outage:
    """One stretch without fixes: start, end and unit ("fraction" of the duration, or "s"
    from the first stamp); `text` as given."""

    start: float
    end: float
    unit: str
    text: str

    def interval_s(self, duration_s: float) -> tuple[float, float]:
        """(start, end) in seconds from the first stamp."""
        if self.unit == "fraction":
            return self.start * duration_s, self.end * duration_s
        return self.start, self.end


def parse_outage(text: str) -> Outage | None:
    """An `--outage` value (module docstring); None for `none`; ConfigError otherwise."""
    spec = str(text).strip()
    if spec.lower() == "none":
        return None
    parts = [p.strip() for p in spec.split(",")]
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"--outage {text!r}: expected START,END (fractions such as 0.25,0.75, or seconds "
                          "such as 20s,45s) or none")
    seconds = [p.lower().endswith("s") for p in parts]
    if seconds[0] != seconds[1]:
        raise ConfigError(f"--outage {text!r}: give both ends as fractions or both in seconds (suffix s)")
    try:
        start, end = (float(p[:-1] if s else p) for p, s in zip(parts, seconds))
    except ValueError:
        raise ConfigError(f"--outage {text!r}: START and END must be numbers") from None
    if not (np.isfinite(start) and np.isfinite(end) and 0.0 <= start < end):
        raise ConfigError(f"--outage {text!r}: need 0 <= START < END")
    if not seconds[0] and end > 1.0:
        raise ConfigError(f"--outage {text!r}: fractions of the recording lie in [0, 1] (seconds take the "
                          "suffix s)")
    return Outage(start, end, "s" if seconds[0] else "fraction", spec)


@dataclass(frozen=True)
class FixOptions:
    """std_m: standard deviation of each fix coordinate (m); rate_hz: fixes per second;
    seed: of the noise; outages: the stretches without fixes."""

    std_m: float = 0.5
    rate_hz: float = 1.0
    seed: int = 0
    outages: tuple[Outage, ...] = field(default_factory=lambda: (parse_outage(DEFAULT_OUTAGE),))

    def __post_init__(self) -> None:
        if not (np.isfinite(self.std_m) and self.std_m > 0.0):
            raise ConfigError(f"--fix-std must be a positive number of metres, got {self.std_m}")
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0.0):
            raise ConfigError(f"--fix-rate must be a positive number of hertz, got {self.rate_hz}")


@dataclass(frozen=True)
class Fixes:
    """The fixes of one recording: node (K,) node positions, stamp (K,) s, position (K, 3)
    measured, truth (K, 3) true positions (m, first scan's LiDAR frame); std_m; intervals
    (start, end) s from the first stamp; in_outage (M,) bool per node."""

    node: np.ndarray
    stamp: np.ndarray
    position: np.ndarray
    truth: np.ndarray
    std_m: float
    intervals: tuple[tuple[float, float], ...]
    in_outage: np.ndarray


def outage_mask(stamps: np.ndarray, intervals) -> np.ndarray:
    """(M,) bool: the stamps inside any (start, end) interval (s from the first stamp)."""
    t = np.asarray(stamps, dtype=float) - float(stamps[0])
    mask = np.zeros(t.shape, dtype=bool)
    for start, end in intervals:
        mask |= (t >= start) & (t <= end)
    return mask


def simulate_fixes(stamps: np.ndarray, positions: np.ndarray, options: FixOptions) -> Fixes:
    """The fixes of nodes with these stamps (M,) s and true positions (M, 3) m (module
    docstring)."""
    stamps = np.asarray(stamps, dtype=float)
    positions = np.asarray(positions, dtype=float)
    t0, duration = float(stamps[0]), float(stamps[-1] - stamps[0])
    intervals = tuple(o.interval_s(duration) for o in options.outages)
    count = int(np.floor(duration * options.rate_hz + 1e-9)) + 1
    times = t0 + np.arange(count) / options.rate_hz
    noise = np.random.default_rng(options.seed).normal(0.0, options.std_m, size=(count, 3))
    node = np.searchsorted(stamps, times - 1e-9, side="left")
    keep = node < len(stamps)
    keep &= np.r_[True, node[1:] != node[:-1]]  # the first fix time of each scan
    in_outage = outage_mask(stamps, intervals)
    keep &= ~in_outage[np.minimum(node, len(stamps) - 1)]
    node = node[keep]
    return Fixes(node=node, stamp=stamps[node], position=positions[node] + noise[keep], truth=positions[node],
                 std_m=float(options.std_m), intervals=intervals, in_outage=in_outage)
