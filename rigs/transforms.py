"""Rigid transforms, named ``a_from_b`` (maps b-coordinates into frame a).

A transform is a 4x4 homogeneous matrix in millimetres; compose left to right::

    camera_from_world = camera_from_rig @ rig_from_world

Rotation vectors are axis * angle in radians (OpenCV's ``rvec``).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "make_transform",
    "split_transform",
    "invert",
    "transform_points",
    "rotate_vectors",
    "rotvec_to_matrix",
    "matrix_to_rotvec",
    "transform_from_rotvec",
    "transform_to_rotvec",
    "look_at",
    "check_transform",
]


def check_transform(T, name: str = "transform") -> np.ndarray:
    """Return ``T`` as a float (4, 4) rigid transform or raise ``ValueError`` naming ``name``."""
    if isinstance(T, (list, tuple)):  # rows of a file: say which row is wrong before numpy does
        if len(T) != 4:
            raise ValueError(f"{name} must be a 4x4 matrix (4 rows of 4 numbers), got {len(T)} rows")
        for i, row in enumerate(T):
            if not isinstance(row, (list, tuple, np.ndarray)) or len(row) != 4:
                got = f"{len(row)} values" if isinstance(row, (list, tuple, np.ndarray)) else repr(row)
                raise ValueError(f"{name} must be a 4x4 matrix (4 rows of 4 numbers): row {i + 1} has {got}")
    try:
        T = np.asarray(T, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a 4x4 matrix of numbers") from None
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains non-finite values")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{name} has a rotation part that is not a proper rotation (R R^T != I or det R < 0)")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return T


def make_transform(R, t) -> np.ndarray:
    """Build a 4x4 transform from rotation ``R`` (3, 3) and translation ``t`` (3,) mm."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=float)
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def split_transform(T) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(R (3, 3), t (3,) mm)`` of a 4x4 transform."""
    T = np.asarray(T, dtype=float)
    return T[:3, :3].copy(), T[:3, 3].copy()


def invert(T) -> np.ndarray:
    """Inverse of a rigid 4x4 transform: ``b_from_a = invert(a_from_b)``."""
    R, t = split_transform(T)
    return make_transform(R.T, -R.T @ t)


def transform_points(a_from_b, points_b) -> np.ndarray:
    """Map points ``(..., 3)`` mm from frame b into frame a."""
    T = np.asarray(a_from_b, dtype=float)
    p = np.asarray(points_b, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def rotate_vectors(a_from_b, vectors_b) -> np.ndarray:
    """Rotate direction vectors ``(..., 3)`` from frame b into frame a (no translation)."""
    T = np.asarray(a_from_b, dtype=float)
    return np.asarray(vectors_b, dtype=float) @ T[:3, :3].T


def rotvec_to_matrix(rvec) -> np.ndarray:
    """Rotation vector(s) ``(..., 3)`` radians to matrices ``(..., 3, 3)``."""
    from scipy.spatial.transform import Rotation

    rvec = np.asarray(rvec, dtype=float)
    return Rotation.from_rotvec(rvec.reshape(-1, 3)).as_matrix().reshape(rvec.shape[:-1] + (3, 3))


def matrix_to_rotvec(R) -> np.ndarray:
    """Rotation matrix/matrices ``(..., 3, 3)`` to rotation vectors ``(..., 3)`` radians."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=float)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def transform_from_rotvec(rvec, t) -> np.ndarray:
    """4x4 transform from an OpenCV-style ``rvec`` (3,) radians and ``tvec`` (3,) mm."""
    return make_transform(rotvec_to_matrix(np.asarray(rvec, dtype=float).reshape(3)), t)


def transform_to_rotvec(T) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(rvec (3,) radians, t (3,) mm)`` of a 4x4 transform."""
    R, t = split_transform(T)
    return matrix_to_rotvec(R), t


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``world_from_camera`` for a camera at ``eye`` looking at ``target`` (both (3,) mm, world frame).

    The camera frame is z forward, x right, y down; ``up`` is the world direction that appears
    up in the image (it must not be parallel to the viewing direction).
    """
    eye = np.asarray(eye, dtype=float)
    z = np.asarray(target, dtype=float) - eye
    norm = np.linalg.norm(z)
    if norm == 0:
        raise ValueError("look_at: eye and target coincide")
    z /= norm
    x = np.cross(z, np.asarray(up, dtype=float))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: 'up' is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.column_stack([x, y, z]), eye)
