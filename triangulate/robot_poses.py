"""Rays of cameras on the robot flange at several robot poses, in the robot base frame.

An eye-in-hand rig (``raxel calib extrinsic --eye-in-hand``: rig frame = flange, ``rig_from_camera``
= ``ee_from_camera``) becomes, at robot poses ``base_from_ee[i]``, a rig of one view per (camera,
pose) in the base frame: view ``"CAMERA@INDEX"`` sits at ``base_from_ee[INDEX] @ ee_from_camera``.
Every tool for rigs then applies as it is: :func:`from_robot_poses` is ``triangulate.from_pixels``
on that rig, and the keypoint noise, uncertainty and inconsistent-view checks of
``raxel triangulate --robot-poses`` are those of any rig. The robot's pose error is not in the
rays: with a pose error of s mm the points carry about s mm more.
"""

from __future__ import annotations

import re
from typing import Iterable, Mapping

import numpy as np

from rigs import Rig, RigCamera
from rigs.robot_poses import RobotPoses

from .pixels import from_pixels

__all__ = ["view_name", "split_view_name", "posed_rig", "from_robot_poses"]

_VIEW = re.compile(r"^(.+)@(\d+)$")


def view_name(camera: str, index: int) -> str:
    """``"CAMERA@INDEX"``: camera ``camera`` at robot pose ``index``."""
    return f"{camera}@{int(index)}"


def split_view_name(name: str) -> tuple[str, int]:
    """``(camera, pose index)`` of ``"CAMERA@INDEX"``; ``ValueError`` for anything else."""
    m = _VIEW.match(str(name))
    if not m:
        raise ValueError(f"view {name!r} is not CAMERA@POSE_INDEX (e.g. 'cam0@3': camera cam0 at robot pose 3)")
    return m.group(1), int(m.group(2))


def posed_rig(rig: Rig, robot_poses: RobotPoses, views: Iterable[str]) -> Rig:
    """The rig of ``views`` (``"CAMERA@INDEX"``) in the robot base frame.

    rig : an eye-in-hand rig (``rig_from_camera`` = ``ee_from_camera``, mm)
    robot_poses : ``base_from_ee`` per pose index, mm
    Raises ``ValueError`` / ``KeyError`` naming an unknown camera, an uncalibrated one or a pose index
    the robot poses lack.
    """
    cameras = {}
    for name in views:
        camera, index = split_view_name(name)
        ee_from_camera = rig.rig_from_camera(camera)
        cameras[name] = RigCamera(name, rig[camera].model, robot_poses.pose(index) @ ee_from_camera,
                                  rig[camera].model_path, f"{camera} at robot pose {index}")
    if not cameras:
        raise ValueError("no views: give keypoints of CAMERA@POSE_INDEX views")
    return Rig(cameras, f"{rig.description} at robot poses (robot base frame)".strip())


def from_robot_poses(rig: Rig, robot_poses: RobotPoses, keypoints: Mapping[str, np.ndarray], **options):
    """Triangulate keypoints seen by cameras on the flange at several robot poses.

    Parameters
    ----------
    rig : eye-in-hand rig (rig frame = flange)
    robot_poses : ``base_from_ee`` per pose index, mm
    keypoints : ``{"CAMERA@INDEX": uv (N, 2) pixels}``, the same N rows for every view, NaN where a
        view does not see a point (one camera at two poses or more is a stereo pair)
    **options : those of :func:`triangulate.from_pixels` (``return_info``, ``max_rmse_mm``, ...)

    Returns
    -------
    points (N, 3) mm in the robot base frame, rmse (N,) mm (and info with ``return_info``)
    """
    return from_pixels(posed_rig(rig, robot_poses, keypoints), keypoints, **options)
