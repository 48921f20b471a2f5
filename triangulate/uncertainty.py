"""Uncertainty of rays and triangulated points of a calibrated rig (rig frame, mm, mm^2).

Two sources, added per ray: keypoint noise (pixels, isotropic; :func:`~triangulate.pixel_ray_sigma`)
and the calibration's own uncertainty of the ray, where the camera model carries one - a per-pixel
4 x 4 covariance of the line ``(ox, oy, a, b)`` (the raxel model, ``line_covariance``) or
``ray_sigma(uv) -> (sigma_rad (N,), sigma_mm (N,))``. A model with neither (a pinhole) has no
calibration covariance: asking for it raises a ``ValueError`` naming the camera, instead of
treating its rays as perfect; pass ``calibration=False`` to use keypoint noise alone, knowingly.

A line ``(ox, oy, a, b)`` in the camera frame passes through ``(ox + a z, oy + b z, z)``; a
perturbation ``dL`` moves it, in the plane of the point's depth ``z``, by ``J(z) dL`` with
``J = [[1, 0, z, 0], [0, 1, 0, z]]``: the ray's displacement at the point has the covariance
``J C J^T`` (camera x, y), rotated into the rig frame. Only its part perpendicular to the ray
moves the triangulated point (:func:`~triangulate.point_covariance`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from rigs import Rig
from rigs.camera import as_points
from rigs.rays import TriangulationInfo, closest_point, point_covariance
from rigs.transforms import invert, transform_points

from .pixels import _checked, pixel_ray_sigma, rays_from_pixels

__all__ = ["has_ray_covariance", "without_ray_covariance", "ray_covariances", "covariance_from_pixels",
           "weighted_from_pixels", "WeightedPoints"]


def has_ray_covariance(model) -> bool:
    """True when ``model`` carries the calibration uncertainty of its rays: a per-pixel line
    covariance (``line_covariance`` with a ``covariance`` array: the raxel model) or ``ray_sigma``."""
    if hasattr(model, "line_covariance"):
        return getattr(model, "covariance", None) is not None
    return hasattr(model, "ray_sigma")


def without_ray_covariance(rig: Rig, cameras) -> list[str]:
    """The names among ``cameras`` whose models carry no calibration covariance (:func:`has_ray_covariance`)."""
    return [n for n in cameras if not has_ray_covariance(rig[n].model)]


def _camera(rig: Rig, name: str) -> str:
    path = rig[name].model_path
    return f"camera {name!r} ({type(rig[name].model).__name__}{', ' + str(path) if path else ''})"


def _lacking(rig: Rig, names) -> str:
    return ", ".join(_camera(rig, c) for c in names) + (" has" if len(names) == 1 else " have")


def _sigma_px(sigma_px, shape) -> np.ndarray:
    s = np.asarray(sigma_px, dtype=float)
    try:
        s = np.broadcast_to(s, shape)
    except ValueError:
        raise ValueError(f"sigma_px must be a number or (N, C) = {shape} pixels, got shape {s.shape}") from None
    if not np.all(s >= 0):
        raise ValueError("sigma_px must be >= 0 pixels (no NaN)")
    return s


def _calibration_part(rig: Rig, name: str, uv, points, t, P) -> np.ndarray:
    """(n, 3, 3) mm^2 rig-frame covariance of the rays of ``uv`` (n, 2) at rig-frame ``points`` (n, 3)
    from the model's calibration; ``t`` (n,) mm along each ray, ``P`` (n, 3, 3) its perpendicular projector."""
    model = rig[name].model
    if hasattr(model, "line_covariance"):
        rig_from_camera = rig.rig_from_camera(name)
        z = transform_points(invert(rig_from_camera), points)[:, 2]
        J = np.zeros((len(z), 3, 4))  # camera-frame displacement in the plane of depth z
        J[:, 0, 0] = J[:, 1, 1] = 1.0
        J[:, 0, 2] = J[:, 1, 3] = z
        R = rig_from_camera[:3, :3]
        RJ = R @ J
        S = RJ @ model.line_covariance(uv) @ np.swapaxes(RJ, 1, 2)
    else:
        rad, mm = (np.asarray(v, dtype=float).reshape(-1) for v in model.ray_sigma(uv))
        S = (mm**2 + (rad * t) ** 2)[:, None, None] * P
    bad = ~np.isfinite(S).all(axis=(1, 2))
    if bad.any():
        raise ValueError(f"{_camera(rig, name)}: no calibration covariance at {int(bad.sum())} of its keypoints "
                         f"(e.g. pixel {np.round(uv[bad][0], 2).tolist()}): its covariance is unknown there")
    return S


def ray_covariances(rig: Rig, keypoints: Mapping[str, np.ndarray], points, sigma_px=0.0, *,
                    calibration: bool = True) -> np.ndarray:
    """Covariance of each ray's displacement at its point (keypoint noise + calibration).

    Parameters
    ----------
    rig : calibrated rig
    keypoints : {camera: uv (N, 2) pixels}, NaN rows where unseen
    points : ndarray, shape (N, 3), mm, rig frame: where the rays are evaluated (e.g. the
        triangulated points; NaN rows give NaN)
    sigma_px : float or (N, C) array, pixels: isotropic keypoint noise (C cameras in the order of
        ``keypoints``)
    calibration : include the models' calibration covariance; every camera that sees a keypoint
        must then carry one (``ValueError`` naming those that do not)

    Returns
    -------
    cov : ndarray, shape (N, C, 3, 3), mm^2, rig frame; NaN where the camera has no ray or the point is NaN
    """
    kp = _checked(rig, keypoints)
    n = len(next(iter(kp.values())))
    points = as_points(points)
    if points.shape != (n, 3):
        raise ValueError(f"points must be (N, 3) = {(n, 3)} mm, got shape {points.shape}")
    sigma = _sigma_px(sigma_px, (n, len(kp)))
    if calibration:
        lacking = without_ray_covariance(rig, [c for c, uv in kp.items() if np.isfinite(uv).all(axis=1).any()])
        if lacking:
            raise ValueError(_lacking(rig, lacking) + " no calibration covariance, so those rays would count as perfect; "
                             "use keypoint noise alone explicitly (calibration=False)")
    origins, directions = rays_from_pixels(rig, kp)
    out = np.full((n, len(kp), 3, 3), np.nan)
    for c, (name, uv) in enumerate(kp.items()):
        ok = np.isfinite(points).all(axis=1) & np.isfinite(origins[:, c]).all(axis=1) & np.isfinite(directions[:, c]).all(axis=1)
        if not ok.any():
            continue
        d = directions[ok, c]
        t = ((points[ok] - origins[ok, c]) * d).sum(axis=1)
        P = np.eye(3) - d[:, :, None] * d[:, None, :]
        S = np.zeros((int(ok.sum()), 3, 3))
        if np.any(sigma[ok, c] > 0):
            rad, mm = pixel_ray_sigma(rig[name].model, uv[ok], sigma[ok, c])
            unknown = ~(np.isfinite(rad) & np.isfinite(mm))
            if unknown.any():
                raise ValueError(f"{_camera(rig, name)}: the keypoint-noise sigma of {int(unknown.sum())} keypoints is unknown "
                                 f"(e.g. pixel {np.round(uv[ok][unknown][0], 2).tolist()}: no ray one pixel on either side)")
            S += (mm**2 + (rad * t) ** 2)[:, None, None] * P
        if calibration:
            S += _calibration_part(rig, name, uv[ok], points[ok], t, P)
        out[ok, c] = S
    return out


def covariance_from_pixels(rig: Rig, keypoints: Mapping[str, np.ndarray], points, sigma_px=0.0, weights=None, *,
                           calibration: bool = True) -> np.ndarray:
    """(N, 3, 3) mm^2 covariance of triangulated ``points`` (N, 3) mm from ray uncertainty.

    The rays' covariances at the points (:func:`ray_covariances`: keypoint noise ``sigma_px``,
    pixels, a number or (N, C), plus each model's calibration covariance) propagated through the
    weighted closest point (:func:`~triangulate.point_covariance`). ``weights`` (N, C), optional:
    the ray weights of the solution (e.g. ``info.used`` of a robust :func:`closest_point`, so
    that dropped rays do not count, or ``WeightedPoints.weights``); None = every ray, weight 1.
    With ``calibration=True`` (default) a camera whose model carries no calibration covariance
    raises ``ValueError`` naming it; ``calibration=False`` uses the keypoint noise alone.
    ``points`` are the result of :func:`from_pixels` on the same ``keypoints`` (NaN stays NaN).
    """
    kp = _checked(rig, keypoints)
    n = len(next(iter(kp.values())))
    if not calibration and not np.any(_sigma_px(sigma_px, (n, len(kp))) > 0):
        raise ValueError("no ray uncertainty: give sigma_px > 0 pixels (calibration=False leaves keypoint noise only)")
    S = ray_covariances(rig, kp, points, sigma_px, calibration=calibration)
    origins, directions = rays_from_pixels(rig, kp)
    return point_covariance(origins, directions, points, weights, ray_covariance=S)


@dataclass(frozen=True)
class WeightedPoints:
    """Result of :func:`weighted_from_pixels`.

    points : (N, 3) mm, rig frame (NaN where the status is not ok); rmse : (N,) mm, weighted RMS
    ray-to-point distance; info : :class:`~triangulate.TriangulationInfo`; covariance :
    (N, 3, 3) mm^2 of the points (NaN rows where NaN); weights : (N, C) 1 / mm^2, the ray weights
    of the solution (0 for rays not used)
    """

    points: np.ndarray
    rmse: np.ndarray
    info: TriangulationInfo
    covariance: np.ndarray
    weights: np.ndarray


def _inverse_variance(rig: Rig, names, directions, S) -> np.ndarray:
    """(N, C) 1 / the mean variance perpendicular to each ray, ``tr(P S P) / 2``; 1 where unknown."""
    P = np.eye(3) - directions[..., :, None] * directions[..., None, :]
    var = np.einsum("ncij,ncji->nc", P, S) / 2  # tr(P S) = tr(P S P): P is a projector
    known = np.isfinite(var)
    zero = known & ~(var > 0)
    if zero.any():
        c = int(np.flatnonzero(zero.any(axis=0))[0])
        raise ValueError(f"{_camera(rig, names[c])}: a ray with zero variance (no keypoint noise and a zero calibration "
                         "covariance): it cannot be weighted; give sigma_px > 0")
    with np.errstate(divide="ignore"):
        return np.where(known, 1.0 / np.where(known, var, 1.0), 1.0)


def weighted_from_pixels(rig: Rig, keypoints: Mapping[str, np.ndarray], sigma_px=0.0, *,
                         max_rmse_mm: float | None = None, **options) -> WeightedPoints:
    """Triangulate with each ray weighted by 1 / its variance at the point, and the points' covariance.

    The variance is that of :func:`ray_covariances` (keypoint noise ``sigma_px`` + the calibration
    covariance of every camera, which all must carry one), at the point's depth: a first solve
    with equal weights gives the depths, the weighted solve the points, and the covariance is
    the first-order covariance of that weighted solution with the full (anisotropic) ray
    covariances. The weight of a ray is scalar (its mean perpendicular variance), so the
    solution is the one of :func:`~triangulate.closest_point`; the covariance is exact to first
    order for it. ``max_rmse_mm`` and ``options`` as for :func:`~triangulate.closest_point`
    (``min_angle``, ``allow_behind``).

    Parameters
    ----------
    rig : calibrated rig whose cameras carry calibration covariance
    keypoints : {camera: uv (N, 2) pixels}, NaN rows where unseen
    sigma_px : float or (N, C) array, pixels, keypoint noise (0 = calibration covariance only)

    Returns
    -------
    WeightedPoints : points (N, 3) mm, rmse (N,) mm, info, covariance (N, 3, 3) mm^2, weights (N, C)
        (a point the equal-weight solve cannot make keeps equal weights, and its status)
    """
    kp = _checked(rig, keypoints)
    lacking = without_ray_covariance(rig, kp)
    if lacking:
        raise ValueError(_lacking(rig, lacking) + " no calibration covariance: weight the rays by keypoint noise "
                         "(from_pixels) and use covariance_from_pixels(..., calibration=False)")
    origins, directions = rays_from_pixels(rig, kp)
    first, _ = closest_point(origins, directions, max_rmse_mm=max_rmse_mm, **options)
    weights = _inverse_variance(rig, list(kp), directions, ray_covariances(rig, kp, first, sigma_px))
    points, rmse, info = closest_point(origins, directions, weights, return_info=True, max_rmse_mm=max_rmse_mm, **options)
    used = np.where(info.used, weights, 0.0)
    S = ray_covariances(rig, kp, points, sigma_px)
    cov = point_covariance(origins, directions, points, used, ray_covariance=S)
    return WeightedPoints(points, rmse, info, cov, used)
