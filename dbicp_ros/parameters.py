"""Parameter metadata: each configuration field declared once, with its meaning and bounds.

A configuration section is a frozen dataclass whose fields are made by `parameter(...)`
(default, unit, description, bounds). From that one declaration come validation
(`check_fields`, raising ConfigError naming the parameter), the parameters the ROS node
declares, config/covariance_node.yaml and docs/node.md's parameter table. Field types:
`str`, `bool`, `int`, `float`, `tuple[float, ...]`; a parameter is named
`PARAMETER_PREFIX + field name` unless the field gives its own `name`. This module is a
leaf: it imports nothing from dbicp_ros but errors.
"""
from __future__ import annotations

import array
import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from dbicp_ros.errors import ConfigError

METADATA_KEY = "dbicp_parameter"
KINDS = ("str", "bool", "int", "float", "tuple[float, ...]")


@dataclass(frozen=True)
class ParameterInfo:
    """What a configuration field means and which values it takes.

    unit: SI unit or counted thing ("m", "rad", "points", "m, m, m, rad, rad, rad"); ""
        for names, choices and flags.
    description: one or two sentences, without the unit (the table shows it apart).
    minimum: smallest allowed value (numbers, and each item of a tuple), or None.
    minimum_exclusive: the minimum itself is not allowed (`> minimum`, not `>=`).
    allow_inf: +inf is allowed (e.g. "no limit"); NaN never is.
    choices: the allowed values (strings, or integers such as compounding_order 2 or 4).
    length: number of items of a `tuple[float, ...]` field.
    non_empty: a string must not be empty.
    name: the parameter name when it is not the section prefix plus the field name.
    """

    unit: str
    description: str
    minimum: float | None = None
    minimum_exclusive: bool = False
    allow_inf: bool = False
    choices: tuple | None = None
    length: int | None = None
    non_empty: bool = False
    name: str | None = None

    def bounds_text(self, kind: str) -> str:
        """The bounds in words for the docs and the ROS descriptor ("" when none)."""
        parts = []
        if self.choices is not None:
            parts.append("one of " + ", ".join(str(c) for c in self.choices))
        if self.length is not None:
            parts.append(f"{self.length} numbers")
        if self.minimum is not None:
            bound = f"{'>' if self.minimum_exclusive else '>='} {_format_number(self.minimum)}"
            parts.append(("each " if kind == "tuple[float, ...]" else "") + bound)
        if self.non_empty:
            parts.append("non-empty")
        if self.allow_inf:
            parts.append(".inf allowed")
        return "; ".join(parts)


def parameter(default: Any, unit: str, description: str, **bounds: Any) -> Any:
    """A dataclass field with its parameter metadata (`ParameterInfo(unit, description,
    **bounds)`); `default` is the field's default (a tuple for `tuple[float, ...]`)."""
    return dataclasses.field(default=default,
                             metadata={METADATA_KEY: ParameterInfo(unit, description, **bounds)})


def info_of(field: dataclasses.Field) -> ParameterInfo:
    """The ParameterInfo of a field made by `parameter`; ConfigError for any other."""
    try:
        return field.metadata[METADATA_KEY]
    except KeyError:
        raise ConfigError(f"field {field.name} has no parameter metadata (declare it with "
                          f"dbicp_ros.parameters.parameter)") from None


def kind_of(field: dataclasses.Field) -> str:
    """The field's type as one of KINDS (the dataclass annotation, as a string)."""
    kind = field.type if isinstance(field.type, str) else getattr(field.type, "__name__", str(field.type))
    if kind not in KINDS:
        raise ConfigError(f"field {field.name} has type {kind}; parameters are one of {KINDS}")
    return kind


def parameter_name(section: Any, field: dataclasses.Field) -> str:
    """The dotted parameter name of a field of a section (class or instance)."""
    return info_of(field).name or f"{getattr(section, 'PARAMETER_PREFIX', '')}{field.name}"


def check_fields(section: Any) -> None:
    """Validate and convert every field of a frozen section in place (its `__post_init__`
    calls this); raises ConfigError naming the first invalid parameter."""
    for field in dataclasses.fields(section):
        value = check_value(parameter_name(section, field), kind_of(field), info_of(field),
                            getattr(section, field.name))
        object.__setattr__(section, field.name, value)


def check_value(name: str, kind: str, info: ParameterInfo, value: Any) -> Any:
    """`value` converted to `kind` (str, bool, int, float, or a tuple of floats) if it is
    allowed by `info`; ConfigError naming parameter `name` otherwise."""
    if kind == "str":
        if not isinstance(value, str) or (info.non_empty and not value):
            raise ConfigError(f"parameter {name} must be a{' non-empty' if info.non_empty else ''} "
                              f"string, got {value!r}")
        converted = value
    elif kind == "bool":
        if not isinstance(value, (bool, np.bool_)):
            raise ConfigError(f"parameter {name} must be true or false, got {value!r}")
        converted = bool(value)
    elif kind == "int":
        if (isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real)
                or not (isinstance(value, numbers.Integral) or float(value).is_integer())):
            raise ConfigError(f"parameter {name} must be an integer, got {value!r}")
        converted = int(value)
        _check_minimum(name, info, converted)
    elif kind == "float":
        converted = _number(name, info, value)
    else:  # tuple[float, ...]
        items = list(value) if isinstance(value, (list, tuple, np.ndarray, array.array)) else None
        if items is None or (info.length is not None and len(items) != info.length):
            raise ConfigError(f"parameter {name} must be a list of {info.length} numbers, got {value!r}")
        converted = tuple(_number(name, info, item) for item in items)
    if info.choices is not None and converted not in info.choices:
        raise ConfigError(f"parameter {name} must be one of {list(info.choices)}, got {converted!r}")
    return converted


def ros_value(value: Any) -> Any:
    """A field value as a ROS parameter / YAML value (tuples become lists)."""
    return list(value) if isinstance(value, tuple) else value


def _number(name: str, info: ParameterInfo, value: Any) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ConfigError(f"parameter {name} must be a number, got {value!r}")
    converted = float(value)
    if math.isnan(converted):
        raise ConfigError(f"parameter {name} is NaN")
    if math.isinf(converted) and not (info.allow_inf and converted > 0):
        raise ConfigError(f"parameter {name} must be finite, got {converted}")
    _check_minimum(name, info, converted)
    return converted


def _check_minimum(name: str, info: ParameterInfo, value: float) -> None:
    if info.minimum is None:
        return
    if info.minimum_exclusive and not value > info.minimum:
        raise ConfigError(f"parameter {name} must be > {_format_number(info.minimum)}, got {value}")
    if not info.minimum_exclusive and not value >= info.minimum:
        raise ConfigError(f"parameter {name} must be >= {_format_number(info.minimum)}, got {value}")


def _format_number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else repr(value)
