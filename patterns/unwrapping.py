"""Temporal phase unwrapping over several fringe frequencies of one axis.

Frequency f (``periods[f]`` periods over ``length`` screen pixels, fringe width
``lam_f = length / periods[f]``) measures the coordinate ``u`` modulo ``lam_f``:
``x_f(n) = (phi_f / 2 pi + n) lam_f`` with noise ``s_f = sigma_f lam_f / (2 pi)``. A chain of
fringe orders ``n = (n_0, ..., n_F-1)`` gives the inverse-variance fused estimate
``u_n = sum_f x_f / s_f^2 / W`` (``W = sum_f 1 / s_f^2``, sd ``1 / sqrt(W)``) and, with a uniform
prior of ``u`` over the screen extent ``[lo, hi]``, the posterior weight

    P(n | phases) ∝ ∫_lo^hi prod_f N(x_f(n_f); u, s_f^2) du ∝ exp(-chi2_n / 2) P(lo <= U <= hi),  U ~ N(u_n, 1 / W)

(``chi2_n = sum_f (x_f - u_n)^2 / s_f^2``; the Gaussian normalisers are the same for every chain).

What "exact" is conditional on: each wrapped phase is the true phase plus independent Gaussian
noise of the standard deviation given (the decoder's sigma, model error included), no other error
(no harmonic bias, no mixed or moving pixels: the chi-square test is what catches those); the
coordinate is a priori uniform over ``[lo, hi]`` and the fringe orders are whatever that implies
(every order combination is a hypothesis, none excluded). The posterior is the probability of the
chosen orders under that model, not a calibrated error rate when the model fails.

* ``probabilistic``: the chain of largest weight, and its **exact** posterior: the weight over the
  sum over all chains, heterodyne sets (no frequency spanning the screen) included.

  Fast path (most pixels, vectorised, :func:`_greedy`): the greedy chain g takes the coarse order
  nearest the extent, then level by level the order nearest the fused estimate. Its posterior is
  written sequentially, ``chi2_n = sum_f>=1 (x_f - u_<f)^2 / s2_f`` with the predictive variance
  ``s2_f = 1 / W_<f + s_f^2`` (the same for every chain). Every other chain leaves g at one first
  level f; over all of those (orders ``k lam_f -+ d_f`` away, ``d_f`` g's residual there), times
  all their completions, the weight relative to g's is at most
  ``B_f C_f exp(R_f) / P_g`` with ``B_f = 2 exp(-lam_f (lam_f - 2 d_f) / (2 s2_f)) / (1 -
  exp(-lam_f^2 / (2 s2_f)))`` (the runner-ups' lead, the farther orders a geometric series),
  ``C_f = prod_g>f (1 + sqrt(2 pi s2_g) / lam_g)`` (a later level's sum over its orders is at most
  one Gaussian peak plus its integral over the order spacing), ``R_f`` = **g's own misfit after f**
  (``sum_g>f (x_g - u_<g)^2 / (2 s2_g)``: an alternative may fit those levels perfectly) and
  ``P_g = P(lo <= U <= hi)`` of g (the alternatives' window is <= 1). The chains through another
  coarse order (all >= ``D`` beyond the extent) weigh at most ``2 Phi(-D / s_0) / (1 -
  exp(-lam_0^2 / (2 s_0^2))) (s_0 sqrt(W)) C_0 exp(chi2_g / 2) / P_g`` (the integral over the
  extent of their coarse Gaussian, the finer levels bounded as above). The pass accepts g when the
  sum ``S`` of these bounds is <= 1e-6, and reports ``1 / (1 + S)``: a lower bound within 1e-6 of
  the exact posterior, so g is the MAP (an earlier version bounded each level's runner-up alone,
  not ``R_f``, and reported a chain beaten by another at posterior > 1 - 1e-6 whenever g's later
  misfit exceeded its lead; the chi-square gate hid most, not all, such pixels).

  Every other pixel is enumerated (:func:`_search`): all coarse orders on the screen (+ ``sqrt(2
  PRUNE)`` sigma), then level by level every order within ``sqrt(2 PRUNE)`` predictive sigmas of
  each chain. The rest is not guessed but bounded: the orders beyond that window by the
  Gaussian tail; a chain is dropped only when a bound on everything its completions can weigh -
  its weight so far times ``prod_g>f sqrt(1 / (W_<g s_g^2) + 1) (1 + sqrt(2 pi) s_g / lam_g)``
  (each later level's sum over orders, at most one full Gaussian plus its integral over the order
  spacing) times its window - falls ``PRUNE`` = 40 log units below the best; and every bound is
  added to the normaliser. If those bounds reach 1e-12 of the kept mass (the leading chains
  collapsed at a finer level, or the best chain fits badly), the search is redone anchored on a
  complete chain's score (the first pass's winner or the greedy chain, a lower bound on the best),
  with each chain's window widened to ``sqrt(2 (PRUNE + e))`` sigmas, ``e`` its lead over the
  anchor (at most 100), which makes the dropped mass at most ``e^-40`` of the winner per chain
  wherever the winner's ``chi2 / 2 < 100`` (beyond, far past any consistency gate, the posterior
  remains a lower bound). The reported
  posterior is thus exact to ~1e-12 and never above the truth (the tests check it against an
  enumeration of every order combination, and the fast path against this search).
* ``hierarchical``: the coarse order is the one nearest the extent ``[lo, hi]`` (not order 0:
  with a fractional period count or the origin elsewhere than the low edge the coordinate need
  not lie in ``[0, lam_0)``), then at each level the fringe order nearest to the previous level's
  coordinate (the classical method); its posterior is the product of the per-level
  probabilities of that choice against its two neighbours, times that of the coarse order
  against its twins ``u + k lam_0`` on the screen. It never questions the coarsest order, so it
  needs a coarsest fringe at least as long as the screen: :func:`unwrap` (and the decoder)
  refuse it otherwise (:func:`check_method`), and its posterior stays <= 2/3 there (1/2 away
  from the screen edges). It takes each level's order from the previous level alone: one
  frequency noisier than its neighbours derails it where the joint posterior is sure.

The screen extent matters at the borders: a pixel just inside the first column has a coarse
phase near 0 that noise may wrap to 2 pi; with integer period counts the fringes of all
frequencies repeat after ``length``, so only the extent prior (probabilistic) or folding the
result back into the extent (hierarchical, whole period counts only) places such a pixel
correctly.

Both are numba kernels over a row of pixels (:func:`unwrap_row`), which the decoder calls for
each image row; :func:`unwrap` runs them over arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

__all__ = ["UnwrapResult", "unwrap", "unwrap_row", "check_method", "METHODS"]

METHODS = ("probabilistic", "hierarchical")
TWO_PI = 2 * np.pi
PRUNE = 40.0  # log-likelihood units below which orders and chains are dropped (their mass bounded)
_LOG_EXACT = math.log(1e-12)  # bound on the dropped mass / the kept, above which the search is redone
_LOG2 = math.log(2.0)
_SQRT_2PI = math.sqrt(2 * math.pi)
_EXP_PRUNE = math.exp(-PRUNE)
_NDTR_Z = 0.5 * math.erfc(math.sqrt(PRUNE))  # P(Z > sqrt(2 PRUNE))
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
_EXP_UNDERFLOW = 746.0  # exp(-q) is exactly 0 beyond
_FAST = 1e-6   # the fast path accepts a chain when the rest weighs at most this much of it
# an accepted chain leads every runner-up by >= log(2 / _FAST) log units (its predictive
# sigma ``sqrt(s2) <= lam / sqrt(2 log(2 / _FAST))``), so each finer level's sum over its orders
# is at most ``1 + sqrt(2 pi s2) / lam`` <= this (the fast path's bound on the coarse twins)
_LOG_SUM_ORDERS = math.log1p(math.sqrt(math.pi / math.log(2 / _FAST)))
_COARSE_Z = 40.0   # coarse twins further than this many coarse sigmas beyond the extent weigh < e^-800
_MAX_LEAD = 100.0   # widest anchored window: sqrt(2 (PRUNE + this)) sigmas (exact while chi2 / 2 of the best < this)
_MAX_HALF_CHI2 = 600.0   # chi2 / 2 of an accepted chain: its runners-up dropped by underflow stay < e^-146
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
    exact enumeration, one pixel at a time, where the greedy choice is not clear-cut.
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
    work = np.empty((6, 64))
    seen = False   # pixels without data all carry the same inputs: their search result is reused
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
            uj, sdj, pj, cj, work = _exact(one, two, lam, lo, hi, work)
            last = (uj, sdj, pj, cj)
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

    Raises ValueError for an unknown method and for "hierarchical" with a coarsest fringe shorter
    than the extent (:func:`check_method`).
    """
    if method not in METHODS:
        raise ValueError(f"unwrapping method must be one of {METHODS}, got {method!r}")
    periods = np.asarray(periods, dtype=np.float64)
    order = np.argsort(periods)
    periods = periods[order]
    check_method(method, periods, length, extent[1] - extent[0])
    phi = np.ascontiguousarray(np.mod(np.asarray(phases, dtype=np.float64)[order], TWO_PI))
    lam = length / periods
    sx = np.ascontiguousarray(np.asarray(sigmas, dtype=np.float64)[order] * (lam / TWO_PI)[:, None])
    periodic = bool(np.all(np.abs(periods - np.rint(periods)) < 1e-9))
    out = np.empty((4, phi.shape[1]))
    _unwrap_chunks(phi, sx, lam, float(extent[0]), float(extent[1]), float(length), method == "hierarchical", periodic, out)
    return UnwrapResult(*out)


def check_method(method: str, periods, length: float, extent: float, axis: str = "") -> None:
    """Raise ValueError when ``method`` cannot unwrap these periods: the hierarchical chain needs a
    coarsest fringe ``length / min(periods)`` at least as long as the screen ``extent`` (pixels);
    a shorter one leaves several screen positions with each coarse phase, and the chain would
    pick one silently (heterodyne sets need the joint likelihood of "probabilistic")."""
    coarsest = length / float(np.min(periods))
    if method == "hierarchical" and coarsest < extent * (1 - 1e-9):
        where = f"axis {axis}: " if axis else ""
        raise ValueError(f"unwrapping method 'hierarchical' cannot decode {where}its coarsest fringe is "
                         f"{coarsest:.1f} screen px ({float(np.min(periods)):g} periods over {length:g} px), shorter "
                         f"than the {extent:g} px screen, so several screen positions share each coarse phase and "
                         f"the chain would pick one without a warning (heterodyne period sets); use method "
                         f"'probabilistic' (raxel decode --method probabilistic, the default), which resolves the "
                         f"fringe orders from all frequencies jointly")


@numba.njit(parallel=True, **_JIT)
def _unwrap_chunks(phi, sx, lam, lo, hi, length, hierarchical, periodic, out):
    n = phi.shape[1]
    step = 4096
    for c in numba.prange((n + step - 1) // step):
        a, b = c * step, min(n, (c + 1) * step)
        unwrap_row(phi[:, a:b], sx[:, a:b], lam, lo, hi, length, hierarchical, periodic,
                   out[0, a:b], out[1, a:b], out[2, a:b], out[3, a:b])


@numba.njit(**_JIT)
def _coarse(phi0, lam0, lo, hi):
    """The coarsest frequency's coordinate (phase phi0, fringe lam0) at its order nearest the extent
    [lo, hi]: in [lo - g / 2, hi + g / 2) for the gap ``g = lam0 - (hi - lo) >= 0`` between a fringe
    and the screen (in [lo, lo + lam0) when the fringe is shorter than the screen)."""
    base = phi0 / TWO_PI * lam0
    return base + math.ceil((lo - 0.5 * max(lam0 - (hi - lo), 0.0) - base) / lam0) * lam0


@numba.njit(**_JIT)
def _greedy(phi, sx, lam, lo, hi, u, sd, posterior, chi2, clear):
    """The greedy chain (coarse order nearest the extent, then level by level the order nearest the
    fused estimate) and, where ``clear``, the proof that it is the MAP with posterior >= 1 - 1e-6
    (module docstring, "fast path"); ``posterior`` is then the proof's lower bound, within 1e-6 of
    the exact value. Loops run over the pixels (vectorised); the transcendental terms, needed only
    where a runner-up is not negligible, are added in separate scalar passes.
    """
    n = phi.shape[1]
    sw, swx, swxx = np.empty(n), np.empty(n), np.empty(n)
    rest = np.zeros(n)   # bound on the chains that leave the greedy one at a finer level, over its weight
    edge, q, den, miss = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    lam0 = lam[0]
    gap = 0.5 * max(lam0 - (hi - lo), 0.0)
    inv = 1.0 / TWO_PI   # multiplications by reciprocals: divisions bound the vector loops
    for j in range(n):
        base = phi[0, j] * inv * lam0
        x = base + math.ceil((lo - gap - base) / lam0) * lam0   # _coarse, inlined for the vector loop
        edge[j] = min(lo - x, x - hi) + lam0   # the other coarse orders lie at least this far beyond the extent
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
            d = xf - uj
            q[j] = lf * (lf - 2 * abs(d))   # / den: log-likelihood lead over the runner-up order (at lf - |d|)
            den[j] = 2 * s2
            miss[j] = d * d                 # / den: the greedy chain's own misfit at this level
            sw[j] += wf
            swx[j] += wf * xf
            swxx[j] += wf * xf * xf
        for j in range(n):
            if rest[j] > 0:   # the chains that left earlier: this level's misfit of the greedy chain, and their sum over its orders
                rest[j] *= math.exp(miss[j] / den[j]) * (1 + math.sqrt(math.pi * den[j]) * inv_lf)
            if q[j] < _EXP_UNDERFLOW * den[j]:   # the orders k lf -+ |d| away, k >= 1
                rest[j] += 2 * math.exp(-q[j] / den[j]) / -math.expm1(-lf * lf / den[j])
    for j in range(n):
        var_u = 1.0 / sw[j]
        uj = swx[j] * var_u
        u[j] = uj
        sd[j] = math.sqrt(var_u)
        chi2[j] = max(swxx[j] - sw[j] * uj * uj, 0.0)
        q[j] = min(hi - uj, uj - lo)
        edge[j] = edge[j] / sx[0, j]
    tail = (phi.shape[0] - 1) * _LOG_SUM_ORDERS
    for j in range(n):
        log_w = _log_ndtr(q[j] / sd[j]) if q[j] < 8 * sd[j] else 0.0   # the greedy chain's window (see _log_window)
        half = 0.5 * chi2[j]
        bound = rest[j]
        z = edge[j]
        if 0 <= z < _COARSE_Z:   # the coarse orders beyond the extent, at >= z of their sigmas
            s0 = sx[0, j]
            bound += math.exp(_LOG2 + _log_ndtr(-z) - math.log(-math.expm1(-0.5 * (lam0 / s0) ** 2))
                              + math.log(s0 / sd[j]) + tail + half)
        ratio = bound * math.exp(-log_w)
        clear[j] = (z >= 0) & (half < _MAX_HALF_CHI2) & (ratio <= _FAST)
        posterior[j] = 1.0 / (1.0 + ratio)


@numba.njit(**_JIT)
def _exact(phi, sx, lam, lo, hi, work):
    """Fringe orders of one pixel by the enumeration of :func:`_search`, redone anchored when the
    first pass's pruned mass is not negligible. Returns (u, sd, posterior, chi2, work)."""
    u, sd, best, log_z, log_b, chi2, work = _search(phi, sx, lam, lo, hi, -math.inf, work)
    if log_b - log_z > _LOG_EXACT:
        anchor = max(best, _nearest_score(phi, sx, lam, lo, hi))   # a complete chain's score
        u, sd, best, log_z, log_b, chi2, work = _search(phi, sx, lam, lo, hi, anchor, work)
    posterior = math.exp(best - _logaddexp(log_z, log_b))
    if not math.isfinite(posterior):
        posterior = 0.0
    return u, sd, posterior, chi2, work


@numba.njit(**_JIT)
def _nearest_score(phi, sx, lam, lo, hi):
    """Score ``-chi2 / 2 + log P(lo <= U <= hi)`` of one pixel's greedy chain (coarse order nearest
    the extent, then the orders nearest the fused estimate): a lower bound on the best chain's."""
    x = _coarse(phi[0], lam[0], lo, hi)
    sw = 1.0 / (sx[0] * sx[0])
    swx, swxx = sw * x, sw * x * x
    for f in range(1, phi.shape[0]):
        t = phi[f] / TWO_PI
        x = (t + math.floor(swx / sw / lam[f] - t + 0.5)) * lam[f]
        w = 1.0 / (sx[f] * sx[f])
        sw += w
        swx += w * x
        swxx += w * x * x
    u = swx / sw
    return -0.5 * max(swxx - sw * u * u, 0.0) + _log_window(u, math.sqrt(1.0 / sw), lo, hi)


@numba.njit(**_JIT)
def _search(phi, sx, lam, lo, hi, anchor, work):
    """Depth-first-by-level enumeration of the fringe-order chains of one pixel (coarse to fine).

    A chain's score is ``-chi2 / 2 + log P(lo <= U <= hi)`` (module docstring). Each level keeps
    every order within ``sqrt(2 (PRUNE + e))`` predictive sigmas of the chain's estimate, ``e`` the
    lead of the chain's partial score over ``anchor`` (0 unanchored), so that what lies beyond is
    bounded at ``e^-PRUNE`` of the anchor however badly the best chain fits; a chain whose bound on
    all its completions falls ``PRUNE`` below the reference is dropped. The reference is
    ``anchor`` (the score of a complete chain, so a lower bound on the best) or, with
    ``anchor = -inf``, the best partial score at that level (a heuristic the caller checks).
    Returns (u, sd, best score, log of the kept chains' total, log of the bound on everything
    dropped, chi2, work); ``work`` (6, capacity) is scratch, grown when needed.
    """
    n_f = phi.shape[0]
    # chain-independent per level: predictive variance s2[f] = 1 / W_<f + sx_f^2, and log_fut[f],
    # the log of a bound on what the levels after f can add to any chain (see module docstring)
    s2 = np.empty(n_f)
    log_fut = np.zeros(n_f)
    sw = 1.0 / (sx[0] * sx[0])
    for f in range(1, n_f):
        s2[f] = 1.0 / sw + sx[f] * sx[f]
        sw += 1.0 / (sx[f] * sx[f])
    for f in range(n_f - 2, -1, -1):
        g = f + 1
        log_fut[f] = log_fut[g] + 0.5 * math.log(s2[g]) - math.log(sx[g]) + math.log1p(_SQRT_2PI * sx[g] / lam[g])
    # level 0: every coarse order within z sigma of the extent; the ones beyond are bounded. Anchored,
    # z grows with the anchor's distance below 0 (the coarse chains' score) so that the bound stays
    # e^-PRUNE of the anchor: Phi(-sqrt(2 (P + e))) <= e^-e Phi(-sqrt(2 P))
    top = anchor if anchor > -math.inf else math.inf   # unanchored: no widening
    z = math.sqrt(2 * (PRUNE + min(max(-top, 0.0), _MAX_LEAD)))
    base = phi[0] / TWO_PI * lam[0]
    n_min = math.ceil((lo - z * sx[0] - base) / lam[0])
    c = max(int(math.floor((hi + z * sx[0] - base) / lam[0]) - n_min) + 1, 0)
    if work.shape[1] < c:
        work = np.empty((6, 2 * c))
    w0 = 1.0 / (sx[0] * sx[0])
    for i in range(c):
        x = base + (n_min + i) * lam[0]
        work[0, i] = 0.0
        work[1, i] = w0 * x
        work[2, i] = w0 * x * x
    log_rest = _LOG2 + _log_ndtr(-z) + math.log1p(2 * sx[0] / (z * lam[0])) + log_fut[0]
    sw = w0
    cur, nxt = 0, 3
    for f in range(n_f):
        if f > 0:
            wf = 1.0 / (sx[f] * sx[f])
            t = phi[f] / TWO_PI
            inv2 = 0.5 / s2[f]
            # per unit parent mass, the orders beyond r = sqrt(2 PRUNE s2) (both sides): <= 2 (g(r) +
            # integral beyond r / lam); a chain e above the anchor takes the orders within
            # sqrt(2 (PRUNE + e) s2), whose tail is <= e^-e that (as at level 0)
            log_tail = _LOG2 + math.log(_EXP_PRUNE + math.sqrt(TWO_PI * s2[f]) / lam[f] * _NDTR_Z) + log_fut[f]
            parents = -math.inf   # their total is bounded by c times the largest (no exp per chain)
            m = 0
            for i in range(c):
                ll, a1, a2 = work[cur, i], work[cur + 1, i], work[cur + 2, i]
                u = a1 / sw
                lead = min(max(ll - top, 0.0), _MAX_LEAD)
                r = math.sqrt(2 * (PRUNE + lead) * s2[f])
                parents = max(parents, ll - lead)
                first = math.ceil((u - r) / lam[f] - t)
                last = math.floor((u + r) / lam[f] - t)
                for n in range(int(first), int(last) + 1):
                    if m >= work.shape[1]:
                        grown = np.empty((6, 2 * work.shape[1] + 16))
                        grown[:, :work.shape[1]] = work
                        work = grown
                    xf = (t + n) * lam[f]
                    work[nxt, m] = ll - (xf - u) * (xf - u) * inv2
                    work[nxt + 1, m] = a1 + wf * xf
                    work[nxt + 2, m] = a2 + wf * xf * xf
                    m += 1
            if c > 0:
                log_rest = _logaddexp(log_rest, parents + math.log(c) + log_tail)
            sw += wf
            cur, nxt = nxt, cur
            c = m
        if f == n_f - 1:
            break
        # prune: a chain's completions add at most log_fut[f] to its score (the window is <= 1)
        sd = math.sqrt(1.0 / sw)
        ref = anchor
        if ref == -math.inf:
            for i in range(c):
                ref = max(ref, work[cur, i] + _log_window(work[cur + 1, i] / sw, sd, lo, hi))
        m = 0
        dropped, worst = 0, -math.inf   # the dropped chains: count and largest bound
        for i in range(c):
            bound = work[cur, i] + _log_window(work[cur + 1, i] / sw, sd, lo, hi) + log_fut[f]
            if bound < ref - PRUNE:
                dropped += 1
                worst = max(worst, bound)
            else:
                work[cur, m], work[cur + 1, m], work[cur + 2, m] = work[cur, i], work[cur + 1, i], work[cur + 2, i]
                m += 1
        if dropped:
            log_rest = _logaddexp(log_rest, worst + math.log(dropped))
        c = m
    sd = math.sqrt(1.0 / sw)
    best, best_i, log_z = -math.inf, -1, -math.inf
    for i in range(c):
        score = work[cur, i] + _log_window(work[cur + 1, i] / sw, sd, lo, hi)
        log_z = _logaddexp(log_z, score)
        if score > best:
            best, best_i = score, i
    if best_i < 0:
        return math.nan, sd, -math.inf, -math.inf, log_rest, math.inf, work
    u = work[cur + 1, best_i] / sw
    chi2 = max(work[cur + 2, best_i] - sw * u * u, 0.0)
    return u, sd, best, log_z, log_rest, chi2, work


@numba.njit(**_JIT)
def _outside(v, lo, hi):
    return max(max(lo - v, v - hi), 0.0)


@numba.njit(**_JIT)
def _hierarchical(phi, sx, lam, lo, hi, length, periodic):
    """The classical chain of one pixel (module docstring): (u, sd, posterior, chi2)."""
    x_prev = _coarse(phi[0], lam[0], lo, hi)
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
        # whole period counts: every frequency repeats after `length`, so a coarse phase that noise
        # wrapped across the seam leaves the chain consistent one `length` away: take the twin
        # u + k length nearest to the extent (with fractional counts the finer levels disagree there)
        for shift in (-length, length):
            if _outside(u + shift, lo, hi) < _outside(u, lo, hi):
                u = u + shift
    # the chain never questions the coarsest order: every u + k lam_0 on the screen (at the seam,
    # or all along it when lam_0 is shorter than the extent) is as likely, weighted by the extent prior
    here = _log_window(u, sd, lo, hi)
    twins = here
    k_lo = math.ceil((lo - 8 * sd - u) / lam[0])
    k_hi = math.floor((hi + 8 * sd - u) / lam[0])
    for k in range(int(k_lo), int(k_hi) + 1):
        if k != 0:
            twins = _logaddexp(twins, _log_window(u + k * lam[0], sd, lo, hi))
    log_post += here - twins
    return u, sd, math.exp(log_post), chi2
