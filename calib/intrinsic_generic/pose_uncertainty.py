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

import numpy as np

__all__ = ["Modes", "line_changes", "rigid_point_changes"]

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
        out = []
        if self.U is not None:
            dP = self.sol.point_changes(S, np.asarray(directions) @ self.rotation, self.U)
            out.append(dP @ self.rotation.T)
        for e in self.extra:
            out.append(np.broadcast_to((e @ self.rotation.T)[None, :, None, :], (1, K, n, 3)))
        return np.concatenate(out) if out else np.zeros((0, K, n, 3))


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
