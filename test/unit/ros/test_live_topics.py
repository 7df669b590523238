"""The live topics' messages (no DDS): the 95% position ellipsoid against a Monte-Carlo
draw, the registered scan in odom, the TF values; the node's command-line checks; and the
rviz2 and Foxglove layouts in config/ showing exactly the topics the node publishes."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from dbicp_ros import se3
from dbicp_ros.errors import ConfigError
from dbicp_ros.ros import live_topics
from dbicp_ros.ros.arguments import help_text, parse_node_arguments, ros_error_text
from dbicp_ros.settings import default_parameters

REPO_ROOT = Path(__file__).resolve().parents[3]


def resolved(name: str) -> str:
    return f"/covariance_node{name[1:]}" if name.startswith("~") else name


def node_topics() -> set[str]:
    defaults = default_parameters()
    names = ("odom_topic", "pose_topic", "diagnostics_topic", "path_topic", "registered_scan_topic",
             "covariance_marker_topic")
    return {resolved(defaults[name]) for name in names} | {live_topics.TF_TOPIC}


def test_the_ellipsoid_holds_95_percent_of_the_positions():
    rng = np.random.default_rng(0)
    T = se3.exp(np.array([3.0, -2.0, 0.5, 0.1, -0.2, 1.2]))
    A = rng.normal(size=(6, 6))
    cov = A @ A.T * 1e-2 + np.diag([0.3, 0.01, 0.05, 1e-3, 1e-3, 1e-3])
    axes, diameters = live_topics.position_ellipsoid(T, cov)
    np.testing.assert_allclose(axes.T @ axes, np.eye(3), atol=1e-12)
    assert np.linalg.det(axes) == pytest.approx(1.0)  # a rotation: the marker's orientation
    xi = rng.multivariate_normal(np.zeros(6), cov, size=20000)
    positions = (T[None] @ se3.exp(xi))[:, :3, 3] - T[:3, 3]  # right perturbations, in odom
    local = positions @ axes  # in the ellipsoid's axes
    inside = np.sum((local / (diameters / 2.0)) ** 2, axis=1) <= 1.0
    assert inside.mean() == pytest.approx(0.95, abs=0.01)


def test_the_marker_and_the_registered_scan():
    T = se3.exp(np.array([1.0, 2.0, 0.0, 0.0, 0.0, 0.5]))
    cov = np.diag([0.04, 0.01, 0.0025, 1e-4, 1e-4, 1e-4])
    marker = live_topics.covariance_marker(12.5, "odom", T, cov)
    assert marker.header.frame_id == "odom" and marker.type == marker.SPHERE and marker.ns == "pose_covariance"
    assert sorted([marker.scale.x, marker.scale.y, marker.scale.z]) == pytest.approx(
        sorted(2.0 * np.sqrt(live_topics.CHI2_3DOF_95 * np.array([0.04, 0.01, 0.0025]))))
    T_base_sensor = se3.transform_from_xyz_rpy([0.4, 0.0, 1.7], [0.0, 0.02, 0.1])
    points = np.random.default_rng(1).normal(size=(100, 3)) * 10
    moved = live_topics.registered_points(points, T, T_base_sensor)
    expected = (T @ T_base_sensor @ np.c_[points, np.ones(100)].T).T[:, :3]
    np.testing.assert_allclose(moved, expected, atol=1e-4)
    (x, y, z), q = live_topics.transform_values(T)
    assert (x, y, z) == pytest.approx(T[:3, 3]) and np.linalg.norm(q) == pytest.approx(1.0)
    path = live_topics.path_message(12.5, "odom", [live_topics.pose_stamped(12.5, "odom", T)])
    assert path.poses[0].pose.position.x == pytest.approx(T[0, 3])


def test_the_node_command_line_is_read_as_rcl_reads_it(tmp_path):
    params = tmp_path / "p.yaml"
    params.write_text("covariance_node:\n  ros__parameters:\n    mc_samples: 5\n")
    arguments = parse_node_arguments(["--ros-args", "--params-file", str(params), "-p", "a:=1", "-r", "x:=y",
                                      "--log-level", "debug", "--enable-rosout-logs", "--", ])
    assert not arguments.help and arguments.parameter_files == [params]
    assert parse_node_arguments(["--ros-args", "--help"]).help
    assert parse_node_arguments(["--ros-args", "--params-file", "/no/such.yaml", "-h"]).help  # help first
    for argv, message in ((["extra"], "unrecognized argument 'extra'"),
                          (["--ros-args", "--bogus"], "unknown ROS argument '--bogus'"),
                          (["--ros-args", "-p"], "--ros-args -p needs a value"),
                          (["--ros-args", "-r", "a"], "expected NAME:=VALUE"),
                          (["--ros-args", "--", "after"], "unrecognized argument 'after'")):
        with pytest.raises(ConfigError, match=message):
            parse_node_arguments(argv)
    empty = tmp_path / "empty_list.yaml"
    empty.write_text("covariance_node:\n  ros__parameters:\n    base_to_sensor:\n      xyz: []\n")
    with pytest.raises(ConfigError, match="an empty list has no type"):
        parse_node_arguments(["--ros-args", "--params-file", str(empty)])
    text = help_text()
    assert all(f"    {name} = " in text for name in default_parameters())
    assert ros_error_text(RuntimeError("failed to initialize rcl: Couldn't parse x, at /src/a.c:12, at /b.c:3")) \
        == "Couldn't parse x"


def test_the_rviz2_config_shows_the_nodes_topics_in_odom():
    config = yaml.safe_load((REPO_ROOT / "config" / "covariance_node.rviz").read_text())
    manager = config["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == default_parameters()["odom_frame"]
    topics = {d["Topic"]["Value"] for d in manager["Displays"] if "Topic" in d}
    assert topics == node_topics() - {"/diagnostics", "/tf", "/covariance_node/pose"}
    assert {d["Class"] for d in manager["Displays"]} >= {"rviz_default_plugins/TF", "rviz_default_plugins/Path",
                                                          "rviz_default_plugins/PointCloud2",
                                                          "rviz_default_plugins/Marker"}


def test_the_foxglove_layout_shows_the_nodes_topics():
    layout = json.loads((REPO_ROOT / "config" / "foxglove_layout.json").read_text())
    panels = layout["configById"]
    three_d = panels["3D!covariance_node"]
    assert set(three_d["topics"]) <= node_topics() and "/covariance_node/registered_scan" in three_d["topics"]
    plotted = {path["value"].split(".", 1)[0] for key, panel in panels.items() if key.startswith("Plot!")
               for path in panel["paths"]}
    assert plotted <= node_topics()

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)  # every panel placed, none missing
