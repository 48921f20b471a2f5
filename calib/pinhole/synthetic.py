"""Simulated board views with ground truth, for testing calibrations against the truth.

The board is printed (gamma 1, black 0.05) and rendered through any camera model by
``rigs.simulate``; poses spread the board over the image at a given distance.
"""

from __future__ import annotations

import numpy as np

from rigs import CameraModel, invert, make_transform, rotvec_to_matrix, transform_points
from rigs.simulate import Sensor, pixel_rays, render, view_plane

from .boards import Board

__all__ = ["board_poses", "render_boards"]


def board_poses(camera: CameraModel, board: Board, count: int, *, distance_mm: float, rng: np.random.Generator,
                max_tilt_deg: float = 35.0, spread: float = 0.55, margin: float = 0.04) -> list[np.ndarray]:
    """``camera_from_board`` (4, 4) mm for ``count`` views spread over the image.

    The board centre is aimed at pixels on a jittered spiral covering ``spread`` of the image
    half-size around the centre, at ``distance_mm`` (+-15 %), tilted by up to ``max_tilt_deg``
    and rolled at random; poses are redrawn until every board point lies inside the image by
    ``margin`` of its size (``ValueError`` if the board cannot fit).
    """
    w, h = camera.image_size
    points = board.object_points
    centre = points.mean(axis=0)
    poses = []
    for k in range(count):
        for _ in range(200):
            a = 2 * np.pi * (k + rng.uniform()) / max(count, 1)
            r = spread * np.sqrt((k + rng.uniform(0.2, 0.8)) / count)
            uv = np.array([[(w - 1) / 2 * (1 + r * np.cos(a)), (h - 1) / 2 * (1 + r * np.sin(a))]])
            o, d = camera.pixel_to_ray(uv)
            target = o[0] + d[0] * distance_mm * rng.uniform(0.85, 1.15)
            tilt = np.deg2rad(max_tilt_deg) * rng.uniform(0.3, 1.0)
            axis = rng.normal(size=2)
            axis /= np.linalg.norm(axis)
            R = rotvec_to_matrix([axis[0] * tilt, axis[1] * tilt, 0.0]) @ rotvec_to_matrix([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
            T = make_transform(R, target - R @ centre)
            p = camera.project(transform_points(T, points))
            with np.errstate(invalid="ignore"):
                inside = (p[:, 0] >= margin * w) & (p[:, 0] <= (1 - margin) * w) & (p[:, 1] >= margin * h) & (p[:, 1] <= (1 - margin) * h)
            if inside.all():
                poses.append(T)
                break
        else:
            raise ValueError(f"board {board.spec} does not fit the {w}x{h} image at {distance_mm} mm")
    return poses


def _texels_per_square(board: Board, footprint_mm: float) -> int:
    """Print resolution: at least 2 texels per camera pixel and 5 per marker bit."""
    need = 2 * board.square_mm / footprint_mm
    if board.kind != "chessboard":
        marker = board.marker_mm if board.kind == "charuco" else board.square_mm
        need = max(need, 5 * board.marker_bits * board.square_mm / marker)
    pps = int(np.clip(np.ceil(need), 8, 600))
    if board.kind == "aruco":  # the gap between markers must be whole texels
        while abs(pps * board.marker_mm / board.square_mm - round(pps * board.marker_mm / board.square_mm)) > 1e-9 and pps < 2400:
            pps += 1
    return pps


def render_boards(camera: CameraModel, board: Board, poses, *, sensor: Sensor = Sensor(blur_sigma_px=0.7),
                  rng: np.random.Generator | None = None, pixels_per_square: int | None = None) -> list[np.ndarray]:
    """Images (H, W) uint16 of ``board`` at each ``camera_from_board`` (4, 4) mm of ``poses``.

    The camera's rays are computed once and intersected with the board at every pose. The print
    is rendered finely enough for its marker bits (or at ``pixels_per_square``) and low-pass
    filtered to the camera's pixel footprint at that distance before it is sampled, which is
    what a pixel integrating its area does: edges come out smooth and unbiased.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    w, h = camera.image_size
    _, d_centre = camera.pixel_to_ray(np.array([[w / 2, h / 2], [w / 2 + 1, h / 2]]))
    pixel_angle = float(np.arccos(np.clip(d_centre[0] @ d_centre[1], -1, 1)))
    rays = pixel_rays(camera)
    images = []
    for T in (np.asarray(T, float) for T in poses):
        footprint = float(np.linalg.norm(T[:3, 3])) * pixel_angle  # mm per camera pixel at the board
        pps = pixels_per_square or _texels_per_square(board, footprint)
        plane, texture, plane_from_board = board.texture(pps)
        # pre-filter the print to the camera's pixel footprint (a pixel integrates its area),
        # so that sampling it at the pixel centres does not alias
        sigma = 0.4 * footprint / plane.pitch_mm
        if sigma > 0.3:
            import cv2

            texture = cv2.GaussianBlur(texture.astype(np.float32) / 255.0, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
        view = view_plane(rays, T @ invert(plane_from_board), plane)
        images.append(render(view, texture, sensor, rng, background=0.02))
    return images
