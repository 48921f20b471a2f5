"""Temporal phase unwrapping over several fringe frequencies of one axis.

Frequency f (``periods[f]`` periods over ``length`` screen pixels, fringe width
``lam_f = length / periods[f]``) measures the coordinate ``u`` modulo ``lam_f``:
``x_f(n) = (phi_f / 2 pi + n) lam_f`` with noise ``sigma_f lam_f / (2 pi)``. Both methods go
from the coarsest frequency to the finest and fuse the chosen ``x_f`` with inverse-variance weights.

* ``hierarchical``: at each level the fringe order is the one nearest to the previous level's
  coordinate (the classical method); its posterior is the product of the per-level
  probabilities of that choice against its two neighbours.
* ``probabilistic``: a beam search for the chain of fringe orders maximising the joint likelihood
  of all phases (each level scored by its Gaussian predictive density given the fused estimate of
  the coarser ones), with a uniform prior over the screen extent. Every coarse candidate inside
  the extent is followed, the few best chains are kept, and the likelihood of every chain dropped
  on the way is added to the normaliser, so the reported posterior of the winner is a lower bound.

The screen extent matters at the borders: a pixel just inside the first column has a coarse
phase near 0 that noise may wrap to 2 pi; with integer period counts the fringes of all
frequencies repeat after ``length``, so only the extent prior (probabilistic) or folding the
result back into the extent (hierarchical) places such a pixel correctly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import log_ndtr

__all__ = ["UnwrapResult", "unwrap", "METHODS"]

METHODS = ("probabilistic", "hierarchical")
TWO_PI = 2 * np.pi
BEAM = 3


@dataclass(frozen=True)
class UnwrapResult:
    """Per-pixel result of :func:`unwrap` (n pixels).

    coordinate : (n,) float64, fused coordinate u, screen pixels (same origin as the phases)
    sigma : (n,) float64, its standard deviation, screen pixels
    posterior : (n,) float64, probability of the chosen fringe orders
    chi2 : (n,) float64, sum over frequencies of ((x_f - u) / sigma_xf)^2 (F - 1 dof)
    """

    coordinate: np.ndarray
    sigma: np.ndarray
    posterior: np.ndarray
    chi2: np.ndarray


def _log_window(u, sd, lo, hi):
    """log P(lo <= U <= hi) for U ~ N(u, sd): the uniform extent prior integrated over the estimate.

    The extent is many sigma wide, so only the nearer edge counts; it is evaluated only within
    8 sigma of an edge (elsewhere the log-probability is below 1e-15).
    """
    z = np.minimum(hi - u, u - lo) / sd
    out = np.zeros_like(z)
    near = z < 8
    out[near] = log_ndtr(z[near])
    return out


def unwrap(phases, sigmas, periods, length: float, extent: tuple[float, float], method: str = "probabilistic") -> UnwrapResult:
    """Unwrap one axis.

    Parameters
    ----------
    phases : (F, n) float, wrapped phases ``2 pi periods[f] u / length`` mod 2 pi, radians
    sigmas : (F, n) float, phase standard deviations, radians (> 0)
    periods : (F,) float, period counts, any order
    length : screen pixels over which the periods are counted
    extent : (lo, hi), range of u on the screen, screen pixels
    method : "probabilistic" or "hierarchical"
    """
    if method not in METHODS:
        raise ValueError(f"unwrapping method must be one of {METHODS}, got {method!r}")
    periods = np.asarray(periods, dtype=np.float64)
    order = np.argsort(periods)
    periods = periods[order]
    phi = np.mod(np.asarray(phases, dtype=np.float64)[order], TWO_PI)
    lam = length / periods
    sx = np.asarray(sigmas, dtype=np.float64)[order] * (lam / TWO_PI)[:, None]
    w = 1.0 / (sx * sx)
    lo, hi = extent
    if method == "hierarchical":
        return _hierarchical(phi, sx, w, lam, periods, length, lo, hi)
    return _probabilistic(phi, sx, w, lam, lo, hi)


def _probabilistic(phi, sx, w, lam, lo, hi) -> UnwrapResult:
    """Greedy chain first; the beam search only where the greedy choice is not clear-cut."""
    u, sd, posterior, chi2, clear = _greedy(phi, sx, w, lam, lo, hi)
    hard = np.flatnonzero(~clear)
    if hard.size:
        r = _beam(phi[:, hard], sx[:, hard], w[:, hard], lam, lo, hi)
        u[hard], sd[hard], posterior[hard], chi2[hard] = r.coordinate, r.sigma, r.posterior, r.chi2
    return UnwrapResult(u, sd, posterior, chi2)


def _greedy(phi, sx, w, lam, lo, hi):
    """Nearest fringe orders to the fused estimate, level by level; ``clear`` where that is surely the MAP.

    Clear: one coarsest-frequency candidate within 5 sigma of the extent, and every runner-up order
    at least ~14 log-likelihood units (posterior > 1 - 1e-6) behind.
    """
    margin = 5 * sx[0] + 0.5
    base = phi[0] / TWO_PI * lam[0]
    n0 = np.ceil((lo - margin - base) / lam[0])
    x = base + n0 * lam[0]
    clear = (x <= hi + margin) & (x + lam[0] > hi + margin)
    sw = w[0].copy()
    swx = w[0] * x
    swxx = swx * x
    log_post = np.zeros(phi.shape[1])
    for f in range(1, phi.shape[0]):
        u = swx / sw
        s2 = 1.0 / sw + sx[f] ** 2
        xf = (phi[f] / TWO_PI + np.rint(u / lam[f] - phi[f] / TWO_PI)) * lam[f]
        d = np.abs(xf - u)
        # runner-up order at lam - d; the ones beyond are bounded by the same term
        log_post -= np.log1p(2 * np.exp(-(lam[f] * (lam[f] - 2 * d)) / (2 * s2)))
        sw += w[f]
        swx += w[f] * xf
        swxx += w[f] * xf * xf
    u = swx / sw
    sd = np.sqrt(1.0 / sw)
    log_post += _log_window(u, sd, lo, hi)
    clear &= log_post > -1e-6
    chi2 = np.maximum(swxx - sw * u * u, 0.0)
    return u, sd, np.exp(log_post), chi2, clear


def _beam(phi, sx, w, lam, lo, hi) -> UnwrapResult:
    n_pix = phi.shape[1]
    # level 0: every fringe order of the coarsest frequency that reaches the extent (+ 5 sigma)
    margin = 5 * sx[0] + 0.5
    base = phi[0] / TWO_PI * lam[0]
    n_min = np.floor((lo - margin - base) / lam[0])
    count = int(np.ceil((hi - lo) / lam[0])) + 3
    x = base + (n_min + np.arange(count)[:, None]) * lam[0]          # (C, n)
    inside = (x >= lo - margin) & (x <= hi + margin)
    ll = np.where(inside, 0.0, -np.inf)                                  # data log-likelihood
    sw = w[0].copy()
    swx = w[0] * x
    swxx = w[0] * x * x
    log_rest = np.full(n_pix, -np.inf)
    for f in range(1, phi.shape[0]):
        u = swx / sw
        var_u = 1.0 / sw
        s2 = var_u + sx[f] ** 2
        n0 = np.floor(u / lam[f] - phi[f] / TWO_PI)
        cand_ll, cand_swx, cand_swxx = [], [], []
        for d in (0.0, 1.0):
            xf = (phi[f] / TWO_PI + n0 + d) * lam[f]
            cand_ll.append(ll - (xf - u) ** 2 / (2 * s2))
            cand_swx.append(swx + w[f] * xf)
            cand_swxx.append(swxx + w[f] * xf * xf)
        # orders beyond the two bracketing ones lie >= lam away: bound their mass
        log_rest = np.logaddexp(log_rest, np.logaddexp.reduce(ll - lam[f] ** 2 / (2 * s2) + np.log(2.0), axis=0))
        ll = np.concatenate(cand_ll)
        swx = np.concatenate(cand_swx)
        swxx = np.concatenate(cand_swxx)
        sw = sw + w[f]
        score = ll + _log_window(swx / sw, np.sqrt(1.0 / sw), lo, hi)
        if ll.shape[0] > BEAM:
            rank = np.argsort(-score, axis=0)
            keep, drop = rank[:BEAM], rank[BEAM:]
            log_rest = np.logaddexp(log_rest, np.logaddexp.reduce(np.take_along_axis(score, drop, 0), axis=0))
            ll = np.take_along_axis(ll, keep, 0)
            swx = np.take_along_axis(swx, keep, 0)
            swxx = np.take_along_axis(swxx, keep, 0)
    u = swx / sw
    sd = np.sqrt(1.0 / sw)
    score = ll + _log_window(u, sd, lo, hi)
    best = np.argmax(score, axis=0)[None]
    with np.errstate(invalid="ignore"):
        log_z = np.logaddexp(np.logaddexp.reduce(score, axis=0), log_rest)
        posterior = np.exp(np.take_along_axis(score, best, 0)[0] - log_z)
    u_best = np.take_along_axis(u, best, 0)[0]
    chi2 = np.take_along_axis(swxx, best, 0)[0] - sw * u_best**2
    posterior = np.where(np.isfinite(posterior), posterior, 0.0)
    return UnwrapResult(u_best, sd, posterior, np.maximum(chi2, 0.0))


def _hierarchical(phi, sx, w, lam, periods, length, lo, hi) -> UnwrapResult:
    x_prev = phi[0] / TWO_PI * lam[0]
    sw = w[0].copy()
    swx = w[0] * x_prev
    swxx = w[0] * x_prev**2
    log_post = np.zeros(phi.shape[1])
    for f in range(1, phi.shape[0]):
        s2 = sx[f - 1] ** 2 + sx[f] ** 2
        n = np.rint(x_prev / lam[f] - phi[f] / TWO_PI)
        xf = (phi[f] / TWO_PI + n) * lam[f]
        d = np.abs(xf - x_prev)
        # log-likelihood of the neighbouring orders (at d + lam and lam - d) relative to the chosen one
        alt = np.logaddexp(-((d + lam[f]) ** 2) / (2 * s2), -((lam[f] - d) ** 2) / (2 * s2)) + d * d / (2 * s2)
        log_post -= np.log1p(np.exp(alt))
        sw += w[f]
        swx += w[f] * xf
        swxx += w[f] * xf * xf
        x_prev = xf
    u = swx / sw
    chi2 = np.maximum(swxx - sw * u * u, 0.0)
    if np.all(np.abs(periods - np.rint(periods)) < 1e-9):
        # the fringes repeat after `length`: take the twin u + k length nearest to the extent
        def outside(v):
            return np.maximum(np.maximum(lo - v, v - hi), 0.0)

        for shift in (-length, length):
            u = np.where(outside(u + shift) < outside(u), u + shift, u)
        # near the seam both twins may lie on the screen: weigh them by the extent prior
        sd = np.sqrt(1.0 / sw)
        here = _log_window(u, sd, lo, hi)
        twin = np.maximum(_log_window(u - length, sd, lo, hi), _log_window(u + length, sd, lo, hi))
        log_post += here - np.logaddexp(here, twin)
    return UnwrapResult(u, np.sqrt(1.0 / sw), np.exp(log_post), chi2)
