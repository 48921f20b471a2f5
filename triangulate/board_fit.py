"""The triangulated board against its nominal shape: per shot, the rigid (6 dof) and the similarity
(7 dof: plus one scale) transform of the board's nominal corners that best fits the triangulated
ones under their (3, 3) covariances, and the chi-square of what is left.

With covariances that are right, ``chi2`` is about its degrees of freedom ``sum(3 N_shot - 6)``
and the normalised RMS ``sqrt(chi2 / dof)`` about 1. A scale error inflates the rigid fit but not
the similarity fit; a board that is not the declared one, corners that do not correspond or
camera models that do not belong to the rig inflate both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs.ray_alignment import rigid_fit
from rigs.transforms import rotvec_to_matrix

__all__ = ["ShapeFit", "board_shape_fit"]


@dataclass(frozen=True)
class ShapeFit:
    """chi2 / dof of the rigid and the similarity fits over every shot; per shot the similarity
    fit's scale (``scale`` {shot: s}, 1 = the nominal size) and the points' residuals (P, 3) mm."""

    chi2: float
    dof: int
    chi2_similarity: float
    dof_similarity: int
    scale: dict
    residual_mm: np.ndarray

    @property
    def normalized_rms(self) -> float:
        return float(np.sqrt(self.chi2 / self.dof)) if self.dof > 0 else float("nan")

    @property
    def normalized_rms_similarity(self) -> float:
        return float(np.sqrt(self.chi2_similarity / self.dof_similarity)) if self.dof_similarity > 0 else float("nan")

    def summary(self) -> dict:
        r = lambda v: round(float(v), 6)  # noqa: E731
        return {"chi2": r(self.chi2), "dof": self.dof, "normalized_rms": r(self.normalized_rms),
                "similarity": {"chi2": r(self.chi2_similarity), "dof": self.dof_similarity,
                               "normalized_rms": r(self.normalized_rms_similarity)},
                "scale_ppm": {s: r((v - 1.0) * 1e6) for s, v in self.scale.items()},
                "residual_rms_mm": r(np.sqrt(np.mean(np.sum(self.residual_mm ** 2, axis=1))))
                if len(self.residual_mm) else None}


def _cross(v):
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1), np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], axis=1)


def _fit(X, Y, W, scale: bool, iterations: int = 4):
    """``Y ~ s R X + t`` minimising sum r^T W r (W (N, 3, 3)); returns (chi2, s, residuals)."""
    T = rigid_fit(X, Y, np.trace(W, axis1=1, axis2=2))
    R, t, s = T[:3, :3], T[:3, 3], 1.0
    for _ in range(iterations):
        p = s * X @ R.T
        r = Y - p - t
        J = np.concatenate([-_cross(p), np.broadcast_to(np.eye(3), (len(X), 3, 3))] + ([p[:, :, None]] if scale else []),
                           axis=2)  # (N, 3, 6 or 7): small rotation, translation, log scale
        H = np.einsum("nia,nij,njb->ab", J, W, J)
        g = np.einsum("nia,nij,nj->a", J, W, r)
        step = np.linalg.solve(H, g)
        R = rotvec_to_matrix(step[:3]) @ R
        t = t + step[3:6]
        if scale:
            s *= float(np.exp(step[6]))
    r = Y - s * X @ R.T - t
    return float(np.einsum("ni,nij,nj->", r, W, r)), s, r


def board_shape_fit(shot, xyz, nominal_xyz, covariance_mm2) -> ShapeFit:
    """Fit every shot's nominal corners to its triangulated ones (module docstring).

    shot : (N,) shot of every point; xyz : (N, 3) mm triangulated; nominal_xyz : (N, 3) mm,
    target frame; covariance_mm2 : (N, 3, 3) mm^2 (rows that are not finite are left out).
    Shots with fewer than 4 points are left out.
    """
    shot = np.asarray(shot)
    xyz = np.asarray(xyz, dtype=float)
    nom = np.asarray(nominal_xyz, dtype=float)
    C = np.asarray(covariance_mm2, dtype=float)
    ok = np.isfinite(C).all(axis=(1, 2)) & np.isfinite(xyz).all(axis=1)
    chi2 = chi2_s = 0.0
    dof = dof_s = 0
    scales = {}
    residual = np.full(xyz.shape, np.nan)
    for s in sorted(set(shot.tolist())):
        sel = np.flatnonzero((shot == s) & ok)
        if len(sel) < 4:
            continue
        W = np.linalg.inv(C[sel])
        c, _, r = _fit(nom[sel], xyz[sel], W, scale=False)
        cs, k, _ = _fit(nom[sel], xyz[sel], W, scale=True)
        chi2 += c
        chi2_s += cs
        dof += 3 * len(sel) - 6
        dof_s += 3 * len(sel) - 7
        scales[s] = k
        residual[sel] = r
    return ShapeFit(chi2, dof, chi2_s, dof_s, scales, residual[np.isfinite(residual).all(axis=1)])
