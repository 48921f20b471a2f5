"""Rigid alignment of known points onto rays (point-to-line ICP), and the point-to-ray residual.

One rigid point-to-line alignment for every package: the extrinsics (a target's known points onto
a camera's rays), the accuracy metric of generic intrinsics and their cross-validation (true
points onto estimated rays). Each ray ``(o_i, d_i)`` (one frame, the rays' frame; any model:
the origins need not coincide) should pass through its known point ``p_i`` (the points' frame).
:func:`point_to_line_icp` finds the rigid ``rays_from_points`` minimising the weighted sum of
squared point-to-ray distances.

The residual of a point and its ray is :func:`ray_offsets`: the point's two coordinates across
the ray in the basis :func:`perpendicular_basis`. Written with array operators only, so the jax
joint refinement of the extrinsics (``calib.extrinsic_icp.refine``) evaluates the same function
on jax arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .transforms import make_transform, matrix_to_rotvec, rotvec_to_matrix

__all__ = ["rotation_fit", "rigid_fit", "perpendicular_basis", "ray_offsets", "closest_points_on_rays",
           "point_to_ray_distances", "point_to_line_icp", "IcpResult"]


def rotation_fit(source, target, weights=None) -> np.ndarray:
    """(3, 3) proper rotation ``R`` minimising ``sum_i w_i |target_i - R source_i|^2`` (Kabsch, no
    centring: for directions, or for points already centred); source, target (N, 3)."""
    src, dst = np.asarray(source, dtype=float), np.asarray(target, dtype=float)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=float)
    U, _, Vt = np.linalg.svd(src.T @ (dst * w[:, None]))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    return Vt.T @ D @ U.T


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
    R = rotation_fit(src - cs, dst - ct, w)
    return make_transform(R, ct - R @ cs)


def perpendicular_basis(directions) -> np.ndarray:
    """(N, 2, 3): two unit vectors across each direction (N, 3) (normalised here), orthogonal to it
    and to each other: the axes of :func:`ray_offsets`."""
    d = np.asarray(directions, dtype=float)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    helper = np.where(np.abs(d[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    return np.stack([e1, np.cross(d, e1)], axis=-2)


def ray_offsets(points, origins, basis):
    """(N, 2) mm: each point's (N, 3) offset from its ray, across the ray, in the ray's
    :func:`perpendicular_basis` (N, 2, 3) (origins (N, 3), one frame). ``|offset|`` is the
    point-to-ray distance. Array operators only: numpy or jax arrays alike."""
    return ((points - origins)[..., None, :] * basis).sum(-1)


def closest_points_on_rays(origins, directions, points) -> np.ndarray:
    """(N, 3): the point of each ray ``origins + s directions`` (unit directions) closest to ``points`` (N, 3)."""
    rel = points - origins
    return origins + np.sum(rel * directions, axis=1, keepdims=True) * directions


def point_to_ray_distances(origins, directions, points) -> np.ndarray:
    """(N,) mm: distance of every point to its ray (all in one frame)."""
    return np.linalg.norm(ray_offsets(np.asarray(points, dtype=float), np.asarray(origins, dtype=float),
                                      perpendicular_basis(directions)), axis=-1)


@dataclass(frozen=True)
class IcpResult:
    """camera_from_points (4, 4) mm (the rays' frame from the points' frame); iterations run;
    converged (the last plain step moved no point by ``tolerance_mm``); rmse_mm of the
    point-to-ray distances at the result (the rows used: finite, not trimmed)."""

    camera_from_points: np.ndarray
    iterations: int
    converged: bool
    rmse_mm: float


class _Problem:
    """The rays, points, weights and trim of one alignment; the pose's 6-vector in millimetres."""

    def __init__(self, o, d, p, w, trim, T0):
        self.o, self.d, self.p, self.w, self.trim = o, d, p, w, trim
        self.basis = perpendicular_basis(d)
        self.T0 = T0
        self.mean = p.mean(axis=0)
        self.centre = self.mapped_centre(T0)  # the points' centroid at T0, rays' frame
        self.length = float(np.sqrt(np.mean(np.sum((p - self.mean) ** 2, axis=1)))) or 1.0  # RMS radius

    def mapped(self, T):
        return self.p @ T[:3, :3].T + T[:3, 3]

    def energy(self, T):
        """Weighted squared distances (N,) at T, and the rows kept (the trimmed largest left out)."""
        e = self.w * np.sum(ray_offsets(self.mapped(T), self.o, self.basis) ** 2, axis=1)
        keep = e <= np.quantile(e, 1.0 - self.trim) if self.trim > 0 else np.ones(len(e), bool)
        return e, keep

    def to_vector(self, T):
        """(6,) mm: ``length`` x the rotation vector about the centroid, and the centroid's shift (from T0)."""
        dR = T[:3, :3] @ self.T0[:3, :3].T
        return np.concatenate([self.length * matrix_to_rotvec(dR), self.mapped_centre(T) - self.centre])

    def mapped_centre(self, T):
        return T[:3, :3] @ self.mean + T[:3, 3]

    def from_vector(self, x):
        dR = rotvec_to_matrix(x[:3] / self.length)
        return make_transform(dR, self.centre + x[3:] - dR @ self.centre) @ self.T0


def _rows(origins, directions, points, weights):
    """The finite rows as float arrays (unit directions); ValueError on shapes or too few rows."""
    o, d, p = (np.asarray(a, dtype=float) for a in (origins, directions, points))
    for a, name in ((o, "origins"), (d, "directions"), (p, "points")):
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"{name} must be (N, 3), got shape {a.shape}")
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=float).ravel()
    if not len(o) == len(d) == len(p) == len(w):
        raise ValueError(f"points, origins, directions (and weights) must have the same length, "
                         f"got {len(p)}, {len(o)}, {len(d)}, {len(w)}")
    with np.errstate(invalid="ignore", divide="ignore"):
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
    if (w < 0).any():
        raise ValueError("weights must be >= 0")
    ok = np.isfinite(np.column_stack([o, d, p, w])).all(axis=1) & (w > 0)
    if ok.sum() < 3:
        raise ValueError(f"need at least 3 finite rays to align, got {int(ok.sum())}")
    return o[ok], d[ok], p[ok], w[ok]


def point_to_line_icp(origins, directions, points, camera_from_points, weights=None, *, trim: float = 0.0,
                      max_iterations: int = 30, tolerance_mm: float = 1e-9, acceleration: str | None = "anderson",
                      history: int = 5) -> IcpResult:
    """Rigid ``camera_from_points`` putting known points on their rays: point-to-line ICP.

    Every iteration is the plain step: the closest points on the rays to the mapped known points,
    then the weighted Kabsch registration (:func:`rigid_fit`) of the known points onto them. That
    fixed-point map decreases the weighted sum of squared point-to-ray distances but converges
    only linearly, slowly along the rays' common direction (depth); ``acceleration="anderson"``
    extrapolates the pose from the last ``history`` steps (Anderson acceleration, as in AA-ICP),
    keeping an extrapolated pose only when it lowers that sum (otherwise the plain step is taken
    and the history restarts), so the result is the same fixed point, reached in far fewer
    iterations. The extrapolation works on the pose as a 6-vector in millimetres: the rotation
    about the points' centroid times their RMS radius about it (the RMS displacement it gives the
    points), and the centroid's shift, so that rotation and translation weigh alike at every
    distance of the points from the rays' origin.

    Parameters
    ----------
    origins, directions : (N, 3) rays in their frame (mm; directions normalised here)
    points : (N, 3) mm, the known point of every ray in the points' frame (e.g. the robot base)
    camera_from_points : (4, 4) start pose (e.g. the PnP seed)
    weights : optional (N,) weights >= 0 (e.g. 1 / sigma_mm^2); 0 = unused
    trim : fraction in [0, 1) of the largest weighted distances left out of every step (trimmed ICP)
    max_iterations : at most this many registrations
    tolerance_mm : stop when the plain step moves no known point by this much (mm);
        ``iterations`` counts the registrations, that last one included
    acceleration : "anderson" or None (the plain loop)
    history : steps kept for Anderson acceleration

    Returns
    -------
    IcpResult. Rows with a non-finite value or zero weight are left out; ``ValueError`` on bad
    shapes, fewer than 3 such rows, a bad ``trim`` or ``acceleration``.
    """
    if acceleration not in (None, "anderson"):
        raise ValueError(f"acceleration must be 'anderson' or None, got {acceleration!r}")
    if not 0.0 <= trim < 1.0:
        raise ValueError(f"trim must be in [0, 1), got {trim}")
    o, d, p, w = _rows(origins, directions, points, weights)
    T = np.asarray(camera_from_points, dtype=float).copy()
    pb = _Problem(o, d, p, w, trim, T)
    x = np.zeros(6)
    xs, fs = [], []  # history of iterates' images G(x) and residuals G(x) - x
    _, keep = pb.energy(T)
    iterations, converged = 0, False
    for iterations in range(1, max_iterations + 1):
        pc = pb.mapped(T)
        G = rigid_fit(p[keep], closest_points_on_rays(o[keep], d[keep], pc[keep]), w[keep])
        if np.max(np.linalg.norm(pb.mapped(G) - pc, axis=1)) < tolerance_mm:  # the plain step no longer moves the points
            T, converged = G, True
            break
        g = pb.to_vector(G)
        T_new, x_new = G, g
        eg, keep = pb.energy(G)
        cost = eg[keep].sum()
        if acceleration == "anderson":
            xs.append(g)
            fs.append(g - x)
            xs, fs = xs[-(history + 1):], fs[-(history + 1):]
            if len(fs) > 1:
                dF = np.diff(np.array(fs), axis=0).T
                dG = np.diff(np.array(xs), axis=0).T
                gamma = np.linalg.lstsq(dF, fs[-1], rcond=None)[0]
                xa = g - dG @ gamma
                if np.isfinite(xa).all():
                    Ta = pb.from_vector(xa)
                    ea, keep_a = pb.energy(Ta)
                    if ea[keep_a].sum() < cost:
                        T_new, x_new, keep = Ta, xa, keep_a
                    else:
                        xs, fs = [g], [g - x]
                else:
                    xs, fs = [g], [g - x]
        T, x = T_new, x_new
    _, keep = pb.energy(T)
    rmse = float(np.sqrt(np.mean(np.sum(ray_offsets(pb.mapped(T), o, pb.basis)[keep] ** 2, axis=1))))
    return IcpResult(T, iterations, converged, rmse)
