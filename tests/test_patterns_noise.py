"""Noise model, shot-noise weighting and clipping of the decoder against closed forms and the truth.

Frames here are rendered analytically (an affine "camera" view of the screen, like the other
generator's test in test_patterns_decode.py) so that the intensity response, the noise and the
clipping are exactly known; the simulator's Poisson-Gaussian scene is in test_patterns_decode.py.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from patterns import DecodeOptions, Frame, PhaseDecoder, PhaseSequence, decode_frames, fit_group, make_sequence, shift_design
from patterns.noise import photon_transfer, residual_noise_rows


def _view(h=96, w=128, screen=(640, 480)):
    """Screen coordinates (h, w, 2) of an affine camera view, and the visible-screen mask (a dark
    border of 8 pixels around it is background)."""
    v, u = np.mgrid[:h, :w]
    xy = np.stack([20 + screen[0] * 0.93 * (u - 8) / (w - 16) + 0.02 * v,
                   15 + screen[1] * 0.93 * (v - 8) / (h - 16) - 0.01 * u], axis=-1)
    hit = (u >= 8) & (u < w - 8) & (v >= 8) & (v < h - 8)
    return xy, hit


def _capture(seq, xy, hit, response, rng, sigma=3.0, gain=None, scale=4000.0, dtype=np.uint16, top=None):
    """(index, image) of every frame: displayed value 0.5 + 0.4 cos(theta) through ``response``
    (on the screen; 0.02 on the background), times ``scale``, plus Gaussian noise ``sigma`` and,
    with ``gain`` (electrons / intensity unit), shot noise; rounded and clipped to ``top``."""
    top = np.iinfo(dtype).max if top is None else top
    out = []
    for f in seq.frames:
        if f.kind == "phase":
            a = "xy".index(f.axis)
            theta = 2 * np.pi * f.periods * xy[..., a] / seq.length[f.axis] + f.shift
            val = response(0.5 + 0.4 * np.cos(theta))
        else:
            val = np.full(xy.shape[:2], response(0.9 if f.kind == "white" else 0.1))
        mean = np.where(hit, val, 0.02) * scale
        var = sigma**2 + (mean / gain if gain else 0)
        img = mean + rng.standard_normal(mean.shape) * np.sqrt(var)
        out.append((f.index, np.clip(np.rint(img), 0, top).astype(dtype)))
    return out


def _spread(dec, xy, hit):
    """Robust spread (median |z| / 0.6745) of (decoded - truth) / sigma per decoded axis."""
    ok = dec.valid & hit
    return [float(np.median(np.abs(dec.screen_xy[ok, a] - xy[ok, a]) / dec.sigma[ok, a]) / 0.6745)
            for a in range(2) if np.isfinite(dec.sigma[ok, a]).any()]


# ----------------------------------------------------------------------------------------------
# the weighted fit


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.sampled_from([3, 4, 5, 8, 12]), offset=st.floats(0.5, 500))
def test_weighted_fit_is_the_weighted_least_squares(seed, n, offset):
    """fit_group(shot_offset=c) against a float64 weighted least squares of A + C cos + S sin with
    weights 1 / (c + mu_k), mu_k from the plain fit; its variance factor against the closed form
    (R' W R)^-1 / (c + A)."""
    rng = np.random.default_rng(seed)
    shifts = 2 * np.pi * np.arange(n) / n + (rng.uniform(-0.2, 0.2, n) if n == 5 else 0)
    design = shift_design(shifts)
    m = 300
    theta = rng.uniform(-np.pi, np.pi, m)
    A = rng.uniform(300, 3000, m)
    B = A * rng.uniform(0.2, 0.98, m)
    I = A + B * np.cos(theta[None] + shifts[:, None])
    I = (I + rng.standard_normal(I.shape) * np.sqrt(offset + I) * 0.3).astype(np.float32)
    t, b, q, rss = fit_group(design, I, shot_offset=offset)
    R = np.column_stack([np.ones(n), np.cos(shifts), np.sin(shifts)])
    plain = design.fit.astype(np.float64) @ I
    mu = R @ plain[:3]
    W = 1 / (offset + np.maximum(mu, 0))
    M = np.einsum("kp,ki,kj->pij", W, R, R)
    coef = np.linalg.solve(M, np.einsum("kp,ki,kp->pi", W, R, I.astype(np.float64))[..., None])[..., 0]
    np.testing.assert_allclose(np.angle(np.exp(1j * (t - np.arctan2(-coef[:, 2], coef[:, 1])))), 0, atol=2e-5)
    np.testing.assert_allclose(b, np.hypot(coef[:, 1], coef[:, 2]), rtol=2e-5)
    Minv = np.linalg.inv(M)
    C, S = coef[:, 1], coef[:, 2]
    expect = (S * S * Minv[:, 1, 1] - 2 * S * C * Minv[:, 1, 2] + C * C * Minv[:, 2, 2]) / (C * C + S * S) ** 2
    np.testing.assert_allclose(q, expect / (offset + np.maximum(plain[0], 0)), rtol=1e-3)
    assert np.all(rss >= 0) and (n > 3 or np.all(rss < 1e-2))


def test_weighting_falls_back_to_plain_without_shot_noise(rng):
    """Read-noise dominated captures (constant sigma): the photon-transfer curve is flat, no group
    is weighted; with shot noise the finest groups (the others carry 1/16 and less of the fused
    information) are weighted when the option asks for it."""
    seq = make_sequence((640, 480), periods=(1, 8, 32), shifts=8)
    xy, hit = _view()
    linear = (lambda v: v)
    flat = PhaseDecoder(seq, xy.shape[:2], DecodeOptions(shot_noise=True))
    for i, img in _capture(seq, xy, hit, linear, rng, sigma=6.0):
        flat.add(i, img)
    dec = flat.result()
    assert not any(flat.weighted.values()) and not flat._photon_transfer().shot
    np.testing.assert_allclose(np.median(dec.noise[hit]), 6.0, rtol=0.1)
    frames = _capture(seq, xy, hit, linear, rng, sigma=2.0, gain=0.5)
    for shot_noise in (True, False):
        d = PhaseDecoder(seq, xy.shape[:2], DecodeOptions(shot_noise=shot_noise))
        for i, img in frames:
            d.add(i, img)
        assert d.weighted == {key: shot_noise and key[1] == 32 for key in seq.groups()}   # the finest groups
        ptc = d._photon_transfer()
        assert ptc.gain == pytest.approx(0.5, rel=0.1)
        np.testing.assert_allclose(ptc.variance(np.array([200.0, 2000.0])), 4 + 1 / 12 + np.array([200.0, 2000.0]) / 0.5, rtol=0.1)
        assert all(0.85 < s < 1.15 for s in _spread(d.result(), xy, hit))


# ----------------------------------------------------------------------------------------------
# the noise model


def test_photon_transfer_recovers_read_noise_and_gain(rng):
    """Closed form: chi-square variance estimates around a + level / g are fitted back; the fit
    ignores 5 % outliers (edges, motion); a curve that is no line is refused."""
    level = rng.uniform(0, 3000, 20000)
    dof = np.full(level.shape, 40.0)
    var = (2.5 + level / 2.0) * rng.chisquare(40, level.shape) / 40
    var[:1000] *= 30
    ptc = photon_transfer(level, var, dof)
    assert ptc.gain == pytest.approx(2.0, rel=0.05)
    x = np.array([100.0, 1000.0, 3000.0])
    np.testing.assert_allclose(ptc.variance(x), 2.5 + x / 2, rtol=0.05)   # (outliers lift the medians ~1.5 %)
    np.testing.assert_allclose(ptc.variance(np.array([0.0, 1000.0])), [ptc.read_variance, ptc.read_variance + 1000 / ptc.gain])
    assert photon_transfer(level, (2.5 + (level / 40) ** 2) * rng.chisquare(40, level.shape) / 40, dof) is None
    assert photon_transfer(level[:50], var[:50], dof[:50]) is None


@pytest.mark.parametrize("n, rtol", [(4, 0.45), (8, 0.15), (12, 0.15)])
def test_residual_noise_ignores_harmonics(rng, n, rtol):
    """Harmonics of a strong nonlinearity (gamma 2.2 of a displayed cosine of 90 % modulation) fill
    the residual (150-400x the noise variance) but not the harmonic-free estimate: within 15 % of
    the noise, whichever way the fringes run across the rows; with 4 shifts within 45 % (the 3rd
    harmonic aliases into the phase the regressors are evaluated at, and its noise leaks through
    the steep 2nd harmonic: (dz/dtheta)^2 var(theta))."""
    design = shift_design(2 * np.pi * np.arange(n) / n)
    w = 21 * 40
    c = np.arange(w)
    theta = np.stack([0.45 * c, 0.3 + 0.002 * c, np.cumsum(rng.uniform(0.1, 0.8, w))])
    clean = [(0.5 + 0.45 * np.cos(theta + s)) ** 2.2 * 3000 for s in design.shifts]
    noisy = [(f + rng.normal(0, 5, f.shape)).astype(np.float32) for f in clean]
    level, energy, dof, orth, b = residual_noise_rows(design, noisy, np.arange(3))
    assert np.all(orth.mean(axis=1) / design.dof > 20 * 25)
    np.testing.assert_allclose(energy.sum(axis=1) / dof.sum(axis=1), 25, rtol=rtol)
    assert np.all(energy.sum(axis=1) / dof.sum(axis=1) > 0.9 * 25)
    level, energy, dof, orth, b = residual_noise_rows(design, [f.astype(np.float32) for f in clean], np.arange(3))
    assert np.all(energy.sum(axis=1) / dof.sum(axis=1) < 0.5)


def _quadratic(v):
    """An intensity response with a pure 2nd harmonic (for 4 shifts it is the whole residual)."""
    return v + 0.4 * v * (1 - v)


def _s_gamma(v):
    """An S-shaped response (smoothstep blend) followed by a gamma of 1.4: harmonics 2, 3 and up."""
    return (0.5 * v + 0.5 * v * v * (3 - 2 * v)) ** 1.4


@pytest.mark.parametrize("n, response", [(4, _quadratic), (8, _s_gamma), (12, _s_gamma)])
def test_sigma_is_honest_with_harmonic_distortion(rng, n, response):
    """White noise (3 DN) and a nonlinear response whose harmonics the fit leaves in its residual
    (4 shifts: the 2nd, 8: 2nd and 3rd, 12: 4th and up): (decoded - truth) / sigma has unit spread
    and the noise estimate is the injected one; the plain residual would count the harmonics."""
    seq = make_sequence((640, 480), periods=(1, 8, 32), shifts=n)
    xy, hit = _view()
    dec = decode_frames(seq, _capture(seq, xy, hit, response, rng))
    assert (dec.valid & hit).sum() > 0.97 * hit.sum()
    spread = _spread(dec, xy, hit)
    assert all(0.8 < s < 1.25 for s in spread), spread
    np.testing.assert_allclose(np.median(dec.noise[hit]), np.sqrt(9 + 1 / 12), rtol=0.15)
    plain = PhaseDecoder(seq, xy.shape[:2])
    for i, img in _capture(seq, xy, hit, response, rng):
        plain.add(i, img)
    assert np.median(np.sqrt(plain._pooled_variance()[hit])) > 1.5 * 3   # what the residual alone says


def test_pure_white_noise_keeps_unit_spread(rng):
    """Sinusoidal fringes with white noise: unit spread for 4, 8 and 12 shifts (as before)."""
    xy, hit = _view()
    for n in (4, 8, 12):
        seq = make_sequence((640, 480), periods=(1, 8, 32), shifts=n)
        spread = _spread(decode_frames(seq, _capture(seq, xy, hit, lambda v: v, rng)), xy, hit)
        assert all(0.85 < s < 1.15 for s in spread), (n, spread)


def test_three_shifts_need_a_noise_source(rng):
    """3 shifts leave no residual: without another source the decoder refuses; a given noise sigma
    is used as is; in a sequence whose other groups have residuals, their photon-transfer curve
    gives the 3-step group's noise at each pixel's level."""
    xy, hit = _view()
    three = make_sequence((640, 480), periods=(1, 8, 32), shifts=3)
    frames = _capture(three, xy, hit, lambda v: v, rng)
    with pytest.raises(ValueError, match="no residual"):
        decode_frames(three, frames)
    dec = decode_frames(three, frames, DecodeOptions(noise=3.0))
    assert all(0.85 < s < 1.15 for s in _spread(dec, xy, hit))
    # coarse groups with 6 shifts, the fine one with 3 (its sigma dominates the fused coordinate)
    specs = [(a, p, 6 if p < 32 else 3) for a in "xy" for p in (1, 8, 32)]
    shown = [(a, p, 2 * np.pi * k / n) for a, p, n in specs for k in range(n)]
    mixed = PhaseSequence(screen_size=(640, 480),
                          frames=[Frame(index=i, axis=a, periods=float(p), shift=d) for i, (a, p, d) in enumerate(shown)])
    dec = decode_frames(mixed, _capture(mixed, xy, hit, lambda v: v, rng, gain=1.0))
    assert all(0.85 < s < 1.15 for s in _spread(dec, xy, hit))


# ----------------------------------------------------------------------------------------------
# clipping


@pytest.mark.parametrize("n", [4, 12])
def test_peaks_touching_the_ceiling_are_valid(n):
    """Noise-free 8-bit fringes whose peaks reach 255 exactly (once per cycle): nothing clipped
    (the old one-sample test flagged every pixel whose sample at the peak rounded to 255)."""
    seq = make_sequence((640, 480), periods=(1, 8, 32), shifts=n)
    xy, hit = _view()
    scale = 255 / 0.9 + 0.4   # the peak 0.9 x scale rounds to 255
    frames = _capture(seq, xy, hit, lambda v: v, np.random.default_rng(0), sigma=0.0, scale=scale, dtype=np.uint8)
    peak = np.max([img for _, img in frames], axis=0)
    assert (peak == 255).mean() > 0.05
    dec = decode_frames(seq, frames, DecodeOptions(noise=0.5))
    assert dec.valid[hit].mean() > 0.99


@pytest.mark.parametrize("n", [4, 12])
def test_clipped_fringes_are_invalid(n):
    """Fringes driven 20 % beyond the ceiling: every pixel whose highest sample would exceed the
    ceiling by 14 noise sigmas is clipped - flat over several shifts, or one sample cut further than
    its fit residual explains (detectable beyond 4 / sqrt(1 - K/N) sigmas: 8 with 4 shifts) - and
    none whose samples all stay 3 sigmas below it; a left-aligned 10-bit ceiling (65472) is found
    as well as 255."""
    seq = make_sequence((640, 480), periods=(1, 8, 32), shifts=n)
    xy, hit = _view()
    for dtype, top, unit in ((np.uint8, 255, 1), (np.uint16, 65472, 64)):
        scale, sigma = 1.2 * top / 0.9, 1.0 * unit
        frames = _capture(seq, xy, hit, lambda v: v, np.random.default_rng(1), sigma=sigma, scale=scale,
                          dtype=dtype, top=top)
        truth = _capture(seq, xy, hit, lambda v: v, np.random.default_rng(1), sigma=0.0, scale=scale,
                         dtype=np.float64, top=np.inf)
        over = np.max([img for _, img in truth], axis=0) - top    # of the most clipped group
        dec = PhaseDecoder(seq, xy.shape[:2])
        for i, img in frames:
            dec.add(i, img)
        sat = dec.saturated()
        assert sat[over > 14 * sigma].all() and (over > 14 * sigma).mean() > 0.2, (dtype, n)
        assert not sat[over < -3 * sigma].any(), (dtype, n)
        assert not dec.result().valid[over > 14 * sigma].any()


def test_white_frames_at_the_ceiling(rng):
    """White / black frames are a group of their own: a white frame at 255 alone is not clipping."""
    seq = make_sequence((640, 480), periods=(1, 8, 32), shifts=8, white_black=True)
    xy, hit = _view()
    frames = _capture(seq, xy, hit, lambda v: v, rng, sigma=0.0, scale=255 / 0.9 + 0.3, dtype=np.uint8)
    dec = decode_frames(seq, frames, DecodeOptions(noise=0.5))
    assert dec.valid[hit].mean() > 0.99
