"""The one configuration (dbicp_ros.settings): metadata, validation, parameter files, and the
files generated from or checked against it (config/covariance_node.yaml, docs/node.md)."""
from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from dbicp_ros import se3
from dbicp_ros.errors import ConfigError
from dbicp_ros.parameters import info_of, kind_of
from dbicp_ros.registration import ICPConfig
from dbicp_ros.settings import (SECTIONS, TABLE_BEGIN, TABLE_END, NodeSettings, default_parameters,
                                flatten_parameters, load_settings, merge_parameters, parameter_names,
                                parameter_specs, parameter_table, read_parameter_file,
                                replace_parameter_table, settings_from_parameters)

REPO_ROOT = Path(__file__).resolve().parents[3]
CONFIG = REPO_ROOT / "config" / "covariance_node.yaml"
NODE_DOC = REPO_ROOT / "docs" / "node.md"


def test_every_field_of_every_section_has_its_metadata():
    for _, section in SECTIONS:
        for field in dataclasses.fields(section):
            info = info_of(field)  # raises for a field declared without parameter(...)
            kind_of(field)
            assert len(info.description) > 20 and info.description.endswith("."), field.name
    names = [spec.name for spec in parameter_specs()]
    assert len(names) == len(set(names))
    assert {f"icp.{f.name}" for f in dataclasses.fields(ICPConfig)} <= set(names)


def test_parameter_names_and_defaults_stay_as_the_node_always_had_them():
    defaults = default_parameters()
    assert defaults["points_topic"] == "points" and defaults["odom_topic"] == "~/odom"
    assert defaults["points_qos.reliability"] == "best_effort" and defaults["points_qos.depth"] == 5
    assert defaults["base_to_sensor.xyz"] == [0.0, 0.0, 0.0]
    assert defaults["constant_covariance_std"] == [0.02, 0.02, 0.02, 0.002, 0.002, 0.002]
    assert (defaults["covariance_source"], defaults["model_path"], defaults["mc_samples"]) == ("auto", "v2_4.pt", 20)
    assert defaults["icp.normal_max_radius"] == np.inf and defaults["icp.num_samples"] == 2048
    assert defaults["model_runtime"] == "auto" and defaults["model_worker"] == "process"
    # + library_threads, the limits (with gap_periods), hypotheses, outcome, monitoring, deskew and
    # cpu_affinity sections, model_worker, the live topics (8) and strict_parameters
    assert set(defaults) == parameter_names() and len(defaults) == 34 + 1 + 8 + 10 + 6 + 3 + 7 + 2 + 1 + 8 + 1
    assert defaults["icp.fine_correspondence_distance"] == 0.5 and defaults["icp.fine_kernel_scale"] == 0.0
    assert defaults["icp.fine_kernel_max_change"] == [0.05, 0.0087]
    assert defaults["limits.gap_periods"] == 3.0 and defaults["limits.max_gap_s"] == np.inf
    assert defaults["hypotheses.enabled"] is True
    assert not any(defaults[f"publish_{name}"] for name in ("path", "registered_scan", "covariance_marker", "tf"))
    assert defaults["strict_parameters"] is False
    assert defaults["library_threads"] == 1  # one thread per OpenMP and BLAS pool
    assert (defaults["cpu_affinity.processing"], defaults["cpu_affinity.workers"]) == (-1, -1)  # not pinned
    assert defaults["epistemic_share_warn"] == 0.45


def test_config_file_holds_exactly_the_declared_parameters_with_their_defaults():
    values = read_parameter_file(CONFIG)
    defaults = default_parameters()
    assert set(values) == set(defaults)
    for name, default in defaults.items():
        assert values[name] == default and type(values[name]) is type(default), name
    settings = load_settings(CONFIG)
    assert settings == NodeSettings()
    assert settings.icp_config == ICPConfig.from_yaml(CONFIG)
    np.testing.assert_array_equal(settings.T_base_sensor, np.eye(4))


def test_docs_parameter_table_is_the_generated_one():
    text = NODE_DOC.read_text()
    assert text.count(TABLE_BEGIN) == 1 and text.count(TABLE_END) == 1
    assert parameter_table() in text, ("docs/node.md's parameter table differs from the configuration's "
                                       "metadata: run `.venv/bin/python -m dbicp_ros.settings --write docs/node.md`")
    for spec in parameter_specs():
        assert f"| `{spec.name}` |" in parameter_table()


def test_settings_module_prints_and_writes_the_table(tmp_path):
    printed = subprocess.run([sys.executable, "-m", "dbicp_ros.settings"], capture_output=True, text=True,
                             check=True, cwd=REPO_ROOT).stdout
    assert printed == parameter_table()
    page = tmp_path / "page.md"
    page.write_text(f"# title\n\n{TABLE_BEGIN}\n| stale |\n{TABLE_END}\n\nafter\n")
    subprocess.run([sys.executable, "-m", "dbicp_ros.settings", "--write", str(page)], check=True, cwd=REPO_ROOT)
    assert page.read_text() == f"# title\n\n{parameter_table()}\nafter\n"
    with pytest.raises(ConfigError, match="markers"):
        replace_parameter_table("no table here")


@pytest.mark.parametrize("name, bad", [
    ("points_qos.reliability", "sometimes"), ("points_qos.depth", 0), ("points_topic", ""),
    ("covariance_source", "guess"), ("compounding_order", 3), ("min_points", 2.5),
    ("base_to_sensor.xyz", [0.0, 1.0]), ("base_to_sensor.rpy", [0.0, float("nan"), 0.0]),
    ("mc_samples", 0), ("model_threads", 0), ("model_mean_correction", 1), ("model_runtime", "fast"), ("model_worker", "fork"),
    ("constant_covariance_std", [0.1] * 5), ("constant_covariance_std", [0.1] * 5 + [0.0]),
    ("icp.sensor_noise_std", -1.0), ("icp.max_iterations", 2.5), ("icp.max_range", float("inf")),
    ("odom_frame", 3),
])
def test_settings_reject_bad_values_naming_the_parameter(name, bad):
    with pytest.raises(ConfigError, match=rf"parameter {name.replace('.', '[.]')} "):
        settings_from_parameters({**default_parameters(), name: bad})


def test_cross_field_check_of_the_icp_section():
    with pytest.raises(ConfigError, match="min_range < max_range"):
        settings_from_parameters({"icp.min_range": 5.0, "icp.max_range": 2.0})


def test_values_are_converted_to_the_field_types():
    settings = settings_from_parameters({"points_qos.depth": 7.0, "icp.min_range": 2, "base_to_sensor.xyz": (1, 2, 3),
                                         "model_mean_correction": np.bool_(False)})
    assert settings.topics.points_depth == 7 and isinstance(settings.topics.points_depth, int)
    assert settings.icp.min_range == 2.0 and isinstance(settings.icp.min_range, float)
    assert settings.frames.base_to_sensor_xyz == (1.0, 2.0, 3.0)
    assert settings.model_mean_correction is False


def test_settings_round_trip_through_parameters():
    settings = settings_from_parameters({"base_to_sensor.rpy": [0.0, 0.02, 0.15], "covariance_source": "censi",
                                         "icp.num_samples": 1024})
    assert settings_from_parameters(settings.to_parameters()) == settings
    assert settings.to_parameters()["base_to_sensor.rpy"] == [0.0, 0.02, 0.15]
    np.testing.assert_array_equal(settings.T_base_sensor, se3.transform_from_xyz_rpy([0, 0, 0], [0.0, 0.02, 0.15]))


def test_flatten_and_merge_nested_and_dotted_parameters():
    assert flatten_parameters({"icp": {"min_range": 2.0}, "icp.seed": 3, "points_qos": {"depth": 1}}) == {
        "icp.min_range": 2.0, "icp.seed": 3, "points_qos.depth": 1}
    with pytest.raises(ConfigError, match="icp.seed is given twice"):
        flatten_parameters({"icp": {"seed": 1}, "icp.seed": 2})
    assert merge_parameters({"icp": {"seed": 1, "min_range": 2.0}}, {"icp.seed": 5}) == {"icp.seed": 5, "icp.min_range": 2.0}


def test_load_settings_from_a_parameter_file_with_overrides(tmp_path):
    path = tmp_path / "robot.yaml"
    path.write_text("/**:\n  ros__parameters:\n    base_frame: chassis\n    icp.seed: 1\n"
                    "covariance_node:\n  ros__parameters:\n    icp:\n      max_range: 60.0\n      seed: 2\n"
                    "    base_to_sensor:\n      xyz: [0.4, -0.1, 1.73]\n    not_a_parameter: 1\n"
                    "other_node:\n  ros__parameters:\n    base_frame: ignored\n")
    settings = load_settings(path, {"covariance_source": "hessian", "icp": {"num_samples": 512}})
    assert settings.frames.base_frame == "chassis"   # /** applies to every node
    assert (settings.icp.seed, settings.icp.max_range, settings.icp.num_samples) == (2, 60.0, 512)
    assert settings.covariance_source == "hessian" and settings.frames.base_to_sensor_xyz == (0.4, -0.1, 1.73)
    assert settings.odometry == NodeSettings().odometry       # everything else: defaults
    # Names that are not parameters are ignored here; parameter_names() lets a tool find them.
    assert set(read_parameter_file(path)) - parameter_names() == {"not_a_parameter"}
    assert load_settings() == NodeSettings()


def test_load_settings_names_the_file_and_the_problem(tmp_path):
    with pytest.raises(ConfigError, match="cannot read parameter file"):
        load_settings(tmp_path / "absent.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("covariance_node: [1, 2\n")
    with pytest.raises(ConfigError, match="cannot read parameter file"):
        load_settings(broken)
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump({"ekf_node": {"ros__parameters": {"frequency": 30.0}}}))
    warnings = []
    assert load_settings(other, on_warning=warnings.append) == NodeSettings()  # as the node: a warning
    assert warnings == [f"{other} has no parameters for covariance_node (sections: ['ekf_node']; expected "
                        "covariance_node or /**): ignored (strict_parameters: true makes this an error)"]
    with pytest.raises(ConfigError, match="no parameters for covariance_node"):
        load_settings(other, strict=True)
    with pytest.raises(ConfigError, match="no parameters for covariance_node"):
        read_parameter_file(other)
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"covariance_node": {"ros__parameters": {"mc_samples": 0}}}))
    with pytest.raises(ConfigError, match=f"{bad}: parameter mc_samples must be >= 1"):
        load_settings(bad)
    not_a_mapping = tmp_path / "not_a_mapping.yaml"
    not_a_mapping.write_text(yaml.safe_dump({"covariance_node": 3}))
    with pytest.raises(ConfigError, match="ros__parameters mapping"):
        load_settings(not_a_mapping)


def test_unknown_parameters_are_named_with_the_closest_known_one():
    from dbicp_ros.settings import unknown_parameter_problems

    problems = unknown_parameter_problems(["mc_sample", "icp.num_sample", "zzz_qqq", "mc_samples", "use_sim_time"])
    assert problems == ["unknown parameter icp.num_sample (did you mean icp.num_samples?)",
                        "unknown parameter mc_sample (did you mean mc_samples?)",
                        "unknown parameter zzz_qqq"]
    assert unknown_parameter_problems(default_parameters()) == []


def test_one_verdict_on_parameter_problems_warning_or_strict_error():
    from dbicp_ros.settings import judge_parameter_problems

    problems = ["unknown parameter mc_sample (did you mean mc_samples?)"]
    assert judge_parameter_problems(problems, strict=False) == [
        "unknown parameter mc_sample (did you mean mc_samples?): ignored (strict_parameters: true makes this an "
        "error)"]
    with pytest.raises(ConfigError, match=r"^unknown parameter mc_sample \(did you mean mc_samples\?\) "
                                          r"\(strict_parameters: true\)$"):
        judge_parameter_problems(problems, strict=True)
    assert judge_parameter_problems([], strict=True) == []


def test_strict_parameters_decides_as_the_node_does(tmp_path):
    from dbicp_ros.errors import ConfigError
    from dbicp_ros.settings import load_settings

    params = tmp_path / "params.yaml"
    params.write_text("covariance_node:\n  ros__parameters:\n    mc_sample: 5\n    use_sim_time: false\n")
    warnings = []
    assert load_settings(params, on_warning=warnings.append).mc_samples == 20  # ignored, with a warning
    assert warnings == ["unknown parameter mc_sample (did you mean mc_samples?): ignored (strict_parameters: "
                        "true makes this an error)"]
    with pytest.raises(ConfigError, match="unknown parameter mc_sample"):
        load_settings(params, strict=True)
    with pytest.raises(ConfigError, match="unknown parameter mc_sample"):  # the file's own switch
        load_settings(params, {"strict_parameters": True})
    with pytest.raises(ConfigError, match="unknown parameter icp.num_sample"):
        load_settings(None, {"icp.num_sample": 5}, strict=True)


def test_parameter_file_sections_match_as_ros_matches_node_names(tmp_path):
    from dbicp_ros.settings import node_sections, parameter_file_values

    document = {"/**": {}, "covariance_node": {}, "/ns/covariance_node": {}, "/**/covariance_node": {},
                "/*/covariance_node": {}, "other": {}, "/covariance_*": {}}
    assert node_sections(document, "covariance_node") == ["/**", "/**/covariance_node", "/covariance_*",
                                                          "covariance_node"]
    assert node_sections(document, "/ns/covariance_node") == ["/**", "/**/covariance_node", "/*/covariance_node",
                                                              "/ns/covariance_node"]
    path = tmp_path / "ns.yaml"
    path.write_text("/robot/lidar_odom:\n  ros__parameters:\n    mc_samples: 7\n")
    assert parameter_file_values(path, "/robot/lidar_odom") == ({"mc_samples": 7}, [])
    assert parameter_file_values(path, "covariance_node")[1][0].startswith(f"{path} has no parameters")


def test_epistemic_share_warn_is_a_fraction():
    from dbicp_ros.settings import MonitoringSettings

    assert MonitoringSettings(epistemic_share_warn=1.0).epistemic_share_warn == 1.0  # 1 disables it
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(ConfigError, match="epistemic_share_warn"):
            MonitoringSettings(epistemic_share_warn=bad)
