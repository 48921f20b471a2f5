"""The compiled whole-image passes (calib.intrinsic_generic.field) against the per-chunk numpy
composition they replaced: ``fit_round`` rounds with outlier rejection and ``fixed_line_residuals``
(both tested on their own against Monte Carlo and closed forms), chunk for chunk.

A small scene (the wavy non-central lens, tilted poses of the 27-inch monitor, 0.02 px decoder
noise, 2 % of the observations moved 1-3 px so that the rejection rounds run), through an ideal
screen and through a cover glass on a bowed panel, free lines and lines through a centre. The
lines, covariances, RMS and used observations must agree to rounding (1e-9 mm, 1e-6 relative in
float32), and so must the chi-square and per-pose sums; a lost or extra rejection round moves
lines by ~1e-4 mm and would fail.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.intrinsic_generic.estimate import model_points
from calib.intrinsic_generic.field import fit_and_score, fit_field, fixed_field
from calib.intrinsic_generic.lines import fit_round, fixed_line_residuals
from calib.intrinsic_generic.observations import MIN_POSES, Observations
from calib.intrinsic_generic.screen_model import ScreenParams
from calib.intrinsic_generic.synthetic import registration_arrays, tilted_poses, wavy_pupil_lens
from rigs import load_screen

TRIU = np.triu_indices(4)


def _scene(seed: int, glass: bool, size=(40, 30), poses: int = 6, central: bool = False):
    plane = load_screen("monitor-27in-4k")
    if glass:
        plane = plane.replace(glass_mm=0.9, bow_mm=(0.4, 0.2))
    camera = wavy_pupil_lens(size, shift_mm=0.0 if central else 0.4)
    rng = np.random.default_rng(seed)
    T = np.stack(tilted_poses(plane, poses))
    arrays = [registration_arrays(camera, plane, Tk, 0.02, rng) for Tk in T]
    xy = np.stack([a[0] for a in arrays])
    sig = np.stack([a[1] for a in arrays])
    valid = np.stack([a[2] for a in arrays])
    bad = valid & (rng.random(valid.shape) < 0.02)
    xy[bad] += rng.choice([-1, 1], size=(bad.sum(), 2)) * rng.uniform(1, 3, (bad.sum(), 2)).astype(np.float32)
    p = plane.pitch_mm
    obs = Observations(xy * np.float32(p), sig * np.float32(p), valid, tuple(f"p{k}" for k in range(poses)), p)
    return obs, T[:, :3, :3].copy(), T[:, :3, 3].copy(), ScreenParams.from_plane(plane) if glass else None


def _reference_fit(obs, R, t, scale, outlier_sigma, centre, chunk, screen):
    """The numpy composition of the previous calibrate_generic (per chunk: fit_round rounds)."""
    w, h = obs.image_size
    n, k = w * h, obs.n_poses
    out = {"lines": np.full((n, 4), np.nan), "cov": np.full((n, 10), np.nan, np.float32),
           "rms": np.full(n, np.nan, np.float32), "used": np.zeros((k, n), bool), "sums": np.zeros(4 + 2 * k)}
    thr = outlier_sigma * scale
    for start in range(0, n, chunk):
        idx = np.arange(start, min(n, start + chunk))
        S, sig, m = obs.flat(idx)
        S = np.nan_to_num(S)
        ideal = screen is None or screen.is_ideal
        P = model_points(S, R, t, screen, None)
        fit = fit_round(P, sig, R, m, None, centre, thr)
        for _ in range(4):
            if not ideal:
                P = model_points(S, R, t, screen, fit.lines[:, 2:])
            fit = fit_round(P, sig, R, m, fit.lines[:, 2:], centre, thr)
            if not fit.outlier.any():
                break
            m = m & ~fit.outlier
        else:
            fit = fit_round(P, sig, R, m, fit.lines[:, 2:], centre, thr)
        with np.errstate(invalid="ignore"):
            ok = (fit.n_obs >= MIN_POSES) & (fit.chi2 <= (3 * scale) ** 2 * np.maximum(fit.dof, 1))
        _add(out, idx, ok, fit.lines, fit.cov[ok][:, TRIU[0], TRIU[1]], fit.distance_mm, fit.var_sum, fit.chi2,
             fit.dof, m)
    return out


def _reference_fixed(obs, R, t, lines, masks, good, chunk, screen):
    w, h = obs.image_size
    n, k = w * h, obs.n_poses
    out = {"lines": np.full((n, 4), np.nan), "cov": None, "rms": np.full(n, np.nan, np.float32),
           "used": np.zeros((k, n), bool), "sums": np.zeros(4 + 2 * k)}
    for start in range(0, n, chunk):
        idx = np.arange(start, min(n, start + chunk))
        S, sig, m = obs.flat(idx)
        m &= (masks | ~good[None])[:, idx]
        L = lines[idx]
        P = model_points(np.nan_to_num(S), R, t, screen, L[:, 2:])
        chi2, n_obs, dist, var_sum = fixed_line_residuals(P, sig, R, m, L)
        m &= np.isfinite(L).all(axis=1)[None]
        ok = np.isfinite(chi2) & (n_obs >= MIN_POSES)
        _add(out, idx, ok, L, None, dist, var_sum, chi2, 2 * n_obs, m)
    return out


def _add(out, idx, ok, lines, cov, distance, var_sum, chi2, dof, m):
    k = m.shape[0]
    m = m & ok[None]
    d2 = np.where(m, distance, 0.0) ** 2
    nk = m.sum(axis=0)
    vsum = np.where(m, var_sum, 0.0).sum(axis=0)
    out["lines"][idx[ok]] = lines[ok]
    if cov is not None:
        out["cov"][idx[ok]] = cov
    with np.errstate(invalid="ignore", divide="ignore"):
        out["rms"][idx[ok]] = np.sqrt(d2.sum(axis=0)[ok] / nk[ok])
    out["used"][:, idx] = m
    s = out["sums"]
    s[:4] += [chi2[ok].sum(), dof[ok].sum(), (vsum[ok] * dof[ok] / np.maximum(2 * nk[ok], 1)).sum(), nk[ok].sum()]
    s[4:4 + k] += d2.sum(axis=1)
    s[4 + k:] += m.sum(axis=1)


def _sums(fld):
    return np.concatenate([[fld.chi2, fld.dof, fld.pred, fld.n], fld.pose_sq, fld.pose_n])


def _compare(fld, ref, with_cov=True, with_used=True):
    fin = np.isfinite(ref["lines"]).all(axis=1)
    assert fin.mean() > 0.5
    np.testing.assert_array_equal(np.isfinite(fld.lines).all(axis=1), fin)
    np.testing.assert_allclose(fld.lines[fin], ref["lines"][fin], rtol=0, atol=1e-9)
    np.testing.assert_allclose(fld.rms[fin], ref["rms"][fin], rtol=1e-6)
    if with_cov:
        np.testing.assert_allclose(fld.cov[fin], ref["cov"][fin], rtol=1e-6, atol=1e-12)
    if with_used:
        np.testing.assert_array_equal(fld.used, ref["used"])
    np.testing.assert_allclose(_sums(fld), ref["sums"], rtol=1e-9)


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 2**16), st.booleans(), st.booleans(), st.sampled_from([97, 300, 5000]),
       st.sampled_from([5.0, 1.5]))
def test_fit_field_is_the_round_composition(seed, glass, central, chunk, outlier_sigma):
    """Free and central lines, ideal and refracting screens, chunks of several sizes, a threshold
    low enough (1.5 sigma) that the chunks reach the last fit after four rejection rounds."""
    obs, R, t, screen = _scene(seed, glass, central=central)
    centre = np.zeros(3) if central else None  # the lens's pupil (central when it does not shift)
    scale = 1.1
    fld = fit_field(obs, R, t, scale=scale, outlier_sigma=outlier_sigma, chunk=chunk, centre=centre, screen=screen)
    _compare(fld, _reference_fit(obs, R, t, scale, outlier_sigma, centre, chunk, screen))


@pytest.mark.parametrize("glass", [False, True])
def test_fixed_field_is_the_residual_composition(glass):
    """Given lines (the per-pixel fit's, perturbed, a few missing) scored on the per-pixel
    inliers, all observations of pixels not weighted."""
    obs, R, t, screen = _scene(3, glass)
    per_pixel = fit_field(obs, R, t, scale=1.0, outlier_sigma=5.0, chunk=400, screen=screen)
    rng = np.random.default_rng(1)
    lines = per_pixel.lines + rng.normal(0, [1e-3, 1e-3, 1e-5, 1e-5], per_pixel.lines.shape)
    lines[rng.random(len(lines)) < 0.05] = np.nan
    good = np.isfinite(per_pixel.lines).all(axis=1) & (rng.random(len(lines)) > 0.1)
    ref = _reference_fixed(obs, R, t, lines, per_pixel.used, good, 400, screen)
    fld = fixed_field(obs, R, t, lines.copy(), per_pixel.used, good, chunk=400, screen=screen)
    _compare(fld, ref, with_cov=False, with_used=False)


def test_one_pass_is_the_two():
    """fit_and_score with both a fit and a scoring gives what each gives alone."""
    obs, R, t, screen = _scene(5, False)
    fit = {"R": R, "t": t, "screen": screen, "scale": 1.0, "outlier_sigma": 5.0, "centre": np.zeros(3)}
    lines = fit_field(obs, R, t, scale=1.0, outlier_sigma=5.0, chunk=300).lines
    good = np.isfinite(lines).all(axis=1)
    score = {"R": R, "t": t, "screen": screen, "masks": obs.valid.reshape(obs.n_poses, -1), "good": good}
    a, b = fit_and_score(obs, fit, score | {"lines": lines.copy()}, chunk=300)
    a1, _ = fit_and_score(obs, fit, chunk=300)
    _, b1 = fit_and_score(obs, score=score | {"lines": lines.copy()}, chunk=300)
    np.testing.assert_array_equal(a.lines, a1.lines)
    np.testing.assert_array_equal(b.lines, b1.lines)
    np.testing.assert_array_equal(_sums(a), _sums(a1))
    np.testing.assert_array_equal(_sums(b), _sums(b1))


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**16))
def test_transform_field_is_transform_lines_and_covariance(seed):
    """The compiled regauge of a field (in place) against the numpy transform of lines and
    covariances (first order, central differences), NaN rows left alone."""
    from calib.intrinsic_generic.gauge import transform_covariance, transform_field, transform_lines
    from rigs import make_transform, rotvec_to_matrix

    rng = np.random.default_rng(seed)
    n = 500
    lines = np.column_stack([rng.normal(0, 2, (n, 2)), rng.normal(0, 0.6, (n, 2))])
    lines[rng.random(n) < 0.1] = np.nan
    A = rng.normal(0, 1, (n, 4, 4)) * np.array([1e-3, 1e-3, 1e-5, 1e-5])[None, :, None]
    C = A @ A.transpose(0, 2, 1)
    packed = C[:, TRIU[0], TRIU[1]].astype(np.float32)
    T = make_transform(rotvec_to_matrix(rng.normal(0, 0.1, 3)), rng.normal(0, 5, 3))
    ok = np.isfinite(lines).all(axis=1)
    C32 = np.zeros((n, 4, 4))
    C32[:, TRIU[0], TRIU[1]] = packed
    C32[:, TRIU[1], TRIU[0]] = packed
    want_cov = transform_covariance(lines[ok], C32[ok], T)[:, TRIU[0], TRIU[1]].astype(np.float32)
    want_lines = transform_lines(lines[ok], T)
    got_lines, got_cov = lines.copy(), packed.copy()
    transform_field(got_lines, got_cov, T)
    np.testing.assert_allclose(got_lines[ok], want_lines, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got_cov[ok], want_cov, rtol=1e-5, atol=1e-14)
    assert np.isnan(got_lines[~ok]).all() and (got_cov[~ok] == packed[~ok]).all()


def test_mode_covariance_is_the_line_changes_composition():
    """The compiled pose-covariance of a chunk against line_changes along the modes and the rigid
    motions, the rigid part removed, summed over the modes (numpy)."""
    from calib.intrinsic_generic.pose_uncertainty import line_changes, mode_covariance, rigid_point_changes

    rng = np.random.default_rng(4)
    K, n, m = 6, 300, 9
    P = np.concatenate([rng.normal(0, 50, (K, n, 2)), rng.uniform(200, 600, (K, n, 1))], axis=2)
    var = rng.uniform(1e-5, 4e-5, (K, n, 2))
    mask = rng.random((K, n)) > 0.2
    lines = np.column_stack([rng.normal(0, 1, (n, 2)), rng.normal(0, 0.5, (n, 2))])
    lines[::17] = np.nan
    mask[:, ::17] = False
    A = rng.normal(0, 1, (n, 4, 4)) * 1e-3
    C = A @ A.transpose(0, 2, 1)
    dP = rng.normal(0, 1e-3, (m, K, n, 3))
    xi = rng.normal(0, 1e-4, (6, m))
    dL = line_changes(P, var, mask, lines, C, dP) - np.einsum("km,kni->mni", xi,
                                                              line_changes(P, var, mask, lines, C, rigid_point_changes(P)))
    want = np.einsum("mni,mnj->nij", dL, dL)[:, TRIU[0], TRIU[1]]
    np.testing.assert_allclose(mode_covariance(P, var, mask, lines, C, dP, xi), want, rtol=1e-10, atol=1e-30)
