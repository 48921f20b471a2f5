"""Straight lines: a robust 2D line fit to pixels (RANSAC + least squares), 3D lines through
points, and binocular ranging of a straight object such as an overhead conductor (live-line paper).

RANSAC: ``iterations`` times, two distinct points drawn at random define a line; its inliers
are the points within ``inlier_px`` of it. The line with most inliers (ties: smaller inlier
RMS) is refitted by total least squares on its inliers (the principal axis of their scatter),
the inliers are re-selected against the refit, and the refit repeated once. For the mask of a
thick object (``band_bin_px``) the stretches where a false-positive blob touches the band are
then dropped by their pixel count, and the band refitted at its own width.

Ranging. For a parallel rig (camera 2 at ``(b, 0, 0)`` in camera 1, same orientation, ideal
pinholes with the same focal length f) the two image lines are intersected with the same image
rows; the disparity ``d = u1 - u2`` of each row gives the depth by triangle similarity
``Z = f b / d`` (:func:`~triangulate.parallel_baseline`), and a 3D line is fitted to the points.
For any two calibrated central views (:func:`line_from_views`) each image line back-projects to
the plane through its camera centre and the rays of its points; the 3D line is the planes'
intersection (the point of it closest to camera 1's centre and its direction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import CameraModel, rotate_vectors, transform_points
from rigs.camera import as_pixels, as_points

from .stereo import parallel_baseline

__all__ = ["Line2D", "Line3D", "fit_line_ransac", "fit_line_3d", "line_from_views", "line_from_parallel_views"]


@dataclass(frozen=True)
class Line2D:
    """An image line ``point + t * direction``.

    point : (2,) pixels; direction : (2,) unit
    inliers : (N,) bool over the fitted points (all True for a plain fit)
    rms_px : RMS distance of the inliers to the line, pixels
    """

    point: np.ndarray
    direction: np.ndarray
    inliers: np.ndarray
    rms_px: float

    @property
    def normal(self) -> np.ndarray:
        """(2,) unit normal (direction turned by +90 degrees)."""
        return np.array([-self.direction[1], self.direction[0]])

    def distance(self, uv) -> np.ndarray:
        """(N,) signed distance of pixels ``uv`` (N, 2) to the line, pixels."""
        return (as_pixels(uv) - self.point) @ self.normal

    def u_at_v(self, v) -> np.ndarray:
        """(N,) column u where the line crosses rows ``v`` (N,); NaN for a horizontal line."""
        v = np.asarray(v, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (v - self.point[1]) / self.direction[1]
        return np.where(abs(self.direction[1]) > 1e-12, self.point[0] + t * self.direction[0], np.nan)


@dataclass(frozen=True)
class Line3D:
    """A 3D line ``point + t * direction``: point (3,) mm, direction (3,) unit, rms_mm of its fit."""

    point: np.ndarray
    direction: np.ndarray
    rms_mm: float = float("nan")

    def distance_to(self, p) -> float:
        """Perpendicular distance of point ``p`` (3,) mm to the line, mm."""
        v = np.asarray(p, dtype=float).reshape(3) - self.point
        return float(np.linalg.norm(v - np.dot(v, self.direction) * self.direction))

    def foot(self, p) -> np.ndarray:
        """(3,) mm, the point of the line closest to ``p`` (3,)."""
        v = np.asarray(p, dtype=float).reshape(3) - self.point
        return self.point + np.dot(v, self.direction) * self.direction


def _principal_axis(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    mean = points.mean(axis=0)
    _, s, vt = np.linalg.svd(points - mean, full_matrices=False)
    rms = float(np.sqrt(np.sum(s[1:] ** 2) / len(points)))
    return mean, vt[0], rms


def _band_refit(uv: np.ndarray, inl: np.ndarray, point, direction, bin_px: float, min_inliers: int):
    """Inliers of a thick band without the stretches where a blob touches it, at the band's own width."""
    idx = np.flatnonzero(inl)
    t = (uv[idx] - point) @ direction
    bins = np.floor((t - t.min()) / bin_px).astype(int)
    counts = np.bincount(bins).astype(float)
    k = 5  # neighbours on each side for the local median count
    local = np.array([np.median(counts[max(0, i - k):i + k + 1]) for i in range(len(counts))])
    keep = idx[counts[bins] <= 1.3 * local[bins]]
    if len(keep) < min_inliers:
        return inl
    p, d, _ = _principal_axis(uv[keep])
    n = np.array([-d[1], d[0]])
    r = np.abs((uv - p) @ n)
    sigma = 1.4826 * float(np.median(r[keep]))
    out = np.zeros(len(uv), dtype=bool)
    out[keep] = r[keep] <= max(1.5, 2.5 * sigma)
    return out if out.sum() >= min_inliers else inl


def fit_line_ransac(uv, inlier_px: float, *, iterations: int = 200, rng: np.random.Generator | None = None,
                    min_inliers: int = 10, band_bin_px: float | None = None) -> Line2D:
    """Robust line through pixels (module docstring).

    Parameters
    ----------
    uv : ndarray, shape (N, 2), pixels (e.g. the pixels of a segmentation mask)
    inlier_px : distance within which a pixel belongs to the line (for a thick object such as a
        conductor's mask: about half its width plus the mask's noise)
    iterations : random two-point hypotheses
    rng : random generator (default: seeded with 0, so the fit is repeatable)
    min_inliers : fewer inliers than this raise ``ValueError``
    band_bin_px : for points that fill a thick band (a mask): after the refit, the inliers are
        binned along the line in bins of this length; bins holding more than 1.3 times the median
        count of their 10 neighbours (a blob touching the band) are left out, and the rest is
        refitted once more with the inlier distance 2.5 robust sigma of the band's own width
        (1.4826 x the median distance)
    """
    uv = as_pixels(uv)
    uv = uv[np.isfinite(uv).all(axis=1)]
    if not inlier_px > 0:
        raise ValueError(f"inlier_px must be > 0, got {inlier_px}")
    if len(uv) < max(2, min_inliers):
        raise ValueError(f"a line fit needs >= {max(2, min_inliers)} points, got {len(uv)}")
    rng = np.random.default_rng(0) if rng is None else rng
    best, best_key = None, (-1, 0.0)
    for _ in range(int(iterations)):
        i, j = rng.choice(len(uv), 2, replace=False)
        d = uv[j] - uv[i]
        n = np.linalg.norm(d)
        if n == 0:
            continue
        normal = np.array([-d[1], d[0]]) / n
        r = np.abs((uv - uv[i]) @ normal)
        inl = r <= inlier_px
        key = (int(inl.sum()), -float(np.sqrt(np.mean(r[inl] ** 2))))
        if key > best_key:
            best, best_key = inl, key
    if best is None or best_key[0] < min_inliers:
        raise ValueError(f"RANSAC line fit: at most {max(best_key[0], 0)} of {len(uv)} points within {inlier_px:g} px "
                         f"of a line (need {min_inliers})")
    inl = best
    for _ in range(2):
        point, direction, _ = _principal_axis(uv[inl])
        normal = np.array([-direction[1], direction[0]])
        inl = np.abs((uv - point) @ normal) <= inlier_px
        if inl.sum() < min_inliers:
            raise ValueError(f"RANSAC line fit: the refit keeps {int(inl.sum())} points (need {min_inliers})")
    if band_bin_px is not None:
        if not band_bin_px > 0:
            raise ValueError(f"band_bin_px must be > 0, got {band_bin_px}")
        point, direction, _ = _principal_axis(uv[inl])
        inl = _band_refit(uv, inl, point, direction, float(band_bin_px), min_inliers)
    point, direction, rms = _principal_axis(uv[inl])
    return Line2D(point, direction, inl, rms)


def fit_line_3d(points) -> Line3D:
    """Least-squares (total) 3D line through ``points`` (N, 3) mm, N >= 2 finite."""
    p = as_points(points)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < 2:
        raise ValueError(f"a 3D line needs >= 2 finite points, got {len(p)}")
    point, direction, rms = _principal_axis(p)
    return Line3D(point, direction, rms)


def _plane_of(model: CameraModel, line: Line2D) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), unit normal (3,)) of the plane an image line back-projects to (central model)."""
    uv = np.vstack([line.point - 50 * line.direction, line.point + 50 * line.direction])
    o, d = model.pixel_to_ray(uv)
    n = np.cross(d[0], d[1])
    if not np.isfinite(n).all() or np.linalg.norm(n) < 1e-12:
        raise ValueError("the image line has no rays (outside the model's field)")
    return o[0], n / np.linalg.norm(n)


def line_from_views(model1: CameraModel, model2: CameraModel, camera1_from_camera2, line1: Line2D, line2: Line2D) -> Line3D:
    """3D line (camera-1 frame, mm) of a straight object seen as ``line1`` and ``line2`` by two
    calibrated central cameras (plane intersection, module docstring). Raises ``ValueError``
    when the planes are parallel (the object lies in an epipolar plane)."""
    if not (model1.is_central and model2.is_central):
        raise ValueError("line_from_views needs central camera models")
    T = np.asarray(camera1_from_camera2, dtype=float)
    o1, n1 = _plane_of(model1, line1)
    o2, n2 = _plane_of(model2, line2)
    o2, n2 = transform_points(T, o2), rotate_vectors(T, n2)
    d = np.cross(n1, n2)
    if np.linalg.norm(d) < 1e-6:
        raise ValueError("the two back-projected planes are parallel: the line lies in an epipolar plane")
    d /= np.linalg.norm(d)
    # the point on both planes closest to camera 1's centre o1
    A = np.vstack([n1, n2, d])
    p = np.linalg.solve(A, np.array([n1 @ o1, n2 @ o2, d @ o1]))
    return Line3D(p, d)


def line_from_parallel_views(line1: Line2D, line2: Line2D, rows, *, focal_px: float, principal_point,
                             baseline_mm: float) -> tuple[Line3D, np.ndarray]:
    """3D line (camera-1 frame, mm) by triangle similarity for a parallel rig (module docstring).

    rows : (K,) image rows v at which both lines are intersected; rows whose disparity is not
        positive are left out
    Returns the line and the (K', 3) mm points it was fitted to.
    """
    v = np.asarray(rows, dtype=float).reshape(-1)
    uv1 = np.column_stack([line1.u_at_v(v), v])
    uv2 = np.column_stack([line2.u_at_v(v), v])
    ok = np.isfinite(uv1).all(axis=1) & np.isfinite(uv2).all(axis=1) & (uv1[:, 0] - uv2[:, 0] > 0)
    if ok.sum() < 2:
        raise ValueError(f"parallel ranging: only {int(ok.sum())} rows with positive disparity (need >= 2)")
    points = parallel_baseline(uv1[ok], uv2[ok], focal_px=focal_px, principal_point=principal_point, baseline_mm=baseline_mm)
    return fit_line_3d(points), points
