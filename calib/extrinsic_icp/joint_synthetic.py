"""Simulated cells on a robot arm with joint zero offsets: the truth for the joint-offset
correction (tests, ``bench/bench_joint_offsets.py``).

A cell of :mod:`.synthetic` (eye-to-hand) or :mod:`.hand_eye_synthetic` (eye-in-hand) is moved into
the arm's base frame (the mean flange pose of its views at the joint angles ``home``); every true
flange pose is reached by joint angles ``q_true`` (numerical inverse kinematics of
``rigs.kinematics.forward``); the encoders are off by ``offsets``, so the robot reports joints
``q_true - offsets`` and, as its pose, the pose of those joints. Corners are projected through the
true poses by the cells' own observers.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from rigs import RigCamera, invert, make_transform, matrix_to_rotvec
from rigs.kinematics import Kinematics
from rigs.robot_poses import RobotPoses

__all__ = ["inverse_kinematics", "JointOffsetCell", "with_joint_offsets"]

#: an arm over a table, the flange facing down (UR joint angles, rad)
HOME = np.radians([0.0, -100.0, 100.0, -90.0, -90.0, 0.0])


def inverse_kinematics(kin: Kinematics, base_from_ee, q0) -> np.ndarray:
    """(J,) rad joint angles whose pose through ``kin`` is ``base_from_ee`` (4, 4) mm, to 1e-7 mm
    (rotations x 300 mm), by least squares from ``q0`` and from ``q0`` with the last joint turned
    by +-180 deg; ``ValueError`` when none reaches it."""
    from scipy.optimize import least_squares

    T = np.asarray(base_from_ee, dtype=float)

    def r(q):
        F = kin(q)
        return np.r_[F[:3, 3] - T[:3, 3], 300.0 * matrix_to_rotvec(T[:3, :3].T @ F[:3, :3])]

    turn = np.zeros(kin.n_joints)
    turn[-1] = np.pi
    for start in (q0, q0 + turn, q0 - turn):
        sol = least_squares(r, start, xtol=1e-15, ftol=1e-15, gtol=1e-15)
        if np.abs(sol.fun).max() < 1e-7:
            return sol.x
    raise ValueError(f"{kin.name}: no joint angles reach the pose at {np.round(T[:3, 3], 1).tolist()} mm")


@dataclass(frozen=True)
class JointOffsetCell:
    """cell : the truth in the arm's base frame (a ``RobotCell`` or ``HandEyeCell``, its true poses);
    reported : the robot's ``RobotPoses`` (the joints' poses, ``joints_rad`` the encoder readings);
    offsets_rad : (J,) the true joint offsets; base_from_cell : (4, 4) mm, the cell's frame in the arm's."""

    cell: object
    reported: RobotPoses
    offsets_rad: np.ndarray
    base_from_cell: np.ndarray


def with_joint_offsets(cell, kin: Kinematics, offsets_deg, home=HOME) -> JointOffsetCell:
    """``cell`` (eye-to-hand ``RobotCell`` or eye-in-hand ``HandEyeCell``) on the arm ``kin`` whose
    joints are off by ``offsets_deg`` (J,) (module docstring)."""
    B = cell.poses.base_from_ee
    mean = make_transform(B[0][:3, :3], B[:, :3, 3].mean(axis=0))
    G = kin(home) @ invert(mean)
    poses = cell.poses.replace(base_from_ee=G @ B)
    if hasattr(cell, "base_from_target") and not callable(cell.base_from_target):  # eye-in-hand: a static target
        moved = replace(cell, base_from_target=G @ cell.base_from_target, poses=poses)
    else:  # eye-to-hand: the cameras are in the base frame
        rig = cell.rig.with_cameras(**{n: RigCamera(n, c.model, G @ cell.rig.rig_from_camera(n))
                                       for n, c in cell.rig.cameras.items()})
        moved = replace(cell, rig=rig, poses=poses)
    q_true, q = [], np.asarray(home, dtype=float)
    for T in poses.base_from_ee:
        try:
            q = inverse_kinematics(kin, T, q)  # from the previous view's joints
        except ValueError:
            q = inverse_kinematics(kin, T, np.asarray(home, dtype=float))
        q_true.append(q)
    offsets = np.radians(np.asarray(offsets_deg, dtype=float))
    q_rep = np.array(q_true) - offsets
    reported = RobotPoses(poses.indices, kin(q_rep), poses.ee_from_target, joints_rad=q_rep)
    return JointOffsetCell(moved, reported, offsets, G)
