"""Base layer of raxel: transforms, camera models, rigs, screens and the scene simulator.

Conventions (docs/CONVENTIONS.md): millimetres, right-handed frames, camera z forward / x right /
y down, pixel centres at integer coordinates, transforms named ``a_from_b``.
"""

from .camera import CameraModel, load_camera, register_format
from .pinhole import DISTORTION_MODELS, PinholeCamera
from .pupil_shift import PupilShiftCamera
from .raxel_camera import RaxelCamera
from .rig import DEFAULT_RIG, Rig, RigCamera, load_rig, save_rig
from .screens import Plane, load_screen, screen_names
from .detection import DetectionOptions, TargetDetection, detect_target
from .pnp import solve_pnp
from .target import Target, load_target, parse_target, render_target, save_target
from .transforms import (
    invert,
    look_at,
    make_transform,
    matrix_to_rotvec,
    rotate_vectors,
    rotvec_to_matrix,
    split_transform,
    transform_from_rotvec,
    transform_points,
    transform_to_rotvec,
)

__all__ = [
    "CameraModel", "load_camera", "register_format", "PinholeCamera", "DISTORTION_MODELS",
    "PupilShiftCamera", "RaxelCamera", "Rig", "RigCamera", "load_rig", "save_rig", "DEFAULT_RIG", "Plane",
    "load_screen", "screen_names", "invert", "look_at", "make_transform", "matrix_to_rotvec",
    "rotate_vectors", "rotvec_to_matrix", "split_transform", "transform_from_rotvec",
    "transform_points", "transform_to_rotvec", "Target", "load_target", "parse_target", "render_target", "save_target",
    "DetectionOptions", "TargetDetection", "detect_target", "solve_pnp",
]
