"""Pinhole calibration: models from datasheets, calibration from boards (single camera, stereo,
multi-camera), interchange with OpenCV and mrcal, undistortion maps and the best pinhole
approximation of any camera model.

The model itself is :class:`rigs.PinholeCamera` (OpenCV's 0/4/5/8/12/14-coefficient variants).
"""

from .approximate import ApproximationOptions, ApproximationResult, best_covering_fit, fit_pinhole, ray_errors_px
from .boards import BOARD_KINDS, Board, Detection, load_board, parse_board
from .calibrate import CalibrationOptions, CalibrationResult, ViewResult, calibrate_camera
from .datasheet import SENSORS, SensorSpec, datasheet_camera, pi_hq_camera
from .detect import DetectionSet, detect_files, read_grey
from .interchange import (
    MRCAL_MODELS,
    load_mrcal,
    load_mrcal_pose,
    load_opencv,
    load_pinhole,
    save_mrcal,
    save_opencv,
    save_pinhole,
)
from .multiview import RIG_METHODS, RigOptions, calibrate_rig
from .rig_result import RigCalibrationResult, frame_key
from .undistort import StereoRectification, ideal_camera, rectify_stereo, undistort_maps

__all__ = [
    "ApproximationOptions", "ApproximationResult", "best_covering_fit", "fit_pinhole", "ray_errors_px",
    "BOARD_KINDS", "Board", "Detection", "load_board", "parse_board",
    "CalibrationOptions", "CalibrationResult", "ViewResult", "calibrate_camera",
    "SENSORS", "SensorSpec", "datasheet_camera", "pi_hq_camera",
    "DetectionSet", "detect_files", "read_grey",
    "MRCAL_MODELS", "load_mrcal", "load_mrcal_pose", "load_opencv", "load_pinhole", "save_mrcal", "save_opencv",
    "save_pinhole",
    "RIG_METHODS", "RigCalibrationResult", "RigOptions", "calibrate_rig", "frame_key",
    "StereoRectification", "ideal_camera", "rectify_stereo", "undistort_maps",
]
