"""The camera's response (the curve from linear light to the image's grey levels), estimated from
the marker edges of one image, and the image brought back to linear light with it.

A print's edge is a step in *linear* light; the lens blurs it there, and only then does the camera
encode it. With a response that is not linear (a gamma), the recorded profile is no longer
antisymmetric about the edge, so a blurred-step fit of the encoded pixels (or any threshold)
moves every edge towards the dark: markers are seen smaller (-0.4 px at gamma 2.2). The shift
depends on each edge's blur and levels, so no common correction removes it exactly.

What a symmetric PSF (of any shape: Gaussian, defocus disk, a blur applied on the pixel grid)
cannot do is make the linear profile asymmetric: across an edge at ``c``, in linear light,
``L(c + u) - m = -(L(c - u) - m)``. :func:`estimate_response` finds the one exponent ``g``
(``encoded = linear^(1 / g)``, 1 for a linear camera) that makes every given edge antisymmetric:
each edge's pixels (the band of its side fit, :class:`rigs.marker_edges.EdgeFit`), linearised
with a trial ``g``, are fitted by ``m + O(s - c(tau))`` with ``O`` *any* odd profile (piecewise
linear, knots every 0.5 px), ``m`` and the offset ``c0`` per edge; the total residual (each pixel
weighted back to grey levels) is minimised over ``g`` for all edges jointly. The PSF's shape goes
into ``O``; only the response can leave an even part. The response is common to the image, so all
edges share it. With the levels of one print under one light the edges see the response over one
range of grey levels, which one exponent describes there (a black offset is not separable from it
and is not estimated).

:func:`linearise` maps the image through the inverse: ``L = 255 (I / 255)^g``. Fitted there,
an edge is a blurred step again, at its true place.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Response", "estimate_response", "linearise"]

_LOG_GAMMA_RANGE = (np.log(0.25), np.log(4.0))
_KNOT_PX = 0.5  # knot spacing of the odd profile
_KNOTS = 8  # knots 0.5 .. 4 px (the widest band's half width); beyond them the profile is flat
_MAX_EDGES = 32  # edges used (spread over the given ones): the response is common, a few dozen edges fix it


@dataclass(frozen=True)
class Response:
    """A camera response ``encoded = linear^(1 / gamma)`` (grey levels 0..255), estimated from
    ``edges`` marker edges; ``gamma_sigma``: 1-sigma of gamma (NaN when not estimated)."""

    gamma: float = 1.0
    gamma_sigma: float = float("nan")
    edges: int = 0


def linearise(image: np.ndarray, gamma: float) -> np.ndarray:
    """The (H, W) grey image (0..255, any dtype) in linear light of ``gamma``:
    ``255 (max(I, 0) / 255)^gamma``, float32. ``gamma`` = 1 returns the image as float32."""
    image = np.asarray(image)
    if gamma == 1.0:
        return image.astype(np.float32)
    if image.dtype == np.uint8:
        lut = (255.0 * (np.arange(256) / 255.0) ** gamma).astype(np.float32)
        return lut[image]
    return (255.0 * (np.clip(image.astype(np.float64), 0, None) / 255.0) ** gamma).astype(np.float32)


@dataclass(frozen=True)
class _Edges:
    """The samples of all edges, concatenated: s (px across, from the side's line), the offset's
    tilt and bow ``c(tau) - c0`` (N,) (from the side fit), values 0..1 (N,), each edge's first
    sample and count (K,)."""

    s: np.ndarray
    bow: np.ndarray
    v: np.ndarray
    starts: np.ndarray
    counts: np.ndarray

    @property
    def edge(self) -> np.ndarray:
        return np.repeat(np.arange(len(self.counts)), self.counts)


def estimate_response(fits, *, min_edges: int = 8, tol: float = 0.01) -> Response:
    """The image's :class:`Response` from side fits of its *recorded* pixels (``EdgeFit`` with
    their ``samples``), all edges with one gamma (module docstring); ``tol``: on log gamma.
    Edges fitted far worse than the others (a neighbour or a reflection in the band) are left
    out. Returns the linear response when fewer than ``min_edges`` edges are usable."""
    fits = [f for f in fits if f is not None and f.samples is not None and f.bright - f.dark > 10.0]
    if len(fits) > _MAX_EDGES:
        fits = [fits[i] for i in np.linspace(0, len(fits) - 1, _MAX_EDGES).round().astype(int)]
    if len(fits) < min_edges:
        return Response(1.0, float("nan"), len(fits))
    # the pixels within 3 px of each edge (beyond it the plateaus only repeat the levels)
    near = [np.abs(f.samples[0] - f.offset(f.samples[1] + 0.5)) <= 3.0 for f in fits]
    counts = np.array([int(k.sum()) for k in near])
    bow = np.concatenate([(f.coef[1] * f.samples[1] + f.coef[2] * (f.samples[1] ** 2 - f.m2))[k] for f, k in zip(fits, near)])
    edges = _Edges(np.concatenate([f.samples[0][k] for f, k in zip(fits, near)]), bow,
                   np.clip(np.concatenate([f.samples[2][k] for f, k in zip(fits, near)]) / 255.0, 0.5 / 255.0, None),
                   np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    c0 = np.array([f.coef[0] for f in fits])
    keep = np.ones(len(fits), bool)
    memo = {}

    def profile(lg):
        """Total cost at log gamma ``lg`` (each edge's c0 refined, warm from the nearest gamma tried)."""
        key = round(lg, 9)
        if key not in memo:
            near = min(memo, key=lambda k: abs(k - lg)) if memo else None
            start = c0 if near is None else memo[near][1]
            cost, c = _fit_edges(edges, np.exp(lg), start)
            memo[key] = (cost, c)
        return float(memo[key][0][keep].sum())

    grid = np.log([0.35, 0.6, 1.0, 1.6, 2.6])
    costs = [profile(lg) for lg in grid]
    k = int(np.argmin(costs))
    per_edge = memo[round(grid[k], 9)][0] / counts
    keep = per_edge <= 16.0 * float(np.median(per_edge))  # an RMS beyond 4x the typical edge's
    if keep.sum() < min_edges:
        return Response(1.0, float("nan"), int(keep.sum()))
    costs = [profile(lg) for lg in grid]
    k = int(np.argmin(costs))
    lo = grid[max(k - 1, 0)] if k > 0 else _LOG_GAMMA_RANGE[0]
    hi = grid[min(k + 1, len(grid) - 1)] if k < len(grid) - 1 else _LOG_GAMMA_RANGE[1]
    lg = _golden(profile, lo, hi, tol)
    # the curvature of the cost at its minimum -> the 1-sigma of log gamma
    h = 0.02
    f0, fp, fm = profile(lg), profile(lg + h), profile(lg - h)
    curv = (fp + fm - 2 * f0) / (h * h)
    dof = max(int(counts[keep].sum()) - (_KNOTS + 2) * int(keep.sum()) - 1, 1)
    sigma_lg = np.sqrt(2.0 * f0 / dof / curv) if curv > 0 else np.nan
    g = float(np.exp(lg))
    return Response(g, float(g * sigma_lg), int(keep.sum()))


def _golden(f, lo: float, hi: float, tol: float) -> float:
    """The minimum of ``f`` on [lo, hi] by golden-section search to ``tol``."""
    r = (np.sqrt(5.0) - 1) / 2
    a, b = lo, hi
    x1, x2 = b - r * (b - a), a + r * (b - a)
    f1, f2 = f(x1), f(x2)
    while b - a > tol:
        if f1 <= f2:
            b, x2, f2 = x2, x1, f1
            x1 = b - r * (b - a)
            f1 = f(x1)
        else:
            a, x1, f1 = x1, x2, f2
            x2 = a + r * (b - a)
            f2 = f(x2)
    return 0.5 * (a + b)


def _design(u: np.ndarray):
    """The sparse rows of ``m + O(u)`` (O odd, piecewise linear through its values at the knots,
    flat beyond the last): columns (N, 3) and values (N, 3) (column 0: m; column j: O at knot j),
    and of the slope ``O'(|u|)``: columns (N, 2), values (N, 2)."""
    a = np.abs(u) / _KNOT_PX
    sign = np.sign(u)
    j = np.minimum(np.floor(a).astype(int), _KNOTS)
    frac = np.where(j < _KNOTS, a - j, 0.0)
    inner, nxt = j >= 1, j < _KNOTS
    cols = np.column_stack([np.zeros_like(j), np.where(inner, j, 0), np.where(nxt, j + 1, 0)])
    vals = np.column_stack([np.ones_like(u), np.where(inner, sign * (1 - frac), 0.0), np.where(nxt, sign * frac, 0.0)])
    dcols = cols[:, 1:]
    dvals = np.column_stack([np.where(inner & nxt, -1.0, 0.0), np.where(nxt, 1.0, 0.0)]) / _KNOT_PX
    return cols, vals, dcols, dvals


def _fit_edges(edges: _Edges, gamma: float, c0: np.ndarray, iterations: int = 3):
    """(cost (K,), c0 (K,)): every edge fitted, in the light linearised with ``gamma``, by an odd
    profile about its offset ``c0`` (refined by Gauss-Newton, the profile's values eliminated);
    the residuals are weighted back to recorded levels (divided by the linearisation's slope)."""
    y = edges.v ** gamma
    w2 = (gamma * edges.v ** (gamma - 1.0)) ** -2.0  # (d recorded / d linear)^2
    edge, starts = edges.edge, edges.starts
    K, P = len(edges.counts), 1 + _KNOTS
    ridge = 1e-9 * np.eye(P)
    ridge[0, 0] = 0.0

    def gram(cols, vals):
        """Per edge X^T W X (K, P, P) of the sparse rows."""
        idx = (edge[:, None, None] * P + cols[:, :, None]) * P + cols[:, None, :]
        wv = w2[:, None, None] * vals[:, :, None] * vals[:, None, :]
        return np.bincount(idx.ravel(), wv.ravel(), K * P * P).reshape(K, P, P)

    def xt(cols, vals, z):
        """Per edge X^T W z (K, P)."""
        return np.bincount((edge[:, None] * P + cols).ravel(), (w2 * z)[:, None].repeat(3, 1).ravel() * vals.ravel(),
                           K * P).reshape(K, P)

    def solve(c0):
        cols, vals, dcols, dvals = _design(edges.s - edges.bow - c0[edge])
        A = gram(cols, vals)
        A += np.einsum("kii->k", A)[:, None, None] * ridge
        beta = np.linalg.solve(A, xt(cols, vals, y)[..., None])[..., 0]
        r = y - np.sum(vals * beta[edge[:, None], cols], axis=1)
        return np.add.reduceat(w2 * r * r, starts), (cols, vals, dcols, dvals, A, beta, r)

    c0 = c0.copy()
    cost, state = solve(c0)
    for _ in range(iterations):
        # Gauss-Newton on c0: d model / d c0 = -O'(|u|), projected off the linear columns
        cols, vals, dcols, dvals, A, beta, r = state
        jc = -np.sum(dvals * beta[edge[:, None], dcols], axis=1)
        b_xc = xt(cols, vals, jc)
        a_cc = np.add.reduceat(w2 * jc * jc, starts) - np.sum(b_xc * np.linalg.solve(A, b_xc[..., None])[..., 0], axis=1)
        step = np.clip(np.add.reduceat(w2 * jc * r, starts) / np.maximum(a_cc, 1e-18), -0.3, 0.3)
        if np.all(np.abs(step) < 1e-4):
            break
        trial_cost, trial = solve(c0 + step)
        better = trial_cost <= cost
        c0 = np.where(better, c0 + step, c0)
        if better.all():
            cost, state = trial_cost, trial
        else:
            cost, state = solve(c0)
    return cost, c0
