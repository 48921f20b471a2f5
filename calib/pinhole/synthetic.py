"""Simulated board views with ground truth, for testing calibrations against the truth.

The board is printed (gamma 1, black 0.05) and rendered through any camera model by
``rigs.simulate``; poses spread the board over the image at a given distance.
"""

from __future__ import annotations

import numpy as np

from rigs import CameraModel, PinholeCamera, invert, look_at, make_transform, rotvec_to_matrix, transform_points
from rigs.simulate import Sensor, pixel_rays, render, view_plane

from .boards import Board, Detection

__all__ = ["board_poses", "render_boards", "ring_rig", "observe_board", "relative_pose_errors"]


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
    return int(np.clip(np.ceil(need), 8, 600))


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

            texture = cv2.GaussianBlur(np.asarray(texture, np.float32), (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
        view = view_plane(rays, T @ invert(plane_from_board), plane)
        images.append(render(view, texture, sensor, rng, background=0.02))
    return images


def ring_rig(n_cameras: int, radius_mm: float = 300.0) -> tuple[dict[str, PinholeCamera], dict[str, np.ndarray]]:
    """Test rig: ``n_cameras`` distorted 640x480 pinholes ``c0, c1, ...`` on a circle of
    ``radius_mm`` at height ``radius_mm``, looking at the origin; returns (cameras, rig_from_camera)."""
    cams, rig_from_camera = {}, {}
    for k in range(n_cameras):
        a = 2 * np.pi * k / n_cameras + 0.3
        eye = np.array([radius_mm * np.cos(a), radius_mm * np.sin(a), radius_mm])
        rig_from_camera[f"c{k}"] = look_at(eye, np.zeros(3), up=(0, 0, 1))
        f = 620 + 15 * k
        cams[f"c{k}"] = PinholeCamera((640, 480), [[f, 0, 318 + 3 * k], [0, f + 1, 241 - 2 * k], [0, 0, 1]],
                                      [-0.15 + 0.02 * k, 0.05, 0.0005, -0.0003, 0.01])
    return cams, rig_from_camera


def observe_board(cams: dict[str, CameraModel], rig_from_camera: dict[str, np.ndarray], points, frames: int,
                  rng: np.random.Generator, *, noise_px: float = 0.1, miss: float = 0.1, min_points: int = 12,
                  full_views: bool = False) -> dict[str, dict[str, Detection]]:
    """Synthetic board detections ``{camera: {frame: Detection}}`` (no images).

    The board (object ``points`` (N, 3) mm) lies near the rig origin, moved and tilted at random
    per frame; each camera sees the points inside its image, misses a fraction ``miss`` at random
    (as partial ChArUco views do) and adds Gaussian noise of ``noise_px`` per coordinate. With
    ``full_views`` only frames in which every camera sees every point are kept (and none is missed).
    """
    P = np.asarray(points, dtype=float)
    dets: dict[str, dict[str, Detection]] = {n: {} for n in cams}
    frame = 0
    while (len(dets[next(iter(cams))]) if full_views else frame) < frames:
        R = rotvec_to_matrix(np.r_[rng.normal(0, 0.35, 2), rng.uniform(-np.pi, np.pi)])
        rig_from_board = make_transform(R, np.r_[rng.normal(0, 30 if full_views else 40, 2), rng.normal(0, 20)] - R @ P.mean(0))
        uvs = {n: c.project(transform_points(invert(rig_from_camera[n]) @ rig_from_board, P)) for n, c in cams.items()}
        seen = {n: cams[n].in_image(uv, margin=-10) for n, uv in uvs.items()}
        if full_views:
            if all(s.all() for s in seen.values()):
                key = str(len(dets[next(iter(cams))]))
                for n, uv in uvs.items():
                    dets[n][key] = Detection(np.arange(len(P)), uv + rng.normal(0, noise_px, uv.shape), P)
        else:
            for n, uv in uvs.items():
                ok = seen[n] & (rng.random(len(P)) > miss)
                if ok.sum() >= min_points:
                    ids = np.flatnonzero(ok)
                    dets[n][str(frame)] = Detection(ids, uv[ids] + rng.normal(0, noise_px, (len(ids), 2)), P[ids])
        frame += 1
    return dets


def relative_pose_errors(estimated: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> np.ndarray:
    """(C - 1, 2): rotation (deg) and translation (mm) errors of every camera's pose relative to
    the first camera, between ``estimated`` (camera-0 frame, as calibrate_rig gives) and ``truth``
    (any rig frame) ``rig_from_camera`` dicts."""
    names = list(truth)
    out = []
    for n in names[1:]:
        true = invert(truth[names[0]]) @ truth[n]
        dR = estimated[n][:3, :3] @ true[:3, :3].T
        angle = np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        out.append((angle, np.linalg.norm(estimated[n][:3, 3] - true[:3, 3])))
    return np.array(out)
