"""Phase retrieval, temporal unwrapping and the streaming decoder against closed forms and the simulator.

The simulator scenes use a display gamma of 2.2, a 12-bit sensor with Poisson-Gaussian noise and
quantisation; the Cramer-Rao bound of each pixel is computed from the sensor's noise model
(``Sensor.sigma_dn``), the expected intensities and their derivative along the screen.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from patterns import DecodeOptions, Frame, PhaseDecoder, PhaseSequence, decode_frames, fit_group, make_sequence, render_frame, shift_design, unwrap
from rigs import load_rig, load_screen
from rigs.simulate import Sensor, stage_poses, texture_luminance, view_plane

# ----------------------------------------------------------------------------------------------
# phase fit


def test_fit_recovers_phase_and_noise(rng):
    shifts = np.sort(rng.uniform(0, 2 * np.pi, 9))
    design = shift_design(shifts)
    n, sigma = 20000, 3.0
    theta = rng.uniform(-np.pi, np.pi, n)
    A, B = rng.uniform(500, 1500, n), rng.uniform(200, 400, n)
    clean = A + B * np.cos(theta[None] + shifts[:, None])
    t, b, q, rss = fit_group(design, clean.astype(np.float32))
    np.testing.assert_allclose(np.angle(np.exp(1j * (t - theta))), 0, atol=2e-5)
    np.testing.assert_allclose(b, B, rtol=1e-5)
    noisy = (clean + rng.normal(0, sigma, clean.shape)).astype(np.float32)
    t, b, q, rss = fit_group(design, noisy)
    err = np.angle(np.exp(1j * (t - theta)))
    z = err / np.sqrt(q * sigma**2)   # predicted phase sigma from the coefficient covariance
    assert abs(np.std(z) - 1) < 0.03
    assert abs(rss.sum() / (n * design.dof) / sigma**2 - 1) < 0.03


def test_harmonics_do_not_bias_equal_shifts():
    """Uncompensated gamma 2.2 adds harmonics: with 12 equal shifts the phase stays exact, and
    the harmonics stay out of the residual used as noise."""
    shifts = 2 * np.pi * np.arange(12) / 12
    design = shift_design(shifts)
    assert design.harmonics == 3 and design.dof == 5
    theta = np.linspace(-3, 3, 101)
    frames = (0.5 + 0.5 * np.cos(theta[None] + shifts[:, None])) ** 2.2 * 4000
    t, b, q, rss = fit_group(design, frames.astype(np.float32))
    np.testing.assert_allclose(t, theta, atol=1e-5)
    assert np.all(rss < 1e-3 * b**2)  # harmonics >= 4 of x**2.2 only


def test_design_rejects_degenerate_shifts():
    with pytest.raises(ValueError, match="do not determine a phase"):
        shift_design([0.0, np.pi, 2 * np.pi])


# ----------------------------------------------------------------------------------------------
# unwrapping against a brute-force decoder


def _brute_force(frames_by_group, periods, length, lo, hi):
    """Independent decoder: per-pixel lstsq phase, then every fringe order of the finest frequency."""
    phis, weights = [], []
    for p in periods:
        shifts, I = frames_by_group[p]
        M = np.column_stack([np.ones_like(shifts), np.cos(shifts), np.sin(shifts)])
        coef, *_ = np.linalg.lstsq(M, I, rcond=None)
        phis.append(np.mod(np.arctan2(-coef[2], coef[1]), 2 * np.pi))
        weights.append(len(shifts) * (coef[1] ** 2 + coef[2] ** 2) * p**2)   # ~ 1 / sigma_x^2 (common noise)
    phis, weights = np.array(phis), np.array(weights)
    lam = length / np.asarray(periods, float)
    f = np.argmax(periods)
    orders = np.arange(np.floor(lo / lam[f]) - 1, np.ceil(hi / lam[f]) + 2)
    x = (phis[f][None] / (2 * np.pi) + orders[:, None]) * lam[f]           # (orders, n)
    cost = np.zeros_like(x)
    for g in range(len(periods)):
        d = np.angle(np.exp(1j * (phis[g][None] - 2 * np.pi * periods[g] * x / length)))
        cost += weights[g] * (d * lam[g] / (2 * np.pi)) ** 2
    cost += 1e9 * np.maximum(np.maximum(lo - x, x - hi), 0) ** 2   # periodic twins: the one on the screen
    xb = x[np.argmin(cost, axis=0), np.arange(x.shape[1])]
    xs = [(phis[g] / (2 * np.pi) + np.rint(xb / lam[g] - phis[g] / (2 * np.pi))) * lam[g] for g in range(len(periods))]
    return np.sum(weights * np.array(xs), axis=0) / weights.sum(axis=0)


@settings(max_examples=25)
@given(seed=st.integers(0, 2**31), length=st.integers(300, 4000), snr=st.floats(30, 300), shifts=st.integers(4, 12),
       method=st.sampled_from(["probabilistic", "hierarchical"]))
@pytest.mark.slow  # > 100 s of a worker in the default suite (make test-slow)
def test_decoder_matches_brute_force(seed, length, snr, shifts, method):
    rng = np.random.default_rng(seed)
    periods = (1, 4, 16, 64)
    seq = make_sequence((length, 2), periods=periods, shifts=shifts, axes=("x",))
    n = 400
    x = rng.uniform(-0.5, length - 0.5, n)
    x[:40] = rng.uniform(-0.5, 3, 40)           # crowd the borders
    x[40:80] = rng.uniform(length - 3.5, length - 0.5, 40)
    A = rng.uniform(1000, 3000, n)
    B = A * rng.uniform(0.3, 0.9, n)
    # one noise level per image: the decoder pools its noise estimate over 5x5 neighbours, and the
    # 400 unrelated pixels of this 1 x 400 image are neighbours (snr is that of the mean modulation)
    sigma = np.full(n, B.mean() / snr)
    frames, by_group = [], {}
    for f in seq.frames:
        img = A + B * np.cos(2 * np.pi * f.periods * x / length + f.shift) + rng.normal(0, 1, n) * sigma
        frames.append((f.index, img.astype(np.float32)[None]))
        shifts_g, rows = by_group.get(f.periods, ([], []))
        by_group[f.periods] = (shifts_g + [f.shift], rows + [img])
    dec = decode_frames(seq, frames, DecodeOptions(method=method, threads=1))
    brute = _brute_force({p: (np.array(s), np.array(r)) for p, (s, r) in by_group.items()}, periods, length, -0.5, length - 0.5)
    got = dec.screen_xy[0, :, 0]
    ok = dec.valid[0]
    # within 1 px of the screen edge the fringe order is honestly ambiguous: the periodic twin of a
    # pixel at x = -0.4 lies at length - 0.4, a few sigma beyond the opposite edge
    near_edge = (x < 0.5) | (x > length - 1.5)
    assert (ok | near_edge).mean() > 0.97
    np.testing.assert_allclose(got[ok], brute[ok], atol=2e-3 * length / 64 / snr * 30 + 1e-4)
    assert np.all(np.abs(got[ok] - x[ok]) < 0.5 * length / 64)


def test_unwrap_extent_prior_at_the_border():
    """A pixel at x = 0.2 whose coarse phase noise wraps to 2 pi: hierarchical folds it back, the
    probabilistic decoder puts it right through the extent prior (and says it is sure)."""
    length = 3840
    periods = np.array([1, 4, 16, 64.0])
    x_true = 0.2
    coarse_error = -8.0  # px, i.e. the coarse phase reads x = -7.8 -> wraps to 3832.2
    phases = 2 * np.pi * periods * (x_true + np.array([coarse_error, 0.5, 0.1, 0.0])) / length
    sig = np.array([0.02, 0.02, 0.02, 0.02])
    for method in ("probabilistic", "hierarchical"):
        r = unwrap(np.mod(phases, 2 * np.pi)[:, None], sig[:, None], periods, length, (-0.5, length - 0.5), method)
        assert abs(r.coordinate[0] - x_true) < 0.05, method
        assert r.posterior[0] > 0.99


def test_ambiguous_order_is_flagged():
    """Coarse phases half a fine fringe off: no order is likely -> low posterior."""
    length, periods = 1000.0, np.array([1.0, 4, 16, 64])
    lam = length / periods
    x = 500.0 + np.array([0.5 * lam[1], 0, 0, 0])     # level-1 phase points between two orders
    phases = np.mod(2 * np.pi * periods * x / length, 2 * np.pi)[:, None]
    sig = (2 * np.pi * np.array([20.0, lam[1] / 6, 1, 0.1]) / lam)[:, None]  # noise that makes it a coin toss
    r = unwrap(phases, sig, periods, length, (-0.5, 999.5), "probabilistic")
    assert r.posterior[0] < 0.9


def _brute_posterior(phases, sigmas, periods, length, lo, hi):
    """Every combination of fringe orders of one pixel, scored ``-chi2 / 2 + log P(lo <= U <= hi)``
    (both edges): (coordinate of the best, its posterior)."""
    from scipy.special import log_ndtr, logsumexp

    lam = length / np.asarray(periods, float)
    sx = np.asarray(sigmas) * lam / (2 * np.pi)
    orders = []
    for f in range(len(lam)):   # every order whose coordinate comes within a fringe (+ 12 sigma) of the screen
        base = np.mod(phases[f], 2 * np.pi) / (2 * np.pi) * lam[f]
        n = np.arange(np.floor((lo - lam[f] - 12 * sx[f] - base) / lam[f]), np.ceil((hi + lam[f] + 12 * sx[f] - base) / lam[f]) + 1)
        orders.append(base + n * lam[f])
    x = np.stack([g.ravel() for g in np.meshgrid(*orders, indexing="ij")])   # (F, combinations)
    w = 1 / sx**2
    u = w @ x / w.sum()
    sd = 1 / np.sqrt(w.sum())
    chi2 = w @ (x - u) ** 2
    # a combination well inside the screen scores >= -chi2_in / 2 - 1e-6: the ones beyond chi2_in + 120
    # weigh < e^-60 of it, so the window (the slow part) is evaluated for the others only
    deep = (u > lo + 5 * sd) & (u < hi - 5 * sd)
    if deep.any():
        keep = chi2 < chi2[deep].min() + 120
        u, chi2 = u[keep], chi2[keep]
    inside = np.exp(log_ndtr((hi - u) / sd)) - np.exp(log_ndtr((lo - u) / sd))
    edge = np.minimum(hi - u, u - lo) / sd
    window = np.where(edge < -5, log_ndtr(edge), np.log(np.maximum(inside, 1e-300)))   # far outside: the tail
    score = -chi2 / 2 + window
    best = np.argmax(score)
    return u[best], np.exp(score[best] - logsumexp(score))


def _check_posterior_against_brute_force(rng, periods, length, n, noise):
    """Random pixels (borders crowded), per-frequency phase noise ``noise`` x U(0.5, 1.5) radians."""
    periods = np.asarray(periods, float)
    x = rng.uniform(-0.5, length - 0.5, n)
    x[: n // 10] = rng.uniform(-0.5, 2, n // 10)
    sig = noise * rng.uniform(0.5, 1.5, (len(periods), n))
    phases = 2 * np.pi * periods[:, None] * x / length + rng.normal(0, 1, sig.shape) * sig
    r = unwrap(np.mod(phases, 2 * np.pi), sig, periods, length, (-0.5, length - 0.5))
    brute = np.array([_brute_posterior(phases[:, j], sig[:, j], periods, length, -0.5, length - 0.5) for j in range(n)])
    # exact; the greedy fast path takes only pixels it proves above 1 - 1e-6, and reports them within 1e-6
    np.testing.assert_allclose(r.posterior, brute[:, 1], atol=1e-6)
    hard = brute[:, 1] < 0.999
    np.testing.assert_allclose(r.posterior[hard], brute[hard, 1], atol=1e-9, rtol=1e-9)
    sure = brute[:, 1] > 0.6     # below, two chains may tie within rounding
    np.testing.assert_allclose(r.coordinate[sure], brute[sure, 0], atol=1e-6)
    return r, brute


@pytest.mark.parametrize("periods, length, noise, n", [((1, 4, 16, 64), 1000, 0.05, 150), ((1, 4, 16, 64), 1000, 0.3, 150),
                                                       ((53, 58, 64), 1920, 0.15, 40), ((53, 58, 64), 1920, 0.25, 40)])
def test_posterior_is_exact(rng, periods, length, noise, n):
    """Classic and heterodyne sets against the enumeration of every order combination, at noise
    levels where posteriors spread over (0, 1): the posterior is exact, not a beam's lower bound
    (the beam of 3 chains reported 0.6 where the exact value is 0.99+ on heterodyne sets)."""
    r, brute = _check_posterior_against_brute_force(rng, periods, length, n, noise)
    assert np.mean(brute[:, 1] < 0.999) > (0 if noise < 0.1 else 0.1)   # the hard cases are there


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), periods=st.lists(st.floats(1, 24), min_size=2, max_size=3, unique=True),
       length=st.floats(150, 800), noise=st.floats(0.02, 0.3))
def test_posterior_is_exact_for_any_period_set(seed, periods, length, noise):
    _check_posterior_against_brute_force(np.random.default_rng(seed), periods, length, 30, noise)


def heterodyne_scene(rng, shape=(256, 320), modulation=(30, 90), noise=2.0):
    """Case B of issue #11, a quarter of its size: a 1920-column projector seen by an 8-bit camera
    (1280 x 1024 / 4), vertical fringes of 64, 58 and 53 periods, 4 shifts, phase offset -pi; a
    perspective view running off both screen edges, modulation 30-90 DN over a mean of 100, read
    noise 2 DN plus shot noise. Returns (sequence, frames, true x with NaN off the screen)."""
    periods, shifts = (64.0, 58.0, 53.0), 2 * np.pi * np.arange(4) / 4
    frames = [Frame(index=4 * g + k, axis="x", periods=p, shift=d) for g, p in enumerate(periods) for k, d in enumerate(shifts)]
    seq = PhaseSequence(screen_size=(1920, 1080), frames=frames, phase_offset=-np.pi)
    h, w = shape
    v, u = np.mgrid[:h, :w] / np.array([h, w])[:, None, None]
    x = 2011 * (0.02 + 0.96 * u + 0.05 * u * v) / (1 + 0.1 * u) - 40
    on = (x > -0.5) & (x < 1919.5)
    A = np.where(on, 100.0, 8.0)
    B = np.where(on, modulation[0] + (modulation[1] - modulation[0]) * (0.5 + 0.5 * np.cos(3 * u + 2 * v)), 0.0)
    images = []
    for f in frames:
        value = A + B * np.cos(2 * np.pi * f.periods * x / 1920 - np.pi + f.shift)
        value += rng.normal(0, 1, value.shape) * np.sqrt(noise**2 + 0.05 * value)
        images.append((f.index, np.clip(np.rint(value), 0, 255).astype(np.uint8)))
    return seq, images, np.where(on, x, np.nan)


def test_heterodyne_coverage(rng):
    """Case B: after the 53- and 58-period steps several fringe orders are still within ~2 sigma
    (most two-frequency posteriors < 0.9), the 64-period step rules them out. The exact posterior
    accepts >= 90 % of the region that passes every other test, without a wrong fringe order."""
    seq, images, truth = heterodyne_scene(rng)
    on = np.isfinite(truth)
    two = PhaseSequence(screen_size=seq.screen_size, frames=[f for f in seq.frames if f.periods != 64], phase_offset=-np.pi)
    first_steps = decode_frames(two, [(i, im) for i, im in images if i >= 4], DecodeOptions(min_posterior=0))
    region = decode_frames(seq, images, DecodeOptions(min_posterior=0)).valid & on
    assert region.sum() > 0.9 * on.sum()
    assert np.mean(first_steps.posterior[..., 0][region] < 0.9) > 0.5
    dec = decode_frames(seq, images)
    ok = dec.valid & on
    assert ok.sum() >= 0.9 * region.sum() and not (dec.valid & ~on).any()
    assert np.all(np.abs(dec.screen_xy[ok, 0] - truth[ok]) < 1920 / 64 / 2)   # no gross error
    assert np.median(np.abs(dec.screen_xy[ok, 0] - truth[ok]) / dec.sigma[ok, 0]) / 0.6745 < 1.2


def test_hierarchical_refuses_fringes_shorter_than_the_screen():
    """The classical chain cannot tell the coarse orders of a heterodyne set apart: it returned
    answers ~690 px off with posterior 1.0. Refused by name; its kernel's posterior is <= 1/2 there."""
    from patterns.unwrapping import unwrap_row

    seq = heterodyne_scene(np.random.default_rng(0), shape=(4, 4))[0]
    with pytest.raises(ValueError, match=r"'hierarchical' cannot decode axis x: its coarsest fringe is 36\.2 screen px.*"
                                         r"--method probabilistic"):
        PhaseDecoder(seq, (4, 4), DecodeOptions(method="hierarchical"))
    periods = np.array([53.0, 58, 64])
    x = np.array([100.0, 1000.0, 1700.0])
    phases = np.mod(2 * np.pi * periods[:, None] * x / 1920, 2 * np.pi)
    with pytest.raises(ValueError, match="hierarchical"):
        unwrap(phases, np.full((3, 3), 0.01), periods, 1920, (-0.5, 1919.5), "hierarchical")
    lam = 1920 / periods
    u, sd, post, chi2 = (np.empty(3) for _ in range(4))
    unwrap_row(phases, np.full((3, 3), 0.01) * (lam / (2 * np.pi))[:, None], lam, -0.5, 1919.5, 1920.0, True, True, u, sd, post, chi2)
    assert np.all(post <= 0.5)


# ----------------------------------------------------------------------------------------------
# simulator scenes


def _fisher_x(view, seq, sensor, screen, axis, poisson: bool):
    """Fisher information (1/px^2) of each pixel about its screen coordinate on ``axis``.

    ``poisson=False``: the noise of every frame is the sensor's sigma at the pixel's mean level,
    i.e. the bound ``sigma_x = sqrt(2 / N) sigma_I / B * lam / (2 pi)`` fused over frequencies.
    ``poisson=True``: each frame's own shot noise (the bound of an intensity-weighted estimator).
    """
    g = sensor.electrons(np.ones(view.screen_xy.shape[:2], np.float32)) * (sensor.max_dn / sensor.full_well_e)
    c = view.screen_xy[..., "xy".index(axis)]
    info = np.zeros_like(c)
    mean_level = g * (screen.black + (1 - screen.black) * 0.5)
    for f in seq.frames:
        if f.kind != "phase" or f.axis != axis:
            continue
        k = 2 * np.pi * f.periods / seq.length[axis]
        phase = k * c + f.shift
        mu = g * (screen.black + (1 - screen.black) * (0.5 + 0.5 * np.cos(phase)))
        dmu = g * (1 - screen.black) * 0.5 * np.sin(phase) * k
        info += dmu**2 / sensor.sigma_dn(mu if poisson else mean_level) ** 2
    return info


@pytest.fixture(scope="module")
def border_scene():
    """cam0 at 1/4 resolution, a full-HD monitor at 600 mm: all four screen borders and the dark
    background are in view."""
    rng = np.random.default_rng(7)
    screen = load_screen("monitor-27in-fhd")
    seq = make_sequence(screen.resolution, gamma=2.2, bit_depth=16)
    cam = load_rig()["cam0"].model.scaled(0.25)
    view = view_plane(cam, stage_poses(screen, [600.0])[0], screen)
    sensor = Sensor()
    frames = [(f.index, sensor.capture(view.sample(texture_luminance(render_frame(seq, f), screen), 0.02), rng))
              for f in seq.frames]
    return screen, seq, view, sensor, frames


@pytest.mark.parametrize("method", ["probabilistic", "hierarchical"])
def test_simulated_accuracy_and_validity(border_scene, method):
    screen, seq, view, sensor, frames = border_scene
    dec = decode_frames(seq, frames, DecodeOptions(method=method, saturation=sensor.max_dn))
    hit = view.hit
    assert 0.3 < hit.mean() < 0.9  # borders and background in view
    assert dec.agreement > 0.95 and dec.orientation > 0.99            # the captures match the sequence
    assert 0.8 < dec.scatter < 1.25                                   # ... and the noise estimate is right
    ok = dec.valid & hit
    assert ok.sum() / hit.sum() > 0.98                               # coverage of the visible screen
    assert (dec.valid & ~hit).sum() < 1e-3 * (~hit).sum()             # background marked valid
    err = dec.screen_xy[ok] - view.screen_xy[ok]
    fine = np.array(seq.screen_size) / 64
    assert (np.abs(err) > fine / 2).any(axis=1).sum() <= 1e-5 * ok.sum()   # gross errors, borders included
    border = np.zeros_like(hit)
    xy = view.screen_xy
    border[hit] = ((xy[hit] < 3) | (xy[hit] > np.array(seq.screen_size) - 3.5)).any(axis=1)
    assert (border & dec.valid).sum() > 200                           # the border strips are decoded ...
    assert np.all(np.abs(dec.screen_xy[border & dec.valid] - xy[border & dec.valid]) < 1.0)  # ... correctly
    inner = ok & ~border
    for a, axis in enumerate("xy"):
        crb = 1 / np.sqrt(_fisher_x(view, seq, sensor, screen, axis, poisson=False))[inner]
        e = np.abs(dec.screen_xy[inner, a] - xy[inner, a])
        assert np.median(e / crb) < 1.3 * 0.6745, axis               # within 1.3x of the Cramer-Rao bound
        # frame-by-frame shot noise: plain least squares (the default) gives up 1.34x at full
        # modulation; shot_noise=True recovers it (test_shot_noise_weighting_against_plain)
        crb_shot = 1 / np.sqrt(_fisher_x(view, seq, sensor, screen, axis, poisson=True))[inner]
        assert np.median(e / crb_shot) < 1.45 * 0.6745, axis
        ratio = np.median(e / dec.sigma[inner, a]) / 0.6745            # the reported sigma is honest
        assert 0.8 < ratio < 1.25, (axis, ratio)


def test_shot_noise_weighting_against_plain(border_scene):
    """The captures fitted plainly (shot_noise=False): 1.34x the bound with each frame's shot noise
    (the loss of unweighted least squares at full modulation; the default); weighted: within 1.1x;
    both sigmas honest."""
    screen, seq, view, sensor, frames = border_scene
    inner = view.hit & np.all((view.screen_xy > 3) & (view.screen_xy < np.array(seq.screen_size) - 3.5), axis=-1)
    ratios = {}
    for shot_noise in (True, False):
        dec = decode_frames(seq, frames, DecodeOptions(saturation=sensor.max_dn, shot_noise=shot_noise))
        ok = dec.valid & inner
        for a, axis in enumerate("xy"):
            crb_shot = 1 / np.sqrt(_fisher_x(view, seq, sensor, screen, axis, poisson=True))[ok]
            e = np.abs(dec.screen_xy[ok, a] - view.screen_xy[ok, a])
            ratios[shot_noise, axis] = np.median(e / crb_shot) / 0.6745
            assert 0.85 < np.median(e / dec.sigma[ok, a]) / 0.6745 < 1.15, (shot_noise, axis)
    for axis in "xy":
        assert ratios[True, axis] < 1.1 and 1.25 < ratios[False, axis] < 1.45, ratios


def test_uncompensated_gamma_and_blur(rng):
    """Gamma 2.2 not pre-compensated, optical blur, ambient light, a saturated patch: still no
    gross errors; clipped pixels invalid."""
    screen = load_screen("monitor-27in-fhd").scaled(0.5)
    seq = make_sequence(screen.resolution, white_black=True)
    cam = load_rig()["cam1"].model.scaled(0.125)
    view = view_plane(cam, stage_poses(screen, [300.0])[0], screen)
    sensor = Sensor(blur_sigma_px=1.0, exposure=0.9)
    h, w = view.screen_xy.shape[:2]
    yy, xx = np.mgrid[:h, :w]
    hot = (np.hypot(xx - w / 2, yy - h / 2) < h / 8).astype(np.float32)   # a specular reflection
    frames = []
    for f in seq.frames:
        lum = view.sample(texture_luminance(render_frame(seq, f), screen), 0.02)
        frames.append((f.index, sensor.capture(lum * (0.6 + 0.4 * xx / w) + 0.08 + 1.5 * hot, rng)))
    dec = decode_frames(seq, frames)   # clipping level detected from the data (12-bit, right-aligned)
    assert not dec.valid[hot > 0].any()
    assert dec.agreement > 0.95 and dec.orientation > 0.99
    ok = dec.valid & view.hit
    assert ok.sum() > 0.85 * (view.hit & (hot == 0)).sum()
    err = np.abs(dec.screen_xy[ok] - view.screen_xy[ok])
    assert np.all(err < 0.5 * np.array(seq.screen_size) / 64)
    assert np.median(err) < 0.1


def test_other_generator_convention(rng):
    """Frames made by another generator: sine fringes, phase decreasing along the axis, edge-of-pixel
    origin, periods counted over 1.25 x the width, 5 uneven shifts, shown in shuffled order."""
    w, h = 800, 600
    L = {"x": 1000.0, "y": 750.0}
    periods = (1.0, 3.5, 14.0, 56.0)
    shifts = np.array([0.0, 1.1, 2.5, 3.9, 5.0])
    specs = [(a, p, d) for a in "xy" for p in periods for d in shifts]
    order = rng.permutation(len(specs))
    frames = [Frame(index=int(i), axis=specs[i][0], periods=specs[i][1], shift=-specs[i][2]) for i in order]
    seq = PhaseSequence(screen_size=(w, h), frames=frames, sign=-1, phase_offset=-np.pi / 2,
                        origin={"x": -0.5, "y": -0.5}, length=L)
    # the "camera": an affine view of the screen, 200 x 150 pixels
    v, u = np.mgrid[:150, :200]
    truth = np.stack([20 + 3.6 * u + 0.3 * v, 15 + 3.9 * v - 0.05 * u], axis=-1)
    images = {}
    for i in order:
        axis, p, d = specs[i]
        c = truth[..., "xy".index(axis)]
        # the other generator's own formula: I = 0.5 + 0.4 sin(-2 pi p (c + 0.5) / L - d)
        val = 0.5 + 0.4 * np.sin(-2 * np.pi * p * (c + 0.5) / L[axis] - d)
        images[int(i)] = np.clip(np.rint(val * 4000 + rng.normal(0, 4, c.shape)), 0, 65535).astype(np.uint16)
    dec = decode_frames(seq, [(int(i), images[int(i)]) for i in rng.permutation(order)])
    assert dec.valid.mean() > 0.99 and dec.agreement > 0.95 and dec.orientation > 0.99
    np.testing.assert_allclose(dec.screen_xy[dec.valid], truth[dec.valid], atol=0.05)



@pytest.mark.parametrize("axis", ["x", "y"])
def test_one_axis_sequence_decodes_into_its_own_channel(rng, axis):
    """A sequence of one axis fills that axis's channel (0 = x, 1 = y) and leaves the other NaN;
    the y-only case used to write y into channel 0."""
    seq = make_sequence((640, 480), periods=(1, 8, 32), shifts=8, axes=(axis,))
    v, u = np.mgrid[:120, :160]
    truth = np.stack([30 + 3.5 * u + 0.2 * v, 20 + 3.4 * v - 0.1 * u], axis=-1)
    a = "xy".index(axis)
    images = []
    for f in seq.frames:
        theta = 2 * np.pi * f.periods * truth[..., a] / seq.extent(axis) + f.shift
        val = 0.5 + 0.4 * np.cos(theta)
        images.append((f.index, np.clip(np.rint(val * 4000 + rng.normal(0, 4, theta.shape)), 0, 65535).astype(np.uint16)))
    dec = decode_frames(seq, images)
    assert dec.valid.mean() > 0.99
    np.testing.assert_allclose(dec.screen_xy[..., a][dec.valid], truth[..., a][dec.valid], atol=0.05)
    assert np.isnan(dec.screen_xy[..., 1 - a]).all() and np.isnan(dec.sigma[..., 1 - a]).all()
    assert np.isfinite(dec.posterior[..., a][dec.valid]).all() and np.isnan(dec.posterior[..., 1 - a]).all()
    assert dec.agreement > 0.95 and np.isnan(dec.orientation)

def test_decoder_input_errors():
    seq = make_sequence((64, 32), periods=(1, 4), shifts=4)
    dec = PhaseDecoder(seq, (10, 12))
    with pytest.raises(ValueError, match="expected"):
        dec.add(0, np.zeros((10, 13), np.uint8))
    dec.add(0, np.zeros((10, 12), np.uint8))
    with pytest.raises(ValueError, match="added twice"):
        dec.add(0, np.zeros((10, 12), np.uint8))
    with pytest.raises(ValueError, match="not in the sequence"):
        dec.add(99, np.zeros((10, 12), np.uint8))
    with pytest.raises(ValueError, match="earlier frames are uint8"):
        dec.add(1, np.zeros((10, 12), np.uint16))
    with pytest.raises(ValueError, match=r"missing frames \[1, 2"):
        dec.result()
    three = make_sequence((64, 32), periods=(1, 4), shifts=3)
    d3 = PhaseDecoder(three, (2, 2))
    for f in three.frames:
        d3.add(f.index, np.full((2, 2), 100 + f.index, np.uint16))
    with pytest.raises(ValueError, match="no residual"):
        d3.result()
    with pytest.raises(ValueError, match="method must be"):
        DecodeOptions(method="spatial")


@pytest.mark.parametrize("shifts", [4, 8])
def test_default_frames_on_a_standard_monitor(tmp_path, rng, shifts):
    """`raxel patterns generate` without --gamma, shown on a gamma-2.2 monitor: with 4 or 8 shifts
    the harmonics of uncompensated frames made the reported sigma ~29x the true error and lost
    pixels; the default pre-compensation keeps the sigma honest and every pixel."""
    import cv2

    import cli
    from patterns import load_sequence

    screen = load_screen("monitor-27in-fhd").scaled(0.25)
    assert screen.gamma == 2.2
    assert cli.main(["patterns", "generate", "--screen", f"{screen.resolution[0]}x{screen.resolution[1]}",
                     "--periods", "1,4,16", "--shifts", str(shifts), "-o", str(tmp_path)]) == 0
    seq = load_sequence(tmp_path)
    cam = load_rig()["cam1"].model.scaled(0.0625)
    view = view_plane(cam, stage_poses(screen, [150.0])[0], screen)
    sensor = Sensor()
    frames = [(f.index, sensor.capture(view.sample(texture_luminance(cv2.imread(str(tmp_path / f"{f.index:04d}.png"),
                                                                                 cv2.IMREAD_UNCHANGED), screen), 0.02), rng))
              for f in seq.frames]
    dec = decode_frames(seq, frames, DecodeOptions(saturation=sensor.max_dn))
    ok = dec.valid & view.hit
    assert view.hit.mean() > 0.9 and ok.sum() > 0.98 * view.hit.sum()
    for a in range(2):
        ratio = np.median(np.abs(dec.screen_xy[ok, a] - view.screen_xy[ok, a]) / dec.sigma[ok, a]) / 0.6745
        assert 0.7 < ratio < 1.4, (a, ratio)


# ----------------------------------------------------------------------------------------------
# fusion of frequencies under real optics


@pytest.fixture(scope="module")
def tilted_view():
    """cam1 at 1/8 resolution, a half-size full-HD monitor at 300 mm tilted by 15 / 20 degrees
    (perspective: the blur kernel covers different screen lengths on its two sides)."""
    screen = load_screen("monitor-27in-fhd").scaled(0.5)
    cam = load_rig()["cam1"].model.scaled(0.125)
    return screen, view_plane(cam, stage_poses(screen, [300.0], tilt_deg=(15.0, -20.0, 3.0))[0], screen)


def _optics_captures(seq, screen, view, rng, blur=0.0, lag=0.0, sharpen=0.0):
    """12-bit captures through a camera defocus (Gaussian ``blur`` sigma, camera px), a display
    that still shows the fraction ``lag`` of the previous frame (response time), and an
    unsharp mask of amount ``sharpen`` (radius 1.5 px) applied by the camera."""
    import cv2

    sensor = Sensor(blur_sigma_px=blur)
    frames, previous = [], None
    for f in seq.frames:
        lum = texture_luminance(render_frame(seq, f), screen)
        shown = lum if previous is None else (1 - lag) * lum + lag * previous
        previous = lum
        img = sensor.capture(view.sample(shown, 0.02), rng).astype(np.float32)
        if sharpen:
            img += sharpen * (img - cv2.GaussianBlur(img, (0, 0), 1.5))
        frames.append((f.index, np.clip(np.rint(img), 0, sensor.max_dn).astype(np.uint16)))
    return frames


def _bias_in_sigma(dec, view):
    """Per axis: median of (decoded - truth) over the valid pixels / the median reported sigma."""
    ok = dec.valid & view.hit
    return np.array([np.median(dec.screen_xy[ok, a] - view.screen_xy[ok, a]) / np.median(dec.sigma[ok, a]) for a in range(2)])


@pytest.mark.parametrize("optics", [dict(blur=1.5), dict(blur=2.0), dict(blur=1.5, sharpen=1.0)])
def test_defocus_leaves_the_default_fusion_unbiased(tilted_view, rng, optics):
    """Simulated defocus (and a sharpening camera on top): with the default fusion the decoded
    coordinates stay within 0.1 sigma of the truth (median over the image, per axis), the
    frequencies show no systematic bias against each other, and sigma is honest."""
    screen, view = tilted_view
    seq = make_sequence(screen.resolution, periods=(1, 4, 16), shifts=8, gamma=screen.gamma, bit_depth=16)
    frames = _optics_captures(seq, screen, view, rng, **optics)
    dec = decode_frames(seq, frames, DecodeOptions(saturation=4095))
    assert (dec.valid & view.hit).sum() > 0.98 * view.hit.sum()
    assert np.all(np.abs(_bias_in_sigma(dec, view)) < 0.1)
    assert all(abs(v) < 0.1 for row in dec.bias.values() for v in row.values()) and dec.biased() == {}
    assert dec.fusion == {"x": "all", "y": "all"}
    finest = decode_frames(seq, frames, DecodeOptions(saturation=4095, fuse="finest"))
    for d in (dec, finest):   # sigma is honest for what is reported
        ok = d.valid & view.hit
        for a in range(2):
            ratio = np.median(np.abs(d.screen_xy[ok, a] - view.screen_xy[ok, a]) / d.sigma[ok, a]) / 0.6745
            assert 0.8 < ratio < 1.25, (d.fusion, a, ratio)


def test_biased_coarse_fringes_switch_auto_fusion_to_the_finest(tilted_view, rng):
    """A display that lags by 1 % of the previous frame shifts every phase by about the same
    angle, i.e. the coordinates of coarse fringes by more pixels: the frequencies disagree
    systematically (median normalised difference ~ -0.5 for every coarser one, 0 +- 0.02 by noise)
    although each pixel passes the chi-square test. "auto" then reports the finest frequency with
    its own (larger, honest) sigma, which is less biased than the fusion."""
    screen, view = tilted_view
    seq = make_sequence(screen.resolution, periods=(1, 4, 16), shifts=8, gamma=screen.gamma, bit_depth=16)
    frames = _optics_captures(seq, screen, view, rng, blur=1.0, lag=0.01)
    auto = decode_frames(seq, frames, DecodeOptions(saturation=4095))
    fused = decode_frames(seq, frames, DecodeOptions(saturation=4095, fuse="all"))
    finest = decode_frames(seq, frames, DecodeOptions(saturation=4095, fuse="finest"))
    assert auto.fusion == finest.fusion == {"x": "finest", "y": "finest"} and fused.fusion == {"x": "all", "y": "all"}
    assert fused.bias == auto.bias and set(auto.biased()) == {"x", "y"}
    assert all(v < -0.3 for row in auto.bias.values() for v in row.values())
    np.testing.assert_array_equal(auto.screen_xy, finest.screen_xy)
    assert (fused.valid == finest.valid).mean() > 0.999     # the fringe orders use every frequency in all modes
    ok = fused.valid & finest.valid
    s_fused, s_finest = np.median(fused.sigma[ok], axis=0), np.median(finest.sigma[ok], axis=0)
    assert np.all(s_finest > s_fused) and np.all(s_finest < 1.1 * s_fused)   # 1,4,16: fusion gains ~3 %
    assert np.all(np.abs(_bias_in_sigma(finest, view)) < 0.85 * np.abs(_bias_in_sigma(fused, view)))


@pytest.mark.parametrize("fuse", ["auto", "all"])
def test_cli_decode_warns_of_biased_coarse_fringes(tilted_view, rng, tmp_path, capsys, monkeypatch, fuse):
    """`raxel decode` names the biased periods, the value and what it did (auto) or what to do."""
    import cv2

    import cli

    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    screen, view = tilted_view
    seq = make_sequence(screen.resolution, periods=(1, 4, 16), shifts=8, gamma=screen.gamma, bit_depth=16)
    seq.save(tmp_path / "sequence.json")
    (tmp_path / "cap" / "pose_00").mkdir(parents=True)
    for i, img in _optics_captures(seq, screen, view, rng, lag=0.01):
        cv2.imwrite(str(tmp_path / "cap" / "pose_00" / f"{i:04d}.png"), img)
    assert cli.main(["decode", str(tmp_path / "cap"), "--sequence", str(tmp_path / "sequence.json"), "--saturation", "4095",
                     "--fuse", fuse, "-o", str(tmp_path / "r.h5")]) == 0
    err = capsys.readouterr().err
    assert "raxel: warning: " in err and "the coarser frequencies are biased against the finest" in err, err
    assert "x: 1 vs 16 periods -0." in err and "4 vs 16 periods -0." in err, err
    assert ("use --fuse finest" in err) == (fuse == "all") and ("from the finest frequency alone" in err) == (fuse == "auto")


@pytest.mark.parametrize("steepness", [0.0, 3.0, 6.0])
def test_heterodyne_s_shaped_response_keeps_coverage_and_honest_sigma(steepness):
    """Case B of issue #11 with an S-shaped camera response: 4 shifts alias its 3rd harmonic into
    every phase, the honest noise (0.3 DN here) then makes the frequencies disagree by 5-7x their
    noise, and the consistency test rejected most pixels (22 % valid at steepness 3). The decoder
    measures that systematic phase error from the disagreement and carries it in sigma: the
    coverage stays, no fringe order is wrong, and (decoded - truth) / sigma keeps a spread ~1."""
    periods, n = (64.0, 58.0, 53.0), 4
    frames = [Frame(index=i * n + k, axis="x", periods=p, shift=2 * np.pi * k / n)
              for i, p in enumerate(periods) for k in range(n)]
    seq = PhaseSequence(screen_size=(1920, 1080), frames=frames, phase_offset=-np.pi)
    v, u = np.mgrid[:96, :640].astype(np.float64)
    x = 300 + 2.2 * u + 0.04 * v
    rng = np.random.default_rng(1)

    def response(val):   # a logistic S-curve mapped onto [0, 1]; steepness 0: linear
        if steepness == 0:
            return val
        s = lambda t: 1 / (1 + np.exp(-steepness * (t - 0.5)))   # noqa: E731
        return (s(val) - s(0)) / (s(1) - s(0))

    images = []
    for f in frames:
        val = 0.5 + 0.4 * np.cos(2 * np.pi * f.periods * x / 1920 - np.pi + f.shift)
        img = 20 + 220 * response(val) + rng.normal(0, 0.3, x.shape)
        images.append((f.index, np.clip(np.rint(img), 0, 255).astype(np.uint8)))
    dec = decode_frames(seq, images)
    valid = dec.valid
    err = dec.screen_xy[..., 0] - x
    assert valid.mean() > 0.95 and dec.agreement > 0.95
    assert np.abs(err[valid]).max() < 0.5 * 1920 / 64   # no fringe-order error
    z = err[valid] / dec.sigma[..., 0][valid]
    assert 0.7 < np.std(z) < 1.3 and abs(np.median(z)) < 0.2
    if steepness == 0:
        assert dec.model_error["x"] == 0 and 0.8 < dec.scatter < 1.25
    else:
        assert dec.model_error["x"] > 0.01 and dec.scatter > 10   # the disagreement before the term


@pytest.mark.parametrize("method", ["probabilistic", "hierarchical"])
def test_unmodulated_background_keeps_the_invalid_conventions(border_scene, method):
    """The dark background fails the modulation test: it is invalid with NaN coordinates and
    sigmas, its posterior is that of the fixed input such pixels get (phase 0, phase sigma 1 rad at
    every frequency, unwrapped once instead of per pixel), and modulation and noise stay reported."""
    screen, seq, view, sensor, frames = border_scene
    dec = decode_frames(seq, frames, DecodeOptions(method=method, saturation=sensor.max_dn))
    background = ~view.hit
    assert background.mean() > 0.1
    assert dec.valid[background].mean() < 1e-3
    invalid = ~dec.valid
    assert np.isnan(dec.screen_xy[invalid]).all() and np.isnan(dec.sigma[invalid]).all()
    assert np.isfinite(dec.modulation).all() and np.isfinite(dec.noise).all()
    for a, axis in enumerate("xy"):
        periods = sorted(p for ax, p in seq.groups() if ax == axis)
        origin = seq.origin[axis]
        fixed = unwrap(np.zeros((len(periods), 1)), np.ones((len(periods), 1)), periods, seq.length[axis],
                       (-0.5 - origin, seq.extent(axis) - 0.5 - origin), method).posterior[0]
        same = dec.posterior[background, a] == np.float32(fixed)
        assert same.mean() > 0.99, (axis, same.mean())   # all but the screen's rim (blurred fringes)


@pytest.mark.parametrize("method, periods", [("probabilistic", (1.0, 8.0, 64.0)), ("hierarchical", (1.0, 8.0, 64.0)),
                                             ("probabilistic", (7.0, 8.0, 9.0))])   # spanning and heterodyne sets
def test_unwrapping_only_the_usable_pixels_changes_nothing(rng, method, periods):
    """The decoder unwraps only the pixels whose phases are usable and gives the others the result
    of the fixed input: bit for bit what unwrapping the whole row with that input in their place
    gives (the decoder did that before)."""
    from patterns.decode import _unwrap_fixed, _unwrap_good
    from patterns.unwrapping import TWO_PI, unwrap_row

    length, n = 1000.0, 3000
    lam = length / np.array(periods)
    lo, hi = -0.5, length - 0.5
    u = rng.uniform(lo, hi, n)
    sd = rng.choice([0.01, 0.05, 0.3], n)[None] * np.ones((len(lam), 1))
    phi = np.mod(TWO_PI * u / lam[:, None] + sd * rng.standard_normal((len(lam), n)), TWO_PI)
    sx = sd * (lam / TWO_PI)[:, None]
    good = rng.random(n) < 0.6
    good[:5] = False   # runs of unusable pixels at the start, the end and between
    good[-7:] = False
    good[1000:1400] = False
    hierarchical = method == "hierarchical"
    before_phi, before_sx = phi.copy(), sx.copy()
    before_phi[:, ~good] = 0.0
    before_sx[:, ~good] = (lam / TWO_PI)[:, None]
    expected = np.empty((4, n))
    unwrap_row(before_phi, before_sx, lam, lo, hi, length, hierarchical, True, *expected)
    fixed = np.empty(4)
    _unwrap_fixed(lam, lo, hi, length, hierarchical, True, fixed)
    got = np.empty((4, n))
    _unwrap_good(phi, sx, good, lam, lo, hi, length, hierarchical, True, fixed, *got)
    np.testing.assert_array_equal(got, expected)
    all_good = np.empty((4, n))
    _unwrap_good(phi, sx, np.ones(n, bool), lam, lo, hi, length, hierarchical, True, fixed, *all_good)
    whole = np.empty((4, n))
    unwrap_row(phi, sx, lam, lo, hi, length, hierarchical, True, *whole)
    np.testing.assert_array_equal(all_good, whole)


@pytest.mark.parametrize("shifts, steepness", [(4, 6.0), (8, 12.0)])
def test_harmonics_warning_names_what_the_shifts_alias(shifts, steepness):
    """A logistic S-shaped response: N equally spaced shifts alias its harmonics of orders N - 1
    and N + 1 into the phase, and the warning says so for the capture's own N, advising N + 4 or
    more shifts - it advised "8 or more shifts" to captures that had 8."""
    from patterns.commands import _harmonics_warning

    seq = make_sequence((640, 480), periods=(1, 4, 16), shifts=shifts, axes=("x",))
    v, u = np.mgrid[:96, :160]
    x = 10 + 3.8 * u + 0.1 * v
    s = lambda t: 1 / (1 + np.exp(-steepness * (t - 0.5)))   # noqa: E731
    rng = np.random.default_rng(0)
    images = []
    for f in seq.frames:
        val = 0.5 + 0.4 * np.cos(2 * np.pi * f.periods * x / 640 + f.shift)
        img = 100 + 3000 * (s(val) - s(0)) / (s(1) - s(0)) + rng.normal(0, 1, x.shape)
        images.append((f.index, np.clip(np.rint(img), 0, 65535).astype(np.uint16)))
    dec = decode_frames(seq, images)
    assert dec.scatter > 10   # the aliased harmonics bias the phases far beyond the 1 DN noise
    text = _harmonics_warning(dec, seq)
    assert f"that {shifts} shifts alias into the phase (orders {shifts - 1}, {shifts + 1})" in text, text
    assert f"capture with {shifts + 4} or more equally spaced shifts (they alias orders {shifts + 3} and {shifts + 5}" in text, text
    assert f"with {shifts} or more" not in text and "8 or more shifts" not in text, text
