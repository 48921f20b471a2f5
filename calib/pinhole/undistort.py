"""Undistortion and stereo-rectification maps for any camera model.

A map says, for every pixel of an ideal (distortion-free, optionally rotated) pinhole image,
where to sample the camera's image: ``cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR)``. The
maps are built through the model's ``project``, so they work for OpenCV models and for
per-pixel ray models alike; non-central models are mapped for points at ``depth_mm``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import CameraModel, PinholeCamera

__all__ = ["undistort_maps", "ideal_camera", "StereoRectification", "rectify_stereo"]


def ideal_camera(camera: PinholeCamera, *, alpha: float = 0.0, image_size: tuple[int, int] | None = None) -> PinholeCamera:
    """Distortion-free camera for undistorted images of ``camera`` (``cv2.getOptimalNewCameraMatrix``).

    alpha : 0 keeps only valid pixels, 1 keeps every source pixel (black borders)
    image_size : (width, height) of the undistorted image; default the camera's
    """
    import cv2

    size = tuple(image_size or camera.image_size)
    K, _ = cv2.getOptimalNewCameraMatrix(camera.K, camera.dist, tuple(camera.image_size), float(alpha), size)
    return PinholeCamera(size, K)


def undistort_maps(
    model: CameraModel,
    target: PinholeCamera,
    *,
    target_from_camera: np.ndarray | None = None,
    depth_mm: float = 1000.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Remap tables from ``model``'s images to the ideal image of ``target``.

    Parameters
    ----------
    model : the real camera (any model)
    target : the ideal pinhole (its distortion, if any, is applied too)
    target_from_camera : (3, 3) or (4, 4) rotation of the ideal camera against the real one
        (rectification); identity if None
    depth_mm : distance along the ideal camera's axis at which non-central rays are mapped

    Returns
    -------
    map_x, map_y : (H, W) float32 source pixel coordinates for ``cv2.remap``; -1 where the model
        cannot see the ideal pixel's ray
    """
    w, h = target.image_size
    R = np.eye(3) if target_from_camera is None else np.asarray(target_from_camera, float)[:3, :3]
    map_x = np.empty((h, w), np.float32)
    map_y = np.empty((h, w), np.float32)
    u = np.arange(w, dtype=float)
    rows = max(1, 400_000 // w)
    for r0 in range(0, h, rows):
        vv, uu = np.meshgrid(np.arange(r0, min(h, r0 + rows), dtype=float), u, indexing="ij")
        uv = np.column_stack([uu.ravel(), vv.ravel()])
        _, d = target.pixel_to_ray(uv)
        with np.errstate(invalid="ignore", divide="ignore"):
            p = d * (depth_mm / d[:, 2:3])
        src = model.project(p @ R)  # camera frame = R^T target frame
        src[~np.all(np.isfinite(src), axis=1)] = -1
        map_x[r0 : r0 + vv.shape[0]] = src[:, 0].reshape(vv.shape)
        map_y[r0 : r0 + vv.shape[0]] = src[:, 1].reshape(vv.shape)
    return map_x, map_y


@dataclass(frozen=True)
class StereoRectification:
    """Rectified stereo pair (``cv2.stereoRectify``).

    ideal1, ideal2 : rectified pinhole cameras (same K; camera 2 shifted along x)
    rect1_from_camera1, rect2_from_camera2 : (3, 3) rotations
    Q : (4, 4) disparity-to-depth matrix (mm)
    maps1, maps2 : (map_x, map_y) remap tables
    """

    ideal1: PinholeCamera
    ideal2: PinholeCamera
    rect1_from_camera1: np.ndarray
    rect2_from_camera2: np.ndarray
    Q: np.ndarray
    maps1: tuple[np.ndarray, np.ndarray]
    maps2: tuple[np.ndarray, np.ndarray]


def rectify_stereo(camera1: PinholeCamera, camera2: PinholeCamera, camera2_from_camera1, *, alpha: float = 0.0) -> StereoRectification:
    """Rectification of a calibrated pair; ``camera2_from_camera1`` (4, 4) mm."""
    import cv2

    if tuple(camera1.image_size) != tuple(camera2.image_size):
        raise ValueError(f"stereo rectification needs equal image sizes, got {camera1.image_size} and {camera2.image_size}")
    T = np.asarray(camera2_from_camera1, float)
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(camera1.K, camera1.dist, camera2.K, camera2.dist,
                                                tuple(camera1.image_size), T[:3, :3].copy(), T[:3, 3].reshape(3, 1).copy(),
                                                alpha=float(alpha))
    ideal1 = PinholeCamera(camera1.image_size, P1[:, :3])
    ideal2 = PinholeCamera(camera2.image_size, P2[:, :3])
    return StereoRectification(ideal1, ideal2, R1, R2, Q,
                               undistort_maps(camera1, ideal1, target_from_camera=R1),
                               undistort_maps(camera2, ideal2, target_from_camera=R2))
