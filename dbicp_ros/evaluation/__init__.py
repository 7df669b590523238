"""Evaluation of predicted covariances: calibration metrics (see metrics.py)."""
from dbicp_ros.evaluation.metrics import (coverage, evaluate, fit_constant_covariance,
                                          gaussian_nll, mahalanobis, mahalanobis_squared, nne,
                                          trajectory_mahalanobis)

__all__ = ["coverage", "evaluate", "fit_constant_covariance", "gaussian_nll", "mahalanobis",
           "mahalanobis_squared", "nne", "trajectory_mahalanobis"]
