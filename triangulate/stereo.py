"""Two-view stereo: the parallel-baseline formula, calibrated two-view triangulation with optimal
correction, and rectification for any central camera model.

Frames: results are in the frame of camera 1; ``camera1_from_camera2`` (4, 4) mm places camera 2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import CameraModel, invert, make_transform, rotate_vectors, transform_points
from rigs.camera import as_pixels
from rigs.rays import closest_point

from .pixels import pixel_ray_sigma

__all__ = ["parallel_baseline", "moved_camera", "two_view", "focal_length_px", "Rectification", "rectify"]


def parallel_baseline(uv1, uv2, *, focal_px: float, principal_point, baseline_mm: float) -> np.ndarray:
    """Depth from a camera moved sideways by a known baseline (wire-insertion paper, Eqs. 11-13).

    ``Z = f b / |p1 - p2|``, ``X = (u1 - cx) Z / f``, ``Y = (v1 - cy) Z / f``: an ideal pinhole
    (no distortion, square pixels) translated along its image plane without rotation.

    Parameters
    ----------
    uv1, uv2 : ndarray, shape (N, 2), pixels of the same points before and after the move
    focal_px : focal length, pixels
    principal_point : (cx, cy), pixels
    baseline_mm : length of the move, mm

    Returns
    -------
    points : ndarray, shape (N, 3), mm, frame of the first camera position (NaN for zero disparity)
    """
    uv1, uv2 = as_pixels(uv1, "uv1"), as_pixels(uv2, "uv2")
    if uv1.shape != uv2.shape:
        raise ValueError(f"uv1 and uv2 must have the same shape, got {uv1.shape} and {uv2.shape}")
    if not focal_px > 0 or not baseline_mm > 0:
        raise ValueError(f"focal_px and baseline_mm must be > 0, got {focal_px} and {baseline_mm}")
    disparity = np.linalg.norm(uv1 - uv2, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        Z = np.where(disparity > 0, focal_px * baseline_mm / disparity, np.nan)
    c = np.asarray(principal_point, dtype=float)
    return np.column_stack([(uv1[:, 0] - c[0]) * Z / focal_px, (uv1[:, 1] - c[1]) * Z / focal_px, Z])


def moved_camera(model: CameraModel, uv1, uv2, baseline_mm, **options):
    """The parallel-baseline setup for a calibrated (possibly non-central) model.

    Parameters
    ----------
    model : the camera's model
    uv1, uv2 : ndarray, shape (N, 2), pixels before and after the move
    baseline_mm : (3,) translation of the camera, mm, in its own (first) frame, e.g. (b, 0, 0)
    **options : passed to :func:`~triangulate.closest_point`

    Returns
    -------
    points (N, 3) mm in the first camera frame, rmse (N,) mm (and info with ``return_info=True``)
    """
    t = np.asarray(baseline_mm, dtype=float).reshape(3)
    return two_view(model, model, make_transform(np.eye(3), t), uv1, uv2, optimal=False, **options)


def focal_length_px(model: CameraModel) -> float:
    """Effective focal length (pixels per radian at the image centre) of any model."""
    w, h = model.image_size
    s_rad, _ = pixel_ray_sigma(model, np.array([[(w - 1) / 2, (h - 1) / 2]]), 1.0)
    return float(1.0 / s_rad[0])


def _normalised(model: CameraModel, uv) -> np.ndarray:
    _, d = model.pixel_to_ray(uv)
    with np.errstate(divide="ignore", invalid="ignore"):
        return d[:, :2] / d[:, 2:3]


def two_view(model1: CameraModel, model2: CameraModel, camera1_from_camera2, uv1, uv2, *, optimal: bool = True, **options):
    """Triangulate matches between two calibrated views.

    With ``optimal`` (central models), the matches are first moved onto the epipolar geometry by
    the Hartley-Sturm optimal correction (``cv2.correctMatches`` on ideal pixel coordinates
    ``f * (x/z, y/z)``), so the corrected rays intersect exactly; otherwise the midpoint of the
    closest approach is returned.

    Parameters
    ----------
    model1, model2 : camera models
    camera1_from_camera2 : (4, 4) mm
    uv1, uv2 : ndarray, shape (N, 2), pixels in each view (NaN rows allowed)
    **options : passed to :func:`~triangulate.closest_point`

    Returns
    -------
    points (N, 3) mm in the camera-1 frame, rmse (N,) mm (ray distance before correction is
    not reported; after correction it is ~0), and info with ``return_info=True``
    """
    uv1, uv2 = as_pixels(uv1, "uv1"), as_pixels(uv2, "uv2")
    if uv1.shape != uv2.shape:
        raise ValueError(f"uv1 and uv2 must have the same shape, got {uv1.shape} and {uv2.shape}")
    T = np.asarray(camera1_from_camera2, dtype=float)
    o1, d1 = model1.pixel_to_ray(uv1)
    o2, d2 = model2.pixel_to_ray(uv2)
    if optimal:
        import cv2

        if not (model1.is_central and model2.is_central):
            raise ValueError("optimal correction needs central models (use optimal=False for non-central ones)")
        f1, f2 = focal_length_px(model1), focal_length_px(model2)
        R21, t21 = invert(T)[:3, :3], invert(T)[:3, 3]  # camera2_from_camera1
        tx = np.array([[0, -t21[2], t21[1]], [t21[2], 0, -t21[0]], [-t21[1], t21[0], 0]])
        E = tx @ R21
        F = np.diag([1 / f2, 1 / f2, 1]) @ E @ np.diag([1 / f1, 1 / f1, 1])
        p1 = f1 * _normalised(model1, uv1)
        p2 = f2 * _normalised(model2, uv2)
        ok = np.isfinite(p1).all(axis=1) & np.isfinite(p2).all(axis=1)
        if ok.any():
            c1, c2 = cv2.correctMatches(F, p1[ok][None], p2[ok][None])
            d1[ok] = np.column_stack([c1[0] / f1, np.ones(ok.sum())])
            d2[ok] = np.column_stack([c2[0] / f2, np.ones(ok.sum())])
    origins = np.stack([o1, transform_points(T, o2)], axis=1)
    directions = np.stack([d1, rotate_vectors(T, d2)], axis=1)
    return closest_point(origins, directions, **options)


@dataclass(frozen=True)
class Rectification:
    """A rectified stereo pair: two virtual pinholes with the same K and orientation, camera 2 at +x.

    K : (3, 3) shared camera matrix of the rectified images, pixels
    size : (width, height) of the rectified images
    rect_from_camera1, rect_from_camera2 : (3, 3) rotations of each camera into its rectified frame
    baseline_mm : distance between the camera centres
    maps : ((H, W) float32 x map, (H, W) float32 y map) per camera, for ``cv2.remap``
    """

    K: np.ndarray
    size: tuple[int, int]
    rect_from_camera1: np.ndarray
    rect_from_camera2: np.ndarray
    baseline_mm: float
    maps: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]

    def remap(self, image1: np.ndarray, image2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rectified images (bilinear)."""
        import cv2

        return tuple(cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                     for img, (mx, my) in zip((image1, image2), self.maps))

    def points_from_disparity(self, uv1_rect, disparity_px) -> np.ndarray:
        """(N, 3) mm in the camera-1 frame of rectified pixels ``uv1_rect`` (N, 2) with disparity u1 - u2 (N,)."""
        uv = as_pixels(uv1_rect, "uv1_rect")
        disp = np.asarray(disparity_px, dtype=float).reshape(-1)
        f, cx, cy = self.K[0, 0], self.K[0, 2], self.K[1, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            Z = np.where(disp > 0, f * self.baseline_mm / disp, np.nan)
        p_rect = np.column_stack([(uv[:, 0] - cx) * Z / f, (uv[:, 1] - cy) * Z / f, Z])
        return p_rect @ self.rect_from_camera1  # camera1 = rect_from_camera1.T @ p


def rectify(model1: CameraModel, model2: CameraModel, camera1_from_camera2, *, size=None,
            focal_px: float | None = None, depth_mm: float = 600.0) -> Rectification:
    """Rectify a stereo pair of any camera models (Fusiello's construction; maps by ``project``).

    The rectified x axis runs along the baseline, z is the mean optical axis made orthogonal to
    it. Maps are computed by projecting each rectified pixel's ray at ``depth_mm`` into the real
    camera (exact for central models; for non-central ones exact at that depth).
    """
    T = np.asarray(camera1_from_camera2, dtype=float)
    t = T[:3, 3]
    b = float(np.linalg.norm(t))
    if b == 0:
        raise ValueError("cameras coincide: no baseline to rectify along")
    x = t / b
    z_mean = np.array([0.0, 0.0, 1.0]) + T[:3, 2]
    y = np.cross(z_mean, x)
    if np.linalg.norm(y) < 1e-9:
        raise ValueError("baseline along the optical axis: cannot rectify")
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    rect_from_camera1 = np.vstack([x, y, z])
    rect_from_camera2 = rect_from_camera1 @ T[:3, :3]
    w, h = size or model1.image_size
    f = focal_px or min(focal_length_px(model1), focal_length_px(model2))
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.column_stack([(u.ravel() - K[0, 2]) / f, (v.ravel() - K[1, 2]) / f, np.ones(u.size)])
    rays *= depth_mm / np.linalg.norm(rays, axis=1, keepdims=True)
    maps = []
    for model, R in ((model1, rect_from_camera1), (model2, rect_from_camera2)):
        uv = model.project(rays @ R)  # camera = R.T @ rect
        uv = np.where(np.isfinite(uv), uv, -1e6).astype(np.float32)
        maps.append((uv[:, 0].reshape(h, w), uv[:, 1].reshape(h, w)))
    return Rectification(K, (w, h), rect_from_camera1, rect_from_camera2, b, tuple(maps))
