"""Pose of a known set of points from their pixels (PnP), for any central camera model."""

from __future__ import annotations

import numpy as np

from .camera import CameraModel, as_pixels, as_points
from .transforms import transform_from_rotvec, transform_points

__all__ = ["solve_pnp", "PNP_METHODS"]

PNP_METHODS = ("sqpnp", "epnp", "iterative")


def solve_pnp(model: CameraModel, object_points, uv, method: str = "sqpnp") -> tuple[np.ndarray, float]:
    """Pose of a known set of points from their pixels, for any central camera model.

    Pixels are turned into normalised coordinates through ``model.pixel_to_ray`` (so distortion
    of any model is handled) and solved with OpenCV's PnP (identity camera matrix). For a
    non-central model this is the pinhole approximation through each ray's direction (a seed).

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
    import cv2

    flags = {"sqpnp": cv2.SOLVEPNP_SQPNP, "epnp": cv2.SOLVEPNP_EPNP, "iterative": cv2.SOLVEPNP_ITERATIVE}
    if method not in flags:
        raise ValueError(f"method must be one of {PNP_METHODS}, got {method!r}")
    X = as_points(object_points, "object_points")
    uv = as_pixels(uv)
    if len(X) != len(uv) or len(X) < 4:
        raise ValueError(f"need >= 4 matching object points and pixels, got {len(X)} and {len(uv)}")
    _, d = model.pixel_to_ray(uv)
    ok = np.isfinite(d).all(axis=1) & (d[:, 2] > 0)
    if ok.sum() < 4:
        raise ValueError(f"only {int(ok.sum())} pixels have a forward ray")
    xy = d[ok, :2] / d[ok, 2:3]
    found, rvec, tvec = cv2.solvePnP(X[ok], xy, np.eye(3), None, flags=flags[method])
    if not found:
        raise ValueError(f"PnP ({method}) found no pose")
    if method != "iterative":  # polish with LM on the same normalised residuals
        rvec, tvec = cv2.solvePnPRefineLM(X[ok], xy, np.eye(3), None, rvec, tvec)
    T = transform_from_rotvec(rvec.ravel(), tvec.ravel())
    err = model.project(transform_points(T, X)) - uv
    return T, float(np.sqrt(np.nanmean(np.sum(err**2, axis=1))))
