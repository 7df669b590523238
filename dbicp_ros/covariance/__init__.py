"""Covariances of the registration error xi = [rho; phi] (right perturbation, reading frame)."""
from dbicp_ros.covariance.analytic import (censi_covariance, constant_covariance, hessian_covariance,
                                           information_condition_number)

__all__ = ["censi_covariance", "constant_covariance", "hessian_covariance", "information_condition_number"]
