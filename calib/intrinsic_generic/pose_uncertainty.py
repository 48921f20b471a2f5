"""The poses' and the screen's uncertainty in every ray's covariance.

A pixel's line is the weighted least-squares line through its points, and those move when the
poses (or the screen's parameters) move: to first order a parameter change ``u`` moves the line
by ``G u`` with ``G = dL/dP dP/dtheta``. With the parameters' covariance ``Sigma = U U^T`` (from
the variable-projection Jacobian, the lines eliminated) each ray's covariance gains
``sum_j (G u_j)(G u_j)^T``. The part of each mode ``u_j`` that moves every ray alike - a rigid
motion of the whole field, which the camera frame (defined by the rays themselves) and any
comparison after rigid alignment absorb - is removed first, by a least-squares fit of the six
rigid motions to the mode's line changes over a grid of pixels (lateral offsets at 450 and
650 mm). What remains is correlated from ray to ray; the stored per-ray 4x4 keeps its marginal.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["Modes", "line_changes", "rigid_point_changes", "mode_covariance"]

_DEPTHS = np.array([450.0, 650.0])


class Modes:
    """Parameter modes of a calibration: point changes (m, K, n, 3) in the final camera frame.

    sol : a :class:`~.poses.PoseSolution` solved with ``covariance=True`` (or None)
    rotation : (3, 3) the rotation from the solve's working frame to the final frame
    extra : (K, 3) arrays, further modes of 1-sigma pose translations in the working frame
        (e.g. a stage axis estimated with its sigma: position * d axis)
    """

    def __init__(self, sol, rotation: np.ndarray, extra=()):
        self.sol, self.rotation = sol, np.asarray(rotation, dtype=float)
        self.U = None
        if sol is not None and sol.covariance is not None:
            lam, V = np.linalg.eigh(0.5 * (sol.covariance + sol.covariance.T))
            keep = lam > max(lam.max(), 0) * 1e-12
            self.U = V[:, keep] * np.sqrt(lam[keep])
        self.extra = [np.asarray(e, dtype=float) for e in extra]
        self.xi = None  # (6, m) rigid part of each mode, set by :meth:`remove_rigid`

    @property
    def count(self) -> int:
        return (0 if self.U is None else self.U.shape[1]) + len(self.extra)

    def point_changes(self, S: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """(m, K, n, 3) mm for screen points S (K, n, 2) seen along final-frame ``directions`` (n, 3)."""
        K, n = S.shape[:2]
        out = np.empty((self.count, K, n, 3))
        j = 0
        if self.U is not None:
            j = self.U.shape[1]
            out[:j] = self.sol.point_changes(S, np.asarray(directions) @ self.rotation, self.U, self.rotation)
        for e in self.extra:
            out[j] = (e @ self.rotation.T)[:, None, :]
            j += 1
        return out


def rigid_point_changes(P: np.ndarray) -> np.ndarray:
    """(6, K, n, 3): the point changes of small rotations (rad, about x, y, z) and translations (mm)."""
    out = [np.cross(np.eye(3)[i], P) for i in range(3)]
    out += [np.broadcast_to(np.eye(3)[i], P.shape) for i in range(3)]
    return np.stack(out)


def line_changes(P, var, mask, lines, cov_unit, dP) -> np.ndarray:
    """(m, n, 4) changes of the least-squares lines (ox, oy, a, b) of n pixels when their points
    P (K, n, 3) move by dP (m, K, n, 3); var (K, n, 2) the residual variances, mask (K, n) the
    observations used, cov_unit (n, 4, 4) the lines' unit-weight covariance ((A^T W A)^-1 per axis)."""
    out = np.zeros((dP.shape[0], P.shape[1], 4))
    z = np.where(mask, P[..., 2], 0.0)
    for axis in (0, 1):
        w = np.where(mask, 1.0 / np.where(mask, var[..., axis], 1.0), 0.0)
        slope = np.nan_to_num(lines[:, 2 + axis])
        dr = dP[..., axis] - slope[None, None, :] * dP[..., 2]  # lateral change (m, K, n)
        rhs = np.stack([(w * dr).sum(axis=1), (w * z * dr).sum(axis=1)], axis=2)  # (m, n, 2)
        ij = [axis, axis + 2]
        C = np.nan_to_num(cov_unit[:, ij][:, :, ij])
        out[..., ij] = np.einsum("nij,mnj->mni", C, rhs)
    return out


def lateral(dL: np.ndarray) -> np.ndarray:
    """(..., n, 4) line changes -> lateral offsets (..., n * 4) at 450 and 650 mm (the metric of the rigid fit)."""
    o, s = dL[..., :2], dL[..., 2:]
    return np.concatenate([o + d * s for d in _DEPTHS], axis=-1).reshape(dL.shape[:-2] + (-1,))


@njit(cache=True, nogil=True, error_model="numpy")
def _mode_covariance_kernel(P, var, mask, lines, cov_unit, dP, xi, out):
    m, K, n = dP.shape[0], P.shape[0], P.shape[1]
    dL = np.zeros((m, 4))
    dR = np.zeros((6, 4))
    dLc = np.empty((m, 4))
    tang = np.empty(3)
    for i in range(n):
        for axis in range(2):
            slope = lines[i, 2 + axis]
            slope = slope if math.isfinite(slope) else 0.0
            c00, c01 = cov_unit[i, axis, axis], cov_unit[i, axis, axis + 2]
            c10, c11 = cov_unit[i, axis + 2, axis], cov_unit[i, axis + 2, axis + 2]
            c00 = c00 if math.isfinite(c00) else 0.0
            c01 = c01 if math.isfinite(c01) else 0.0
            c10 = c10 if math.isfinite(c10) else 0.0
            c11 = c11 if math.isfinite(c11) else 0.0
            for j in range(m + 6):
                s0 = 0.0
                s1 = 0.0
                for k in range(K):
                    if not mask[k, i]:
                        continue
                    if j < m:
                        t_a, t_z = dP[j, k, i, axis], dP[j, k, i, 2]
                    else:  # the rigid motions: rotations about x, y, z, then translations
                        r = j - m
                        if r < 3:
                            tang[0], tang[1], tang[2] = 0.0, 0.0, 0.0
                            p0, p1, p2 = P[k, i, 0], P[k, i, 1], P[k, i, 2]
                            if r == 0:
                                tang[1], tang[2] = -p2, p1
                            elif r == 1:
                                tang[0], tang[2] = p2, -p0
                            else:
                                tang[0], tang[1] = -p1, p0
                        else:
                            tang[0], tang[1], tang[2] = 0.0, 0.0, 0.0
                            tang[r - 3] = 1.0
                        t_a, t_z = tang[axis], tang[2]
                    w = 1.0 / var[k, i, axis]
                    d = t_a - slope * t_z
                    s0 += w * d
                    s1 += w * P[k, i, 2] * d
                if j < m:
                    dL[j, axis] = c00 * s0 + c01 * s1
                    dL[j, axis + 2] = c10 * s0 + c11 * s1
                else:
                    dR[j - m, axis] = c00 * s0 + c01 * s1
                    dR[j - m, axis + 2] = c10 * s0 + c11 * s1
        for j in range(m):
            for q in range(4):
                rigid = 0.0
                for r in range(6):
                    rigid += xi[r, j] * dR[r, q]
                dLc[j, q] = dL[j, q] - rigid
        p = 0
        for a in range(4):
            for b in range(a, 4):
                s = 0.0
                for j in range(m):
                    s += dLc[j, a] * dLc[j, b]
                out[i, p] = s
                p += 1


def mode_covariance(P, var, mask, lines, cov_unit, dP, xi) -> np.ndarray:
    """(n, 10) packed covariances the modes add to n lines, their rigid part removed: the sum
    over modes j of ``(dL_j - xi_j . dR)(dL_j - xi_j . dR)^T``, with dL = :func:`line_changes`
    along dP (m, K, n, 3), dR along :func:`rigid_point_changes` and xi (6, m) the modes' rigid
    parts; P, var, mask, lines, cov_unit as :func:`line_changes`. One compiled loop per pixel."""
    out = np.empty((P.shape[1], 10))
    _mode_covariance_kernel(np.asarray(P, dtype=float), np.asarray(var, dtype=float), np.asarray(mask, dtype=bool),
                            np.asarray(lines, dtype=float), np.asarray(cov_unit, dtype=float), np.asarray(dP, dtype=float),
                            np.ascontiguousarray(xi, dtype=float), out)
    return out
