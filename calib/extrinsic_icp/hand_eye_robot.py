"""Eye-in-hand with the robot's pose errors: every camera's ``ee_from_camera``, ``base_from_target``
and a 6-DoF correction of every robot pose, jointly, with a Gaussian prior on the corrections from
the robot's stated accuracy.

The robot reports ``base_from_ee[i]``; the flange was at ``base_from_ee[i] @ D_i`` with
``D_i = [exp(a_i) | b_i]`` (rotation ``a_i`` about the flange, rad; translation ``b_i``, mm, flange
frame). Residuals: every corner's reprojection error over its sigma (pixels through the camera's
model, ``CameraModel.project``) for ``p_cam = inv(ee_from_camera) @ inv(D_i) @ inv(base_from_ee[i])
@ base_from_target @ X``, and the prior ``a_i / sigma_rad``, ``b_i / sigma_mm``. Without the
corrections a robot pose error moves all corners of its view together, which a fit that trusts the
robot puts into ``ee_from_camera`` (a rotation of the camera mimics a shift of the flange); with
them that error is explained where it arises, as far as the prior allows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import invert, make_transform, rotvec_to_matrix

__all__ = ["PoseCorrection", "refine_with_robot_errors"]


@dataclass(frozen=True)
class PoseCorrection:
    """ee_from_camera (C, 4, 4) mm; base_from_target (4, 4) mm; corrections (P, 4, 4) ``D_i``
    (true flange = reported @ D_i); correction_sigma (P,) the larger of |a_i| / sigma_rad and
    |b_i| / sigma_mm (per-axis prior units); cost before and after (sum of squared residuals);
    converged (scipy's status > 0)."""

    ee_from_camera: np.ndarray
    base_from_target: np.ndarray
    corrections: np.ndarray
    correction_sigma: np.ndarray
    initial_cost: float
    cost: float
    converged: bool


def _exp(v) -> np.ndarray:
    """(..., 4, 4) from (..., 6): rotation vector (rad), translation."""
    v = np.asarray(v, dtype=float).reshape(-1, 6)
    T = np.tile(np.eye(4), (len(v), 1, 1))
    T[:, :3, :3] = rotvec_to_matrix(v[:, :3])
    T[:, :3, 3] = v[:, 3:]
    return T


def refine_with_robot_errors(models, camera, pose, points, uv, sigma_px, base_from_ee, ee_from_camera0,
                             base_from_target0, sigma_mm: float, sigma_deg: float, *, loss_scale: float = 3.0,
                             lever_mm: float = 100.0) -> PoseCorrection:
    """Jointly refine the hand-eye, the target and a correction of every robot pose.

    Parameters
    ----------
    models : C camera models; camera (M,) int, each corner's camera; pose (M,) int, its robot pose row
    points : (M, 3) mm target frame; uv (M, 2) px; sigma_px (M,) px
    base_from_ee : (P, 4, 4) mm reported robot poses
    ee_from_camera0 : (C, 4, 4) mm; base_from_target0 : (4, 4) mm start values (e.g. the joint fit)
    sigma_mm, sigma_deg : the robot's pose accuracy, per axis (> 0)
    loss_scale : Huber threshold in sigmas of the corner residuals
    lever_mm : length that scales rotations of the cameras and target to mm (conditioning only)
    """
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    if not (sigma_mm > 0 and sigma_deg > 0):
        raise ValueError(f"the robot's accuracy must be > 0, got {sigma_mm} mm / {sigma_deg} deg")
    C, P = len(models), len(base_from_ee)
    camera, pose = np.asarray(camera, int), np.asarray(pose, int)
    X, uv, s = np.asarray(points, float), np.asarray(uv, float), np.asarray(sigma_px, float)
    E = np.array([invert(B) for B in base_from_ee])  # ee_from_base, reported
    X0 = np.asarray(ee_from_camera0, float).reshape(C, 4, 4)
    W0 = np.asarray(base_from_target0, float)
    sr = np.deg2rad(sigma_deg)
    scale = np.array([lever_mm] * 3 + [1.0] * 3)
    prior_scale = np.array([sr] * 3 + [sigma_mm] * 3)
    rows = [np.flatnonzero(camera == c) for c in range(C)]
    pairs = np.unique(np.column_stack([camera, pose]), axis=0)
    pair_of = {(int(c), int(i)): k for k, (c, i) in enumerate(pairs)}
    row_pair = np.array([pair_of[(int(c), int(i))] for c, i in zip(camera, pose)])

    def unpack(x):
        cams = X0 @ _exp(x[:6 * C].reshape(C, 6) / scale)
        W = W0 @ _exp(x[6 * C:6 * C + 6] / scale)[0]
        D = _exp(x[6 * C + 6:].reshape(P, 6) * prior_scale)
        return cams, W, D

    def residuals(x):
        cams, W, D = unpack(x)
        T = np.array([invert(cams[c]) @ invert(D[i]) @ E[i] @ W for c, i in pairs])  # camera_from_target per pair
        Tr = T[row_pair]
        p = np.einsum("mij,mj->mi", Tr[:, :3, :3], X) + Tr[:, :3, 3]
        r = np.zeros((len(X), 2))
        for c in range(C):
            r[rows[c]] = (models[c].project(p[rows[c]]) - uv[rows[c]]) / s[rows[c], None]
        r = np.nan_to_num(r, nan=1e3)
        d = np.linalg.norm(r, axis=1)  # Huber on the corner's 2D residual, by scaling the pair
        w = np.where(d > loss_scale, np.sqrt(np.maximum(2 * loss_scale * d - loss_scale ** 2, 0)) / np.maximum(d, 1e-300), 1.0)
        return np.concatenate([(r * w[:, None]).ravel(), x[6 * C + 6:]])

    n = 6 * C + 6 + 6 * P
    J = lil_matrix((2 * len(X) + 6 * P, n), dtype=int)
    for m in range(len(X)):
        for k in (2 * m, 2 * m + 1):
            J[k, 6 * camera[m]:6 * camera[m] + 6] = 1
            J[k, 6 * C:6 * C + 6] = 1
            J[k, 6 * C + 6 + 6 * pose[m]:6 * C + 6 + 6 * pose[m] + 6] = 1
    J[2 * len(X):, 6 * C + 6:] = np.eye(6 * P, dtype=int)
    x0 = np.zeros(n)
    c0 = float(np.sum(residuals(x0) ** 2))
    # scipy TRF with the sparse finite-difference Jacobian (docs/ARCHITECTURE.md, Optimisers): 6 per
    # pose, camera and target; a pose's columns touch only its view's rows
    sol = least_squares(residuals, x0, jac_sparsity=J.tocsr(), method="trf", x_scale="jac", xtol=1e-12, ftol=1e-12,
                        max_nfev=200)
    cams, W, D = unpack(sol.x)
    corr = sol.x[6 * C + 6:].reshape(P, 6)
    return PoseCorrection(cams, W, D, np.abs(corr).max(axis=1), c0, float(np.sum(sol.fun ** 2)), bool(sol.status > 0))
