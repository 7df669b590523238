"""The ICP chain: configuration, scan preparation (crop, sampling, normals), point-to-plane ICP."""
from dbicp_ros.registration.config import ICPConfig
from dbicp_ros.registration.icp import (PreparedScan, RegistrationResult, point_to_plane_jacobian,
                                        point_to_plane_residuals, prepare_scan, register)

__all__ = ["ICPConfig", "PreparedScan", "RegistrationResult", "point_to_plane_jacobian",
           "point_to_plane_residuals", "prepare_scan", "register"]
