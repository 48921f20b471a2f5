"""The numba kernels of the decoder against independent numpy references.

fit_frames: any number of shifts (padded internally to a multiple of 4), integer and float
frames, several passes of 8 projections (16 shifts with 3 harmonics), against a float64 lstsq;
the float32 atan2 against numpy's over all octants; copy=False against copy=True.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from patterns import DecodeOptions, PhaseDecoder, make_sequence, shift_design
from patterns.fastmath import atan2_f32
from patterns.phase import fit_frames


def _reference(shifts, frames):
    """float64 least squares with the design's harmonics: phase, B, residual sum of squares."""
    design = shift_design(shifts)
    cols = [np.ones_like(shifts)]
    for h in range(1, design.harmonics + 1):
        cols += [np.cos(h * shifts), np.sin(h * shifts)]
    M = np.column_stack(cols)
    I = frames.reshape(len(shifts), -1).astype(np.float64)
    coef, *_ = np.linalg.lstsq(M, I, rcond=None)
    rss = np.sum((I - M @ coef) ** 2, axis=0)
    return np.arctan2(-coef[2], coef[1]), np.hypot(coef[1], coef[2]), rss, design


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.sampled_from([3, 5, 7, 12, 16]), dtype=st.sampled_from(["uint16", "float32"]))
@pytest.mark.slow  # > 100 s of a worker in the default suite (make test-slow)
def test_fit_frames_matches_lstsq(seed, n, dtype):
    rng = np.random.default_rng(seed)
    shifts = 2 * np.pi * np.arange(n) / n + (rng.uniform(-0.3, 0.3, n) if n in (5, 7) else 0)   # uneven or equal
    h, w = 3, 1100                     # more than one row chunk of the kernel
    theta = rng.uniform(-np.pi, np.pi, (h, w))
    A, B = rng.uniform(800, 2000, (h, w)), rng.uniform(200, 700, (h, w))
    frames = A + B * np.cos(theta[None] + shifts[:, None, None]) + rng.normal(0, 4, (n, h, w))
    frames = np.rint(frames).astype(dtype)
    t_ref, b_ref, rss_ref, design = _reference(shifts, frames)
    out = [np.empty((h, w), np.float32), np.empty((h, w), np.float32), np.zeros((h, w), np.float32),
           np.full((h, w), 5.0, np.float32)]
    peak = np.zeros((h, w), frames.dtype)
    fit_frames(design, list(frames), *out, peak)
    t, factor, rss, modulation = out
    np.testing.assert_allclose(np.angle(np.exp(1j * (t.ravel() - t_ref))), 0, atol=2e-6)
    np.testing.assert_allclose(modulation.ravel() - 5.0, b_ref, rtol=1e-5)   # added to what was there
    np.testing.assert_allclose(rss.ravel(), rss_ref, rtol=2e-3, atol=1e-2 * n)
    assert np.array_equal(peak, frames.max(axis=0))
    v = design.cov_cs                                  # phase variance factor from (C, S)'s covariance
    c, s = b_ref * np.cos(t_ref), -b_ref * np.sin(t_ref)
    expect = (s * s * v[0, 0] - 2 * s * c * v[0, 1] + c * c * v[1, 1]) / b_ref**4
    np.testing.assert_allclose(factor.ravel(), expect, rtol=1e-4)


def testatan2_f32_all_octants():
    rng = np.random.default_rng(3)
    y = np.concatenate([rng.normal(0, 1, 20000), [0, 0, 1, -1, 1, -1]]).astype(np.float32)
    x = np.concatenate([rng.normal(0, 1, 20000), [1, -1, 0, 0, 1, -1]]).astype(np.float32)
    got = np.array([atan2_f32(a, b) for a, b in zip(y[:2000], x[:2000])] +
                   [atan2_f32(a, b) for a, b in zip(y[-6:], x[-6:])], np.float32)
    ref = np.arctan2(np.r_[y[:2000], y[-6:]], np.r_[x[:2000], x[-6:]])
    assert np.max(np.abs(got - ref)) < 5e-7
    assert atan2_f32(np.float32(0), np.float32(0)) == 0


@pytest.mark.parametrize("order", ["display", "reversed"])
def test_reference_frames_equal_copies(rng, order):
    """copy=False (frames referenced until their group is fitted) gives exactly the copies' result;
    with copy=True the caller may overwrite its frame right after add()."""
    seq = make_sequence((64, 48), periods=(1, 8), shifts=6)
    coord = {"x": np.linspace(0, 63, 40)[None].repeat(30, 0), "y": np.linspace(0, 47, 30)[:, None].repeat(40, 1)}
    frames = []
    for f in seq.frames:
        img = 1500 + 800 * np.cos(2 * np.pi * f.periods * coord[f.axis] / seq.length[f.axis] + f.shift)
        frames.append((f.index, (img + rng.normal(0, 3, img.shape)).astype(np.uint16)))
    if order == "reversed":
        frames = frames[::-1]
    results = []
    for copy in (True, False):
        dec = PhaseDecoder(seq, (30, 40), DecodeOptions(threads=1))
        scratch = np.empty((30, 40), np.uint16)
        for index, img in frames:
            if copy:
                scratch[:] = img
                dec.add(index, scratch, copy=True)
                scratch[:] = 0                          # the decoder holds its own copy
            else:
                dec.add(index, img, copy=False)
        results.append(dec.result())
    a, b = results
    assert a.valid.mean() > 0.9
    for name in ("screen_xy", "sigma", "posterior", "noise", "modulation"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
