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

from dataclasses import dataclass

import numpy as np

__all__ = ["ShiftDesign", "shift_design", "fit_group"]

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
    coef = design.fit[:3] @ intensities
    resid = design.null @ intensities
    rss = np.einsum("ij,ij->j", resid, resid)
    c, s = coef[1], coef[2]
    theta = np.arctan2(-s, c)
    b2 = c * c + s * s
    v = design.cov_cs
    with np.errstate(divide="ignore", invalid="ignore"):
        if abs(v[0, 1]) < 1e-12 * v[0, 0] and abs(v[0, 0] - v[1, 1]) < 1e-12 * v[0, 0]:
            factor = np.float32(v[0, 0]) / b2  # isotropic (e.g. equally spaced shifts): 2 / (N B^2)
        else:
            factor = (s * s * np.float32(v[0, 0]) - 2 * s * c * np.float32(v[0, 1]) + c * c * np.float32(v[1, 1])) / (b2 * b2)
    return theta, np.sqrt(b2), factor, rss
