"""The project's typed errors: what a caller may catch, and what it must let surface.

Every error here is a ValueError, so callers that already catch ValueError keep working,
but code that decides what to do with a failure (drop a scan, exit a command with a given
code, fall back to another covariance source) catches the specific type below, never a
bare ValueError: a ValueError of any other origin is a bug and must surface.

- ConfigError: a setting, parameter or argument is invalid (the node exits 2 at start,
  a `dbicp` command exits EXIT_USAGE).
- InputError: data given to a tool cannot be used (corrupt or truncated file, missing
  topic, no or insufficient ground truth); a command exits EXIT_FAILURE.
- ModelError: a model file cannot be loaded, verified (sha256, manifest) or used with
  the configured ICP chain; a ConfigError, since the choice of model is configuration.
- RegistrationFailed: ICP could not register a pair (too few correspondences, a failed
  preprocessing step, a diverged solution); the odometry drops and counts the scan.
- CovarianceInvalid: a covariance is not finite, not symmetric or not positive
  (semi-)definite; the odometry drops and counts the scan, nothing is published.
"""
from __future__ import annotations


class DbicpError(ValueError):
    """Base of every error this package raises on purpose."""


class ConfigError(DbicpError):
    """An invalid setting, ROS parameter or command-line argument."""


class InputError(DbicpError):
    """Input data that cannot be used: corrupt files, missing topics, missing ground truth."""


class ModelError(ConfigError):
    """A model file that cannot be loaded, verified or used with the configured ICP chain."""


class RegistrationFailed(DbicpError):
    """A scan pair that ICP (or its preprocessing) could not register."""


class CovarianceInvalid(DbicpError):
    """A covariance that is not finite, symmetric and positive (semi-)definite."""
