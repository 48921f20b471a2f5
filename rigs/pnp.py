"""Pose of a known set of points from their pixels or rays (PnP), for any camera model (a seed for non-central ones)."""

from __future__ import annotations

import numpy as np

from .camera import CameraModel, as_pixels, as_points
from .transforms import transform_from_rotvec, transform_points

__all__ = ["solve_pnp", "pose_from_rays", "PNP_METHODS"]

PNP_METHODS = ("sqpnp", "epnp", "iterative")


def pose_from_rays(directions, object_points, method: str = "sqpnp") -> tuple[np.ndarray, float]:
    """``camera_from_object`` (4, 4) mm from unit ray directions (N, 3) (camera frame, z > 0) and
    their known points (N, 3) mm: OpenCV's PnP on the normalised coordinates ``d_xy / d_z``
    (identity camera matrix), polished by Levenberg-Marquardt. Rays without a forward direction
    are skipped. Also returns the RMS in normalised coordinates (~ radians near the axis).

    Any camera model reduces to this through its ray directions; for a non-central model the
    origins are ignored (the pinhole approximation: a seed).
    """
    import cv2

    flags = {"sqpnp": cv2.SOLVEPNP_SQPNP, "epnp": cv2.SOLVEPNP_EPNP, "iterative": cv2.SOLVEPNP_ITERATIVE}
    if method not in flags:
        raise ValueError(f"method must be one of {PNP_METHODS}, got {method!r}")
    d = np.asarray(directions, dtype=float)
    X = as_points(object_points, "object_points")
    if d.shape != X.shape:
        raise ValueError(f"directions {d.shape} and object points {X.shape} differ")
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d).all(axis=1) & np.isfinite(X).all(axis=1) & (d[:, 2] > 1e-6)
    need = 6 if method == "iterative" else 4
    if ok.sum() < need:
        raise ValueError(f"PnP ({method}): only {int(ok.sum())} points have a forward ray (need >= {need})")
    xy = np.ascontiguousarray(d[ok, :2] / d[ok, 2:3])
    Xo = np.ascontiguousarray(X[ok])
    # OpenCV (docs/ARCHITECTURE.md, Optimisers): closed-form PnP starts (SQPnP, EPnP), then its LM polish
    found, rvec, tvec = cv2.solvePnP(Xo, xy, np.eye(3), None, flags=flags[method])
    if not found:
        raise ValueError(f"PnP ({method}) found no pose")
    if method != "iterative":  # polish with LM on the same normalised residuals
        rvec, tvec = cv2.solvePnPRefineLM(Xo, xy, np.eye(3), None, rvec, tvec)
    T = transform_from_rotvec(rvec.ravel(), tvec.ravel())
    pc = transform_points(T, Xo)
    return T, float(np.sqrt(np.mean(np.sum((pc[:, :2] / pc[:, 2:3] - xy) ** 2, axis=1))))


def solve_pnp(model: CameraModel, object_points, uv, method: str = "sqpnp") -> tuple[np.ndarray, float]:
    """Pose of a known set of points from their pixels, for any camera model.

    Pixels are turned into rays through ``model.pixel_to_ray`` (so distortion of any model is
    handled) and solved by :func:`pose_from_rays`. For a non-central model this is the pinhole
    approximation through each ray's direction (a seed).

    Parameters
    ----------
    model : camera model
    object_points : (N, 3) mm in the object frame (N >= 4; >= 6 for non-planar "iterative")
    uv : (N, 2) pixels
    method : "sqpnp", "epnp" or "iterative" (Levenberg-Marquardt from a DLT/homography seed)

    Returns
    -------
    camera_from_object : (4, 4) mm
    rms_px : reprojection RMS, pixels
    """
    X = as_points(object_points, "object_points")
    uv = as_pixels(uv)
    if len(X) != len(uv) or len(X) < 4:
        raise ValueError(f"need >= 4 matching object points and pixels, got {len(X)} and {len(uv)}")
    _, d = model.pixel_to_ray(uv)
    T, _ = pose_from_rays(d, X, method)
    err = model.project(transform_points(T, X)) - uv
    return T, float(np.sqrt(np.nanmean(np.sum(err**2, axis=1))))
