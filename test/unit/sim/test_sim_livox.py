"""Tests of the simulator's non-repetitive (Livox-class) scan patterns and of the one ray
caster they share with the spinning sensors (dbicp_ros.sim.sensors, sim.raycast)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dbicp_ros.sim import SENSORS, simulate_sweep
from dbicp_ros.sim.sensors import randomised_sensor

LIVOX = ("livox_avia", "livox_mid360")
SPINNING = ("hdl32", "hdl64", "hesai_p64", "hesai_xt32", "os0_128", "os0_32", "os0_64", "os1_128",
            "os1_32", "os1_64", "os2_128", "os2_32", "os2_64", "vlp16", "vlp32c")


def _sweep(world, sensor, trajectory, k, seed=0, moving=True):
    return simulate_sweep(world, sensor, trajectory.poses[k], np.random.default_rng([seed, k]),
                          trajectory.pose_at if moving else None, float(trajectory.stamps[k]))


def _angles_deg(points):
    """(azimuth, elevation) in degrees of points (N, 3) in the sensor frame."""
    azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    elevation = np.degrees(np.arctan2(points[:, 2], np.linalg.norm(points[:, :2], axis=1)))
    return azimuth, elevation


# --- the spinning sensors keep exactly what they gave before the patterns ----------------

# One sweep per sensor, computed with the code of main at the branch point of the pattern
# work (ad10248): every sensor with randomised effects (randomised_sensor, default_rng(i)) at
# 180 columns with motion distortion, the full HDL-64E without motion, the VLP-16 at 20 Hz.
# Per sweep: (returns, sum of x, y, z (m), sum of intensity, sum of ring, sum of time (s)).
# They were sha256 digests first; with the same code, the OS0-64 sweep differed in its last
# bits on another CPU (AMD EPYC, AVX-512, 2026-12-23), so the check compares these sums
# (to a relative 1e-5, or 0.1 m over the whole sweep's x, y, z, 0.01 of intensity and 0.1 ms
# of time, last-bit differences of float32 points summed) and the counts exactly.
SPINNING_SUMS = {
    "hdl32": (3250, (-1094.053902, 2696.78765, -708.037302), 575.7754853, 53033, -0.2749999961),
    "hdl64": (8840, (-6309.168276, 2736.086576, -10136.44531), 1447.874621, 271708, 2.215000072),
    "hesai_p64": (9206, (-15134.34098, 11759.74748, -3362.644086), 2326.111179, 292193, 2.202222225),
    "hesai_xt32": (4753, (-5564.954919, 6791.905648, 4541.279491), 1079.514862, 73113, 3.62916668),
    "os0_128": (15571, (-25158.00173, -3154.68981, 23137.07083), 2740.629403, 851375, 33.53805566),
    "os0_32": (4228, (-7436.35076, -393.545728, 6377.843566), 740.1584442, 56141, 8.947777794),
    "os0_64": (7084, (-12551.91644, -2147.17315, 11169.69919), 1320.242235, 196463, 17.36722224),
    "os1_128": (13855, (-21643.75781, 19367.72087, 29861.59217), 3825.049421, 940452, 12.12583343),
    "os1_32": (4796, (-7587.154163, 4257.831035, 7447.7828), 1159.438073, 71408, 3.883333388),
    "os1_64": (8025, (-11730.7078, 5117.625911, 10936.2027), 2105.065439, 239172, 9.205277865),
    "os2_128": (20089, (-44768.51115, 14030.47279, 17070.57033), 6689.674353, 1316826, 12.54416682),
    "os2_32": (4161, (-8666.501761, -1348.405257, 2950.686901), 1341.93154, 64562, 0.6702778329),
    "os2_64": (10449, (-19207.07521, -13071.57359, 6632.661342), 3372.997239, 327686, 3.613611149),
    "vlp16": (2081, (-1323.452624, -3517.749724, 1543.975237), 650.2931061, 15124, 0.8091666891),
    "vlp32c": (4573, (-2390.062247, -9375.667187, 637.9642966), 1561.07227, 72751, -0.7002777583),
    "hdl64_full_static": (123997, (-123221.9005, 64994.53084, -149258.9645), 20034.92353, 3934837, 13.10134427),
    "vlp16_20hz": (13270, (-18023.17628, 18294.05092, 13069.77491), 3094.632542, 96645, 4.520222228),
}


def _sums(scan) -> tuple:
    return (len(scan.points), tuple(scan.points.astype(np.float64).sum(axis=0)),
            float(np.sum(scan.intensity, dtype=np.float64)), int(np.sum(scan.ring, dtype=np.int64)),
            float(np.sum(scan.time, dtype=np.float64)))


def test_spinning_sensors_give_the_points_they_gave_before_the_patterns(street, street_trajectory):
    sums = {}
    for i, name in enumerate(SPINNING):
        sensor = randomised_sensor(SENSORS[name], np.random.default_rng(i)).replace(azimuth_steps=180)
        assert sensor.spinning and sensor.scan_pattern == "spinning"
        sums[name] = _sums(_sweep(street, sensor, street_trajectory, 4 + i, seed=i))
    sums["hdl64_full_static"] = _sums(_sweep(street, SENSORS["hdl64"], street_trajectory, 7, 1, moving=False))
    sums["vlp16_20hz"] = _sums(_sweep(street, SENSORS["vlp16"].at_rate(20.0), street_trajectory, 9, 2))
    assert sums.keys() == SPINNING_SUMS.keys()
    for name, (count, xyz, intensity, ring, time) in SPINNING_SUMS.items():
        got = sums[name]
        assert got[0] == count and got[3] == ring, name
        np.testing.assert_allclose(got[1], xyz, rtol=1e-5, atol=0.1, err_msg=name)
        np.testing.assert_allclose(got[2], intensity, rtol=1e-5, atol=0.01, err_msg=name)
        np.testing.assert_allclose(got[4], time, rtol=1e-5, atol=1e-4, err_msg=name)


# --- the Livox-class patterns ---------------------------------------------------------

@pytest.mark.parametrize("name, azimuth_range, elevation_range, low, high", [
    ("livox_avia", (-35.2, 35.2), (-38.6, 38.6), 12_000, 24_000),
    ("livox_mid360", (-180.0, 180.0), (-7.0, 52.0), 8_000, 20_000)])
def test_livox_field_of_view_and_points_per_frame(street, street_trajectory, name, azimuth_range,
                                                  elevation_range, low, high):
    sensor = SENSORS[name]
    assert not sensor.spinning and sensor.num_rays == {"livox_avia": 24_000, "livox_mid360": 20_000}[name]
    scan = _sweep(street, sensor, street_trajectory, 10)
    assert low <= len(scan) <= high
    ranges = np.linalg.norm(scan.points, axis=1)
    assert ranges.min() >= sensor.min_range and ranges.max() <= sensor.max_range
    elevation, azimuth, times = sensor.firing_pattern(street_trajectory.stamps[10])
    margin = 0.01
    for angles, (lowest, highest) in ((np.degrees(azimuth), azimuth_range), (np.degrees(elevation), elevation_range)):
        assert lowest - margin <= angles.min() and angles.max() <= highest + margin
        assert angles.min() < lowest + 1.0 and angles.max() > highest - 1.0  # the whole span is swept
    assert times.min() >= -sensor.sweep_period / 2 and times.max() <= sensor.sweep_period / 2
    np.testing.assert_array_equal(times, times[:, :1].repeat(sensor.num_beams, axis=1))  # lasers fire together
    assert set(np.unique(scan.ring)) == set(range(sensor.num_beams))


@pytest.mark.parametrize("name", LIVOX)
def test_livox_points_lie_along_the_pattern(street, street_trajectory, name):
    """Each return is reported along its laser's nominal direction at its firing time."""
    sensor = SENSORS[name].replace(beam_jitter_std_deg=0.0)
    k = 12
    scan = _sweep(street, sensor, street_trajectory, k)
    elevation, azimuth = sensor.pattern_angles(street_trajectory.stamps[k] + scan.time.astype(np.float64))
    rows = np.arange(len(scan))
    got_azimuth, got_elevation = _angles_deg(scan.points)
    np.testing.assert_allclose(got_elevation, np.degrees(elevation[rows, scan.ring]), atol=2e-3)
    wrapped = (got_azimuth - np.degrees(azimuth[rows, scan.ring]) + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(wrapped, 0.0, atol=2e-3)


def _coverage(sensor, stamps, cell_deg: float = 0.25) -> int:
    """Cells of cell_deg x cell_deg (azimuth x elevation) hit by the nominal rays of the
    sweeps at `stamps`."""
    cells = set()
    for stamp in stamps:
        elevation, azimuth, _ = sensor.firing_pattern(stamp)
        cells.update(zip(np.floor(np.degrees(azimuth.ravel()) / cell_deg).astype(int),
                         np.floor(np.degrees(elevation.ravel()) / cell_deg).astype(int)))
    return len(cells)


@pytest.mark.parametrize("name", LIVOX)
def test_livox_pattern_does_not_repeat(name):
    sensor = SENSORS[name]
    period = sensor.sweep_period
    first_elevation, first_azimuth, _ = sensor.firing_pattern(3.0)
    second_elevation, second_azimuth, _ = sensor.firing_pattern(3.0 + period)
    differs = np.hypot(first_elevation - second_elevation, first_azimuth - second_azimuth)
    assert np.median(differs) > np.radians(1.0)  # consecutive frames fire along other directions
    one = _coverage(sensor, [3.0])
    five = _coverage(sensor, [3.0 + j * period for j in range(5)])
    assert five > 1.8 * one  # the coverage grows with the integration time
    np.testing.assert_array_equal(sensor.firing_pattern(3.0)[0], first_elevation)  # a function of the time only


@pytest.mark.parametrize("name", LIVOX)
def test_livox_sweep_is_determined_by_seed_and_randomises(street, street_trajectory, name):
    sensor = SENSORS[name]
    a, b = _sweep(street, sensor, street_trajectory, 8, seed=4), _sweep(street, sensor, street_trajectory, 8, seed=4)
    c = _sweep(street, sensor, street_trajectory, 8, seed=5)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.time, b.time)
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)
    drawn = randomised_sensor(sensor, np.random.default_rng(3))
    assert drawn.pattern == sensor.pattern and drawn.elevations_deg == sensor.elevations_deg
    assert drawn.range_noise_std != sensor.range_noise_std and drawn.calibration_seed != sensor.calibration_seed
    assert len(_sweep(street, drawn, street_trajectory, 8)) > 5_000
    faster = sensor.at_rate(20.0)  # a fixed point rate: half the firings per frame
    assert faster.azimuth_steps == sensor.azimuth_steps // 2 and faster.sweep_period == pytest.approx(0.05)


@pytest.mark.parametrize("name, max_translation_m, max_rotation_deg", [
    ("livox_avia", 0.05, 0.3), ("livox_mid360", 0.15, 0.3)])
def test_icp_registers_consecutive_livox_frames(street, street_trajectory, name, max_translation_m,
                                                max_rotation_deg):
    from dbicp_ros import se3
    from dbicp_ros.registration import ICPConfig, prepare_scan, register
    from dbicp_ros.sim.sequence import SimulatedSequence

    sequence = SimulatedSequence(street, SENSORS[name], street_trajectory, seed=2, motion_distortion=False)
    config, k = ICPConfig(), 15
    reference = prepare_scan(sequence[k].points, config, np.random.default_rng(0))
    reading = prepare_scan(sequence[k + 1].points, config, np.random.default_rng(1))
    T = np.linalg.inv(street_trajectory.poses[k]) @ street_trajectory.poses[k + 1]
    T_init = T @ se3.exp(np.array([0.3, -0.2, 0.05, 0.01, -0.01, 0.02]))  # 36 cm, 1.4 deg off
    xi = se3.xi_error(register(reading, reference, T_init, config).T_hat, T)
    assert np.linalg.norm(xi[:3]) < max_translation_m
    assert np.degrees(np.linalg.norm(xi[3:])) < max_rotation_deg


def test_pattern_sensors_are_checked():
    from dbicp_ros.errors import ConfigError

    avia = SENSORS["livox_avia"]
    with pytest.raises(ConfigError, match="azimuth offsets"):
        avia.replace(elevations_deg=(0.0, 1.0))
    with pytest.raises(ConfigError, match="spins"):
        SENSORS["vlp16"].pattern_angles(np.zeros(3))


# --- recording the pattern, and azimuth deskewing refused ------------------------------

def test_dbicp_sim_records_the_scan_pattern_and_azimuth_deskew_is_refused(tmp_path, capsys):
    from dbicp_ros.cli import main
    from dbicp_ros.errors import ConfigError
    from dbicp_ros.registration.deskew import DeskewSettings
    from dbicp_ros.replay.run import ReplayOptions, run_replay
    from dbicp_ros.sim.recording import recorded_scan_pattern

    out = tmp_path / "avia"
    assert main(["sim", "--world", "street", "--sensor", "livox_avia", "--scans", "2", "--seed", "1",
                 "--azimuth-steps", "1000", "--format", "kitti", "--out", str(out)]) == 0
    metadata = json.loads((out / "sim.json").read_text())
    assert metadata["scan_pattern"] == "rosette" and metadata["azimuth_gives_point_time"] is False
    assert metadata["sensor"]["pattern"]["prism_hz"] == [304.3, -197.9]
    assert recorded_scan_pattern(out / "kitti") == "rosette"
    capsys.readouterr()
    options = ReplayOptions(overrides={"deskew.mode": "azimuth", "covariance_source": "hessian"},
                            methods=("hessian",), progress=False, plots=False)
    with pytest.raises(ConfigError, match="non-repetitive"):
        run_replay(out / "kitti", options)
    assert DeskewSettings(mode="field").mode == "field"  # the time field is the way for such a sensor


def test_dataset_builder_refuses_azimuth_deskew_for_a_livox_source():
    from dbicp_ros.dataset import BuildSettings, SimulatedSource, make_strategy
    from dbicp_ros.dataset.sources import source_from_dict
    from dbicp_ros.errors import ConfigError
    from dbicp_ros.registration import ICPConfig
    from dbicp_ros.registration.deskew import DeskewSettings

    livox = SimulatedSource(world="street", sensor="livox_mid360", num_scans=3, seed=1)
    assert livox.to_dict()["scan_pattern"] == "spiral"
    assert source_from_dict(livox.to_dict()) == livox
    assert "scan_pattern" not in SimulatedSource(world="street", sensor="vlp16").to_dict()
    common = dict(icp_config=ICPConfig(), strategy=make_strategy("paper"), sources=(livox,))
    with pytest.raises(ConfigError, match="azimuth.*non-repetitive \\(spiral\\)"):
        BuildSettings(deskew=DeskewSettings(mode="azimuth"), **common)
    assert BuildSettings(deskew=DeskewSettings(mode="field"), **common).deskew.mode == "field"


def test_rays_of_one_firing_at_different_times_get_their_own_poses():
    from dbicp_ros.sim.raycast import _firing_poses

    def pose_at(times):
        poses = np.broadcast_to(np.eye(4), (len(times), 4, 4)).copy()
        poses[:, 0, 3] = 10.0 * np.asarray(times)  # 10 m/s along x
        return poses

    together = np.repeat(np.array([[-0.01], [0.02]]), 3, axis=1)
    staggered = together + np.array([0.0, 0.001, 0.002])[None, :]
    assert _firing_poses(np.eye(4), pose_at, 5.0, together).shape == (2, 1, 4, 4)
    poses = _firing_poses(np.eye(4), pose_at, 5.0, staggered)
    assert poses.shape == (2, 3, 4, 4)
    np.testing.assert_allclose(poses[..., 0, 3], 10.0 * (5.0 + staggered))
    assert _firing_poses(np.eye(4), None, 5.0, staggered).shape == (2, 1, 4, 4)
