"""Closed-form weighted line fits: each pixel's 3D line through its screen points.

A pixel's line is ``x = ox + a z, y = oy + b z`` in a working frame whose z runs roughly along the
rays (the camera's or the first screen's normal). The screen point of pose k, in that frame
``P_k = R_k (sx, sy, 0) + t_k``, is off the line by the lateral residual
``(x_k - ox - a z_k, y_k - oy - b z_k)``, whose variance follows from the decoder's sigma of
``(sx, sy)`` (the noise lies in the screen plane; the noise in z is second order). x and y are
fitted separately, each by weighted least squares on its own variance, in closed form for millions
of pixels at once; with a fixed centre ``c`` (central variant) only the slopes remain.

The decoder's x and y errors are independent (separate fringe sequences; the registration has no
cross term), but on a tilted screen both lateral residuals see both screen axes, so they are
correlated (``residual_variance(..., cross=True)``; about -0.3 to +0.3, up to -0.5, at 30 deg at the
field edge). The separate fit ignores that in its weights but not in its covariance: the x-y
cross block of each line's covariance is propagated from those correlations, so the reported
covariance matches the Monte-Carlo scatter (tests/test_calib_generic_line_covariance.py). The
price against the maximum-likelihood fit with the full 2x2 covariance (generalised least squares)
is measured there: none on square screens, 10 % in variance (5 % in sigma) of a field-edge ray at
30 deg tilt.

The fits run pixel by pixel in compiled loops (numba, no per-pixel temporaries): :func:`fit_lines`
on given residual variances, :func:`fit_round` on the decoder's sigmas (the variances formed in the
loop, as :func:`residual_variance` does), and :func:`fixed_line_residuals` for given lines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

__all__ = ["LineFit", "RoundFit", "screen_points", "residual_variance", "fit_lines", "fit_round",
           "fixed_line_residuals", "PARAMS"]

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


def residual_variance(R: np.ndarray, sigma: np.ndarray, slopes: np.ndarray | None = None,
                      cross: bool = False) -> np.ndarray:
    """(K, n, 2) variance of the lateral residuals (x, y) for screen sigma (K, n, 2) mm; with
    ``cross``, (K, n, 3): their covariance xy too.

    A screen offset ``ds`` moves the point by ``R[:, :2] ds``, and the x residual by
    ``(R[0, :2] - a R[2, :2]) ds`` (y alike with b); ``slopes`` (n, 2) are the lines' current
    ``(a, b)`` (None: 0). The decoder's x and y come from separate fringe sequences (independent
    errors, no cross term in the registration), but on a tilted screen both residuals see both
    screen axes, so they are correlated: ``cov_xy = sum_j cx_j cy_j sigma_j^2``.
    """
    a = np.zeros(sigma.shape[1]) if slopes is None else np.nan_to_num(slopes[:, 0])
    b = np.zeros(sigma.shape[1]) if slopes is None else np.nan_to_num(slopes[:, 1])
    s2 = sigma * sigma
    cx = R[:, None, 0, :2] - a[None, :, None] * R[:, None, 2, :2]  # (K, n, 2)
    cy = R[:, None, 1, :2] - b[None, :, None] * R[:, None, 2, :2]
    parts = [(cx * cx * s2).sum(axis=2), (cy * cy * s2).sum(axis=2)] + ([(cx * cy * s2).sum(axis=2)] if cross else [])
    return np.stack(parts, axis=2)


@njit(cache=True, nogil=True, error_model="numpy")
def _fit_pixel(P, var, m, centre, central, line, cov):
    """Weighted line (4,) and its covariance (4, 4) of one pixel's points P (K, 3), residual
    variances var (K, 3) (x, y and their covariance xy), used where m (K,) (see :func:`fit_lines`).

    x and y are fitted separately, each weighted by its own variance; the covariance is that of
    these estimates, their x-y cross block from the residuals' xy covariance (each estimate is a
    linear combination of the points, with the weights ``g`` below)."""
    K = P.shape[0]
    for i in range(4):
        for j in range(4):
            cov[i, j] = 0.0
    zref = np.empty(2)  # the centre's z, or the weighted mean z
    sw = np.empty(2)
    szz = np.empty(2)
    for axis in range(2):
        if central:
            zref[axis] = centre[2]
            s_zz = 0.0
            sxz = 0.0
            for k in range(K):
                if m[k]:
                    w = 1.0 / var[k, axis]
                    zc = P[k, 2] - centre[2]
                    s_zz += w * zc * zc
                    sxz += w * zc * (P[k, axis] - centre[axis])
            slope = sxz / s_zz
            line[axis] = centre[axis] - slope * centre[2]
            cov[axis, axis] = centre[2] * centre[2] / s_zz
            cov[axis, axis + 2] = cov[axis + 2, axis] = -centre[2] / s_zz
        else:
            s_w = 0.0
            swz = 0.0
            swx = 0.0
            for k in range(K):
                if m[k]:
                    w = 1.0 / var[k, axis]
                    s_w += w
                    swz += w * P[k, 2]
                    swx += w * P[k, axis]
            zbar = swz / s_w
            xbar = swx / s_w
            s_zz = 0.0
            sxz = 0.0
            for k in range(K):
                if m[k]:
                    w = 1.0 / var[k, axis]
                    zc = P[k, 2] - zbar
                    s_zz += w * zc * zc
                    sxz += w * zc * (P[k, axis] - xbar)
            slope = sxz / s_zz
            line[axis] = xbar - slope * zbar
            cov[axis, axis] = 1.0 / s_w + zbar * zbar / s_zz
            cov[axis, axis + 2] = cov[axis + 2, axis] = -zbar / s_zz
            zref[axis], sw[axis] = zbar, s_w
        line[axis + 2] = slope
        cov[axis + 2, axis + 2] = 1.0 / s_zz
        szz[axis] = s_zz
    # x-y cross block: origin = sum g0 x, slope = sum g1 x (x: ox, a; y: oy, b)
    c00 = c01 = c10 = c11 = 0.0
    for k in range(K):
        if m[k] and var[k, 2] != 0.0:
            wx, wy = 1.0 / var[k, 0], 1.0 / var[k, 1]
            gx1 = wx * (P[k, 2] - zref[0]) / szz[0]
            gy1 = wy * (P[k, 2] - zref[1]) / szz[1]
            if central:
                gx0, gy0 = -centre[2] * gx1, -centre[2] * gy1
            else:
                gx0, gy0 = wx / sw[0] - zref[0] * gx1, wy / sw[1] - zref[1] * gy1
            c00 += gx0 * gy0 * var[k, 2]
            c01 += gx0 * gy1 * var[k, 2]
            c10 += gx1 * gy0 * var[k, 2]
            c11 += gx1 * gy1 * var[k, 2]
    cov[0, 1] = cov[1, 0] = c00
    cov[0, 3] = cov[3, 0] = c01
    cov[2, 1] = cov[1, 2] = c10
    cov[2, 3] = cov[3, 2] = c11


@njit(cache=True, nogil=True, error_model="numpy")
def _residuals_pixel(P, var, m, line, normalized, distance):
    """Normalized residuals (K, 2) and point-to-line distances (K,) (NaN where not m) of one
    pixel's points P (K, 3) from ``line`` (4,); returns their chi2 (NaN for a NaN line)."""
    a, b = line[2], line[3]
    finite = True
    for i in range(4):
        if not math.isfinite(line[i]):
            finite = False
    chi2 = 0.0
    for k in range(P.shape[0]):
        if not m[k]:
            normalized[k, 0] = normalized[k, 1] = distance[k] = np.nan
            continue
        rx = P[k, 0] - line[0] - a * P[k, 2]
        ry = P[k, 1] - line[1] - b * P[k, 2]
        nx = rx / math.sqrt(var[k, 0])
        ny = ry / math.sqrt(var[k, 1])
        normalized[k, 0], normalized[k, 1] = nx, ny
        if not math.isnan(nx):
            chi2 += nx * nx
        if not math.isnan(ny):
            chi2 += ny * ny
        along = (rx * a + ry * b) ** 2 / (1.0 + a * a + b * b)
        d2 = rx * rx + ry * ry - along
        distance[k] = math.sqrt(d2) if not d2 < 0.0 else 0.0
    return chi2 if finite else np.nan


@njit(cache=True, nogil=True, error_model="numpy")
def _usable(P, var, mask, m):
    """m (K,) = mask & finite points & finite positive variances; returns the count."""
    count = 0
    for k in range(P.shape[0]):
        ok = mask[k] and math.isfinite(P[k, 0]) and math.isfinite(P[k, 1]) and math.isfinite(P[k, 2])
        ok = ok and math.isfinite(var[k, 0]) and var[k, 0] > 0 and math.isfinite(var[k, 1]) and var[k, 1] > 0
        m[k] = ok
        count += ok
    return count


@njit(cache=True, nogil=True, error_model="numpy")
def _pixel_variance(R, sig, a, b, var):
    """var (K, 3): :func:`residual_variance` of one pixel (x, y) and the xy covariance, for
    sigmas sig (K, 2) and slopes a, b."""
    for k in range(R.shape[0]):
        vx = 0.0
        vy = 0.0
        vxy = 0.0
        for j in range(2):
            s2 = sig[k, j] * sig[k, j]
            cx = R[k, 0, j] - a * R[k, 2, j]
            cy = R[k, 1, j] - b * R[k, 2, j]
            vx += cx * cx * s2
            vy += cy * cy * s2
            vxy += cx * cy * s2
        var[k, 0], var[k, 1], var[k, 2] = vx, vy, vxy


@njit(cache=True, nogil=True, error_model="numpy")
def _fit_lines_kernel(P, var, mask, centre, central, min_obs, lines, cov, normalized, distance, chi2, n_obs):
    K, n = mask.shape
    m = np.empty(K, np.bool_)
    for i in range(n):
        v = var[:, i]
        n_obs[i] = _usable(P[:, i], v, mask[:, i], m)
        _fit_pixel(P[:, i], v, m, centre, central, lines[i], cov[i])
        if n_obs[i] < min_obs:
            lines[i, :] = np.nan
            cov[i, :, :] = np.nan
        chi2[i] = _residuals_pixel(P[:, i], v, m, lines[i], normalized[:, i], distance[:, i])


@njit(cache=True, nogil=True, error_model="numpy")
def _fit_round_kernel(P, sig, R, mask, slopes, centre, central, min_obs, threshold,
                      lines, cov, chi2, n_obs, outlier, distance, var_sum):
    K, n = mask.shape
    m = np.empty(K, np.bool_)
    var = np.empty((K, 3))
    normalized = np.empty((K, 2))
    for i in range(n):
        a, b = slopes[i, 0], slopes[i, 1]
        _pixel_variance(R, sig[:, i], a if math.isfinite(a) else 0.0, b if math.isfinite(b) else 0.0, var)
        n_obs[i] = _usable(P[:, i], var, mask[:, i], m)
        _fit_pixel(P[:, i], var, m, centre, central, lines[i], cov[i])
        if n_obs[i] < min_obs:
            lines[i, :] = np.nan
            cov[i, :, :] = np.nan
        chi2[i] = _residuals_pixel(P[:, i], var, m, lines[i], normalized, distance[:, i])
        for k in range(K):
            outlier[k, i] = mask[k, i] and (abs(normalized[k, 0]) > threshold or abs(normalized[k, 1]) > threshold)
            var_sum[k, i] = var[k, 0] + var[k, 1]


@njit(cache=True, nogil=True, error_model="numpy")
def _fixed_kernel(P, sig, R, mask, lines, chi2, n_obs, distance, var_sum):
    K, n = mask.shape
    m = np.empty(K, np.bool_)
    var = np.empty((K, 3))
    normalized = np.empty((K, 2))
    for i in range(n):
        finite = True
        for j in range(4):
            finite = finite and math.isfinite(lines[i, j])
        a, b = lines[i, 2], lines[i, 3]
        _pixel_variance(R, sig[:, i], a if math.isfinite(a) else 0.0, b if math.isfinite(b) else 0.0, var)
        count = 0
        for k in range(K):
            m[k] = mask[k, i] and finite
            count += m[k]
        n_obs[i] = count
        chi2[i] = _residuals_pixel(P[:, i], var, m, lines[i], normalized, distance[:, i])
        for k in range(K):
            var_sum[k, i] = var[k, 0] + var[k, 1]


def _centre_args(centre):
    return (np.zeros(3), False) if centre is None else (np.asarray(centre, dtype=float).reshape(3), True)


def fit_lines(P: np.ndarray, var: np.ndarray, mask: np.ndarray, centre=None, min_obs: int = 3) -> LineFit:
    """Weighted least-squares lines through points ``P`` (K, n, 3) mm.

    Parameters
    ----------
    P : (K, n, 3) working-frame points of n pixels at K poses, mm (any value where not observed)
    var : (K, n, 2) variances of the x and y residuals, mm^2, or (K, n, 3) with their covariance
        xy (see :func:`residual_variance`; without it the covariance has no x-y cross block)
    mask : (K, n) bool, observations to use
    centre : (3,) mm or None; given, every line passes through it (central model)
    min_obs : pixels with fewer observations get NaN lines
    """
    P, var = np.asarray(P, dtype=float), np.asarray(var, dtype=float)
    if var.shape[-1] == 2:
        var = np.concatenate([var, np.zeros(var.shape[:2] + (1,))], axis=2)
    K, n = mask.shape
    c, central = _centre_args(centre)
    lines, cov = np.empty((n, 4)), np.empty((n, 4, 4))
    normalized, distance = np.empty((K, n, 2)), np.empty((K, n))
    chi2, n_obs = np.empty(n), np.empty(n, np.int64)
    _fit_lines_kernel(P, var, np.asarray(mask, dtype=bool), c, central, min_obs, lines, cov, normalized, distance,
                      chi2, n_obs)
    return LineFit(lines, cov, normalized, distance, chi2, n_obs, central)


class RoundFit(NamedTuple):
    """One round of :func:`fit_round` for n pixels at K poses.

    lines : (n, 4); cov : (n, 4, 4) (NaN where fewer than ``min_obs`` observations)
    chi2 : (n,); n_obs : (n,) observations used
    outlier : (K, n) bool, observations of ``mask`` with a normalized residual beyond the threshold
    distance_mm : (K, n) point-to-line distances (NaN where not used)
    var_sum : (K, n) mm^2, the variances' sum x + y of every observation (any value where unused)
    central : the lines were constrained through a centre
    """

    lines: np.ndarray
    cov: np.ndarray
    chi2: np.ndarray
    n_obs: np.ndarray
    outlier: np.ndarray
    distance_mm: np.ndarray
    var_sum: np.ndarray
    central: bool

    @property
    def dof(self) -> np.ndarray:
        return np.maximum(2 * self.n_obs - (2 if self.central else 4), 0)


def fit_round(P, sig, R, mask, slopes=None, centre=None, threshold: float = np.inf, min_obs: int = 3) -> RoundFit:
    """:func:`fit_lines` with the variances of :func:`residual_variance` ``(R, sig, slopes)``
    formed pixel by pixel, and the observations whose normalized residual exceeds ``threshold``.

    P : (K, n, 3) mm; sig : (K, n, 2) mm, the screen sigmas; R : (K, 3, 3); mask : (K, n) bool;
    slopes : (n, 2) the lines' current ``(a, b)`` (None or NaN: 0); centre : (3,) mm or None
    """
    K, n = mask.shape
    c, central = _centre_args(centre)
    slopes = np.zeros((n, 2)) if slopes is None else np.ascontiguousarray(slopes, dtype=float)
    lines, cov = np.empty((n, 4)), np.empty((n, 4, 4))
    chi2, n_obs = np.empty(n), np.empty(n, np.int64)
    outlier, distance, var_sum = np.empty((K, n), bool), np.empty((K, n)), np.empty((K, n))
    _fit_round_kernel(np.asarray(P, dtype=float), np.asarray(sig, dtype=float), np.asarray(R, dtype=float),
                      np.asarray(mask, dtype=bool), slopes, c, central, min_obs, float(threshold), lines, cov, chi2,
                      n_obs, outlier, distance, var_sum)
    return RoundFit(lines, cov, chi2, n_obs, outlier, distance, var_sum, central)


def fixed_line_residuals(P, sig, R, mask, lines):
    """Residuals of points P (K, n, 3) mm from given ``lines`` (n, 4), the variances from
    :func:`residual_variance` ``(R, sig, lines[:, 2:])``; observations used where ``mask``
    (K, n) and the line is finite.

    Returns chi2 (n,) (NaN for NaN lines), n_obs (n,), distance_mm (K, n) (NaN where unused) and
    var_sum (K, n) mm^2 (x + y variance of every observation).
    """
    K, n = mask.shape
    chi2, n_obs = np.empty(n), np.empty(n, np.int64)
    distance, var_sum = np.empty((K, n)), np.empty((K, n))
    _fixed_kernel(np.asarray(P, dtype=float), np.asarray(sig, dtype=float), np.asarray(R, dtype=float),
                  np.asarray(mask, dtype=bool), np.ascontiguousarray(lines, dtype=float), chi2, n_obs, distance, var_sum)
    return chi2, n_obs, distance, var_sum

