"""N-step least-squares phase retrieval for any list of phase shifts.

The frames of one (axis, periods) group follow ``I_k = A + B cos(theta + delta_k)`` plus, where
the shifts allow it, display harmonics ``B_h cos(h (theta + delta_k) + ...)``, h = 2..H. Writing
``C = B cos theta`` and ``S = -B sin theta`` makes the model linear,
``I_k = A + C cos delta_k + S sin delta_k + ...``, so one fixed (K, N) matrix maps the N intensities
of a pixel to its coefficients. The residual lives in the (N - K)-dimensional space orthogonal to
the model; its energy, pooled over a pixel's groups, estimates the intensity noise. The phase
variance follows from the coefficient covariance ``sigma_I^2 (R^T R)^-1``; for N equally spaced
shifts it is ``2 sigma_I^2 / (N B^2)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .fastmath import atan2_f32

__all__ = ["ShiftDesign", "shift_design", "fit_group", "fit_frames"]

MAX_HARMONIC = 3


@dataclass(frozen=True)
class ShiftDesign:
    """The least-squares design of one group of shifts.

    shifts : (N,) radians
    harmonics : highest harmonic in the model (1 = plain sinusoid)
    fit : (K, N) float32, coefficients [A, C, S, ...] = fit @ I
    null : (N - K, N) float32, orthonormal rows spanning the residual space
    cov_cs : (2, 2) float64, covariance of (C, S) per unit intensity variance
    """

    shifts: np.ndarray
    harmonics: int
    fit: np.ndarray
    null: np.ndarray
    cov_cs: np.ndarray

    @property
    def dof(self) -> int:
        """Residual degrees of freedom per pixel."""
        return self.null.shape[0]


def _columns(shifts: np.ndarray, harmonics: int) -> np.ndarray:
    cols = [np.ones_like(shifts)]
    for h in range(1, harmonics + 1):
        cols += [np.cos(h * shifts), np.sin(h * shifts)]
    return np.column_stack(cols)


def shift_design(shifts) -> ShiftDesign:
    """The design for ``shifts`` (N,) radians; harmonics up to 3 where 4 residual dof remain.

    Raises ValueError when the shifts cannot determine a phase (fewer than 3 distinct values mod 2 pi).
    """
    shifts = np.asarray(shifts, dtype=np.float64)
    n = len(shifts)
    base = _columns(shifts, 1)
    if n < 3 or np.linalg.matrix_rank(base, tol=1e-6) < 3:
        raise ValueError(f"shifts {np.round(shifts, 4).tolist()} do not determine a phase (need >= 3 distinct shifts)")
    harmonics = 1
    for h in range(2, MAX_HARMONIC + 1):
        R = _columns(shifts, h)
        if n - R.shape[1] >= 4 and np.linalg.cond(R) < 1e4:
            harmonics = h
    R = _columns(shifts, harmonics)
    normal_inv = np.linalg.inv(R.T @ R)
    fit = normal_inv @ R.T
    u, _, _ = np.linalg.svd(R, full_matrices=True)
    null = u[:, R.shape[1]:].T
    return ShiftDesign(shifts, harmonics, fit.astype(np.float32), np.ascontiguousarray(null, dtype=np.float32),
                       normal_inv[1:3, 1:3].copy())


def fit_group(design: ShiftDesign, intensities: np.ndarray):
    """Fit one group of frames.

    Parameters
    ----------
    design : ShiftDesign of the group's N shifts
    intensities : (N, n) float32, the N frames of n pixels

    Returns
    -------
    theta : (n,) float32, phase ``atan2(-S, C)`` in (-pi, pi], radians
    modulation : (n,) float32, B, intensity units
    variance_factor : (n,) float32, phase variance per unit intensity variance, rad^2 / intensity^2
    rss : (n,) float32, residual sum of squares, intensity^2
    """
    intensities = np.ascontiguousarray(intensities, dtype=np.float32)
    n = intensities.shape[1]
    theta, factor = np.empty((1, n), np.float32), np.empty((1, n), np.float32)
    rss, modulation = np.zeros((1, n), np.float32), np.zeros((1, n), np.float32)
    fit_frames(design, [row[None] for row in intensities], theta, factor, rss, modulation,
               np.full((1, n), -np.inf, np.float32))
    return theta[0], modulation[0], factor[0], rss[0]


def fit_frames(design: ShiftDesign, frames, theta, factor, rss, modulation, peak) -> None:
    """Fit a group of whole frames in place, each pixel's N samples read once, a row at a time.

    frames : N arrays (H, W), C-contiguous, all of one integer or float dtype, in the order of
        ``design.shifts``
    theta, factor : (H, W) float32, set to the phase and variance factor (see :func:`fit_group`)
    rss, modulation : (H, W) float32, the residual sum of squares and B are added to them
    peak : (H, W) of the frames' dtype, raised to each pixel's maximum over the frames
    """
    v = design.cov_cs
    isotropic = abs(v[0, 1]) < 1e-12 * v[0, 0] and abs(v[0, 0] - v[1, 1]) < 1e-12 * v[0, 0]
    rows = np.vstack([design.fit[1:3], design.null])
    # the kernel is compiled per number of frames: pad them to a multiple of 4 with zero-weight
    # repeats of the first frame, so that few variants exist (4, 8, 12, ...)
    n = len(frames)
    padded = -(-n // 4) * 4
    weights = np.zeros((-(-len(rows) // LANES) * LANES, padded), np.float32)
    weights[:len(rows), :n] = rows
    frames = tuple(frames) + (frames[0],) * (padded - n)
    _fit_kernel(frames, weights, isotropic, np.float32(v[0, 0]), np.float32(v[0, 1]), np.float32(v[1, 1]),
                theta, factor, rss, modulation, peak)


LANES = 8  # projections accumulated per pass over a row chunk (weights padded with zero rows)
CHUNK = 1024  # pixels of a row fitted together: their accumulators stay in L1


@numba.njit(cache=True, parallel=True, error_model="numpy", nogil=True, fastmath={"contract"})
def _fit_kernel(frames, weights, isotropic, v00, v01, v11, theta, factor, rss, modulation, peak):
    n = len(frames)
    h, w = theta.shape
    zero = np.float32(0)
    for r in numba.prange(h):
        a0, a1, a2, a3 = np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32)
        a4, a5, a6, a7 = np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32)
        c, s, e = np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32)
        top = np.empty(CHUNK, peak.dtype)
        for c0 in range(0, w, CHUNK):
            size = min(CHUNK, w - c0)
            top[:size] = frames[0][r, c0:c0 + size]
            e[:size] = 0
            for p in range(0, weights.shape[0], LANES):
                first = p == 0   # rows 0, 1 of the first pass are C and S; all others span the residual
                a0[:], a1[:], a2[:], a3[:], a4[:], a5[:], a6[:], a7[:] = zero, zero, zero, zero, zero, zero, zero, zero
                for k in range(n):
                    row = frames[k][r, c0:c0 + size]
                    w0, w1, w2, w3 = weights[p, k], weights[p + 1, k], weights[p + 2, k], weights[p + 3, k]
                    w4, w5, w6, w7 = weights[p + 4, k], weights[p + 5, k], weights[p + 6, k], weights[p + 7, k]
                    for j in range(size):
                        value = row[j]
                        top[j] = max(top[j], value)   # (again in later passes: harmless)
                        x = np.float32(value)
                        a0[j] += w0 * x
                        a1[j] += w1 * x
                        a2[j] += w2 * x
                        a3[j] += w3 * x
                        a4[j] += w4 * x
                        a5[j] += w5 * x
                        a6[j] += w6 * x
                        a7[j] += w7 * x
                for j in range(size):
                    if first:
                        c[j], s[j] = a0[j], a1[j]
                    q0 = zero if first else a0[j] * a0[j]
                    q1 = zero if first else a1[j] * a1[j]
                    e[j] += (q0 + q1 + a2[j] * a2[j] + a3[j] * a3[j] + a4[j] * a4[j] + a5[j] * a5[j]
                             + a6[j] * a6[j] + a7[j] * a7[j])
            for j in range(size):
                cj, sj = c[j], s[j]
                b2 = cj * cj + sj * sj
                theta[r, c0 + j] = atan2_f32(-sj, cj)
                if isotropic:  # e.g. equally spaced shifts: 2 / (N B^2)
                    factor[r, c0 + j] = v00 / b2
                else:
                    factor[r, c0 + j] = (sj * sj * v00 - 2 * sj * cj * v01 + cj * cj * v11) / (b2 * b2)
                rss[r, c0 + j] += e[j]
                modulation[r, c0 + j] += math.sqrt(b2)
                peak[r, c0 + j] = max(peak[r, c0 + j], top[j])
