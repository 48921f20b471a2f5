"""The noise floor of a generic (per-pixel line) calibration in closed form, for the tests.

Independent of ``calib.intrinsic_generic`` (no ``fit_lines``, no screen model of the estimator):
every pixel's TRUE ray is intersected with every TRUE screen pose; a decoded screen coordinate with
Gaussian noise of ``sigma_px`` (screen pixels, per axis) moves the 3D point within the screen plane
by ``pitch * sigma_px`` along the screen's x and y axes, i.e. the point leaves the ray laterally by
``J delta`` with ``J = [[1, 0, -a], [0, 1, -b]]`` (a move along the ray does not count). With the
line ``(ox, oy, a, b)`` and ``x(z) = ox + a z``, ``y(z) = oy + b z``, the best (Gauss-Markov) line
fit has the covariance ``C = (sum_k A_k^T S_k^-1 A_k)^-1``, ``A_k = [[1, 0, z_k, 0], [0, 1, 0, z_k]]``,
``S_k`` the 2 x 2 lateral covariance of pose k's point - the Cramer-Rao bound of any per-pixel
estimator given the true poses. Deterministic errors of the 3D points that the estimator does not
know about (stage positions, a mis-measured stage axis: ``offsets_mm``) move each line by
``C sum_k A_k^T S_k^-1 J delta_k`` to first order.

`predicted_cameras` draws one line per pixel from that distribution (plus the bias) around the
true line, so the tests score it with the same metric (``ray_errors``, rigid alignment included) as
the calibrated camera.
"""

from __future__ import annotations

import numpy as np

from rigs import RaxelCamera
from rigs.raxel_camera import lines_from_rays


def line_fit_design(truth, plane, poses, sigma_px: float, offsets_mm=None, min_poses: int = 3):
    """Per-pixel closed form of the line fit with the true poses.

    Parameters
    ----------
    truth : rigs.CameraModel, the true lens (camera frame = the scene's)
    plane : rigs.Plane, the screen (flat, no glass: the points are plain ray-plane hits)
    poses : (K, 4, 4) camera_from_screen, true
    sigma_px : decoding noise per screen axis, screen pixels
    offsets_mm : optional (K, 3) camera-frame error of every 3D point of pose k (estimated - true)
    min_poses : pixels seen by fewer poses have no line (as the calibration requires)

    Returns
    -------
    lines (N, 4) true lines of every pixel (row-major), covariance (N, 4, 4) mm / rad^2 (NaN where
    invalid), bias (N, 4) from ``offsets_mm`` (zeros without), valid (N,) bool, excess (N,) the
    offsets' chi-square left in each line fit's residuals, dof (N,) each fit's degrees of freedom
    """
    o, d = truth.pixel_to_ray(truth.pixel_grid())
    lines = lines_from_rays(o, d)
    n = len(lines)
    a, b = lines[:, 2], lines[:, 3]
    pitch = np.asarray(plane.pitch_xy, dtype=float)
    W, H = plane.resolution
    info, moment, seen, chi2 = np.zeros((n, 4, 4)), np.zeros((n, 4)), np.zeros(n, int), np.zeros(n)
    for k, T in enumerate(np.asarray(poses, dtype=float)):
        R, t = T[:3, :3], T[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((t - o) @ R[:, 2]) / (d @ R[:, 2])
        X = o + s[:, None] * d
        xy = ((X - t) @ R[:, :2]) / pitch  # screen pixels
        ok = np.isfinite(xy).all(1) & (s > 0) & (xy[:, 0] >= 0) & (xy[:, 0] <= W - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= H - 1)
        lateral = lambda v: np.stack([v[..., 0] - a * v[..., 2], v[..., 1] - b * v[..., 2]], axis=-1)  # noqa: E731
        ex, ey = lateral(R[:, 0] * pitch[0] * sigma_px), lateral(R[:, 1] * pitch[1] * sigma_px)
        S = ex[:, :, None] * ex[:, None, :] + ey[:, :, None] * ey[:, None, :]
        Si = np.linalg.inv(np.where(ok[:, None, None], S, np.eye(2)))
        A = np.zeros((n, 2, 4))
        A[:, 0, 0] = A[:, 1, 1] = 1.0
        A[:, 0, 2] = A[:, 1, 3] = X[:, 2]
        AtSi = np.swapaxes(A, 1, 2) @ Si
        info += np.where(ok[:, None, None], AtSi @ A, 0.0)
        if offsets_mm is not None:
            L = lateral(np.broadcast_to(np.asarray(offsets_mm, dtype=float)[k], (n, 3)))
            moment += np.where(ok[:, None], (AtSi @ L[:, :, None])[..., 0], 0.0)
            chi2 += np.where(ok, np.einsum("ni,nij,nj->n", L, Si, L), 0.0)
        seen += ok
    valid = seen >= min_poses
    C = np.full((n, 4, 4), np.nan)
    C[valid] = np.linalg.inv(info[valid])
    bias = np.zeros((n, 4))
    bias[valid] = (C[valid] @ moment[valid][:, :, None])[..., 0]
    # the offsets' share of the fit's chi-square that no line absorbs, per pixel
    excess = np.zeros(n)
    excess[valid] = chi2[valid] - np.einsum("ni,ni->n", bias[valid], moment[valid])
    return lines, C, bias, valid, excess, np.where(valid, 2 * seen - 4, 0)


def predicted_cameras(truth, plane, poses, sigma_px: float, rng, offsets_mm=None):
    """One draw of what the best per-pixel line fit with the true poses returns: every valid
    pixel's true line + Gaussian noise of its closed-form covariance, (1) + its bias from
    ``offsets_mm`` and (2) without it (the same noise draw: the two differ by the bias alone);
    (3) the normalised RMS such a fit reports, sqrt((dof + excess) / dof) over all pixels."""
    w, h = truth.image_size
    lines, C, bias, valid, excess, dof = line_fit_design(truth, plane, poses, sigma_px, offsets_mm)
    noisy = np.full(lines.shape, np.nan)
    L = np.linalg.cholesky(C[valid])
    noisy[valid] = lines[valid] + (L @ rng.standard_normal((int(valid.sum()), 4, 1)))[..., 0]
    shape, mask = (h, w, 4), valid.reshape(h, w)
    normalized_rms = float(np.sqrt((dof.sum() + excess.sum()) / dof.sum()))
    return RaxelCamera((noisy + bias).reshape(shape), mask), RaxelCamera(noisy.reshape(shape), mask), normalized_rms
