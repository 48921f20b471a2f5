"""Closed-form weighted line fits: each pixel's 3D line through its screen points.

A pixel's line is ``x = ox + a z, y = oy + b z`` in a working frame whose z runs roughly along the
rays (the camera's or the first screen's normal). The screen point of pose k, in that frame
``P_k = R_k (sx, sy, 0) + t_k``, is off the line by the lateral residual
``(x_k - ox - a z_k, y_k - oy - b z_k)``, whose variance follows from the decoder's sigma of
``(sx, sy)`` (the noise lies in the screen plane). Weighted least squares on these residuals is
the maximum-likelihood line (the noise in z is second order) and is solved in closed form for
millions of pixels at once; with a fixed centre ``c`` (central variant) only the slopes remain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LineFit", "screen_points", "residual_variance", "fit_lines", "line_residuals", "PARAMS"]

#: Line parameters, in order: canonical origin (ox, oy) mm on the plane z = 0, slopes (a, b).
PARAMS = ("ox", "oy", "a", "b")


@dataclass(frozen=True)
class LineFit:
    """Per-pixel lines of n pixels seen at K poses.

    lines : (n, 4) ``(ox, oy, a, b)``; NaN where fewer than 3 observations
    covariance : (n, 4, 4) of ``(ox, oy, a, b)`` from the given variances (unit weight)
    normalized : (K, n, 2) residuals / their sigma (NaN where not observed)
    distance_mm : (K, n) distance of each point from its line, mm (NaN where not observed)
    chi2 : (n,) sum of squared normalized residuals
    n_obs : (n,) observations used
    central : the lines were constrained through a centre
    """

    lines: np.ndarray
    covariance: np.ndarray
    normalized: np.ndarray
    distance_mm: np.ndarray
    chi2: np.ndarray
    n_obs: np.ndarray
    central: bool = False

    @property
    def dof(self) -> np.ndarray:
        """(n,) residual degrees of freedom (2 per observation minus the line's 4, or 2 if central)."""
        return np.maximum(2 * self.n_obs - (2 if self.central else 4), 0)


def screen_points(S: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Working-frame points (K, n, 3) mm of screen points ``S`` (K, n, 2) mm at poses ``R`` (K, 3, 3), ``t`` (K, 3)."""
    return np.einsum("kij,knj->kni", R[:, :, :2], S) + t[:, None, :]


def residual_variance(R: np.ndarray, sigma: np.ndarray, slopes: np.ndarray | None = None) -> np.ndarray:
    """(K, n, 2) variance of the lateral residuals (x, y) for screen sigma (K, n, 2) mm.

    A screen offset ``ds`` moves the point by ``R[:, :2] ds``, and the x residual by
    ``(R[0, :2] - a R[2, :2]) ds`` (y alike with b); ``slopes`` (n, 2) are the lines' current
    ``(a, b)`` (None: 0).
    """
    a = np.zeros(sigma.shape[1]) if slopes is None else np.nan_to_num(slopes[:, 0])
    b = np.zeros(sigma.shape[1]) if slopes is None else np.nan_to_num(slopes[:, 1])
    s2 = sigma * sigma
    cx = R[:, None, 0, :2] - a[None, :, None] * R[:, None, 2, :2]  # (K, n, 2)
    cy = R[:, None, 1, :2] - b[None, :, None] * R[:, None, 2, :2]
    return np.stack([(cx * cx * s2).sum(axis=2), (cy * cy * s2).sum(axis=2)], axis=2)


def fit_lines(P: np.ndarray, var: np.ndarray, mask: np.ndarray, centre=None, min_obs: int = 3) -> LineFit:
    """Weighted least-squares lines through points ``P`` (K, n, 3) mm.

    Parameters
    ----------
    P : (K, n, 3) working-frame points of n pixels at K poses, mm (any value where not observed)
    var : (K, n, 2) variances of the x and y residuals, mm^2 (see :func:`residual_variance`)
    mask : (K, n) bool, observations to use
    centre : (3,) mm or None; given, every line passes through it (central model)
    min_obs : pixels with fewer observations get NaN lines
    """
    m = mask & np.isfinite(P).all(axis=2) & (np.isfinite(var) & (var > 0)).all(axis=2)
    z = np.where(m, P[..., 2], 0.0)
    n_obs = m.sum(axis=0)
    n = P.shape[1]
    lines = np.empty((n, 4))
    cov = np.zeros((n, 4, 4))
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in (0, 1):
            w = np.where(m, 1.0 / np.where(m, var[..., axis], 1.0), 0.0)
            x = np.where(m, P[..., axis], 0.0)
            if centre is None:
                sw = w.sum(axis=0)
                zbar = (w * z).sum(axis=0) / sw
                xbar = (w * x).sum(axis=0) / sw
                zc = np.where(m, z - zbar, 0.0)
                szz = (w * zc * zc).sum(axis=0)
                slope = (w * zc * (x - xbar)).sum(axis=0) / szz
                lines[:, axis] = xbar - slope * zbar
                cov[:, axis, axis] = 1.0 / sw + zbar * zbar / szz
                cov[:, axis, axis + 2] = cov[:, axis + 2, axis] = -zbar / szz
            else:
                c = np.asarray(centre, dtype=float)
                zc = np.where(m, z - c[2], 0.0)
                szz = (w * zc * zc).sum(axis=0)
                slope = (w * zc * np.where(m, x - c[axis], 0.0)).sum(axis=0) / szz
                lines[:, axis] = c[axis] - slope * c[2]
                cov[:, axis, axis] = c[2] * c[2] / szz
                cov[:, axis, axis + 2] = cov[:, axis + 2, axis] = -c[2] / szz
            lines[:, axis + 2] = slope
            cov[:, axis + 2, axis + 2] = 1.0 / szz
        bad = n_obs < min_obs
        lines[bad] = np.nan
        cov[bad] = np.nan
    normalized, distance, chi2 = line_residuals(lines, P, var, m)
    return LineFit(lines, cov, normalized, distance, chi2, n_obs, centre is not None)


def line_residuals(lines: np.ndarray, P: np.ndarray, var: np.ndarray, mask: np.ndarray):
    """Residuals of points ``P`` (K, n, 3) from given ``lines`` (n, 4).

    Returns normalized (K, n, 2) lateral residuals / sigma, distance_mm (K, n) point-to-line
    distances, chi2 (n,) (NaN where the line is NaN); unobserved entries are NaN.
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        rx = P[..., 0] - lines[None, :, 0] - lines[None, :, 2] * P[..., 2]
        ry = P[..., 1] - lines[None, :, 1] - lines[None, :, 3] * P[..., 2]
        normalized = np.stack([rx / np.sqrt(var[..., 0]), ry / np.sqrt(var[..., 1])], axis=2)
        normalized[~mask] = np.nan
        a, b = lines[None, :, 2], lines[None, :, 3]
        along = (rx * a + ry * b) ** 2 / (1 + a * a + b * b)
        distance = np.sqrt(np.maximum(rx * rx + ry * ry - along, 0.0))
        distance[~mask] = np.nan
    chi2 = np.where(np.isfinite(lines).all(axis=1), np.nansum(normalized**2, axis=(0, 2)), np.nan)
    return normalized, distance, chi2
