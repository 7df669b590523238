"""The ICP chain: configuration, scan preparation (crop, sampling, normals), point-to-plane ICP."""
from dbicp_ros.registration.config import ICPConfig
from dbicp_ros.registration.icp import (CroppedScan, PreparedScan, RegistrationResult, SampledScan, crop_and_sample,
                                        crop_scan, point_to_plane_jacobian, point_to_plane_residuals, prepare_scan,
                                        register,
                                        sample_scan, scan_normals)

__all__ = ["CroppedScan", "ICPConfig", "PreparedScan", "RegistrationResult", "SampledScan", "crop_and_sample",
           "crop_scan",
           "point_to_plane_jacobian", "point_to_plane_residuals", "prepare_scan", "register", "sample_scan",
           "scan_normals"]
