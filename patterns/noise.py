"""Intensity noise of phase-shift captures: harmonic-free residuals and the photon-transfer curve.

The residual of an N-step fit (the projections ``z_j = n_j . I``, j = 1..dof, of a pixel's N
samples on the residual space of its design) holds the noise, but also every display / camera
harmonic the design does not fit: with 4 shifts the single residual direction is exactly the 2nd
harmonic, with 8 the 2nd and 3rd. A static nonlinearity ``f`` of the displayed cosine adds
``sum_h beta_h cos(h (theta + d_k))`` with amplitudes ``beta_h`` set by the pixel's A and B,
which change slowly across the image, so its share of ``z_j`` is

    z_j = sum_h p_h (cos(h theta) a_jh - sin(h theta) b_jh) + q_h (sin(h theta) a_jh + cos(h theta) b_jh)

with ``a_jh = n_j . cos(h d)``, ``b_jh = n_j . sin(h d)`` known from the design and ``theta``
from the fit. Regressing the ``z_j`` of a block of ``WINDOW`` pixels along an image row on these
``P = 2 x 4`` regressors (the four lowest harmonics that reach the residual, ``p_h, q_h`` common
to the block) removes the harmonics, whatever the fringe direction (along the fringes ``theta`` is
constant and the regression takes the block's mean instead); what is left is white noise with
``WINDOW x dof - rank`` degrees of freedom (regressors that are numerically dependent, e.g. along
the fringes, are dropped).

Those harmonic-free variances, in blocks on a few image rows, feed the photon-transfer curve
``var_I = a + b I`` (``a`` the read and quantisation variance, ``b = 1 / gain``, intensity units;
:func:`photon_transfer`), fitted robustly to the medians of intensity bins. The decoder evaluates
it at every pixel's mean level: one noise model for the weights of the fit and for sigma.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .fastmath import atan2_f32
from .phase import ShiftDesign

__all__ = ["PhotonTransfer", "photon_transfer", "residual_noise_rows", "noise_rows", "harmonic_excess"]

WINDOW = 21  # pixels along a row over which the harmonic amplitudes are taken as constant
NOISE_ROWS = 8  # image rows (evenly spread, at least) on which the harmonic-free residuals are measured
NOISE_BLOCKS = 600  # ... and at least this many blocks of WINDOW pixels where the image has them
MAX_HARMONIC_SEARCH = 12  # highest harmonic considered for the regression
REGRESSED = 4  # at most this many harmonics are regressed out of the residual (the lowest ones that reach it)
DEPENDENT = 1e-9  # a regressor whose part independent of the earlier ones is below this share of it is dropped
MIN_BIN = 30  # pixels per intensity bin of the photon-transfer fit


def noise_rows(height: int, width: int) -> np.ndarray:
    """The rows (int64) of an (height, width) image on which the residual noise is measured: at
    least ``NOISE_ROWS``, enough for ``NOISE_BLOCKS`` blocks, evenly spread."""
    n = min(height, max(NOISE_ROWS, -(-NOISE_BLOCKS // max(1, width // WINDOW))))
    return np.unique(np.linspace(0, height - 1, n).round().astype(np.int64))


@dataclass(frozen=True)
class _Residual:
    proj: np.ndarray      # (3 + n_fitted + dof, N) float32: A, C, S, fitted harmonics (orthonormal), residual space
    n_fitted: int         # fitted harmonic directions beyond the first
    alpha: np.ndarray     # (dof, P/2) float64
    beta: np.ndarray      # (dof, P/2) float64
    harmonics: np.ndarray  # (P/2,) float64


def _residual_model(design: ShiftDesign) -> _Residual:
    d = design.shifts
    cols = [np.ones_like(d), np.cos(d), np.sin(d)]
    for h in range(2, design.harmonics + 1):
        cols += [np.cos(h * d), np.sin(h * d)]
    q, _ = np.linalg.qr(np.column_stack(cols))
    fitted = q[:, 3:].T
    null = design.null.astype(np.float64)
    hs = []
    for h in range(design.harmonics + 1, MAX_HARMONIC_SEARCH + 1):
        a, b = null @ np.cos(h * d), null @ np.sin(h * d)
        if math.hypot(np.linalg.norm(a), np.linalg.norm(b)) > 0.3 * math.sqrt(len(d) / 2):
            hs.append((h, a, b))
        if len(hs) == min(REGRESSED, WINDOW * design.dof // 6):   # 2 parameters each, a third of the block's data
            break
    alpha = np.array([a for _, a, _ in hs]).T.reshape(design.dof, len(hs))
    beta = np.array([b for _, _, b in hs]).T.reshape(design.dof, len(hs))
    proj = np.vstack([design.fit[:3].astype(np.float64), fitted, null]).astype(np.float32)
    return _Residual(proj, fitted.shape[0], alpha, beta, np.array([h for h, _, _ in hs], np.float64))


def residual_noise_rows(design: ShiftDesign, frames, rows: np.ndarray):
    """Harmonic-free residual noise of a group of frames, in blocks of ``WINDOW`` pixels of ``rows``.

    Parameters
    ----------
    design : the group's ShiftDesign (at least 1 residual dof)
    frames : N arrays (H, W) in the order of ``design.shifts``
    rows : (R,) int64 image rows

    Returns, per block (R, W // WINDOW), float32
    -------
    level : mean level A, intensity units
    energy : residual energy of the block once the harmonics are regressed out, intensity^2
    dof : its degrees of freedom (energy / dof estimates the noise variance)
    orth : the block's mean energy per pixel outside ``A + C cos d + S sin d`` (fitted harmonics
        and residual), intensity^2, over ``design.dof + 2 (harmonics - 1)`` dimensions
    modulation : mean B, intensity units
    """
    if design.dof == 0:
        raise ValueError("the design leaves no residual")
    m = _residual_model(design)
    frames = tuple(frames)
    r, blocks = len(rows), frames[0].shape[1] // WINDOW
    out = [np.empty((r, blocks), np.float32) for _ in range(5)]
    # the kernel is compiled per length of the frame tuple: it is padded to a multiple of 4 with
    # the first frame, never read (n_real), so that few variants exist (4, 8, 12, as fit_frames);
    # alpha and beta C-contiguous, so that their layout does not make another variant
    n = len(frames)
    padded = frames + (frames[0],) * (-(-n // 4) * 4 - n)
    _noise_rows_kernel(padded, n, np.asarray(rows, np.int64), m.proj, m.n_fitted, np.ascontiguousarray(m.alpha),
                       np.ascontiguousarray(m.beta), m.harmonics, WINDOW, *out)
    return tuple(out)


@numba.njit(cache=True, parallel=True, error_model="numpy", nogil=True)
def _noise_rows_kernel(frames, n_real, rows, proj, n_fitted, alpha, beta, harmonics, window, level, energy, dof_out, orth,
                       modulation):
    """See :func:`residual_noise_rows`; ``frames[:n_real]`` are the group's frames (the rest: padding)."""
    n = n_real
    n_proj = proj.shape[0]
    dof = n_proj - 3 - n_fitted
    nh = harmonics.shape[0]
    p = 2 * nh
    blocks = level.shape[1]
    w = blocks * window
    for i in numba.prange(rows.shape[0]):
        r = rows[i]
        x = np.zeros((n_proj, w), np.float32)
        for k in range(n):
            row = frames[k][r]
            for q in range(n_proj):
                wq = proj[q, k]
                for c in range(w):
                    x[q, c] += wq * np.float32(row[c])
        gm = np.empty((p, p))
        chol = np.empty((p, p))
        b = np.empty(p)
        y = np.empty(p)
        g = np.empty(p)
        trig = np.empty(p)
        for blk in range(blocks):
            gm[:] = 0.0
            b[:] = 0.0
            zz, lev, o, bsum = 0.0, 0.0, 0.0, 0.0
            for c in range(blk * window, (blk + 1) * window):
                cc, ss = x[1, c], x[2, c]
                lev += x[0, c]
                bsum += math.sqrt(cc * cc + ss * ss)
                for q in range(3, n_proj):
                    o += x[q, c] * x[q, c]
                th = np.float64(atan2_f32(-ss, cc))
                for hh in range(nh):
                    trig[2 * hh], trig[2 * hh + 1] = math.cos(harmonics[hh] * th), math.sin(harmonics[hh] * th)
                for j in range(dof):
                    z = np.float64(x[3 + n_fitted + j, c])
                    for hh in range(nh):
                        ch, sh = trig[2 * hh], trig[2 * hh + 1]
                        g[2 * hh] = ch * alpha[j, hh] - sh * beta[j, hh]
                        g[2 * hh + 1] = sh * alpha[j, hh] + ch * beta[j, hh]
                    for u in range(p):
                        for v in range(u + 1):
                            gm[u, v] += g[u] * g[v]
                        b[u] += g[u] * z
                    zz += z * z
            for u in range(p):
                for v in range(u):
                    gm[v, u] = gm[u, v]
            rank = _project(gm, b, chol, y)
            fitted = 0.0
            for u in range(p):
                fitted += y[u] * y[u]
            level[i, blk] = lev / window
            modulation[i, blk] = bsum / window
            orth[i, blk] = o / window
            energy[i, blk] = max(zz - fitted, 0.0)
            dof_out[i, blk] = window * dof - rank


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _project(gm, b, chol, y):
    """Cholesky of the normal matrix ``gm`` that skips regressors (numerically) dependent on the
    earlier ones: y = L^-1 b on the kept ones, 0 elsewhere, so that |y|^2 is the energy of the
    least-squares fit; returns the rank."""
    p = gm.shape[0]
    rank = 0
    for u in range(p):
        d = gm[u, u]
        for v in range(u):
            d -= chol[u, v] * chol[u, v]
        if not d > DEPENDENT * gm[u, u]:
            for q in range(p):
                chol[q, u] = 0.0
            y[u] = 0.0
            continue
        rank += 1
        chol[u, u] = math.sqrt(d)
        for q in range(u + 1, p):
            x = gm[q, u]
            for v in range(u):
                x -= chol[q, v] * chol[u, v]
            chol[q, u] = x / chol[u, u]
        x = b[u]
        for v in range(u):
            x -= chol[u, v] * y[v]
        y[u] = x / chol[u, u]
    return rank


@dataclass(frozen=True)
class PhotonTransfer:
    """Intensity noise variance against the mean level, ``var_I = read_variance + level / gain``.

    read_variance : intensity^2, read noise and quantisation
    gain : intensity units^-1 (electrons per intensity unit); inf when the data show no shot noise
    """

    read_variance: float
    gain: float

    @property
    def shot(self) -> bool:
        """Whether the noise grows measurably with the level (a finite gain)."""
        return math.isfinite(self.gain)

    @property
    def shot_offset(self) -> float:
        """read_variance x gain: the level (intensity units) whose shot noise equals the read noise."""
        return self.read_variance * self.gain

    def variance(self, level):
        """var_I (intensity^2) at ``level`` (any shape, intensity units; negative levels count as 0;
        a non-finite level - a pixel a reader marked clipped, +inf - gives NaN)."""
        slope = 0.0 if not self.shot else 1.0 / self.gain
        level = np.asarray(level)
        with np.errstate(invalid="ignore"):
            return np.where(np.isfinite(level), self.read_variance + slope * np.maximum(level, 0), np.nan)


def photon_transfer(level, variance, dof, min_rise: float = 0.25):
    """Robust photon-transfer fit ``var = a + b level`` to per-pixel noise estimates.

    Parameters
    ----------
    level : (n,) mean levels, intensity units
    variance : (n,) noise variance estimates, intensity^2 (chi-square distributed with ``dof``)
    dof : (n,) their degrees of freedom
    min_rise : the variance must grow by this fraction between the 5 % and 95 % levels for the
        shot noise to count as measured (else the gain is inf and the curve flat)

    Returns
    -------
    PhotonTransfer, or None when the data do not follow the model: fewer than 3 intensity bins of
    ``MIN_BIN`` pixels, or a bin median more than 30 % off the fitted curve.

    The pixels are cut into up to 24 bins of equal count by level; each bin gives its median level
    and its median variance (divided by the chi-square median / mean ratio, ``(1 - 2 / (9 nu))^3``
    for the bin's median dof ``nu``): medians ignore edges, moving or clipped pixels. The line is a
    weighted least-squares fit to the bins (weights count / var^2), with bins beyond 30 % rejected
    twice.
    """
    level, variance, dof = (np.asarray(v, np.float64).ravel() for v in (level, variance, dof))
    ok = np.isfinite(level) & np.isfinite(variance) & np.isfinite(dof) & (dof >= 3) & (variance > 0)
    level, variance, dof = level[ok], variance[ok], dof[ok]
    n_bins = min(24, len(level) // MIN_BIN)
    if n_bins < 3:
        return None
    order = np.argsort(level, kind="stable")
    xs, vs, ns = [], [], []
    for chunk in np.array_split(order, n_bins):
        nu = float(np.median(dof[chunk]))
        xs.append(float(np.median(level[chunk])))
        vs.append(float(np.median(variance[chunk])) / (1 - 2 / (9 * nu)) ** 3)
        ns.append(len(chunk))
    xs, vs, ns = np.array(xs), np.array(vs), np.array(ns, np.float64)
    keep = np.ones(len(xs), bool)
    for _ in range(3):
        wts = ns[keep] / vs[keep] ** 2
        X = np.column_stack([np.ones(keep.sum()), np.maximum(xs[keep], 0)])
        a, b = np.linalg.lstsq(X * np.sqrt(wts)[:, None], vs[keep] * np.sqrt(wts), rcond=None)[0]
        model = a + b * np.maximum(xs, 0)
        off = np.abs(vs - model) > 0.3 * np.maximum(model, 1e-12)
        if not (off & keep).any():
            break
        keep &= ~off
        if keep.sum() < 3:
            return None
    if (off & keep).any() or keep.sum() < max(3, len(xs) // 2):
        return None
    lo, hi = np.quantile(level, [0.05, 0.95])
    if not (b > 0 and a + b * max(hi, 0) >= (1 + min_rise) * (max(a, 0) + b * max(lo, 0))):
        # no measurable shot noise (or a curve through zero): flat at the weighted median
        flat = float(np.median(variance) / (1 - 2 / (9 * float(np.median(dof)))) ** 3)
        if np.any(np.abs(vs[keep] - flat) > 0.3 * flat):
            return None
        return PhotonTransfer(flat, math.inf)
    # an intercept at or below 0 is noise of the fit (shot noise far above the read noise): keep it
    # positive, so that the weights 1 / (a + b I) stay finite in the dark
    return PhotonTransfer(float(max(a, 0.05 * vs[keep].min())), float(1 / b))


def harmonic_excess(orth, energy, dof, modulation, dims: int) -> float:
    """How much more energy the well-modulated blocks hold outside ``A + C cos d + S sin d`` than
    their harmonic-free noise explains: the median over the blocks with ``B > 10 sigma`` of
    ``orth / (dims x energy / dof)``, minus 1 (arrays as returned by :func:`residual_noise_rows`,
    ``dims`` = the design's dof + 2 (harmonics - 1)); about 0 (+- 0.01) for sinusoidal fringes
    (medians ignore the screen's edges), NaN with fewer than 100 such blocks."""
    var = energy / np.maximum(dof, 1e-9)
    ok = np.isfinite(orth) & np.isfinite(var) & (dof >= 3) & (modulation > 10 * np.sqrt(var)) & (var > 0)
    if np.count_nonzero(ok) < 100:
        return math.nan
    return float(np.median(orth[ok] / (dims * var[ok])) - 1)
