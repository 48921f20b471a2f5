"""Triangulation: the point closest to n rays (any frame, central or non-central cameras), pixels of a
calibrated rig to rig-frame points, two-view stereo, the geometry the consumer pipelines need, and
metrology validation with ArUco targets. Imports ``rigs`` only.
"""

from .pixels import covariance_from_pixels, expected_rmse_mm, from_pixels, pixel_ray_sigma, rays_from_pixels
from .geometry import (
    Curve, curve_from_keypoints, curve_through, end_tangent, grasp_pose, rotation_between, solve_pnp,
    tangent_angles, wire_end_frame,
)
from .rays import STATUS, TriangulationInfo, closest_point, point_covariance
from .stereo import Rectification, focal_length_px, moved_camera, parallel_baseline, rectify, two_view

__all__ = [
    "closest_point", "point_covariance", "TriangulationInfo", "STATUS",
    "from_pixels", "rays_from_pixels", "pixel_ray_sigma", "covariance_from_pixels", "expected_rmse_mm",
    "parallel_baseline", "moved_camera", "two_view", "focal_length_px", "Rectification", "rectify",
    "Curve", "curve_through", "curve_from_keypoints", "end_tangent", "tangent_angles", "wire_end_frame",
    "grasp_pose", "rotation_between", "solve_pnp",
]
