"""Triangulation: the point closest to n rays (any frame, central or non-central cameras), pixels of a
calibrated rig to rig-frame points (dropping inconsistent views), two-view stereo, the geometry the
consumer pipelines need (curves, frames, grasp poses, straight lines, the wire extraction), and
metrology validation with ArUco targets. Imports ``rigs`` only.
"""

from rigs.rays import STATUS, TriangulationInfo, closest_point, point_covariance

from .pixels import ViewSelection, drop_inconsistent_views, expected_rmse_mm, from_pixels, pixel_ray_sigma, rays_from_pixels
from .uncertainty import (
    WeightedPoints, covariance_from_pixels, has_ray_covariance, ray_covariances, weighted_from_pixels, without_ray_covariance,
)
from .geometry import (
    Curve, curve_from_keypoints, curve_through, end_tangent, grasp_clearance_mm, grasp_pose, rotation_between,
    solve_pnp, tangent_angles, wire_end_frame,
)
from .lines import Line2D, Line3D, fit_line_3d, fit_line_ransac, line_from_parallel_views, line_from_views
from .robot_poses import from_robot_poses, posed_rig, split_view_name, view_name
from .stereo import Rectification, focal_length_px, moved_camera, parallel_baseline, rectify, two_view
from .wire import (
    LABEL_POSITIONS, LabelFeatures, LabelOptions, WireAxis, WireOptions, extract_wire, label_features, label_normal,
    label_position, match_columns,
)

__all__ = [
    "closest_point", "point_covariance", "TriangulationInfo", "STATUS",
    "from_pixels", "rays_from_pixels", "pixel_ray_sigma", "covariance_from_pixels", "expected_rmse_mm",
    "ray_covariances", "weighted_from_pixels", "WeightedPoints", "has_ray_covariance", "without_ray_covariance",
    "parallel_baseline", "moved_camera", "two_view", "focal_length_px", "Rectification", "rectify",
    "Curve", "curve_through", "curve_from_keypoints", "end_tangent", "tangent_angles", "wire_end_frame",
    "grasp_pose", "grasp_clearance_mm", "rotation_between", "solve_pnp",
    "ViewSelection", "drop_inconsistent_views", "from_robot_poses", "posed_rig", "view_name", "split_view_name",
    "Line2D", "Line3D", "fit_line_ransac", "fit_line_3d", "line_from_views", "line_from_parallel_views",
    "WireOptions", "WireAxis", "extract_wire", "LabelOptions", "LabelFeatures", "LABEL_POSITIONS", "label_features",
    "label_position", "label_normal", "match_columns",
]
