"""N-step least-squares phase retrieval for any list of phase shifts.

The frames of one (axis, periods) group follow ``I_k = A + B cos(theta + delta_k)`` plus, where
the shifts allow it, display harmonics ``B_h cos(h (theta + delta_k) + ...)``, h = 2..H. Writing
``C = B cos theta`` and ``S = -B sin theta`` makes the model linear,
``I_k = A + C cos delta_k + S sin delta_k + ...``, so one fixed (K, N) matrix maps the N intensities
of a pixel to its coefficients. The residual lives in the (N - K)-dimensional space orthogonal to
the model; its energy, pooled over a pixel's groups, estimates the intensity noise. The phase
variance follows from the coefficient covariance ``sigma_I^2 (R^T R)^-1``; for N equally spaced
shifts it is ``2 sigma_I^2 / (N B^2)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .fastmath import atan2_f32

__all__ = ["ShiftDesign", "shift_design", "fit_group", "fit_frames", "aliased_harmonics"]

MAX_HARMONIC = 3


@dataclass(frozen=True)
class ShiftDesign:
    """The least-squares design of one group of shifts.

    shifts : (N,) radians
    harmonics : highest harmonic in the model (1 = plain sinusoid)
    fit : (K, N) float32, coefficients [A, C, S, ...] = fit @ I
    null : (N - K, N) float32, orthonormal rows spanning the residual space
    cov_cs : (2, 2) float64, covariance of (C, S) per unit intensity variance
    """

    shifts: np.ndarray
    harmonics: int
    fit: np.ndarray
    null: np.ndarray
    cov_cs: np.ndarray

    @property
    def dof(self) -> int:
        """Residual degrees of freedom per pixel."""
        return self.null.shape[0]


def _columns(shifts: np.ndarray, harmonics: int) -> np.ndarray:
    cols = [np.ones_like(shifts)]
    for h in range(1, harmonics + 1):
        cols += [np.cos(h * shifts), np.sin(h * shifts)]
    return np.column_stack(cols)


def shift_design(shifts) -> ShiftDesign:
    """The design for ``shifts`` (N,) radians; harmonics up to 3 where 4 residual dof remain.

    Raises ValueError when the shifts cannot determine a phase (fewer than 3 distinct values mod 2 pi).
    """
    shifts = np.asarray(shifts, dtype=np.float64)
    n = len(shifts)
    base = _columns(shifts, 1)
    if n < 3 or np.linalg.matrix_rank(base, tol=1e-6) < 3:
        raise ValueError(f"shifts {np.round(shifts, 4).tolist()} do not determine a phase (need >= 3 distinct shifts)")
    harmonics = 1
    for h in range(2, MAX_HARMONIC + 1):
        R = _columns(shifts, h)
        if n - R.shape[1] >= 4 and np.linalg.cond(R) < 1e4:
            harmonics = h
    R = _columns(shifts, harmonics)
    normal_inv = np.linalg.inv(R.T @ R)
    fit = normal_inv @ R.T
    u, _, _ = np.linalg.svd(R, full_matrices=True)
    null = u[:, R.shape[1]:].T
    return ShiftDesign(shifts, harmonics, fit.astype(np.float32), np.ascontiguousarray(null, dtype=np.float32),
                       normal_inv[1:3, 1:3].copy())


def aliased_harmonics(design: ShiftDesign, count: int = 2, gain: float = 0.1) -> list[int]:
    """The ``count`` lowest harmonic orders above the fitted ones that alias into the phase: a
    harmonic ``cos(h (theta + delta_k))`` of the fringe profile reaches the fitted (C, S) with a
    gain above ``gain`` (N equally spaced shifts: orders N - 1 and N + 1, with gain 1; uneven
    shifts leak lower orders partly). Searched up to order 4 N + 1."""
    cs = design.fit[1:3].astype(np.float64)
    out = []
    for h in range(design.harmonics + 1, 4 * len(design.shifts) + 2):
        columns = np.column_stack([np.cos(h * design.shifts), np.sin(h * design.shifts)])
        if np.linalg.norm(cs @ columns, 2) > gain:
            out.append(h)
            if len(out) == count:
                break
    return out


def fit_group(design: ShiftDesign, intensities: np.ndarray, shot_offset: float | None = None):
    """Fit one group of frames.

    Parameters
    ----------
    design : ShiftDesign of the group's N shifts
    intensities : (N, n) float32, the N frames of n pixels
    shot_offset : None for plain least squares; else the samples are weighted for Poisson-Gaussian
        noise, ``var_k = (shot_offset + I_k) / gain`` (``shot_offset`` = read variance x gain,
        intensity units; see :func:`fit_frames`)

    Returns
    -------
    theta : (n,) float32, phase ``atan2(-S, C)`` in (-pi, pi], radians
    modulation : (n,) float32, B, intensity units
    variance_factor : (n,) float32, phase variance per unit intensity variance at the pixel's mean
        level, rad^2 / intensity^2
    rss : (n,) float32, residual sum of squares of the (unweighted) model, intensity^2
    """
    intensities = np.ascontiguousarray(intensities, dtype=np.float32)
    n = intensities.shape[1]
    theta, factor = np.empty((1, n), np.float32), np.empty((1, n), np.float32)
    rss, modulation = np.zeros((1, n), np.float32), np.zeros((1, n), np.float32)
    fit_frames(design, [row[None] for row in intensities], theta, factor, rss, modulation,
               np.full((1, n), -np.inf, np.float32), shot_offset=shot_offset)
    return theta[0], modulation[0], factor[0], rss[0]


def fit_frames(design: ShiftDesign, frames, theta, factor, rss, modulation, peak, *, level=None, clip=None,
               shot_offset: float | None = None, clip_noise: tuple[float, float] | None = None) -> None:
    """Fit a group of whole frames in place, each pixel's N samples read once, a row at a time.

    frames : N arrays (H, W), C-contiguous, all of one integer or float dtype, in the order of
        ``design.shifts``
    theta, factor : (H, W) float32, set to the phase and variance factor (see :func:`fit_group`)
    rss, modulation : (H, W) float32, the residual sum of squares and B are added to them
    peak : (H, W) of the frames' dtype, raised to each pixel's maximum over the frames
    level : (H, W) float32 or None, the mean level A is added to it
    clip : (H, W) of the frames' dtype or None, raised to the group's clipping evidence: its
        second-highest sample, or its highest when the fit predicts that sample more than 4 sigmas
        of its residual above it (a single clipped sample)
    shot_offset : None: plain least squares. Else one exact weighted least-squares solve of
        ``A + C cos d_k + S sin d_k`` with weights ``1 / (shot_offset + mu_k)``, ``mu_k`` the plain
        fit's prediction (harmonics are left out of this model: use it where the data show none);
        the factor is then ``var(theta) / var_I(A)`` for ``var_I = (shot_offset + I) / gain``
    clip_noise : (a, b): intensity noise variance ``a + b I`` for the single-sample clipping test;
        None: the pixel's own residual variance
    """
    v = design.cov_cs
    isotropic = abs(v[0, 1]) < 1e-12 * v[0, 0] and abs(v[0, 0] - v[1, 1]) < 1e-12 * v[0, 0]
    rows = np.vstack([design.fit[1:3], design.fit[:1], design.null])   # C, S, A, residual space
    # the kernel is compiled per number of frames: pad them to a multiple of 4 with zero-weight
    # repeats of the first frame, so that few variants exist (4, 8, 12, ...)
    n = len(frames)
    padded = -(-n // 4) * 4
    weights = np.zeros((-(-len(rows) // LANES) * LANES, padded), np.float32)
    weights[:len(rows), :n] = rows
    frames = tuple(frames) + (frames[0],) * (padded - n)
    cosd, sind = np.cos(design.shifts).astype(np.float32), np.sin(design.shifts).astype(np.float32)
    dummy = np.zeros((1, 1), np.float32)
    a, b = clip_noise if clip_noise is not None else (-1.0, 0.0)
    _fit_kernel(frames, weights, n, cosd, sind, isotropic, np.float32(v[0, 0]), np.float32(v[0, 1]),
                np.float32(v[1, 1]), shot_offset is not None, np.float32(shot_offset or 1.0), np.float32(design.dof),
                np.float32(a), np.float32(b), theta, factor, rss, modulation, peak,
                dummy if level is None else level, level is not None,
                np.zeros((1, 1), peak.dtype) if clip is None else clip, clip is not None, _lowest(peak.dtype))


def _lowest(dtype):
    """The lowest value of ``dtype`` (-inf for floats), as a scalar of that dtype."""
    dtype = np.dtype(dtype)
    return dtype.type(np.iinfo(dtype).min if np.issubdtype(dtype, np.integer) else -np.inf)


LANES = 8  # projections accumulated per pass over a row chunk (weights padded with zero rows)
CHUNK = 512  # pixels of a row fitted together: their accumulators (8 x 2 kB) stay in L1


@numba.njit(cache=True, error_model="numpy", nogil=True, fastmath={"contract"}, inline="always")
def _project4(r0, r1, r2, r3, wt, size, a0, a1, a2, a3, a4, a5, a6, a7):
    """a_l[j] += wt[l, 0] r0[j] + ... + wt[l, 3] r3[j] for the 8 projections l, added in frame
    order (the same fused multiply-adds as one frame at a time, a quarter of the loads and stores)."""
    w00, w01, w02, w03 = wt[0, 0], wt[0, 1], wt[0, 2], wt[0, 3]
    w10, w11, w12, w13 = wt[1, 0], wt[1, 1], wt[1, 2], wt[1, 3]
    w20, w21, w22, w23 = wt[2, 0], wt[2, 1], wt[2, 2], wt[2, 3]
    w30, w31, w32, w33 = wt[3, 0], wt[3, 1], wt[3, 2], wt[3, 3]
    w40, w41, w42, w43 = wt[4, 0], wt[4, 1], wt[4, 2], wt[4, 3]
    w50, w51, w52, w53 = wt[5, 0], wt[5, 1], wt[5, 2], wt[5, 3]
    w60, w61, w62, w63 = wt[6, 0], wt[6, 1], wt[6, 2], wt[6, 3]
    w70, w71, w72, w73 = wt[7, 0], wt[7, 1], wt[7, 2], wt[7, 3]
    for j in range(size):
        x0, x1, x2, x3 = np.float32(r0[j]), np.float32(r1[j]), np.float32(r2[j]), np.float32(r3[j])
        a0[j] = (((a0[j] + w00 * x0) + w01 * x1) + w02 * x2) + w03 * x3
        a1[j] = (((a1[j] + w10 * x0) + w11 * x1) + w12 * x2) + w13 * x3
        a2[j] = (((a2[j] + w20 * x0) + w21 * x1) + w22 * x2) + w23 * x3
        a3[j] = (((a3[j] + w30 * x0) + w31 * x1) + w32 * x2) + w33 * x3
        a4[j] = (((a4[j] + w40 * x0) + w41 * x1) + w42 * x2) + w43 * x3
        a5[j] = (((a5[j] + w50 * x0) + w51 * x1) + w52 * x2) + w53 * x3
        a6[j] = (((a6[j] + w60 * x0) + w61 * x1) + w62 * x2) + w63 * x3
        a7[j] = (((a7[j] + w70 * x0) + w71 * x1) + w72 * x2) + w73 * x3


# The kernel's per-pixel steps are loops over few arrays each: the compiler vectorises a loop only
# when its arrays' overlap checks are few (LLVM's limit is 8 pairs).
@numba.njit(cache=True, error_model="numpy", nogil=True, fastmath={"contract"}, inline="always")
def _add_energy(e, size, first, a0, a1, a2, a3, a4, a5, a6, a7):
    """e[j] += the squared projections onto the residual space (a3..a7; a0..a2 too unless ``first``,
    where they are C, S and A)."""
    zero = np.float32(0)
    for j in range(size):
        q_0 = zero if first else a0[j] * a0[j]
        q_1 = zero if first else a1[j] * a1[j]
        q_2 = zero if first else a2[j] * a2[j]
        e[j] += (q_0 + q_1 + q_2 + a3[j] * a3[j] + a4[j] * a4[j] + a5[j] * a5[j]
                 + a6[j] * a6[j] + a7[j] * a7[j])


@numba.njit(cache=True, error_model="numpy", nogil=True, fastmath={"contract"}, inline="always")
def _phase_step(c, s, size, isotropic, v00, v01, v11, theta, factor, modulation):
    """The plain fit's phase, variance factor and modulation (added) from C, S."""
    for j in range(size):
        cj, sj = c[j], s[j]
        b2 = cj * cj + sj * sj
        theta[j] = atan2_f32(-sj, cj)
        if isotropic:  # e.g. equally spaced shifts: 2 / (N B^2)
            factor[j] = v00 / b2
        else:
            factor[j] = (sj * sj * v00 - 2 * sj * cj * v01 + cj * cj * v11) / (b2 * b2)
        modulation[j] += math.sqrt(b2)


@numba.njit(cache=True, parallel=True, error_model="numpy", nogil=True, fastmath={"contract"})
def _fit_kernel(frames, weights, n_real, cosd, sind, isotropic, v00, v01, v11, weighted, offset, dof, clip_a, clip_b,
                theta, factor, rss, modulation, peak, level, has_level, clip, track, lowest):
    n = len(frames)
    h, w = theta.shape
    zero, one = np.float32(0), np.float32(1)
    spread = one - np.float32(3) / np.float32(n_real)   # 1 - leverage of a sample in A + C cos + S sin (on average)
    # noise variance for the clipping test: ca + cb I from the curve, else cr x the pixel's residual energy
    ptc = clip_a >= 0
    ca, cb = (clip_a, clip_b) if ptc else (zero, zero)
    cr = zero if ptc else (one / dof if dof > 0 else np.float32(np.inf))
    # equally spaced shifts (d0 + 2 pi k / N in any order): the nearest shift to the peak in closed form
    first_shift = math.atan2(sind[0], cosd[0])
    equal = True
    for k in range(n_real):
        u = (math.atan2(sind[k], cosd[k]) - first_shift) * n_real / (2 * math.pi)
        equal &= abs(u - math.floor(u + 0.5)) < 1e-4
    d0 = np.float32(first_shift)
    per_turn, turn_per = np.float32(n_real / (2 * math.pi)), np.float32(2 * math.pi / n_real)
    for r in numba.prange(h):
        a0, a1, a2, a3 = np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32)
        a4, a5, a6, a7 = np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32)
        c, s, e, am = np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32)
        top = np.empty(CHUNK, peak.dtype)
        t2, best = np.empty(CHUNK, peak.dtype), np.empty(CHUNK, np.float32)
        m0, m1, m2 = np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32)
        m11, m12, m22 = np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32)
        q0, q1, q2 = np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32)
        wk, rk = np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32)
        for c0 in range(0, w, CHUNK):
            size = min(CHUNK, w - c0)
            top[:size] = lowest
            t2[:size] = lowest
            e[:size] = 0
            for p in range(0, weights.shape[0], LANES):
                first = p == 0   # rows 0, 1, 2 of the first pass are C, S and A; all others span the residual
                a0[:], a1[:], a2[:], a3[:], a4[:], a5[:], a6[:], a7[:] = zero, zero, zero, zero, zero, zero, zero, zero
                for k in range(0, n, 4):   # 4 frames per sweep (n is a multiple of 4), each sum in frame order
                    f0, f1 = frames[k][r, c0:c0 + size], frames[k + 1][r, c0:c0 + size]
                    f2, f3 = frames[k + 2][r, c0:c0 + size], frames[k + 3][r, c0:c0 + size]
                    if first:   # the two highest of the real samples, once
                        for i in range(min(4, n_real - k)):
                            row = frames[k + i][r, c0:c0 + size]
                            for j in range(size):
                                value = row[j]
                                old = top[j]
                                t2[j] = max(t2[j], min(old, value))
                                top[j] = max(old, value)
                    _project4(f0, f1, f2, f3, weights[p:p + LANES, k:k + 4], size, a0, a1, a2, a3, a4, a5, a6, a7)
                if first:
                    for j in range(size):
                        c[j], s[j], am[j] = a0[j], a1[j], a2[j]
                _add_energy(e, size, first, a0, a1, a2, a3, a4, a5, a6, a7)
            if track and not equal:   # the fit's highest prediction among the samples
                best[:size] = -np.inf
                for k in range(n_real):
                    ck, sk = cosd[k], sind[k]
                    for j in range(size):
                        best[j] = max(best[j], c[j] * ck + s[j] * sk)
            if weighted:   # the weighted normal equations (the chunk's samples are in cache)
                m0[:], m1[:], m2[:], m11[:], m12[:], m22[:], q0[:], q1[:], q2[:] = zero, zero, zero, zero, zero, zero, zero, zero, zero
                for k in range(n_real):
                    row = frames[k][r, c0:c0 + size]
                    ck, sk = cosd[k], sind[k]
                    cc, cs, ss = ck * ck, ck * sk, sk * sk
                    for j in range(size):
                        mu = am[j] + c[j] * ck + s[j] * sk
                        wt = one / (offset + max(mu, zero))
                        wk[j] = wt
                        rk[j] = wt * (np.float32(row[j]) - mu)
                    for j in range(size):
                        wt, wr = wk[j], rk[j]
                        m0[j] += wt
                        m1[j] += wt * ck
                        m2[j] += wt * sk
                        m11[j] += wt * cc
                        m12[j] += wt * cs
                        m22[j] += wt * ss
                        q0[j] += wr
                        q1[j] += wr * ck
                        q2[j] += wr * sk
            th, fa, mo = theta[r, c0:c0 + size], factor[r, c0:c0 + size], modulation[r, c0:c0 + size]
            if weighted:   # exact 3 x 3 weighted solve, as a correction of the plain fit (float64)
                for j in range(size):
                    cj, sj = c[j], s[j]
                    M00, M01, M02 = np.float64(m0[j]), np.float64(m1[j]), np.float64(m2[j])
                    M11, M12, M22 = np.float64(m11[j]), np.float64(m12[j]), np.float64(m22[j])
                    k00, k01, k02 = M11 * M22 - M12 * M12, M02 * M12 - M01 * M22, M01 * M12 - M02 * M11
                    k11, k12, k22 = M00 * M22 - M02 * M02, M01 * M02 - M00 * M12, M00 * M11 - M01 * M01
                    det = M00 * k00 + M01 * k01 + M02 * k02
                    r0, r1, r2 = np.float64(q0[j]), np.float64(q1[j]), np.float64(q2[j])
                    cw = np.float64(cj) + (k01 * r0 + k11 * r1 + k12 * r2) / det
                    sw = np.float64(sj) + (k02 * r0 + k12 * r1 + k22 * r2) / det
                    bw2 = cw * cw + sw * sw
                    th[j] = atan2_f32(np.float32(-sw), np.float32(cw))
                    f = (sw * sw * k11 - 2 * sw * cw * k12 + cw * cw * k22) / (det * bw2 * bw2)
                    fa[j] = f / (offset + max(am[j], zero))
                    mo[j] += np.float32(math.sqrt(bw2))
            else:
                _phase_step(c, s, size, isotropic, v00, v01, v11, th, fa, mo)
            out = rss[r, c0:c0 + size]
            for j in range(size):
                out[j] += e[j]
            top_out = peak[r, c0:c0 + size]
            for j in range(size):
                top_out[j] = max(top_out[j], top[j])
            if has_level:
                for j in range(size):
                    level[r, c0 + j] += am[j]
            if track:
                # a single sample at the top is clipping when the fit predicts it well above itself
                # (the highest sample is the one nearest the fitted peak, but for noise among equals);
                # the residual of one sample against A + C cos + S sin has the variance var (1 - 3 / N)
                if equal:   # B cos of the distance from the fitted peak to the nearest shift
                    for j in range(size):
                        u = (th[j] + d0) * per_turn
                        x = (u - np.floor(u + np.float32(0.5))) * turn_per
                        x2 = x * x
                        cosx = one - x2 * (np.float32(0.5) - x2 * (np.float32(1 / 24) - x2 * np.float32(1 / 720)))
                        best[j] = np.sqrt(c[j] * c[j] + s[j] * s[j]) * cosx
                for j in range(size):
                    hi = np.float32(top[j])
                    excess = am[j] + best[j] - hi
                    var = ca + cb * max(hi, zero) + cr * e[j]
                    best[j] = one if (excess > 0) & (excess * excess > 16 * var * spread) else zero
                out = clip[r, c0:c0 + size]
                for j in range(size):
                    out[j] = max(out[j], top[j] if best[j] > zero else t2[j])
