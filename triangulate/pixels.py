"""Triangulation from pixel keypoints of the cameras of a calibrated rig (rig frame, mm)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from rigs import Rig
from rigs.camera import as_pixels
from rigs.rays import closest_point

__all__ = ["outside_image", "rays_from_pixels", "from_pixels", "pixel_ray_sigma", "expected_rmse_mm", "ViewSelection",
           "drop_inconsistent_views"]


def outside_image(rig: Rig, name: str, uv: np.ndarray) -> np.ndarray:
    """(N,) bool: the keypoints ``uv`` (N, 2) pixels that lie outside camera ``name``'s image
    ([-0.5, w - 0.5] x [-0.5, h - 0.5], docs/CONVENTIONS.md); NaN rows (unseen) are not outside."""
    w, h = rig[name].model.image_size
    u, v = uv[:, 0], uv[:, 1]
    with np.errstate(invalid="ignore"):
        return np.isfinite(uv).all(axis=1) & ((u < -0.5) | (u > w - 0.5) | (v < -0.5) | (v > h - 0.5))


def _checked(rig: Rig, keypoints: Mapping[str, np.ndarray], ids=None) -> dict[str, np.ndarray]:
    if not keypoints:
        raise ValueError("no keypoints given (expected {camera_name: uv (N, 2)})")
    out = {}
    for name, uv in keypoints.items():
        rig[name]  # KeyError naming the rig's cameras
        out[name] = as_pixels(uv, f"keypoints[{name!r}]")
        if (bad := np.flatnonzero(outside_image(rig, name, out[name]))).size:
            w, h = rig[name].model.image_size
            label = [f"{ids[i]!r}" if ids is not None else f"row {i}" for i in bad]
            first = ", ".join(f"{label[k]} at ({out[name][i, 0]:.1f}, {out[name][i, 1]:.1f})" for k, i in enumerate(bad[:3]))
            raise ValueError(f"keypoints of camera {name!r}: {len(bad)} outside its {w}x{h} image: {first}"
                             f"{' ...' if len(bad) > 3 else ''} (keypoints of another image size or camera? "
                             f"NaN marks a point the camera does not see)")
    sizes = {len(uv) for uv in out.values()}
    if len(sizes) != 1:
        raise ValueError("every camera needs the same number of keypoints (NaN rows where unseen), got "
                         + ", ".join(f"{n}: {len(uv)}" for n, uv in out.items()))
    return out


def rays_from_pixels(rig: Rig, keypoints: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Rig-frame rays of keypoints.

    Parameters
    ----------
    rig : calibrated rig (every named camera needs ``rig_from_camera``)
    keypoints : {camera_name: uv (N, 2) pixels}; the same N for every camera, row i is point i,
        NaN rows where a camera does not see the point

    Returns
    -------
    origins, directions : ndarray, shape (N, C, 3), mm / unit, rig frame; C cameras in the
        order of ``keypoints``; NaN rows where a camera has no ray for the point
    """
    kp = _checked(rig, keypoints)
    n = len(next(iter(kp.values())))
    origins = np.full((n, len(kp), 3), np.nan)
    directions = np.full((n, len(kp), 3), np.nan)
    for c, (name, uv) in enumerate(kp.items()):
        seen = np.isfinite(uv).all(axis=1)
        if seen.any():
            origins[seen, c], directions[seen, c] = rig.rays(name, uv[seen])
    return origins, directions


def from_pixels(rig: Rig, keypoints: Mapping[str, np.ndarray], weights=None, **options):
    """Triangulate keypoints seen by several cameras of ``rig``.

    Parameters
    ----------
    rig : calibrated rig
    keypoints : {camera_name: uv (N, 2) pixels}, NaN rows where a camera does not see a point
    weights : (N, C) optional ray weights (C cameras in the order of ``keypoints``)
    **options : passed to :func:`~triangulate.closest_point` (``return_info``, ``max_rmse_mm``,
        ``min_angle``, ``allow_behind``)

    Returns
    -------
    points : ndarray, shape (N, 3), mm, rig frame (NaN where fewer than 2 cameras see a point)
    rmse : ndarray, shape (N,), mm
    info : only with ``return_info=True``
    """
    origins, directions = rays_from_pixels(rig, keypoints)
    return closest_point(origins, directions, weights, **options)


def pixel_ray_sigma(model, uv, sigma_px) -> tuple[np.ndarray, np.ndarray]:
    """Ray uncertainty of pixels ``uv`` (N, 2) with isotropic position noise ``sigma_px`` (pixels, a
    number or (N,)), by finite differences.

    Works for any :class:`~rigs.CameraModel`: the ray of ``uv`` is compared with those of
    ``uv + (1, 0)`` and ``uv + (0, 1)``, or ``uv - (1, 0)`` / ``uv - (0, 1)`` where the pixel one
    on has no ray (the edge of a calibrated field); NaN only where neither has one.

    Returns
    -------
    sigma_rad : ndarray, shape (N,), radians, angular sigma of the ray direction
    sigma_mm : ndarray, shape (N,), mm, sigma of the ray origin (0 for central models)
    """
    uv = as_pixels(uv)
    o, d = model.pixel_to_ray(uv)
    ang, shift = [], []
    for step in ((1.0, 0.0), (0.0, 1.0)):
        o2, d2 = model.pixel_to_ray(uv + np.asarray(step))
        back = ~np.isfinite(d2).all(axis=1)
        if back.any():
            o2[back], d2[back] = model.pixel_to_ray(uv[back] - np.asarray(step))
        ang.append(np.arccos(np.clip((d * d2).sum(axis=1), -1, 1)))
        shift.append(np.linalg.norm(o2 - o, axis=1))
    rms = lambda pair: np.sqrt((pair[0] ** 2 + pair[1] ** 2) / 2)  # noqa: E731
    return sigma_px * rms(ang), sigma_px * rms(shift)


def expected_rmse_mm(rig: Rig, keypoints: Mapping[str, np.ndarray], points, sigma_px: float, used=None) -> np.ndarray:
    """(N,) mm: the RMSE (ray-to-point distance, as :func:`closest_point` reports it) that keypoint
    noise ``sigma_px`` (pixels, isotropic) alone gives the triangulated ``points`` (N, 3).

    Each ray of a point deviates laterally by sigma_i = ``sigma_px`` times the millimetres one
    pixel of its camera spans at the point (:func:`pixel_ray_sigma`); k rays have 2k lateral
    residuals of which the point takes 3, so the expected RMSE is
    ``sqrt(mean(sigma_i^2) * (2k - 3) / k)``. A measured RMSE many times this means the keypoints
    do not correspond (or the rig is not calibrated for these images). ``used`` (N, C) bool: the
    rays of the solution (``info.used``); None = every seen ray. NaN where a point is NaN.
    """
    if not sigma_px > 0:
        raise ValueError(f"sigma_px must be > 0, got {sigma_px}")
    kp = _checked(rig, keypoints)
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    var = np.full((len(points), len(kp)), np.nan)
    finite = np.isfinite(points).all(axis=1)
    for c, (name, uv) in enumerate(kp.items()):
        ok = np.isfinite(uv).all(axis=1) & finite
        if used is not None:
            ok &= np.asarray(used, dtype=bool)[:, c]
        if ok.any():
            rad, mm = pixel_ray_sigma(rig[name].model, uv[ok], sigma_px)
            centre = rig.rig_from_camera(name)[:3, 3]
            var[ok, c] = (rad * np.linalg.norm(points[ok] - centre, axis=1) + mm) ** 2
    k = np.isfinite(var).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_var = np.nansum(np.nan_to_num(var, nan=0.0), axis=1) / k
        out = np.sqrt(mean_var * (2 * k - 3) / k)
    out[(k < 2) | ~finite] = np.nan
    return out


@dataclass(frozen=True)
class ViewSelection:
    """Result of :func:`drop_inconsistent_views`.

    points : (N, 3) mm, rig frame, triangulated from ``cameras``
    rmse : (N,) mm, ray-to-point RMSE of each point
    cameras : the cameras kept; dropped : the cameras dropped, in the order they were dropped
    rmse_ratio : RMS of ``rmse`` over RMS of the RMSE the keypoint noise predicts (1 ~ consistent)
    ratios : {camera set "a+b+c": rmse_ratio} of every set tried
    """

    points: np.ndarray
    rmse: np.ndarray
    cameras: tuple[str, ...]
    dropped: tuple[str, ...]
    rmse_ratio: float
    ratios: dict


def _rmse_ratio(rig: Rig, kp: dict, sigma_px: float):
    points, rmse = from_pixels(rig, kp)
    expected = expected_rmse_mm(rig, kp, points, sigma_px)
    ok = np.isfinite(rmse) & np.isfinite(expected)
    ratio = float(np.sqrt(np.mean(rmse[ok] ** 2) / np.mean(expected[ok] ** 2))) if ok.any() else np.inf
    return points, rmse, ratio


def drop_inconsistent_views(rig: Rig, keypoints: Mapping[str, np.ndarray], sigma_px: float, *,
                            max_rmse_ratio: float = 5.0, min_cameras: int = 2) -> ViewSelection:
    """Triangulate keypoints, dropping whole views whose keypoints do not fit the others.

    A view (one camera's detections of every keypoint) is wrong as a whole when its detector
    failed (the harness paper's low-certainty view). While the RMSE of the points, relative to
    what ``sigma_px`` of keypoint noise predicts (:func:`expected_rmse_mm`), exceeds
    ``max_rmse_ratio`` and more than ``min_cameras`` cameras remain, the camera whose removal
    gives the lowest ratio is dropped. With ``min_cameras`` left the ratio is reported as it is
    (two views alone cannot say which of them is wrong).

    Parameters
    ----------
    rig : calibrated rig
    keypoints : {camera: uv (N, 2) pixels}, the same N keypoints in every camera
    sigma_px : keypoint noise, pixels (> 0)
    """
    if not max_rmse_ratio > 0 or min_cameras < 2:
        raise ValueError(f"max_rmse_ratio must be > 0 and min_cameras >= 2, got {max_rmse_ratio} and {min_cameras}")
    kp = _checked(rig, keypoints)
    names = list(kp)
    ratios = {}
    points, rmse, ratio = _rmse_ratio(rig, kp, sigma_px)
    ratios["+".join(names)] = ratio
    dropped = []
    while ratio > max_rmse_ratio and len(names) > min_cameras:
        trials = []
        for name in names:
            rest = [n for n in names if n != name]
            p, r, q = _rmse_ratio(rig, {n: kp[n] for n in rest}, sigma_px)
            ratios["+".join(rest)] = q
            trials.append((q, name, p, r))
        ratio, name, points, rmse = min(trials, key=lambda t: t[0])
        names.remove(name)
        dropped.append(name)
    return ViewSelection(points, rmse, tuple(names), tuple(dropped), ratio, ratios)
