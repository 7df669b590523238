"""The covariance_node's command line before rclpy reads it: `--help`, the `--ros-args`
sections (rcl's grammar), and their parameter files checked, so that a mistake is one line
on stderr and exit code 2 instead of an rcl traceback. No rclpy import: tested without DDS.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from dbicp_ros.errors import ConfigError
from dbicp_ros.settings import (NODE_NAME, ROS_PARAMETERS_KEY, SECTIONS, flatten_parameters, parameter_specs,
                                read_parameter_document)

ROS_ARGS = "--ros-args"
END_OF_ROS_ARGS = "--"
HELP_FLAGS = ("-h", "--help")
# rcl's flags that take a value, and those that do not (ros2 run ... --ros-args --help lists them).
VALUE_FLAGS = ("-r", "--remap", "-p", "--param", "--params-file", "-e", "--enclave", "--log-level",
               "--log-file-name", "--log-config-file")
SWITCHES = ("--enable-rosout-logs", "--disable-rosout-logs", "--enable-stdout-logs", "--disable-stdout-logs",
            "--enable-external-lib-logs", "--disable-external-lib-logs")
ASSIGNMENT_FLAGS = ("-r", "--remap", "-p", "--param")  # NAME:=VALUE
SCALAR_TYPES = (bool, int, float, str)


@dataclass
class NodeArguments:
    """What the command line asks for: `help`, the parameter files of its --ros-args (in
    order) and the arguments to hand rclpy (`ros_argv`, the program name not included)."""

    help: bool = False
    parameter_files: list[Path] = field(default_factory=list)
    ros_argv: list[str] = field(default_factory=list)


def parse_node_arguments(argv: list[str]) -> NodeArguments:
    """Read `argv` (without the program name) as rcl would, with `-h` / `--help` anywhere
    (also inside --ros-args) asking for the help. ConfigError, one line, for an argument
    outside --ros-args, an unknown ROS flag, a flag without its value, a `-p` / `-r` without
    `:=`, and a parameter file that cannot be read or that rcl would refuse
    (check_parameter_file)."""
    arguments = NodeArguments(ros_argv=list(argv))
    in_ros_args, k = False, 0
    while k < len(argv):
        arg = argv[k]
        if arg in HELP_FLAGS:
            arguments.help = True
        elif arg == ROS_ARGS:
            in_ros_args = True
        elif in_ros_args and arg == END_OF_ROS_ARGS:
            in_ros_args = False
        elif not in_ros_args:
            raise ConfigError(f"unrecognized argument {arg!r}; ROS arguments go after --ros-args "
                              f"({NODE_NAME} --help)")
        elif arg in VALUE_FLAGS:
            if k + 1 >= len(argv) or argv[k + 1] in (ROS_ARGS, END_OF_ROS_ARGS):
                raise ConfigError(f"--ros-args {arg} needs a value")
            value = argv[k + 1]
            if arg in ASSIGNMENT_FLAGS and ":=" not in value:
                raise ConfigError(f"--ros-args {arg} {value}: expected NAME:=VALUE")
            if arg == "--params-file":
                arguments.parameter_files.append(Path(value))
            k += 1
        elif arg not in SWITCHES:
            raise ConfigError(f"unknown ROS argument {arg!r} ({NODE_NAME} --help lists them)")
        k += 1
    if not arguments.help:
        for path in arguments.parameter_files:
            check_parameter_file(path)
    return arguments


def check_parameter_file(path: Path) -> Mapping:
    """The document of a --params-file, checked as rcl's parser would read it: readable
    YAML, node names mapping to {ros__parameters: {...}}, every value a scalar or a list of
    scalars of one type (rcl refuses [0, 0, 1.73]: write 0.0). ConfigError naming the
    file and the value."""
    document = read_parameter_document(path)
    for node, body in document.items():
        if not isinstance(body, Mapping) or not isinstance(body.get(ROS_PARAMETERS_KEY), Mapping):
            raise ConfigError(f"parameter file {path}: {node} must hold a {ROS_PARAMETERS_KEY} mapping")
        try:
            values = flatten_parameters(body[ROS_PARAMETERS_KEY])
        except ConfigError as error:
            raise ConfigError(f"parameter file {path}: {node}: {error}") from None
        for name, value in values.items():
            problem = _ros_value_problem(value)
            if problem:
                raise ConfigError(f"parameter file {path}: {node}: {name}: {problem}")
    return document


def _ros_value_problem(value: Any) -> str | None:
    """Why rcl would refuse `value` as a parameter value, or None."""
    if isinstance(value, SCALAR_TYPES):
        return None
    if isinstance(value, list):
        if not value:
            return "an empty list has no type (rcl refuses it)"
        kinds = {type(item) for item in value}
        if not kinds <= set(SCALAR_TYPES):
            return f"{value!r}: a list may hold only numbers, booleans or strings"
        if len(kinds) > 1:
            return (f"{value!r} mixes {' and '.join(sorted(kind.__name__ for kind in kinds))}; a list holds one "
                    "type (write 0.0, not 0, in a list of floats)")
        return None
    return f"{value!r} is not a parameter value (a number, boolean, string or a list of one of them)"


def ros_error_text(error: BaseException) -> str:
    """One line of an error rclpy.init raised: rcl's message without its source locations."""
    text = " ".join(str(error).split())
    text = re.sub(r", at /\S+:\d+", "", text)
    if type(error).__name__ == "UnknownROSArgsError":
        return f"unknown ROS arguments {text}"
    return text.removeprefix("failed to initialize rcl: ")


def help_text() -> str:
    """`covariance_node --help`: usage, topics, every parameter with its default and unit
    (their meaning: docs/node.md, or `ros2 param describe` on the running node), exit codes."""
    defaults = {spec.name: spec for spec in parameter_specs()}
    lines = [
        f"usage: {NODE_NAME} [--help] [--ros-args [-p NAME:=VALUE] [--params-file FILE] [-r FROM:=TO] ...]",
        "",
        "LiDAR odometry with an honest covariance: registers consecutive sensor_msgs/PointCloud2 scans",
        "with point-to-plane ICP and publishes nav_msgs/Odometry and PoseWithCovarianceStamped whose",
        "covariances come from a learned model (MC dropout) or the Hessian, Censi or a constant.",
        "",
        "topics (names are parameters; ~ is the node's name):",
        f"  in   {defaults['points_topic'].default} (sensor_msgs/PointCloud2; remap with -r points:=/your/topic)",
        f"  out  {defaults['odom_topic'].default} (nav_msgs/Odometry), {defaults['pose_topic'].default} "
        f"(PoseWithCovarianceStamped), {defaults['diagnostics_topic'].default}",
        f"       off by default: {defaults['path_topic'].default} (publish_path), "
        f"{defaults['registered_scan_topic'].default} (publish_registered_scan),",
        f"       {defaults['covariance_marker_topic'].default} (publish_covariance_marker), /tf (publish_tf)",
        "",
        "parameters (name = default [unit]; meaning and bounds: docs/node.md):",
    ]
    for section_name, _ in SECTIONS:
        specs = [spec for spec in parameter_specs() if spec.section == section_name]
        lines.append(f"  {section_name}:")
        for spec in specs:
            unit = f"  [{spec.unit}]" if spec.unit else ""
            lines.append(f"    {spec.name} = {_value_text(spec.default)}{unit}")
    lines += [
        "",
        "ROS arguments (after --ros-args): -p NAME:=VALUE, --params-file FILE, -r FROM:=TO,",
        "  -r __node:=NAME, -r __ns:=/NAMESPACE, --log-level LEVEL, -e ENCLAVE, --enable/--disable-rosout-logs,",
        "  --enable/--disable-stdout-logs, --enable/--disable-external-lib-logs, --log-file-name, --log-config-file.",
        "",
        "examples:",
        f"  {NODE_NAME} --ros-args --params-file config/covariance_node.yaml -r points:=/velodyne_points",
        f"  {NODE_NAME} --ros-args --params-file config/presets/ouster_64.yaml -p publish_path:=true",
        "",
        "exit codes: 0 stopped by Ctrl-C or SIGTERM; 2 bad arguments, parameters or model (one line on stderr).",
    ]
    return "\n".join(lines)


def _value_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "[" + ", ".join(_value_text(v) for v in value) + "]"
    if isinstance(value, float) and value == float("inf"):
        return ".inf"
    return str(value) if value != "" else "''"
