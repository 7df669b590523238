"""The project's typed errors: what a caller may catch, and what it must let surface.

Every error here is a ValueError, so callers that already catch ValueError keep working,
but code that decides what to do with a failure (drop a scan, exit with a given code, fall
back to another covariance source) catches the specific type, never a bare ValueError: a
ValueError of any other origin is a bug and must surface. ConfigError (settings; exit 2),
InputError (unusable data; EXIT_FAILURE), ModelError (a ConfigError: a model file that
cannot be loaded, verified or used), RegistrationFailed and CovarianceInvalid (the
odometry drops and counts the scan).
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
