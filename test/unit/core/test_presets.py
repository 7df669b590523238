"""The sensor presets of config/presets/: each one passes the parameter metadata (types,
bounds, no unknown name), keeps the shipped model's icp.* settings (so covariance_source
auto keeps the model), and is documented: its README lists every parameter it sets."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from dbicp_ros.registration.config import FIELDS_NOT_LEARNED, ICPConfig
from dbicp_ros.settings import NodeSettings, default_parameters, load_settings, read_parameter_file

REPO_ROOT = Path(__file__).resolve().parents[3]
PRESETS = REPO_ROOT / "config" / "presets"
README = PRESETS / "README.md"
# The sensors a preset must exist for (a 16-beam spinning sensor, Ouster 64 and 128, Hesai 64,
# Livox Avia and Mid-360, a 2 Hz key-frame source, sweeps compensated upstream).
EXPECTED = ("velodyne_vlp16", "ouster_64", "ouster_128", "hesai_pandar64", "livox_avia", "livox_mid360",
            "keyframes_2hz", "motion_compensated")


def preset_files() -> list[Path]:
    return sorted(PRESETS.glob("*.yaml"))


def test_every_expected_sensor_has_a_preset():
    assert sorted(p.stem for p in preset_files()) == sorted(EXPECTED)


@pytest.mark.parametrize("preset", preset_files(), ids=lambda p: p.stem)
def test_a_preset_passes_the_metadata_and_keeps_the_models_icp_settings(preset):
    settings = load_settings(preset, strict=True)  # unknown names and bad values raise
    assert settings != NodeSettings()
    model_icp = json.loads((REPO_ROOT / "models" / "v2_4.json").read_text(), parse_constant=float)["icp_config"]
    assert settings.icp.differences(ICPConfig.from_record(model_icp), ignore=FIELDS_NOT_LEARNED) == {}
    values = read_parameter_file(preset)
    assert {"base_to_sensor.xyz", "base_to_sensor.rpy", "points_topic", "covariance_source"}.isdisjoint(values)


@pytest.mark.parametrize("preset", preset_files(), ids=lambda p: p.stem)
def test_a_preset_that_deskews_gets_the_models_calibration_for_deskewed_sweeps(preset):
    """Deskewed sweeps (deskew.mode field, azimuth, upstream) are served by the shipped model's
    calibration for them, raw ones by its raw calibration."""
    from dbicp_ros.model.model_file import calibration_factors

    settings = load_settings(preset, strict=True)
    metadata = json.loads((REPO_ROOT / "models" / settings.model_path).with_suffix(".json").read_text(),
                          parse_constant=float)
    which = calibration_factors(metadata, settings.deskew.sweeps_deskewed)[0]
    assert which == ("deskewed" if settings.deskew.mode != "none" else "raw"), preset.name


@pytest.mark.parametrize("preset", preset_files(), ids=lambda p: p.stem)
def test_a_preset_is_documented_with_every_parameter_it_sets(preset):
    rows = [line for line in README.read_text().splitlines() if line.startswith(f"| `{preset.name}` |")]
    assert len(rows) == 1, preset.name
    row = rows[0]
    documented = set(read_parameter_file(preset))
    if "as `ouster_64.yaml`" in row:  # the 128-beam row names what it adds to the 64-beam one
        documented -= set(read_parameter_file(PRESETS / "ouster_64.yaml"))
    defaults = default_parameters()
    for name, value in read_parameter_file(preset).items():
        if name in documented:
            assert f"`{name}` {value}" in row, (preset.name, name, value)
        assert value == defaults[name] or name in row or "as `ouster_64.yaml`" in row, (preset.name, name)
    assert f"config/presets/{preset.name}" in preset.read_text()  # its own usage line
