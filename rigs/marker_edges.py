"""Sub-pixel straight edges of printed markers, fitted as blurred steps, and the marker's own
measure of how much its black grows (printer dot gain plus the camera's response).

:func:`fit_edge` fits, by least squares over the pixels of a band across an edge, the model

    I(s) = dark + (bright - dark) * Phi((s - c(tau)) / sigma)

(s: distance across the edge, towards the bright side; c(tau) = c0 + c1 tau [+ c2 (tau^2 - m2)]:
the edge's offset along it; Phi the normal CDF) with the dark and bright levels and the blur
estimated locally. The pixels themselves are fitted (no interpolation), in a band symmetric about
the edge, so for any symmetric PSF the position is unbiased (a PSF that is not Gaussian only
changes the shape, which is even about the edge, and cannot move it), at any levels and noise.

A camera whose response is not linear (gamma) or a print whose ink spreads makes every
black-to-white edge move by the same amount into the white or the black: the marker's sides
alone cannot tell. Its bits can: a marker's inner black/white transitions (between bit cells of
equal nominal width) move with the black, the nominal grid through the outer corners does not.
:func:`edge_growth` measures that growth, with the same edge fit as the sides (so a response
bias of the fit itself is measured too, and removed with it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["EdgeFit", "fit_edge", "band_half_width", "edge_growth", "growth_summary", "growth_line"]

_SQRT2 = np.sqrt(2.0)
# The narrowest profile a camera can record: a perfectly sharp step integrated over a square
# pixel of full fill factor has, along any normal, the spread of the pixel's footprint projected
# on it, whose standard deviation is sqrt((nx^2 + ny^2) / 12) = 1/sqrt(12) px. A fitted blur
# below that is the fit chasing the sampling (too few pixels on the slope to hold the position).
_PIXEL_BLUR_PX = 1.0 / np.sqrt(12.0)


@dataclass(frozen=True)
class EdgeFit:
    """A fitted edge: ``origin + tau * along`` (tau in [0, 1] over the segment), offset
    ``c0 + c1 (tau - 0.5) + c2 ((tau - 0.5)^2 - m2)`` px along ``normal`` (dark -> bright).

    coef : (3,) c0, c1, c2 px; cov : (3, 3) their covariance px^2; dark, bright : levels (image
    units); sigma : blur px (of the erf model); n : pixels fitted; m2 : mean (tau - 0.5)^2 of them
    """

    origin: np.ndarray
    along: np.ndarray
    normal: np.ndarray
    coef: np.ndarray
    cov: np.ndarray
    dark: float
    bright: float
    sigma: float
    n: int
    m2: float

    def offset(self, tau) -> np.ndarray:
        tc = np.asarray(tau, float) - 0.5
        return self.coef[0] + self.coef[1] * tc + self.coef[2] * (tc * tc - self.m2)

    def points(self, tau) -> np.ndarray:
        """(K, 2) pixels on the fitted edge at ``tau`` (K,)."""
        tau = np.asarray(tau, float)
        return self.origin + tau[:, None] * self.along + self.offset(tau)[:, None] * self.normal

    def offset_sigma(self, tau: float) -> float:
        """1-sigma of the *straight-line* offset at ``tau`` (px): the line through the fitted edge's
        points over a symmetric range keeps c0 + m2' c2 + c1 (tau - 0.5)."""
        g = np.array([1.0, tau - 0.5, 0.0])
        return float(np.sqrt(max(g @ self.cov @ g, 0.0)))


def band_half_width(module_px: float) -> float:
    """Half width (px) of the band fitted across a marker edge: well inside one module (the bits
    and the border are one module wide) and no more than 4 px; the same for every edge of the
    marker, so every edge's fit has the same bias for a profile that is not symmetric."""
    return float(np.clip(0.42 * module_px, 1.2, 4.0))


def fit_edge(image: np.ndarray, a: np.ndarray, b: np.ndarray, bright_side: np.ndarray, half_width: float, *,
             tau_range=(0.0, 1.0), end_margin_px: float = 0.0, curvature: bool = False,
             iterations: int = 12) -> EdgeFit | None:
    """Fit the blurred step across the segment ``a`` -> ``b`` (pixels, pixel centres at integers).

    bright_side : a 2-vector pointing (roughly) to the bright side; the band holds the pixels
    within ``half_width`` of the segment's line, with tau in ``tau_range`` and at least
    ``end_margin_px`` from the segment's ends. Returns None when the band has too few pixels, too
    little contrast, or the fit does not converge within the band.
    """
    from scipy.special import erf

    a, b = np.asarray(a, float), np.asarray(b, float)
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return None
    along = b - a
    length = float(np.hypot(*along))
    if length < 1e-6:
        return None
    t = along / length
    normal = np.array([t[1], -t[0]])
    if normal @ np.asarray(bright_side, float) < 0:
        normal = -normal
    h, w = image.shape
    pad = half_width + 1.0
    lo = np.floor(np.minimum(a, b) - pad).astype(int)
    hi = np.ceil(np.maximum(a, b) + pad).astype(int)
    x0, y0 = max(lo[0], 0), max(lo[1], 0)
    x1, y1 = min(hi[0], w - 1), min(hi[1], h - 1)
    if x1 <= x0 or y1 <= y0:
        return None
    yy, xx = np.mgrid[y0:y1 + 1, x0:x1 + 1]
    d = np.column_stack([xx.ravel() - a[0], yy.ravel() - a[1]])
    s = d @ normal
    tau = (d @ t) / length
    t_lo = max(tau_range[0], end_margin_px / length)
    t_hi = min(tau_range[1], 1.0 - end_margin_px / length)
    sel = (np.abs(s) <= half_width) & (tau >= t_lo) & (tau <= t_hi)
    if sel.sum() < 12:
        return None
    s, tau = s[sel], tau[sel]
    v = image[yy.ravel()[sel], xx.ravel()[sel]].astype(float)
    if not (finite := np.isfinite(v)).all():  # pixels without a value (NaN where a model has no ray)
        s, tau, v = s[finite], tau[finite], v[finite]
        if len(v) < 12:
            return None
    tc = tau - 0.5
    m2 = float(np.mean(tc * tc))
    q = tc * tc - m2
    dark, bright = float(np.percentile(v, 10)), float(np.percentile(v, 90))
    if bright - dark < 1e-3 * max(abs(bright), 1.0):
        return None
    p = np.array([0.0, 0.0, 0.0, dark, bright, 0.8])  # c0, c1, c2, dark, bright, sigma
    cols = [0, 1, 2, 3, 4, 5] if curvature else [0, 1, 3, 4, 5]
    lam = 1e-3
    cost = None
    for _ in range(iterations):
        c = p[0] + p[1] * tc + p[2] * q
        z = (s - c) / p[5]
        Phi = 0.5 * (1 + erf(z / _SQRT2))
        phi = np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)
        r = v - (p[3] + (p[4] - p[3]) * Phi)
        cost_now = float(r @ r)
        if cost is not None and cost_now > cost:  # the last step made it worse: undo, damp more
            p = p_old
            lam *= 10
            c = p[0] + p[1] * tc + p[2] * q
            z = (s - c) / p[5]
            Phi = 0.5 * (1 + erf(z / _SQRT2))
            phi = np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)
            r = v - (p[3] + (p[4] - p[3]) * Phi)
        else:
            cost = cost_now
            lam = max(lam / 10, 1e-6)
        dc = -(p[4] - p[3]) * phi / p[5]
        J = np.column_stack([dc, dc * tc, dc * q, 1 - Phi, Phi, dc * z])[:, cols]
        JtJ = J.T @ J
        step = np.linalg.solve(JtJ + lam * np.diag(np.diag(JtJ) + 1e-12), J.T @ r)
        p_old = p.copy()
        p[cols] += step
        p[5] = float(np.clip(p[5], _PIXEL_BLUR_PX, 2.0 * half_width))
        if abs(step[0]) < 1e-5 and abs(step[-1]) < 1e-5:
            break
    c = p[0] + p[1] * tc + p[2] * q
    z = (s - c) / p[5]
    Phi = 0.5 * (1 + erf(z / _SQRT2))
    phi = np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)
    r = v - (p[3] + (p[4] - p[3]) * Phi)
    if not (p[4] - p[3] > 0.05 * max(abs(p[4]), 1e-6)) or abs(p[0]) > half_width or not np.isfinite(p).all():
        return None
    dc = -(p[4] - p[3]) * phi / p[5]
    if p[5] <= _PIXEL_BLUR_PX * (1 + 1e-9):  # the blur at its bound is held there, not estimated
        cols = cols[:-1]
    J = np.column_stack([dc, dc * tc, dc * q, 1 - Phi, Phi, dc * z])[:, cols]
    dof = max(len(v) - len(cols), 1)
    try:
        C = np.linalg.inv(J.T @ J) * float(r @ r) / dof
    except np.linalg.LinAlgError:
        return None
    cov = np.zeros((3, 3))
    k = 3 if curvature else 2
    cov[:k, :k] = C[:k, :k]
    return EdgeFit(a, along, normal, p[:3].copy(), cov, float(p[3]), float(p[4]), float(p[5]), int(len(v)), m2)


def _transitions(bits: np.ndarray):
    """Inner black/white transitions of a marker's cells ``bits`` (n, n) bool (True = black):
    [(axis, line, start, stop, black_low)]: on grid line ``u = line`` (axis 0) or ``v = line``
    (axis 1), cells ``start`` .. ``stop`` - 1 along it, black on the side of lower u (v) or not."""
    n = bits.shape[0]
    out = []
    for axis in (0, 1):
        cells = bits if axis == 0 else bits.T  # cells[j, i]: row j (along the line), column i (across)
        for i in range(1, n):
            low, high = cells[:, i - 1], cells[:, i]
            diff = low != high
            j = 0
            while j < n:
                if not diff[j]:
                    j += 1
                    continue
                j1 = j
                while j1 + 1 < n and diff[j1 + 1] and low[j1 + 1] == low[j]:
                    j1 += 1
                out.append((axis, i, j, j1 + 1, bool(low[j])))
                j = j1 + 1
    return out


def edge_growth(image: np.ndarray, to_image, bits: np.ndarray, module_px: float) -> tuple[float, float] | None:
    """(growth px, 1-sigma px) of the black of one marker, from its inner transitions.

    to_image : maps (K, 2) marker-grid coordinates (u, v in cells, 0..n from the top-left
        corner; the outer corners are where the outer sides were fitted) to (K, 2) image pixels
    bits : (n, n) bool cells, True = black (border included)
    module_px : one cell in the image, pixels

    A transition with black on its low side at grid line u, whose edge the fit finds ``o`` px
    towards the white from the nominal grid line, measures ``o = g (1 + p - 2 p u / n)`` with
    ``p = +1`` (black low) or ``-1``: the black grows by ``g`` into the white, and the grid
    through the outer corners (themselves grown by ``g``) is stretched by ``2 g / n`` per cell.
    Returns None when fewer than three transitions could be fitted.
    """
    n = bits.shape[0]
    hw = band_half_width(module_px)
    margin = min(0.3 * module_px, 3.0)
    rows, obs, weights = [], [], []
    for axis, line, j0, j1, black_low in _transitions(bits):
        if axis == 0:
            ends = np.array([[line, j0], [line, j1]], float)
            into_white = np.array([1.0, 0.0]) if black_low else np.array([-1.0, 0.0])
        else:
            ends = np.array([[j0, line], [j1, line]], float)
            into_white = np.array([0.0, 1.0]) if black_low else np.array([0.0, -1.0])
        mid = ends.mean(axis=0)
        A, B, M, W = to_image(np.vstack([ends, mid, mid + 0.5 * into_white]))
        fit = fit_edge(image, A, B, W - M, hw, end_margin_px=margin)
        if fit is None:
            continue
        # the fitted edge's offset at the middle, from the nominal line through its (curved) midpoint
        o = float(fit.offset(0.5) - (M - A - 0.5 * (B - A)) @ fit.normal)
        pol = 1.0 if black_low else -1.0
        coef = 1.0 + pol - 2.0 * pol * line / n
        var = float(fit.cov[0, 0])
        if not (var > 0 and np.isfinite(o)):
            continue
        rows.append(coef)
        obs.append(o)
        weights.append(1.0 / var)
    if len(rows) < 3:
        return None
    a, o, wt = np.array(rows), np.array(obs), np.array(weights)
    # robust: drop transitions more than 4 sigma off a first estimate (a mis-fitted bit)
    for _ in range(2):
        g = float(np.sum(wt * a * o) / np.sum(wt * a * a))
        res = (o - g * a) * np.sqrt(wt)
        scale = max(1.4826 * float(np.median(np.abs(res))), 1.0)
        keep = np.abs(res) < 4 * scale
        if keep.sum() < 3:
            break
        a, o, wt = a[keep], o[keep], wt[keep]
    g = float(np.sum(wt * a * o) / np.sum(wt * a * a))
    chi2 = float(np.sum(wt * (o - g * a) ** 2)) / max(len(a) - 1, 1)
    sigma = float(np.sqrt(max(chi2, 1.0) / np.sum(wt * a * a)))
    return g, sigma


def growth_summary(detections) -> dict | None:
    """``{"median_mm", "min_mm", "max_mm", "images"}`` of the edge growth measured in the given
    detections (``TargetDetection.edge_growth_mm``; ArUco grids), None when none measured it:
    the print's dot gain plus the camera response's pull on an edge, already corrected in the
    corners; a growth far from 0 says the print (or the camera's gamma) needs it."""
    g = np.array([d.edge_growth_mm for d in detections if np.isfinite(getattr(d, "edge_growth_mm", np.nan))])
    if not len(g):
        return None
    return {"median_mm": float(np.median(g)), "min_mm": float(g.min()), "max_mm": float(g.max()), "images": int(len(g))}


def growth_line(summary: dict | None) -> str | None:
    """One line for a command's output about :func:`growth_summary`."""
    if summary is None:
        return None
    return (f"  marker edge growth (dot gain + camera response), corrected in the corners: median "
            f"{1000 * summary['median_mm']:+.1f} um ({1000 * summary['min_mm']:+.1f} to {1000 * summary['max_mm']:+.1f}) "
            f"over {summary['images']} images")
