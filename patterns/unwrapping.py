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

Both are numba kernels over a row of pixels (:func:`unwrap_row`), which the decoder calls for
each image row; :func:`unwrap` runs them over arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

__all__ = ["UnwrapResult", "unwrap", "unwrap_row", "METHODS"]

METHODS = ("probabilistic", "hierarchical")
TWO_PI = 2 * np.pi
BEAM = 3
_LOG2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
_EXP_UNDERFLOW = 746.0  # exp(-q) is exactly 0 beyond
_JIT = dict(cache=True, error_model="numpy", nogil=True)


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


@numba.njit(**_JIT)
def _log_ndtr(z):
    """log of the standard normal CDF, accurate in both tails."""
    if z > 0:
        return math.log1p(-0.5 * math.erfc(z / math.sqrt(2.0)))
    if z > -20:
        return math.log(0.5 * math.erfc(-z / math.sqrt(2.0)))
    if z == -math.inf:
        return -math.inf
    r = 1.0 / (z * z)   # asymptotic series of the Mills ratio
    return -0.5 * z * z - math.log(-z) - _HALF_LOG_2PI + math.log1p(r * (-1.0 + r * (3.0 + r * (-15.0 + r * 105.0))))


@numba.njit(**_JIT)
def _log_window(u, sd, lo, hi):
    """log P(lo <= U <= hi) for U ~ N(u, sd): the uniform extent prior integrated over the estimate.

    The extent is many sigma wide, so only the nearer edge counts; it is evaluated only within
    8 sigma of an edge (elsewhere the log-probability is below 1e-15).
    """
    z = min(hi - u, u - lo) / sd
    if z < 8:
        return _log_ndtr(z)
    return 0.0


@numba.njit(**_JIT)
def _logaddexp(a, b):
    if a == -math.inf:
        return b
    if b == -math.inf:
        return a
    return max(a, b) + math.log1p(math.exp(-abs(a - b)))


@numba.njit(**_JIT)
def unwrap_row(phi, sx, lam, lo, hi, length, hierarchical, periodic, u, sd, posterior, chi2):
    """Unwrap n pixels of one axis (numba kernel; frequencies sorted coarse to fine).

    phi : (F, n) float64, wrapped phases in [0, 2 pi], radians
    sx : (F, n) float64, standard deviation of each frequency's coordinate, screen pixels
    lam : (F,) float64, fringe widths, screen pixels
    lo, hi : extent of the coordinate, screen pixels; length : screen pixels of the period counts
    hierarchical : bool, the method; periodic : bool, all period counts are integers
    u, sd, posterior, chi2 : (n,) float64, set as in :class:`UnwrapResult`

    The probabilistic method runs the greedy chain over all pixels at once (vectorised) and the
    beam search, one pixel at a time, where the greedy choice is not clear-cut.
    """
    n_f, n = phi.shape
    one = np.empty(n_f)
    two = np.empty(n_f)
    if hierarchical:
        for j in range(n):
            one[:] = phi[:, j]
            two[:] = sx[:, j]
            u[j], sd[j], posterior[j], chi2[j] = _hierarchical(one, two, lam, lo, hi, length, periodic)
        return
    clear = np.empty(n, np.bool_)
    _greedy(phi, sx, lam, lo, hi, u, sd, posterior, chi2, clear)
    seen = False   # pixels without data all carry the same inputs: their beam result is reused
    last = (0.0, 0.0, 0.0, 0.0)
    for j in range(n):
        if clear[j]:
            continue
        same = seen
        for f in range(n_f):
            same = same and phi[f, j] == one[f] and sx[f, j] == two[f]
        if not same:
            one[:] = phi[:, j]
            two[:] = sx[:, j]
            last = _beam(one, two, lam, lo, hi)
            seen = True
        u[j], sd[j], posterior[j], chi2[j] = last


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
    phi = np.ascontiguousarray(np.mod(np.asarray(phases, dtype=np.float64)[order], TWO_PI))
    lam = length / periods
    sx = np.ascontiguousarray(np.asarray(sigmas, dtype=np.float64)[order] * (lam / TWO_PI)[:, None])
    periodic = bool(np.all(np.abs(periods - np.rint(periods)) < 1e-9))
    out = np.empty((4, phi.shape[1]))
    _unwrap_chunks(phi, sx, lam, float(extent[0]), float(extent[1]), float(length), method == "hierarchical", periodic, out)
    return UnwrapResult(*out)


@numba.njit(parallel=True, **_JIT)
def _unwrap_chunks(phi, sx, lam, lo, hi, length, hierarchical, periodic, out):
    n = phi.shape[1]
    step = 4096
    for c in numba.prange((n + step - 1) // step):
        a, b = c * step, min(n, (c + 1) * step)
        unwrap_row(phi[:, a:b], sx[:, a:b], lam, lo, hi, length, hierarchical, periodic,
                   out[0, a:b], out[1, a:b], out[2, a:b], out[3, a:b])


@numba.njit(**_JIT)
def _greedy(phi, sx, lam, lo, hi, u, sd, posterior, chi2, clear):
    """Nearest fringe orders to the fused estimate, level by level; ``clear`` where that is surely the MAP.

    Clear: one coarsest-frequency candidate within 5 sigma of the extent, and every runner-up order
    at least ~14 log-likelihood units (posterior > 1 - 1e-6) behind. Loops run over the pixels
    (vectorised); the rare transcendental terms are added in separate scalar passes.
    """
    n = phi.shape[1]
    sw, swx, swxx = np.empty(n), np.empty(n), np.empty(n)
    log_post, q, den = np.zeros(n), np.empty(n), np.empty(n)   # q / den: a ratio needed only where small
    lam0 = lam[0]
    inv = 1.0 / TWO_PI   # multiplications by reciprocals: divisions bound the vector loops
    for j in range(n):
        margin = 5 * sx[0, j] + 0.5
        base = phi[0, j] * inv * lam0
        x = base + math.ceil((lo - margin - base) / lam0) * lam0
        clear[j] = (x <= hi + margin) & (x + lam0 > hi + margin)
        w0 = 1.0 / (sx[0, j] * sx[0, j])
        sw[j] = w0
        swx[j] = w0 * x
        swxx[j] = w0 * x * x
    for f in range(1, phi.shape[0]):
        lf, inv_lf = lam[f], 1.0 / lam[f]
        for j in range(n):
            wf = 1.0 / (sx[f, j] * sx[f, j])
            var_u = 1.0 / sw[j]
            uj = swx[j] * var_u
            s2 = var_u + sx[f, j] * sx[f, j]
            fringe = phi[f, j] * inv
            xf = (fringe + math.floor(uj * inv_lf - fringe + 0.5)) * lf
            # runner-up order at lam - d; the ones beyond are bounded by the same term
            q[j] = lf * (lf - 2 * abs(xf - uj))
            den[j] = 2 * s2
            sw[j] += wf
            swx[j] += wf * xf
            swxx[j] += wf * xf * xf
        for j in range(n):
            if q[j] < _EXP_UNDERFLOW * den[j]:
                log_post[j] -= math.log1p(2 * math.exp(-q[j] / den[j]))
    for j in range(n):
        var_u = 1.0 / sw[j]
        uj = swx[j] * var_u
        u[j] = uj
        sd[j] = math.sqrt(var_u)
        chi2[j] = max(swxx[j] - sw[j] * uj * uj, 0.0)
        q[j] = min(hi - uj, uj - lo)
    for j in range(n):
        if q[j] < 8 * sd[j]:   # within 8 sigma of an edge (see _log_window)
            log_post[j] += _log_ndtr(q[j] / sd[j])
        clear[j] = clear[j] and log_post[j] > -1e-6
        posterior[j] = math.exp(log_post[j]) if log_post[j] != 0 else 1.0


@numba.njit(**_JIT)
def _beam(phi, sx, lam, lo, hi):
    # level 0: every fringe order of the coarsest frequency that reaches the extent (+ 5 sigma)
    margin = 5 * sx[0] + 0.5
    base = phi[0] / TWO_PI * lam[0]
    n_min = math.floor((lo - margin - base) / lam[0])
    count = int(math.ceil((hi - lo) / lam[0])) + 3
    size = 2 * max(count, BEAM)
    ll, swx, swxx = np.empty(size), np.empty(size), np.empty(size)
    nll, nswx, nswxx, score = np.empty(size), np.empty(size), np.empty(size), np.empty(size)
    w0 = 1.0 / (sx[0] * sx[0])
    for i in range(count):
        x = base + (n_min + i) * lam[0]
        ll[i] = 0.0 if (x >= lo - margin) and (x <= hi + margin) else -math.inf   # data log-likelihood
        swx[i] = w0 * x
        swxx[i] = w0 * x * x
    sw = w0
    log_rest = -math.inf
    c = count
    for f in range(1, phi.shape[0]):
        wf = 1.0 / (sx[f] * sx[f])
        s2 = 1.0 / sw + sx[f] ** 2
        rest = -math.inf
        for i in range(c):
            u = swx[i] / sw
            n0 = math.floor(u / lam[f] - phi[f] / TWO_PI)
            for d in range(2):
                xf = (phi[f] / TWO_PI + n0 + d) * lam[f]
                j = d * c + i
                nll[j] = ll[i] - (xf - u) ** 2 / (2 * s2)
                nswx[j] = swx[i] + wf * xf
                nswxx[j] = swxx[i] + wf * xf * xf
            # orders beyond the two bracketing ones lie >= lam away: bound their mass
            rest = _logaddexp(rest, ll[i] - lam[f] ** 2 / (2 * s2) + _LOG2)
        log_rest = _logaddexp(log_rest, rest)
        c *= 2
        sw = sw + wf
        sd = math.sqrt(1.0 / sw)
        for j in range(c):
            score[j] = nll[j] + _log_window(nswx[j] / sw, sd, lo, hi)
        if c > BEAM:
            # keep the BEAM best (first index on ties); the dropped ones join the normaliser
            for b in range(BEAM):
                best = b
                for j in range(b + 1, c):
                    if score[j] > score[best]:
                        best = j
                for arr in (score, nll, nswx, nswxx):
                    arr[b], arr[best] = arr[best], arr[b]
            dropped = -math.inf
            for j in range(BEAM, c):
                dropped = _logaddexp(dropped, score[j])
            log_rest = _logaddexp(log_rest, dropped)
            c = BEAM
        for j in range(c):
            ll[j], swx[j], swxx[j] = nll[j], nswx[j], nswxx[j]
    sd = math.sqrt(1.0 / sw)
    best = 0
    log_z = -math.inf
    for j in range(c):
        score[j] = ll[j] + _log_window(swx[j] / sw, sd, lo, hi)
        if score[j] > score[best]:
            best = j
        log_z = _logaddexp(log_z, score[j])
    log_z = _logaddexp(log_z, log_rest)
    posterior = math.exp(score[best] - log_z)
    if not math.isfinite(posterior):
        posterior = 0.0
    u_best = swx[best] / sw
    chi2 = swxx[best] - sw * u_best**2
    return u_best, sd, posterior, max(chi2, 0.0)


@numba.njit(**_JIT)
def _outside(v, lo, hi):
    return max(max(lo - v, v - hi), 0.0)


@numba.njit(**_JIT)
def _hierarchical(phi, sx, lam, lo, hi, length, periodic):
    x_prev = phi[0] / TWO_PI * lam[0]
    w0 = 1.0 / (sx[0] * sx[0])
    sw = w0
    swx = w0 * x_prev
    swxx = w0 * x_prev**2
    log_post = 0.0
    for f in range(1, phi.shape[0]):
        wf = 1.0 / (sx[f] * sx[f])
        s2 = sx[f - 1] ** 2 + sx[f] ** 2
        n = np.rint(x_prev / lam[f] - phi[f] / TWO_PI)
        xf = (phi[f] / TWO_PI + n) * lam[f]
        d = abs(xf - x_prev)
        # log-likelihood of the neighbouring orders (at d + lam and lam - d) relative to the chosen one
        alt = _logaddexp(-((d + lam[f]) ** 2) / (2 * s2), -((lam[f] - d) ** 2) / (2 * s2)) + d * d / (2 * s2)
        log_post -= math.log1p(math.exp(alt))
        sw += wf
        swx += wf * xf
        swxx += wf * xf * xf
        x_prev = xf
    u = swx / sw
    chi2 = max(swxx - sw * u * u, 0.0)
    sd = math.sqrt(1.0 / sw)
    if periodic:
        # the fringes repeat after `length`: take the twin u + k length nearest to the extent
        for shift in (-length, length):
            if _outside(u + shift, lo, hi) < _outside(u, lo, hi):
                u = u + shift
        # near the seam both twins may lie on the screen: weigh them by the extent prior
        here = _log_window(u, sd, lo, hi)
        twin = max(_log_window(u - length, sd, lo, hi), _log_window(u + length, sd, lo, hi))
        log_post += here - _logaddexp(here, twin)
    return u, sd, math.exp(log_post), chi2
