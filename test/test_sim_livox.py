"""Tests of the simulator's non-repetitive (Livox-class) scan patterns and of the one ray
caster they share with the spinning sensors (dbicp_ros.sim.sensors, sim.raycast)."""
from __future__ import annotations

import hashlib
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

# sha256 (first 16 hex digits) of points, intensity, ring and time of one sweep per sensor,
# computed with the code of main at the branch point of the pattern work (ad10248): every
# sensor with randomised effects (randomised_sensor, default_rng(i)) at 180 columns with
# motion distortion, the full HDL-64E without motion, the VLP-16 at 20 Hz.
SPINNING_DIGESTS = {
    "hdl32": "8b05bafc7743c105", "hdl64": "0cfcfe97ea741653", "hesai_p64": "6f7b6173ad7fcd15",
    "hesai_xt32": "759b8296a5d6bb44", "os0_128": "3947a4df55b3cfcd", "os0_32": "76a09303e357082b",
    "os0_64": "a9b33703d8c80687", "os1_128": "ebb1ef0fb27d4f28", "os1_32": "a8c34ba5fe7e13e7",
    "os1_64": "5000d1d9fa890a6e", "os2_128": "b34c3b9db3fd9a94", "os2_32": "cf09eaa9c1f9947b",
    "os2_64": "fd1cf2d0b739e843", "vlp16": "c5621c35a53e3346", "vlp32c": "a97fe566f3923654",
    "hdl64_full_static": "07b81bdd1355e9e9", "vlp16_20hz": "c93358ce36f809fe",
}


def _digest(scan) -> str:
    digest = hashlib.sha256()
    for array in (scan.points, scan.intensity, scan.ring, scan.time):
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()[:16]


def test_spinning_sensors_give_the_points_they_gave_before_the_patterns(street, street_trajectory):
    digests = {}
    for i, name in enumerate(SPINNING):
        sensor = randomised_sensor(SENSORS[name], np.random.default_rng(i)).replace(azimuth_steps=180)
        assert sensor.spinning and sensor.scan_pattern == "spinning"
        digests[name] = _digest(_sweep(street, sensor, street_trajectory, 4 + i, seed=i))
    digests["hdl64_full_static"] = _digest(_sweep(street, SENSORS["hdl64"], street_trajectory, 7, 1, moving=False))
    digests["vlp16_20hz"] = _digest(_sweep(street, SENSORS["vlp16"].at_rate(20.0), street_trajectory, 9, 2))
    assert digests == SPINNING_DIGESTS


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
