"""Accuracy of a calibrated camera model against the true one, in any pair of camera frames.

The estimated camera frame is only defined up to a rigid transform (the gauge), so the metric first
finds the rigid ``truth_from_estimated`` that best puts the estimated rays through true 3D points,
then reports each point's distance to the estimated ray of its pixel. Only ``pixel_to_ray`` and
``image_size`` of the models are used, so central and non-central models compare alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs.camera import as_pixels, as_points
from rigs.ray_alignment import point_to_line_icp, point_to_ray_distances, rotation_fit
from rigs.rays import closest_point
from rigs.transforms import check_transform, invert, make_transform, rotate_vectors, transform_points

__all__ = ["RayErrors", "ray_errors", "align_rays"]


@dataclass(frozen=True)
class RayErrors:
    """Point-to-ray distances of an estimated model against the truth.

    Attributes
    ----------
    uv : (N, 2) pixels sampled
    depths_mm : (D,) z-depths of the true points in the true camera frame, mm
    distance_mm : (N, D) distance of each true point to the estimated ray of its pixel after
        alignment, mm; NaN where the true or estimated ray is missing
    truth_from_estimated : (4, 4) rigid alignment used (rotation, translation mm)
    """

    uv: np.ndarray
    depths_mm: np.ndarray
    distance_mm: np.ndarray
    truth_from_estimated: np.ndarray

    def summary(self) -> dict:
        """``median_um, p95_um, max_um, rms_um`` (float, None when no point) over the finite distances,
        ``n`` points measured and ``n_missing`` points skipped (int)."""
        d = self.distance_mm[np.isfinite(self.distance_mm)] * 1e3
        stats = {"median_um": np.median, "p95_um": lambda x: np.percentile(x, 95), "max_um": np.max,
                 "rms_um": lambda x: np.sqrt(np.mean(x ** 2))}
        out = {k: (float(f(d)) if d.size else None) for k, f in stats.items()}
        return out | {"n": int(d.size), "n_missing": int(self.distance_mm.size - d.size)}


def align_rays(points, origins, directions, *, initial=None, truth_directions=None, trim=0.0) -> np.ndarray:
    """Rigid ``truth_from_estimated`` minimising the squared distances of points to rays.

    Parameters
    ----------
    points : (N, 3) mm, truth frame; row i is meant to lie on ray i
    origins, directions : (N, 3) mm and (N, 3) directions (normalised here), estimated frame
    initial : optional (4, 4) starting ``truth_from_estimated``
    truth_directions : optional (N, 3) true directions of the same rays (truth frame); without
        ``initial`` they give the closed-form start (Kabsch rotation of ``directions`` onto them);
        with neither, the start rotation is the identity
    trim : fraction in [0, 1) of the largest distances left out of each iteration

    Returns
    -------
    (4, 4) truth_from_estimated (rotation, translation mm). Rows with a non-finite value are
    skipped. Without ``initial`` the start translation solves the (linear) point-to-line least
    squares for the start rotation (the point closest to the rays moved by it,
    ``rigs.rays.closest_point``); then the point-to-line ICP of the points onto the rays
    (``rigs.ray_alignment.point_to_line_icp``, trimmed) until a step moves no point by 1e-10 mm,
    or 200 iterations.
    """
    p, o, d = (as_points(a, n) for a, n in ((points, "points"), (origins, "origins"), (directions, "directions")))
    td = None if truth_directions is None else as_points(truth_directions, "truth_directions")
    if not len(p) == len(o) == len(d) == (len(p) if td is None else len(td)):
        raise ValueError(f"points, origins, directions (and truth_directions) must have the same length, "
                         f"got {len(p)}, {len(o)}, {len(d)}" + ("" if td is None else f", {len(td)}"))
    if not 0.0 <= trim < 1.0:
        raise ValueError(f"trim must be in [0, 1), got {trim}")
    ok = np.isfinite(np.hstack([p, o, d] + ([] if td is None else [td]))).all(1)
    if ok.sum() < 3:
        raise ValueError(f"need at least 3 finite rays to align, got {int(ok.sum())}")
    p, o, d = p[ok], o[ok], d[ok] / np.linalg.norm(d[ok], axis=1, keepdims=True)
    if initial is not None:
        T = check_transform(initial, "initial")
    else:
        R = np.eye(3) if td is None else rotation_fit(d, td[ok])
        t, _ = closest_point((p - o @ R.T)[None], (d @ R.T)[None], allow_behind=True, min_angle=0.0)
        T = make_transform(R, t[0])
    icp = point_to_line_icp(o, d, p, invert(T), trim=trim, max_iterations=200, tolerance_mm=1e-10)
    return invert(icp.camera_from_points)


def ray_errors(estimated, truth, *, depths_mm=(450.0, 650.0), step_px=8, uv=None, align=True, trim=0.0) -> RayErrors:
    """Distances of true 3D points to the estimated rays of their pixels, after rigid alignment.

    Parameters
    ----------
    estimated, truth : rigs.CameraModel with the same ``image_size``, each in its own frame
    depths_mm : (D,) z-depths > 0 in the TRUE camera frame (not distances along the ray): pixel i's
        true point at depth z is ``o + s d`` on its true ray with ``o_z + s d_z = z`` (rays that
        cannot reach z in front of their origin count as missing)
    step_px : int, grid spacing of the sampled pixels (from pixel 0, 0) when ``uv`` is None
    uv : optional (N, 2) pixels to sample instead of the grid
    align : False when both models already share one frame (``truth_from_estimated`` = identity)
    trim : fraction in [0, 1) of the largest distances left out of the alignment (all are reported)

    Returns
    -------
    RayErrors; ``ValueError`` on different image sizes, bad ``uv``/``depths_mm``/``step_px``, or fewer
    than 3 pixels with both rays finite.
    """
    if tuple(estimated.image_size) != tuple(truth.image_size):
        raise ValueError(f"image sizes differ: estimated {tuple(estimated.image_size)}, truth {tuple(truth.image_size)}")
    z = np.asarray(depths_mm, dtype=float).ravel()
    if z.size == 0 or not np.all(np.isfinite(z) & (z > 0)):
        raise ValueError(f"depths_mm must be finite and > 0 mm, got {z.tolist()}")
    if uv is None:
        if int(step_px) != step_px or step_px < 1:
            raise ValueError(f"step_px must be a positive integer, got {step_px}")
        w, h = truth.image_size
        gu, gv = np.meshgrid(np.arange(0, w, int(step_px), dtype=float), np.arange(0, h, int(step_px), dtype=float))
        uv = np.column_stack([gu.ravel(), gv.ravel()])
    uv = as_pixels(uv)
    to, td = truth.pixel_to_ray(uv)
    eo, ed = estimated.pixel_to_ray(uv)
    ed = ed / np.linalg.norm(ed, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (z[None, :] - to[:, 2:3]) / td[:, 2:3]  # (N, D) parameter along the true ray
        s[~(s > 0)] = np.nan
    pts = to[:, None, :] + s[..., None] * td[:, None, :]  # (N, D, 3)
    ok = np.isfinite(pts).all(2) & np.isfinite(np.hstack([eo, ed])).all(1)[:, None]
    if ok.any(1).sum() < 3:
        raise ValueError(f"need at least 3 pixels with finite true and estimated rays, got {int(ok.any(1).sum())}")
    rep = lambda a: np.repeat(a[:, None, :], len(z), axis=1)[ok]  # noqa: E731  (N, 3) -> (M, 3)
    T = align_rays(pts[ok], rep(eo), rep(ed), truth_directions=rep(td), trim=trim) if align else np.eye(4)
    dist = np.full(ok.shape, np.nan)
    dist[ok] = point_to_ray_distances(transform_points(T, rep(eo)), rotate_vectors(T, rep(ed)), pts[ok])
    return RayErrors(uv=uv, depths_mm=z, distance_mm=dist, truth_from_estimated=T)
