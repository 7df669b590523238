"""Where exported covariance models are found, and what `covariance_source auto` becomes.

Used at the edge only (the node, the `dbicp` commands): a covariance estimator receives a
resolved, existing model file and never looks anything up itself. An absolute model path is
used as given; a relative one is looked up in the package's models folder
(`share/dbicp_ros/models` of the installed package, else `models/` of the source tree).
`covariance_source auto` is a choice made at start: the model when model_path names
another file than the default, or the default file exists; "hessian" only for a missing
default. Importing this module imports neither torch nor the model package.
"""
from __future__ import annotations

from pathlib import Path

from dbicp_ros.covariance.estimators import SOURCES
from dbicp_ros.errors import ConfigError

AUTO = "auto"
SOURCE_CHOICES = (AUTO,) + SOURCES  # what the node's covariance_source parameter accepts
AUTO_FALLBACK = "hessian"            # what "auto" resolves to without the default model file
DEFAULT_MODEL = "v2_4.pt"            # the default model_path (the shipped model)
PACKAGE_NAME = "dbicp_ros"
SOURCE_TREE_MODELS = Path(__file__).resolve().parents[1] / "models"


def models_directory() -> Path:
    """The folder relative model paths resolve against: `<share>/dbicp_ros/models` of the
    installed package when the ament index knows it (AMENT_PREFIX_PATH), else `models/` of
    this source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory(PACKAGE_NAME)) / "models"
    except (ImportError, LookupError, OSError, ValueError):
        return SOURCE_TREE_MODELS


def resolve_model_path(model_path: str | Path) -> Path | None:
    """The model file `model_path` names: None for "", the path itself when absolute,
    `models_directory() / model_path` when relative (see the module docstring). The file
    need not exist (see `existing_model_file`)."""
    if not isinstance(model_path, (str, Path)):
        raise ConfigError(f"model_path must be a string or a path, got {model_path!r}")
    if str(model_path) == "":
        return None
    path = Path(model_path).expanduser()
    return path if path.is_absolute() else models_directory() / path


def existing_model_file(model_path: str | Path) -> Path:
    """The resolved model file for covariance_source "model"; ConfigError when model_path
    is empty or names no existing file."""
    path = resolve_model_path(model_path)
    if path is None:
        raise ConfigError("covariance_source 'model' needs an exported model file, but model_path is empty")
    if not path.is_file():
        raise ConfigError(f"covariance_source 'model' needs an exported model file: model_path "
                          f"{str(model_path)!r} resolves to {path}, which does not exist "
                          f"(relative paths are looked up in {models_directory()})")
    return path


def model_is_named(model_path: str | Path) -> bool:
    """Whether `model_path` names a model the user chose: anything but the default
    (DEFAULT_MODEL) or empty. A named model that is missing or unusable is an error; only
    the default falls back to the Hessian under covariance_source auto."""
    return str(model_path) not in ("", DEFAULT_MODEL)


def resolve_covariance_source(source: str, model_path: str | Path, model_named: bool | None = None
                              ) -> tuple[str, str]:
    """(the covariance source to build, why): "auto" becomes "model" when `model_path`
    (resolved by `resolve_model_path`) is a file, "hessian" when it is the default model
    and missing; any other source of SOURCES is returned as is. `model_named` (None:
    `model_is_named(model_path)`): the user named the model (a command's --model), so a
    missing file is a ConfigError, not a fallback. Raises ConfigError for an unknown
    source."""
    if source not in SOURCE_CHOICES:
        raise ConfigError(f"unknown covariance source {source!r}; expected one of {SOURCE_CHOICES}")
    if source != AUTO:
        return source, f"covariance_source {source} requested"
    named = model_is_named(model_path) if model_named is None else model_named
    path = resolve_model_path(model_path)
    if path is None:
        return AUTO_FALLBACK, f"auto: no model_path set, using {AUTO_FALLBACK}"
    if path.is_file():
        return "model", f"auto: model file {path} is present"
    if named:
        raise ConfigError(f"model {str(model_path)!r} resolves to {path}, which does not exist (relative "
                          f"paths are looked up in {models_directory()}); covariance_source auto falls back "
                          f"to {AUTO_FALLBACK} only for the default model, {DEFAULT_MODEL}")
    return AUTO_FALLBACK, f"auto: the default model {path} is not there, falling back to {AUTO_FALLBACK}"
