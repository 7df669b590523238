"""Simulated position fixes (dbicp_ros.fusion.fixes): the --outage syntax, the schedule,
and reproducibility: the same fixes for every method and every run with the same seed."""
from __future__ import annotations

import numpy as np
import pytest

from dbicp_ros.errors import ConfigError
from dbicp_ros.fusion.fixes import FixOptions, parse_outage, simulate_fixes

import fusion_synthetic


def test_outage_fractions_seconds_and_none():
    fraction = parse_outage("0.25,0.75")
    assert (fraction.start, fraction.end, fraction.unit) == (0.25, 0.75, "fraction")
    assert fraction.interval_s(40.0) == (10.0, 30.0)
    seconds = parse_outage(" 20s, 45.5s ")
    assert (seconds.start, seconds.end, seconds.unit) == (20.0, 45.5, "s")
    assert seconds.interval_s(1000.0) == (20.0, 45.5)
    assert parse_outage("none") is None
    for bad in ("0.5", "0.8,0.2", "0.2,1.5", "10s,0.5", "a,b", "", "1,2,3", "-1s,2s"):
        with pytest.raises(ConfigError, match="--outage"):
            parse_outage(bad)


def test_schedule_one_fix_per_period_none_in_the_outage():
    stamps = 100.0 + 0.1 * np.arange(201)  # 20 s at 10 Hz
    positions = np.column_stack([np.arange(201.0), np.zeros(201), np.zeros(201)])
    fixes = simulate_fixes(stamps, positions, FixOptions(std_m=0.5, rate_hz=1.0, seed=0,
                                                         outages=(parse_outage("5s,10s"),)))
    t = fixes.stamp - stamps[0]
    np.testing.assert_allclose(t, [0, 1, 2, 3, 4, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20], atol=1e-9)
    assert not fixes.in_outage[fixes.node].any()
    assert fixes.in_outage.sum() == 51  # 5.0 .. 10.0 s inclusive
    np.testing.assert_array_equal(fixes.truth, positions[fixes.node])
    assert 0.2 < np.std(fixes.position - fixes.truth) < 0.8
    with pytest.raises(ConfigError, match="--fix-std"):
        FixOptions(std_m=0.0)
    with pytest.raises(ConfigError, match="--fix-rate"):
        FixOptions(rate_hz=-1.0)


def test_fixes_are_reproducible_and_an_outage_only_removes_fixes():
    chain = fusion_synthetic.make_chain(80, seed=4)
    positions = chain.world[:, :3, 3]
    a = simulate_fixes(chain.stamps, positions, FixOptions(seed=5, rate_hz=2.0, outages=()))
    b = simulate_fixes(chain.stamps, positions, FixOptions(seed=5, rate_hz=2.0, outages=()))
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.node, b.node)
    other = simulate_fixes(chain.stamps, positions, FixOptions(seed=6, rate_hz=2.0, outages=()))
    assert not np.allclose(other.position, a.position)
    gap = simulate_fixes(chain.stamps, positions, FixOptions(seed=5, rate_hz=2.0, outages=(parse_outage("0.3,0.6"),)))
    assert 0 < len(gap.node) < len(a.node)
    kept = np.isin(a.node, gap.node)
    np.testing.assert_array_equal(a.position[kept], gap.position)  # draw for draw


def test_every_method_gets_the_same_fixes_and_every_run_the_same(tmp_path):
    """Two runs of run_fusion with the same seed write the same fixes.csv; within a run
    every method's graph holds the same GPSFactor measurements."""
    gtsam = pytest.importorskip("gtsam")
    from dbicp_ros.fusion.graph import build_graph
    from dbicp_ros.fusion.report import fixes_csv
    from dbicp_ros.fusion.run import FuseOptions, edges_of, run_fusion

    chain = fusion_synthetic.make_chain(60, seed=7)
    folder = fusion_synthetic.write_replay_folder(tmp_path / "replay", chain)
    options = FuseOptions(fixes=FixOptions(rate_hz=2.0, seed=3), plots=False, progress=False)
    first, second = run_fusion(folder, options), run_fusion(folder, options)
    assert fixes_csv(first) == fixes_csv(second)
    assert len(first.fixes.node) > 5
    measured = {}
    for method in first.input.methods:
        graph, _ = build_graph(first.input.nodes, edges_of(first.input, method), first.fixes)
        factors = [graph.at(i) for i in range(graph.size())]
        measured[method] = np.array([f.measurementIn() for f in factors if isinstance(f, gtsam.GPSFactor)])
    assert set(measured) == {"model", "hessian", "constant", "constant-fit", "fixed"}
    for values in measured.values():
        np.testing.assert_array_equal(values, first.fixes.position)
    for method in first.input.methods:
        assert first.methods[method].row == second.methods[method].row
