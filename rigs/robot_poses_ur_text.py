"""The robot-pose text export of the ``eye_in_hand_calibration`` UR scripts (RTDE ``getActualTCPPose``
printed by pose index), read as it is::

    0:
    Rotation:
    [-3.0785117149353027, 0.001408824697136879, -0.0184481143951416]
    Translation:
    [-0.14490629732608795, 0.19395717978477478, 0.47780242562294006]

    1:
    ...

Per pose ``N`` the flange (TCP) in the robot base frame, ``base_from_ee``: ``Rotation`` a UR
rotation vector (axis x angle, radians), ``Translation`` in metres (converted to mm here). The
file has no format name; :func:`is_ur_pose_text` recognises it by its first lines, which is how
``rigs.robot_poses.read_robot_poses`` picks this reader.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .transforms import transform_from_rotvec

__all__ = ["is_ur_pose_text", "read_ur_pose_text"]

_INDEX = re.compile(r"^(\d+):$")
_VECTOR = re.compile(r"^\[([^\]]*)\]$")


def _lines(text: str) -> list[tuple[int, str]]:
    return [(k, s.strip()) for k, s in enumerate(text.splitlines(), start=1) if s.strip()]


def is_ur_pose_text(text: str) -> bool:
    """Whether ``text`` starts like the UR text export (``N:`` then ``Rotation:``)."""
    lines = [s for _, s in _lines(text[:2000])]
    return len(lines) >= 2 and bool(_INDEX.match(lines[0])) and lines[1].lower() == "rotation:"


def _vector(path, line: int, text: str, what: str, index: int) -> np.ndarray:
    m = _VECTOR.match(text)
    try:
        v = np.array([float(x) for x in m.group(1).split(",")]) if m else None
    except ValueError:
        v = None
    if v is None or v.shape != (3,) or not np.isfinite(v).all():
        raise ValueError(f"{path}:{line}: pose {index}: {what} must be [a, b, c] (3 finite numbers), got {text!r}")
    return v


def read_ur_pose_text(path) -> tuple[np.ndarray, np.ndarray]:
    """``(indices (P,) int, base_from_ee (P, 4, 4) mm)`` of a UR text export; ``ValueError`` naming
    the file, line and pose for anything else."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such robot-poses file") from None
    lines = _lines(text)
    indices, poses, k = [], [], 0
    while k < len(lines):
        line, s = lines[k]
        m = _INDEX.match(s)
        if not m:
            raise ValueError(f"{path}:{line}: expected a pose index 'N:', got {s!r}")
        index = int(m.group(1))
        block = lines[k + 1:k + 5]
        labels = [b[1].lower() for b in block[0::2]]
        if len(block) < 4 or labels != ["rotation:", "translation:"]:
            raise ValueError(f"{path}:{line}: pose {index} needs 'Rotation:' [rx, ry, rz] (rad) then "
                             "'Translation:' [x, y, z] (m)")
        rvec = _vector(path, block[1][0], block[1][1], "Rotation (rotation vector, rad)", index)
        t_m = _vector(path, block[3][0], block[3][1], "Translation (m)", index)
        indices.append(index)
        poses.append(transform_from_rotvec(rvec, t_m * 1000.0))
        k += 5
    if not poses:
        raise ValueError(f"{path}: no poses")
    return np.array(indices), np.array(poses)
