"""Per-call time of the SE(3) functions on the odometry's per-scan path, printed as JSON.

ICP composes its estimate with `se3.exp` of every Gauss-Newton step (about 8 a scan). The
constant-velocity guess and the twist use `se3.log`, and the integration uses `inverse`,
`adjoint` and the 4th-order `compose_uncertain`. Each function is called on one pose, as
the odometry calls it, --repeats times after a warm-up. The benchmark reports the median
over --rounds rounds of the mean microseconds per call. The inputs are seeded small
motions, below and above se3.SERIES_ANGLE (the switch between the Taylor series and the
closed forms).

    .venv/bin/python benchmarks/bench_se3.py [--repeats 2000] [--rounds 5]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

from dbicp_ros import se3


def time_call(function, argument, repeats: int, rounds: int) -> float:
    """Median over `rounds` of the mean wall time of `function(*argument)`, microseconds."""
    for _ in range(min(repeats, 100)):
        function(*argument)
    means = []
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(repeats):
            function(*argument)
        means.append(1e6 * (time.perf_counter() - start) / repeats)
    return float(np.median(means))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    step = np.concatenate([rng.normal(size=3) * 0.01, rng.normal(size=3) * 1e-3])  # an ICP step
    motion = np.concatenate([[1.2, 0.02, 0.0], [0.0, 0.01, 0.15]])                 # one scan at 12 m/s
    T_step, T_motion = se3.exp(step), se3.exp(motion)
    cov = np.diag([1e-4] * 3 + [1e-6] * 3)
    calls = {
        "exp (small angle: series)": (se3.exp, (step,)),
        "exp (0.15 rad: closed form)": (se3.exp, (motion,)),
        "log (small angle)": (se3.log, (T_step,)),
        "log (0.15 rad)": (se3.log, (T_motion,)),
        "inverse": (se3.inverse, (T_motion,)),
        "adjoint": (se3.adjoint, (T_motion,)),
        "compose_uncertain (4th order)": (se3.compose_uncertain, (T_motion, cov, T_motion, cov)),
    }
    result = {
        "benchmark": "se3_per_call",
        "unit": "microseconds per call, median over rounds of the mean",
        "repeats": args.repeats, "rounds": args.rounds,
        "per_call_us": {name: round(time_call(f, a, args.repeats, args.rounds), 2)
                        for name, (f, a) in calls.items()},
        "machine": {"python": platform.python_version(), "numpy": np.__version__,
                    "cpu_count": os.cpu_count(), "load_average_1_5_15": list(os.getloadavg())},
    }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
