"""A closed-form seed of the mount ``ee_from_target`` (and one camera) for the eye-to-hand cell:
robot-world hand-eye, so that ``--estimate-mount`` needs no mount file.

Each view ``i`` of a static camera gives ``camera_from_target[i]`` by PnP through the camera's
rays (the pinhole approximation of a non-central model: a seed), and the robot gives
``base_from_ee[i]``. With the unknowns ``camera_from_base`` (Z) and ``target_from_ee`` (X)::

    camera_from_target[i] @ target_from_ee = camera_from_base @ base_from_ee[i]     (A_i X = Z B_i)

which is OpenCV's ``calibrateRobotWorldHandEye`` with its "world" the target, its "gripper" our
base and its "base" our flange. The camera with the most views gives the seed; the joint
refinement (``refine.refine_rig_extrinsics(..., estimate_mount=True)``) polishes it with every camera.
"""

from __future__ import annotations

import numpy as np

from rigs import invert, make_transform
from rigs.pnp import pose_from_rays

__all__ = ["mount_seed"]


def mount_seed(views, base_from_ee: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Seed of ``(ee_from_target, camera_from_base)`` from one camera's views.

    Parameters
    ----------
    views : {pose index: (directions (N, 3) unit rays in the camera frame, target points (N, 3) mm)}
    base_from_ee : {pose index: (4, 4) mm} robot poses of those views

    Raises ``ValueError`` with fewer than 3 usable views (the rotation needs two distinct axes).
    """
    import cv2

    A_R, A_t, B_R, B_t = [], [], [], []
    for i in sorted(views):
        d, X = views[i]
        if len(X) < 4 or i not in base_from_ee:
            continue
        try:
            camera_from_target, _ = pose_from_rays(d, X)
        except ValueError:
            continue
        A_R.append(camera_from_target[:3, :3])
        A_t.append(camera_from_target[:3, 3].reshape(3, 1))
        B_R.append(base_from_ee[i][:3, :3])
        B_t.append(base_from_ee[i][:3, 3].reshape(3, 1))
    if len(A_R) < 3:
        raise ValueError(f"the mount cannot be seeded: {len(A_R)} views with a PnP pose (needs >= 3 robot poses "
                         "rotating about two axes)")
    R_tb, t_tb, R_cb, t_cb = cv2.calibrateRobotWorldHandEye(A_R, A_t, B_R, B_t, method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH)
    target_from_ee = make_transform(R_tb, np.ravel(t_tb))
    camera_from_base = make_transform(R_cb, np.ravel(t_cb))
    if not (np.isfinite(target_from_ee).all() and np.isfinite(camera_from_base).all()):
        raise ValueError("the mount cannot be seeded: the robot-world hand-eye solve is degenerate "
                         "(do the robot poses rotate about two axes?)")
    return invert(target_from_ee), camera_from_base
