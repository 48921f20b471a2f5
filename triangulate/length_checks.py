"""Every distance a target defines: all pairs of a shot's triangulated corners against their nominal
distance on the board (up to the board's diagonal), and the straight-line fit of the length error
against the nominal length.

A scale error - a wrong marker size in the target file, a print scaled by the printer, a rig whose
scale is off - makes the error grow with the length: it is the fit's slope ``b`` in
``error = a + b * length`` (``b = -0.003``: the lengths come out 0.3 % short). The pairs share
their corners, so their errors are far from independent; the slope's standard error is the
propagation of every corner's (3, 3) covariance through the least-squares fit (exact for the
linearised lengths), multiplied by the Birge ratio of the board's shape fit when that is above 1
(the corners scatter more than their covariance says: the standard error grows with it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PairLengths", "ScaleFit", "all_pairs", "fit_scale", "binned_errors"]

SIGNIFICANT_SIGMA = 3.0  # a slope beyond this many standard errors is a scale error


@dataclass(frozen=True)
class PairLengths:
    """All pairs of triangulated corners of each shot.

    shot (P,) str; rows (P, 2) int rows of the points of the result; length_mm (P,) measured,
    nominal_mm (P,) on the board; direction (P, 3) unit vector from the first point to the second
    """

    shot: np.ndarray
    rows: np.ndarray
    length_mm: np.ndarray
    nominal_mm: np.ndarray
    direction: np.ndarray

    @property
    def error_mm(self) -> np.ndarray:
        """(P,) measured minus nominal, mm."""
        return self.length_mm - self.nominal_mm

    def __len__(self) -> int:
        return len(self.length_mm)


def all_pairs(shot, xyz, nominal_xyz) -> PairLengths:
    """Every pair of points of the same shot.

    shot : (N,) shot of every triangulated point; xyz : (N, 3) mm, triangulated;
    nominal_xyz : (N, 3) mm, the same corners on the board (target frame)
    """
    shot = np.asarray(shot)
    xyz = np.asarray(xyz, dtype=float).reshape(-1, 3)
    nom = np.asarray(nominal_xyz, dtype=float).reshape(-1, 3)
    s_out, rows = [], []
    for s in sorted(set(shot.tolist())):
        idx = np.flatnonzero(shot == s)
        i, j = np.triu_indices(len(idx), 1)
        rows.append(np.column_stack([idx[i], idx[j]]))
        s_out.append(np.full(len(i), s, dtype=object))
    rows = np.concatenate(rows) if rows else np.zeros((0, 2), int)
    d = xyz[rows[:, 1]] - xyz[rows[:, 0]]
    length = np.linalg.norm(d, axis=1)
    nominal = np.linalg.norm(nom[rows[:, 1]] - nom[rows[:, 0]], axis=1)
    u = d / np.where(length > 0, length, 1.0)[:, None]
    return PairLengths(np.concatenate(s_out).astype(str) if s_out else np.zeros(0, str), rows, length, nominal, u)


@dataclass(frozen=True)
class ScaleFit:
    """``error = intercept + slope * nominal length`` over all pairs.

    intercept_mm, intercept_sigma_mm : a and its standard error, mm
    slope, slope_sigma : b and its standard error (dimensionless: -0.003 = lengths 0.3 % short)
    birge : the factor the propagated standard errors were multiplied by (>= 1)
    pairs : pairs fitted; max_length_mm : the longest nominal length
    """

    intercept_mm: float
    intercept_sigma_mm: float
    slope: float
    slope_sigma: float
    birge: float
    pairs: int
    max_length_mm: float

    @property
    def n_sigma(self) -> float:
        return abs(self.slope) / self.slope_sigma if self.slope_sigma > 0 else float("inf")

    @property
    def significant(self) -> bool:
        """The slope is a scale error: beyond :data:`SIGNIFICANT_SIGMA` standard errors."""
        return bool(self.n_sigma > SIGNIFICANT_SIGMA)

    def text(self) -> str:
        """``scale error -2987 +- 61 ppm (-2.99 per mille, 49 sigma)``."""
        return (f"scale error {self.slope * 1e6:+.0f} +- {self.slope_sigma * 1e6:.0f} ppm ({self.slope * 1e3:+.2f} per "
                f"mille, {self.n_sigma:.1f} sigma{', significant' if self.significant else ''})")

    def summary(self) -> dict:
        r = lambda v: round(float(v), 9)  # noqa: E731
        return {"model": "error_mm = intercept_mm + slope * nominal_mm", "intercept_mm": r(self.intercept_mm),
                "intercept_sigma_mm": r(self.intercept_sigma_mm), "slope_ppm": r(self.slope * 1e6),
                "slope_sigma_ppm": r(self.slope_sigma * 1e6), "slope_per_mille": r(self.slope * 1e3),
                "slope_sigma_per_mille": r(self.slope_sigma * 1e3), "n_sigma": r(self.n_sigma),
                "significant": self.significant, "significant_above_sigma": SIGNIFICANT_SIGMA,
                "birge_ratio": r(self.birge), "pairs": self.pairs, "max_length_mm": r(self.max_length_mm)}


def fit_scale(pairs: PairLengths, covariance_mm2, birge: float = 1.0) -> ScaleFit:
    """Least-squares line through the pairs' length errors against their nominal lengths.

    pairs : :func:`all_pairs`; covariance_mm2 : (N, 3, 3) mm^2 of the points ``pairs.rows`` index
    birge : the shape fit's normalised RMS; standard errors are multiplied by ``max(1, birge)``
    """
    if len(pairs) < 3:
        raise ValueError(f"a scale fit needs >= 3 pairs of corners, got {len(pairs)}")
    L = pairs.nominal_mm
    A = np.column_stack([np.ones_like(L), L])
    AtA_inv = np.linalg.inv(A.T @ A)
    beta = AtA_inv @ (A.T @ pairs.error_mm)
    # the errors are e = U delta (delta the stacked point errors): G = A^T U, one (2, 3) block per point
    C = np.asarray(covariance_mm2, dtype=float)
    G = np.zeros((len(C), 2, 3))
    contrib = A[:, :, None] * pairs.direction[:, None, :]          # (P, 2, 3)
    np.add.at(G, pairs.rows[:, 1], contrib)
    np.add.at(G, pairs.rows[:, 0], -contrib)
    used = np.isfinite(C).all(axis=(1, 2))
    middle = np.einsum("nai,nij,nbj->ab", G[used], C[used], G[used])
    cov = AtA_inv @ middle @ AtA_inv
    factor = max(1.0, float(birge))
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0)) * factor
    return ScaleFit(float(beta[0]), float(sig[0]), float(beta[1]), float(sig[1]), factor, len(pairs), float(L.max()))


def binned_errors(pairs: PairLengths, n_bins: int = 12) -> dict:
    """Length error by nominal length: ``{"length_mm", "mean_mm", "std_mm", "pairs"}`` per bin
    (bin centres, mm), for the report and its plot."""
    L, e = pairs.nominal_mm, pairs.error_mm
    edges = np.linspace(0.0, float(L.max()) * (1 + 1e-9), n_bins + 1)
    k = np.clip(np.digitize(L, edges) - 1, 0, n_bins - 1)
    out = {"length_mm": [], "mean_mm": [], "std_mm": [], "pairs": []}
    for b in range(n_bins):
        sel = k == b
        if sel.sum() < 2:
            continue
        out["length_mm"].append(round(float(0.5 * (edges[b] + edges[b + 1])), 6))
        out["mean_mm"].append(round(float(e[sel].mean()), 6))
        out["std_mm"].append(round(float(e[sel].std(ddof=1)), 6))
        out["pairs"].append(int(sel.sum()))
    return out
