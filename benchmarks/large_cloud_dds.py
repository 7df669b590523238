"""How many large best-effort PointCloud2 messages cross DDS between two processes, with the
Fast DDS defaults and with config/fastdds_shm.xml (32 MB shared-memory segment).

For every profile and rate, a subscriber process and a publisher process
(test/fixtures/large_cloud_peer.py) run on this machine; the publisher sends ``--count`` clouds of
``--points`` points (x, y, z, intensity float32, point_step 20: 100k points = 2.0 MB) with
sensor-data QoS (best effort by default) and the subscriber counts those that arrive and decode exactly. Prints JSON.

    .venv/bin/python benchmarks/large_cloud_dds.py --count 20 --rates 2 5 10
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
PEER = REPO_ROOT / "test" / "fixtures" / "large_cloud_peer.py"
PROFILE = REPO_ROOT / "config" / "fastdds_shm.xml"
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def environment(profile: str, domain_id: int, discovery_range: str) -> dict:
    """Environment of both peers: Fast DDS, one domain, the chosen profile or none."""
    env = {k: v for k, v in os.environ.items() if k not in PROFILE_VARIABLES}
    env.update(RMW_IMPLEMENTATION="rmw_fastrtps_cpp", ROS_DOMAIN_ID=str(domain_id),
               ROS_AUTOMATIC_DISCOVERY_RANGE=discovery_range, PYTHONUNBUFFERED="1")
    if profile == "shm":
        for name in PROFILE_VARIABLES:
            env[name] = str(PROFILE)
    return env


def run_once(profile: str, rate: float, args, domain_id: int) -> dict:
    env = environment(profile, domain_id, args.discovery_range)
    common = ["--topic", "/dbicp_bench/points", "--count", str(args.count), "--points", str(args.points),
              "--reliability", args.reliability]
    subscriber = subprocess.Popen([sys.executable, str(PEER), "subscribe", *common, "--timeout", "120"],
                                  env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True)
    publisher = None
    try:
        ready = subscriber.stdout.readline()
        if not ready:
            raise RuntimeError(f"subscriber failed to start: {subscriber.stderr.read()}")
        publisher = subprocess.run([sys.executable, str(PEER), "publish", *common, "--rate", str(rate)],
                                   env=env, capture_output=True, text=True, timeout=120)
        if publisher.returncode != 0:
            raise RuntimeError(f"publisher failed ({publisher.returncode}): {publisher.stderr}")
        out, err = subscriber.communicate("stop\n", timeout=30)
        if subscriber.returncode != 0:
            raise RuntimeError(f"subscriber failed ({subscriber.returncode}): {err}")
    finally:
        if subscriber.poll() is None:
            subscriber.kill()
            subscriber.wait()
    published = json.loads(publisher.stdout.strip().splitlines()[-1])
    received = json.loads(out.strip().splitlines()[-1])
    # Fast DDS 2.14 logs XML parser errors to stdout.
    logs = publisher.stdout + publisher.stderr + out + err
    xml_errors = [line for line in logs.splitlines() if "XMLPARSER" in line]
    return {
        "profile": profile,
        "rate_hz": rate,
        "published": published["published"],
        "received": received["received"],
        "received_exact": received["exact"],
        "bytes_per_message": published["bytes_per_message"],
        "xml_errors": xml_errors,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=20, help="clouds per run")
    parser.add_argument("--points", type=int, default=100_000, help="points per cloud")
    parser.add_argument("--rates", type=float, nargs="+", default=[2.0, 5.0, 10.0], help="publishing rates (Hz)")
    parser.add_argument("--profiles", nargs="+", choices=("default", "shm"), default=["default", "shm"])
    parser.add_argument("--reliability", choices=("best_effort", "reliable"), default="best_effort",
                        help="QoS reliability of both peers (depth 5, volatile either way)")
    parser.add_argument("--discovery-range", default="LOCALHOST", choices=("LOCALHOST", "SUBNET"),
                        help="ROS_AUTOMATIC_DISCOVERY_RANGE of both peers")
    parser.add_argument("--domain-id", type=int, default=150 + os.getpid() % 50)
    args = parser.parse_args(argv)
    runs = []
    start = time.monotonic()
    for profile in args.profiles:
        for rate in args.rates:
            runs.append(run_once(profile, rate, args, args.domain_id))
    print(json.dumps({
        "benchmark": "large_cloud_dds",
        "points": args.points,
        "discovery_range": args.discovery_range,
        "reliability": args.reliability,
        "profile_file": str(PROFILE.relative_to(REPO_ROOT)),
        "runs": runs,
        "wall_s": round(time.monotonic() - start, 1),
    }, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
