"""The PnP seed of a camera's pose: all views' corners together, points in the robot base frame.

The corners of all robot poses form one non-planar 3D point set in the base frame, so one PnP
gives ``camera_from_base`` directly. Any camera model is reduced to a pinhole by its ray
directions (normalised coordinates ``d_xy / d_z``); for a non-central model the ray origins are
ignored here - the seed only has to be close enough for ICP.
"""

from __future__ import annotations

import numpy as np

from rigs.transforms import transform_from_rotvec

__all__ = ["pnp_seed"]


def pnp_seed(directions, points) -> tuple[np.ndarray, float]:
    """``camera_from_points`` from ray directions and their known points (SQPnP, then LM).

    Parameters
    ----------
    directions : (N, 3) unit ray directions of the corners, camera frame (z > 0)
    points : (N, 3) mm, the corners' known points (e.g. base frame), N >= 6

    Returns
    -------
    camera_from_points : (4, 4) mm
    rms : reprojection RMS in normalised image coordinates (radians near the axis)
    """
    import cv2

    d = np.asarray(directions, dtype=float)
    X = np.asarray(points, dtype=float)
    ok = np.isfinite(d).all(1) & np.isfinite(X).all(1) & (d[:, 2] > 1e-6)
    if ok.sum() < 6:
        raise ValueError(f"PnP seed: only {int(ok.sum())} corners have a forward ray (need >= 6)")
    xy = np.ascontiguousarray(d[ok, :2] / d[ok, 2:3])
    Xo = np.ascontiguousarray(X[ok])
    found, rvec, tvec = cv2.solvePnP(Xo, xy, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
    if not found:
        raise ValueError("PnP seed: OpenCV found no pose")
    rvec, tvec = cv2.solvePnPRefineLM(Xo, xy, np.eye(3), None, rvec, tvec)
    T = transform_from_rotvec(rvec.ravel(), tvec.ravel())
    pc = Xo @ T[:3, :3].T + T[:3, 3]
    rms = float(np.sqrt(np.mean(np.sum((pc[:, :2] / pc[:, 2:3] - xy) ** 2, axis=1))))
    return T, rms
