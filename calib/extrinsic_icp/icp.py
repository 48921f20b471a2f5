"""Point-to-line ICP: rigid registration of known 3D points onto camera rays (numpy only).

Each ray ``(o_i, d_i)`` of a camera (camera frame, any model: the origins need not coincide)
should pass through its known point ``p_i`` (e.g. a target corner in the robot base frame).
Every iteration maps the points by the current ``camera_from_points``, takes the closest point on
each ray, and rigidly registers the known points onto those closest points (weighted Kabsch, no
scale); this is the paper's loop. It converges linearly from a good start (the PnP seed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["rigid_fit", "closest_points_on_rays", "point_to_ray_distances", "point_to_line_icp", "IcpResult"]


def rigid_fit(source, target, weights=None) -> np.ndarray:
    """Weighted least-squares rigid transform (Kabsch / Umeyama without scale).

    Parameters
    ----------
    source, target : (N, 3) corresponding points (N >= 3, not all collinear), any frames s and t
    weights : optional (N,) non-negative weights

    Returns
    -------
    (4, 4) ``target_from_source`` minimising ``sum_i w_i |target_i - T source_i|^2`` (proper rotation).
    """
    src = np.asarray(source, dtype=float)
    dst = np.asarray(target, dtype=float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"rigid_fit needs two (N, 3) arrays with N >= 3, got {src.shape} and {dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=float).ravel()
    if len(w) != len(src) or not (w >= 0).all() or w.sum() <= 0:
        raise ValueError("weights must be (N,) non-negative with a positive sum")
    w = w / w.sum()
    cs, ct = w @ src, w @ dst
    H = (src - cs).T @ ((dst - ct) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, ct - R @ cs
    return T


def closest_points_on_rays(origins, directions, points) -> np.ndarray:
    """(N, 3): the point of each ray ``origins + s directions`` (unit directions) closest to ``points`` (N, 3)."""
    rel = points - origins
    return origins + np.sum(rel * directions, axis=1, keepdims=True) * directions


def point_to_ray_distances(origins, directions, points) -> np.ndarray:
    """(N,) mm: distance of every point to its ray (all in one frame, unit directions)."""
    return np.linalg.norm(points - closest_points_on_rays(origins, directions, points), axis=1)


@dataclass(frozen=True)
class IcpResult:
    """camera_from_points (4, 4) mm; iterations run; converged (the last change was below the
    tolerance); rmse_mm of the point-to-ray distances at the result."""

    camera_from_points: np.ndarray
    iterations: int
    converged: bool
    rmse_mm: float


def _energy(o, d, p, T, w) -> float:
    pc = p @ T[:3, :3].T + T[:3, 3]
    return float(np.sum(w * point_to_ray_distances(o, d, pc) ** 2))


def _angle(R) -> float:
    """Rotation angle of ``R`` (rad), accurate near 0 (arccos of the trace alone is not below ~1e-8)."""
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.arctan2(0.5 * np.linalg.norm(vee), 0.5 * (np.trace(R) - 1.0)))


def _to_vector(T, T0) -> np.ndarray:
    """6-vector (rotation vector rad, translation mm) of ``T`` relative to ``T0`` (left increment)."""
    from rigs.transforms import matrix_to_rotvec

    dR = T[:3, :3] @ T0[:3, :3].T
    return np.concatenate([matrix_to_rotvec(dR), T[:3, 3] - T0[:3, 3]])


def _from_vector(x, T0) -> np.ndarray:
    from rigs.transforms import rotvec_to_matrix

    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(x[:3]) @ T0[:3, :3]
    T[:3, 3] = T0[:3, 3] + x[3:]
    return T


def point_to_line_icp(origins, directions, points, camera_from_points, weights=None, *,
                      max_iterations: int = 30, tolerance: float = 1e-9, acceleration: str | None = "anderson",
                      history: int = 5) -> IcpResult:
    """Point-to-line ICP of known points onto rays.

    Every iteration is the paper's step: closest points on the rays to the mapped known points,
    then the weighted Kabsch registration of the known points onto them. That fixed-point map
    decreases the weighted sum of squared point-to-ray distances but converges only linearly,
    slowly along the rays' common direction (depth); ``acceleration="anderson"`` extrapolates
    the pose from the last ``history`` steps (Anderson acceleration, as in AA-ICP), keeping an
    extrapolated pose only when it lowers that sum (otherwise the plain step is taken and the
    history restarts), so the result is the same fixed point, reached in far fewer iterations.

    Parameters
    ----------
    origins, directions : (N, 3) rays in the camera frame (mm, unit directions)
    points : (N, 3) mm, the known point of every ray in the points' frame (e.g. the robot base)
    camera_from_points : (4, 4) start pose (e.g. the PnP seed)
    weights : optional (N,) weights (e.g. 1 / sigma_mm^2)
    max_iterations : at most this many registrations
    tolerance : stop when the plain step changes the pose by less than this (translation mm and
        rotation rad); ``iterations`` counts the registrations, that last one included
    acceleration : "anderson" or None (the plain loop)
    history : steps kept for Anderson acceleration

    Returns
    -------
    IcpResult
    """
    if acceleration not in (None, "anderson"):
        raise ValueError(f"acceleration must be 'anderson' or None, got {acceleration!r}")
    o = np.asarray(origins, dtype=float)
    d = np.asarray(directions, dtype=float)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    p = np.asarray(points, dtype=float)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=float)
    T0 = np.asarray(camera_from_points, dtype=float).copy()
    T = T0.copy()
    x = np.zeros(6)
    xs, fs = [], []  # history of iterates' images G(x) and residuals G(x) - x
    iterations, converged = 0, False
    for iterations in range(1, max_iterations + 1):
        pc = p @ T[:3, :3].T + T[:3, 3]
        G = rigid_fit(p, closest_points_on_rays(o, d, pc), w)
        angle = _angle(G[:3, :3] @ T[:3, :3].T)
        shift = np.linalg.norm(G[:3, 3] - T[:3, 3])
        if shift < tolerance and angle < tolerance:  # the plain step no longer moves the pose
            T, converged = G, True
            break
        g = _to_vector(G, T0)
        T_new, x_new = G, g
        if acceleration == "anderson":
            xs.append(g)
            fs.append(g - x)
            xs, fs = xs[-(history + 1):], fs[-(history + 1):]
            if len(fs) > 1:
                dF = np.diff(np.array(fs), axis=0).T
                dG = np.diff(np.array(xs), axis=0).T
                gamma = np.linalg.lstsq(dF, fs[-1], rcond=None)[0]
                xa = g - dG @ gamma
                Ta = _from_vector(xa, T0)
                if np.isfinite(xa).all() and _energy(o, d, p, Ta, w) < _energy(o, d, p, G, w):
                    T_new, x_new = Ta, xa
                else:
                    xs, fs = [g], [g - x]
        T, x = T_new, x_new
    pc = p @ T[:3, :3].T + T[:3, 3]
    rmse = float(np.sqrt(np.mean(point_to_ray_distances(o, d, pc) ** 2)))
    return IcpResult(T, iterations, converged, rmse)
