"""Extrinsics from a robot-held target: every camera of a rig in the robot base frame.

Typical use::

    poses = read_robot_poses("poses.json")                  # base_from_ee per index, ee_from_target
    obs = detect_captures("CAPDIR", rig, target, indices=poses.indices)   # CAPDIR/<camera>/NNNN.png
    result = calibrate_extrinsics(rig, target, poses, obs, ExtrinsicOptions(estimate_mount=False))
    save_rig(result.rig(rig), "rig_calibrated.toml")         # rig_from_camera = base_from_camera

PnP seed over all views, point-to-line ICP (the paper), then a joint robust least-squares
refinement (jax + optimistix) of all cameras and optionally the mount. Works with any
``rigs.CameraModel`` (non-central models included). The names below load on first use (PEP 562),
so that importing ``calib.extrinsic_icp.commands`` for ``raxel --help`` loads no heavy library.
"""

import importlib

_EXPORTS = {
    "ExtrinsicOptions": "calibrate", "ExtrinsicResult": "calibrate", "CameraExtrinsics": "calibrate",
    "ViewResidual": "calibrate", "calibrate_extrinsics": "calibrate",
    "RobotPoses": "rigs.robot_poses", "read_robot_poses": "rigs.robot_poses", "write_robot_poses": "rigs.robot_poses",
    "CornerObservation": "observations", "check_observations": "observations",
    "rigid_fit": "rigs.ray_alignment", "point_to_line_icp": "rigs.ray_alignment",
    "point_to_ray_distances": "rigs.ray_alignment",
    "detect_captures": "detect", "capture_paths": "detect",
    "refine_rig_extrinsics": "refine", "leave_out_refits": "refine",
    "KinematicCorrection": "calibrate", "corrected_poses": "calibrate", "icp_fit": "calibrate",
    "diagnose": "robot_checks", "consistency": "robot_checks", "alternative_readings": "robot_checks",
    "leave_one_out": "crossval", "mount_seed": "robot_world", "Detections": "detect",
    "ExtrinsicStudy": "study", "extrinsic_study": "study",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'calib.extrinsic_icp' has no attribute {name!r}")
    value = getattr(importlib.import_module(module if "." in module else f".{module}", __name__), name)
    globals()[name] = value
    return value
