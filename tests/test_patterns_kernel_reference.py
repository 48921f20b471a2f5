"""The decoder's optimised numba kernels against straightforward numpy references, on random inputs.

fit_frames (4 frames per sweep, the per-pixel steps in separate loops, row chunks of 512 pixels)
against the same least-squares projections written as float64 matrix products: phase, variance
factor, modulation, residual energy, level, peak and the clipping evidence (second-highest sample,
or the highest where the fit predicts it more than 4 residual sigmas above itself). The float32
kernel sums in another order than numpy, so the tolerances are float32 rounding of those sums
(a few 1e-7 of the summed magnitudes), thousands of times below the intensity noise the decoder
reports. The small decode kernels (handedness and agreement counts, the noise curve) must equal
their numpy expressions exactly.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from patterns import shift_design
from patterns.decode import _count_below, _curve_variance, _handedness
from patterns.noise import PhotonTransfer
from patterns.phase import fit_frames

EPS32 = float(np.finfo(np.float32).eps)


def _reference_fit(design, frames, clip_noise):
    """float64 numpy: (theta, factor, modulation, rss, level, peak, clip evidence, clip margin)."""
    n = len(design.shifts)
    I = frames.reshape(n, -1).astype(np.float64)
    coef = design.fit.astype(np.float64) @ I
    A, C, S = coef[0], coef[1], coef[2]
    b2 = C * C + S * S
    v = design.cov_cs
    theta = np.arctan2(-S, C)
    factor = (S * S * v[0, 0] - 2 * S * C * v[0, 1] + C * C * v[1, 1]) / b2**2
    rss = np.sum((design.null.astype(np.float64) @ I) ** 2, axis=0)
    srt = np.sort(I, axis=0)
    top, second = srt[-1], srt[-2]
    # the fit's highest prediction among the shifts (for equally spaced shifts the kernel's closed form)
    best = np.max(np.cos(design.shifts)[:, None] * C + np.sin(design.shifts)[:, None] * S, axis=0)
    excess = A + best - top
    a, b = clip_noise
    limit = 16 * (a + b * np.maximum(top, 0)) * (1 - 3 / n)
    single = (excess > 0) & (excess**2 > limit)
    # where the float32 test may round either way: near its threshold, or a fit that predicts the
    # highest sample to rounding (3 shifts: the fit is exact)
    clear = (np.abs(excess**2 - limit) > 1e-3 * limit) & (np.abs(excess) > 0.05)
    return theta, factor, np.sqrt(b2), rss, A, top, np.where(single, top, second), clear, I


@pytest.mark.slow  # compiles every fit-kernel specialisation (~100-250 s; make test-slow)
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.sampled_from([3, 4, 5, 6, 8, 9, 12, 16]),
       uneven=st.booleans(), dtype=st.sampled_from(["uint16", "float32"]),
       w=st.sampled_from([7, 512, 513, 1100]), ceiling=st.sampled_from([None, 2600.0]))
def test_fit_kernel_equals_numpy_reference(seed, n, uneven, dtype, w, ceiling):
    rng = np.random.default_rng(seed)
    shifts = 2 * np.pi * np.arange(n) / n + (rng.uniform(-0.25, 0.25, n) if uneven else 0)
    design = shift_design(shifts)
    h = 3
    A = rng.uniform(300, 2000, (h, w))
    B = rng.uniform(150, 900, (h, w))
    theta = rng.uniform(-np.pi, np.pi, (h, w))
    frames = A + B * np.cos(theta[None] + shifts[:, None, None]) + rng.normal(0, 3, (n, h, w))
    if ceiling is not None:
        frames = np.minimum(frames, ceiling)          # clipped samples: runs and single ones
    frames = np.clip(np.rint(frames), 0, 65535).astype(dtype)
    clip_noise = (4.0, 0.05)
    t_ref, f_ref, m_ref, rss_ref, a_ref, top_ref, clip_ref, clear, I = _reference_fit(design, frames, clip_noise)

    out_t, out_f = np.empty((h, w), np.float32), np.empty((h, w), np.float32)
    rss, modulation, level = (np.full((h, w), 1.5, np.float32) for _ in range(3))   # the kernel adds to these
    peak = np.zeros((h, w), frames.dtype)
    clip = np.zeros((h, w), frames.dtype)
    fit_frames(design, list(frames), out_t, out_f, rss, modulation, peak, level=level, clip=clip,
               clip_noise=clip_noise)

    # float32 rounding of the kernel's sums: a few eps of the summed magnitudes sum_k |w_k| I_k
    mag = np.abs(design.fit.astype(np.float64)) @ I        # (K, pixels)
    b = m_ref
    err_cs = 8 * EPS32 * (mag[1] + mag[2])               # |error| of C and S
    d_theta = np.angle(np.exp(1j * (out_t.ravel() - t_ref)))
    assert np.all(np.abs(d_theta) <= err_cs / b + 6e-7)   # + the float32 atan2's own error
    assert np.all(np.abs(modulation.ravel() - 1.5 - b) <= err_cs + 4 * EPS32 * (b + 1.5))
    assert np.all(np.abs(out_f.ravel() - f_ref) <= (4 * err_cs / b + 1e-6) * f_ref)
    assert np.all(np.abs(level.ravel() - 1.5 - a_ref) <= 8 * EPS32 * mag[0] + 4 * EPS32 * (np.abs(a_ref) + 1.5))
    if design.dof:   # the residual energy: sum of squared projections, each off by err_r
        null = design.null.astype(np.float64)
        proj, err_r = null @ I, 8 * EPS32 * (np.abs(null) @ I)
        tol = np.sum(2 * np.abs(proj) * err_r + err_r**2, axis=0) + 4 * design.dof * EPS32 * (rss_ref + 1.5)
        assert np.all(np.abs(rss.ravel() - 1.5 - rss_ref) <= tol)
    else:
        assert np.all(rss == np.float32(1.5))
    assert np.array_equal(peak.ravel(), top_ref.astype(frames.dtype))
    assert np.array_equal(clip.ravel()[clear], clip_ref.astype(frames.dtype)[clear])
    if n > 3:
        assert np.count_nonzero(clear) >= 0.9 * clear.size

@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), h=st.integers(2, 40), w=st.integers(2, 60), k=st.integers(1, 5),
       nan_share=st.sampled_from([0.0, 0.2, 0.7]))
def test_decode_count_kernels_equal_numpy(seed, h, w, k, nan_share):
    rng = np.random.default_rng(seed)
    # handedness: the numpy triple test over the valid cells
    xy = rng.normal(0, 50, (h, w, 2)).astype(np.float32) + np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1)
    valid = rng.uniform(size=(h, w)) >= nan_share
    if k < min(h, w):
        cell = valid[:-k, :-k] & valid[:-k, k:] & valid[k:, :-k]
        x, y = xy[..., 0], xy[..., 1]
        xu, yu = (x[:-k, k:] - x[:-k, :-k])[cell], (y[:-k, k:] - y[:-k, :-k])[cell]
        xv, yv = (x[k:, :-k] - x[:-k, :-k])[cell], (y[k:, :-k] - y[:-k, :-k])[cell]
        assert _handedness(xy, valid, k) == (np.count_nonzero(cell), np.count_nonzero(xu * yv - xv * yu > 0))
    # agreement: finite chi-squares and those at or below a float64 quantile
    chi2 = rng.chisquare(3, (h, w, 2)).astype(np.float32)
    chi2[rng.uniform(size=(h, w, 2)) < nan_share] = np.nan
    limit = float(np.float64(np.median(chi2[np.isfinite(chi2)])) if np.isfinite(chi2).any() else 1.0) + 1e-9
    for a in (0, 1):
        c = chi2[..., a]
        finite = np.isfinite(c)
        assert _count_below(chi2, a, limit) == (np.count_nonzero(finite), np.count_nonzero(c[finite] <= np.float64(limit)))
    # the noise curve at the mean level, as PhotonTransfer.variance evaluates a float32 level
    level_sum = rng.uniform(-50, 8000, (h, w)).astype(np.float32)
    level_sum[rng.uniform(size=(h, w)) < nan_share / 4] = np.inf
    for gain in (math.inf, 0.37):
        ptc = PhotonTransfer(float(rng.uniform(0.1, 30)), gain)
        groups = np.float32(8)
        ref = ptc.variance(level_sum / groups).astype(np.float32)
        got = _curve_variance(level_sum, groups, np.float32(ptc.read_variance),
                              np.float32(1 / gain if ptc.shot else 0.0))
        np.testing.assert_array_equal(got, ref)
