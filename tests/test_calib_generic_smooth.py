"""B-spline smoothing of per-pixel fields: exact polynomial reproduction, noise reduction, holes,
weights, evaluation and derivatives, bad input, and the full-resolution budget."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from calib.intrinsic_generic.smooth import BSplineField, fit_bspline_field

CUBIC_TERMS = [(i, j) for i in range(4) for j in range(4) if i + j <= 3]


def grid(W, H):
    v, u = np.mgrid[0:H, 0:W].astype(float)
    return u, v


def cubic(coeffs, u, v, W, H):
    """Cubic polynomial in (u, v) (normalised to about [-0.5, 0.5]) with 10 coefficients."""
    x, y = (u - W / 2) / W, (v - H / 2) / H
    return sum(c * x**i * y**j for c, (i, j) in zip(coeffs, CUBIC_TERMS))


def rel_error(fit, truth):
    return np.abs(fit - truth).max() / np.abs(truth).max()


def test_cubic_reproduced_exactly(rng):
    W, H = 90, 70
    u, v = grid(W, H)
    truth = np.dstack([cubic(rng.normal(size=10), u, v, W, H) for _ in range(3)])
    truth[..., 2] += 600.0  # an offset like a ray parameter in mm
    field = fit_bspline_field(truth, np.ones((H, W)), knot_spacing_px=9.0, smoothness=1e-15)
    assert field.coefficients.shape == (8 + 3, 10 + 3, 3)
    assert rel_error(field.evaluate_grid(), truth) < 1e-9
    # per-channel weights take the per-channel path and give the same answer
    field_c = fit_bspline_field(truth, np.ones((H, W, 3)), knot_spacing_px=9.0, smoothness=1e-15)
    assert rel_error(field_c.evaluate_grid(), truth) < 1e-9


@given(
    st.integers(20, 120),
    st.integers(20, 120),
    st.floats(4.0, 40.0),
    st.lists(st.floats(-10.0, 10.0), min_size=10, max_size=10),
)
def test_property_cubic_reproduction(W, H, spacing, coeffs):
    coeffs = np.array(coeffs)
    coeffs[0] += 1.0 + np.abs(coeffs).sum()  # keep the field away from zero: a relative error is meaningful
    u, v = grid(W, H)
    truth = cubic(coeffs, u, v, W, H)[..., None]
    field = fit_bspline_field(truth, np.ones((H, W)), knot_spacing_px=spacing, smoothness=1e-16)
    assert rel_error(field.evaluate_grid(), truth) < 1e-9


def smooth_field(u, v, W, H):
    x, y = u / W, v / H
    return np.dstack([
        np.sin(2 * np.pi * x) + 0.5 * np.cos(3 * np.pi * y) + 0.3 * x * x - 0.2 * x * y,
        0.7 * np.sin(2 * np.pi * (x + y)) + y * y,
    ])


def test_noise_is_averaged_down(rng):
    """The fit is linear in the data: fit(truth + noise) = fit(truth) + fit(noise). Its hat matrix
    has eigenvalues in [0, 1], so E |fit(noise)|^2 summed over pixels <= sigma^2 * ncoef: the RMS
    of the fitted noise is at most sigma * sqrt(ncoef / npixels) (+30 % for the chi-square spread
    with ncoef ~ 400 degrees of freedom, whose relative sd is sqrt(2 / 400) = 7 %)."""
    W, H, spacing, sigma = 160, 120, 8.0, 0.05
    u, v = grid(W, H)
    truth = smooth_field(u, v, W, H)
    noise = rng.normal(0.0, sigma, truth.shape)
    weights = np.full((H, W), 1.0 / sigma**2)
    fitted = fit_bspline_field(truth + noise, weights, spacing).evaluate_grid()
    bias = fit_bspline_field(truth, weights, spacing).evaluate_grid() - truth
    ncoef = (math.ceil(H / spacing) + 3) * (math.ceil(W / spacing) + 3)
    bound = sigma * math.sqrt(ncoef / (W * H))
    assert bound < 0.2 * sigma
    assert np.abs(bias).max() < 0.01 * sigma  # low frequencies: the spline represents them well
    for c in range(truth.shape[2]):
        rms = np.sqrt(np.mean((fitted[..., c] - truth[..., c]) ** 2))
        assert rms < 1.3 * bound + np.sqrt(np.mean(bias[..., c] ** 2))
        assert rms > 0.5 * bound  # the bound is not vacuous: most of the ncoef modes are fitted


def test_hole_and_border_band_are_filled():
    W, H, spacing = 128, 96, 8.0
    u, v = grid(W, H)
    weights = np.ones((H, W))
    hole = (u - 70) ** 2 + (v - 45) ** 2 < 25**2  # about 6 cells across
    weights[hole] = 0
    band = weights.copy()
    band[:, :20] = 0
    band[-16:, :] = 0
    coeffs = np.array([1.0, -3.0, 0.5, 0.0, 2.0, -2.0, 0.0, 1.0, 0.0, 0.0])
    # a cubic inside the hole: the penalty's Euler-Lagrange operator (a discrete biharmonic) is
    # zero on cubics, so the hole is filled with the cubic itself
    f3 = cubic(coeffs + np.array([0, 0, 0, -1, 0, 2, 0, 0, -1, 1]), u, v, W, H)
    g = fit_bspline_field(np.where(weights > 0, f3, np.nan)[..., None], weights, spacing).evaluate_grid()[..., 0]
    assert np.abs(g - f3)[hole].max() < 1e-5 * np.ptp(f3)
    # a plane (not penalised) through the hole and the border band: exact everywhere
    plane = 1.0 + 0.02 * u - 0.03 * v
    g = fit_bspline_field(np.where(band > 0, plane, np.nan)[..., None], band, spacing).evaluate_grid()[..., 0]
    assert rel_error(g, plane) < 1e-9
    # a quadratic in the band is extrapolated about linearly from the data edge, a distance d plus
    # the two cells whose coefficients the data constrain only partly: error <= |Hessian| (d + 2h)^2 / 2
    f2 = cubic(coeffs, u, v, W, H)  # 1 - 3y + y^2/2 + 2x - 2xy + x^2
    g = fit_bspline_field(np.where(band > 0, f2, np.nan)[..., None], band, spacing).evaluate_grid()[..., 0]
    fxx, fxy, fyy = 2 * coeffs[7] / W**2, coeffs[5] / (W * H), 2 * coeffs[2] / H**2  # per px^2
    hessian = np.array([[fxx, fxy], [fxy, fyy]])
    d = math.hypot(20, 16) + 2 * spacing
    assert np.isfinite(g).all()
    assert np.abs(g - f2).max() < np.abs(np.linalg.eigvalsh(hessian)).max() * d**2 / 2
    assert np.abs(g - f2)[band > 0].max() < 1e-3 * np.ptp(f2)


def test_weights_are_honoured(rng):
    W, H = 50, 40
    u, v = grid(W, H)
    data = smooth_field(u, v, W, H) + rng.normal(0, 0.1, (H, W, 2))
    weights = rng.uniform(0.2, 3.0, (H, W))
    base = fit_bspline_field(data, weights, 6.0, 1e-4).coefficients
    # every observation twice = each once with twice the weight; the penalty is relative to the data
    np.testing.assert_allclose(fit_bspline_field(data, 2 * weights, 6.0, 1e-4).coefficients, base, rtol=1e-10, atol=1e-12)
    # (H, W, C) weights equal in every channel = shared (H, W) weights
    per_channel = np.repeat(weights[..., None], 2, axis=2)
    np.testing.assert_allclose(fit_bspline_field(data, per_channel, 6.0, 1e-4).coefficients, base, rtol=1e-10, atol=1e-12)
    # outliers (and NaNs) with weight 0 have no effect
    out = rng.random((H, W)) < 0.1
    w0 = np.where(out, 0.0, weights)
    clean = fit_bspline_field(data, w0, 6.0, 1e-4).coefficients
    spoiled = data.copy()
    spoiled[out] = 1e6
    spoiled[out & (u < 25)] = np.nan
    np.testing.assert_array_equal(fit_bspline_field(spoiled, w0, 6.0, 1e-4).coefficients, clean)


def test_matches_dense_weighted_least_squares(rng):
    """Closed forms of the weighted fit. One cell (knots wider than the image) spans the bicubic
    polynomials, so the fit is the weighted least-squares bicubic; with several cells the fit is
    the dense weighted least squares on the design matrix evaluated basis by basis."""
    W, H = 30, 25
    u, v = grid(W, H)
    data = rng.normal(size=(H, W, 1))
    weights = rng.uniform(0.0, 2.0, (H, W))
    sw = np.sqrt(weights.ravel())[:, None]
    x, y = (u.ravel() - W / 2) / W, (v.ravel() - H / 2) / H
    mono = np.stack([x**i * y**j for i in range(4) for j in range(4)], axis=1)
    sol = np.linalg.lstsq(sw * mono, sw[:, 0] * data.ravel(), rcond=None)[0]
    fit = fit_bspline_field(data, weights, 40.0, 1e-18).evaluate_grid()[..., 0]
    np.testing.assert_allclose(fit.ravel(), mono @ sol, atol=1e-7)

    field = fit_bspline_field(data, weights, 7.0, 1e-18)
    ny, nx, _ = field.coefficients.shape
    design = np.empty((H * W, ny * nx))
    for k in range(ny * nx):
        onehot = np.zeros(ny * nx)
        onehot[k] = 1
        design[:, k] = BSplineField((W, H), 7.0, onehot.reshape(ny, nx, 1)).evaluate_grid().ravel()
    sol = np.linalg.lstsq(sw * design, sw[:, 0] * data.ravel(), rcond=None)[0]
    np.testing.assert_allclose(field.evaluate_grid().ravel(), design @ sol, atol=1e-7)


def test_evaluate_and_derivatives(rng):
    W, H = 41, 33
    u, v = grid(W, H)
    coeffs = rng.normal(size=10)
    truth = cubic(coeffs, u, v, W, H)
    field = fit_bspline_field(np.dstack([truth, smooth_field(u, v, W, H)]), np.ones((H, W)), 5.0, 1e-3)
    g = field.evaluate_grid()
    uv = np.column_stack([u.ravel(), v.ravel()])
    np.testing.assert_allclose(field.evaluate(uv), g.reshape(-1, 3), atol=1e-12)
    val, du, dv = field.evaluate_with_derivatives(uv)
    np.testing.assert_allclose(val, g.reshape(-1, 3), atol=1e-12)
    # derivatives against central differences at random points (error ~ step^2 |f'''|)
    pts = np.column_stack([rng.uniform(0, W - 1, 200), rng.uniform(0, H - 1, 200)])
    step = 1e-4
    _, du, dv = field.evaluate_with_derivatives(pts)
    fd_u = (field.evaluate(pts + [step, 0]) - field.evaluate(pts - [step, 0])) / (2 * step)
    fd_v = (field.evaluate(pts + [0, step]) - field.evaluate(pts - [0, step])) / (2 * step)
    np.testing.assert_allclose(du, fd_u, atol=1e-8)
    np.testing.assert_allclose(dv, fd_v, atol=1e-8)
    # and against the closed form of the exactly reproduced cubic (channel 0), smoothing aside
    exact = fit_bspline_field(truth[..., None], np.ones((H, W)), 5.0, 1e-15)
    _, du, dv = exact.evaluate_with_derivatives(pts)
    x, y = (pts[:, 0] - W / 2) / W, (pts[:, 1] - H / 2) / H
    dx = sum(c * i * x ** max(i - 1, 0) * y**j for c, (i, j) in zip(coeffs, CUBIC_TERMS)) / W
    dy = sum(c * j * x**i * y ** max(j - 1, 0) for c, (i, j) in zip(coeffs, CUBIC_TERMS)) / H
    np.testing.assert_allclose(du[:, 0], dx, atol=1e-9 * np.abs(coeffs).sum())
    np.testing.assert_allclose(dv[:, 0], dy, atol=1e-9 * np.abs(coeffs).sum())
    # NaN rows outside the image or for non-finite input; the image edges are inside
    bad = np.array([[-0.51, 3], [W - 0.49, 3], [3, -0.6], [3, H], [np.nan, 1], [1, np.inf]])
    edges = np.array([[-0.5, -0.5], [W - 0.5, H - 0.5]])
    assert np.isnan(field.evaluate(bad)).all()
    assert np.isfinite(field.evaluate(edges)).all()
    for part in field.evaluate_with_derivatives(np.vstack([bad, edges])):
        assert np.isnan(part[:6]).all() and np.isfinite(part[6:]).all()


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(values=np.zeros((10, 12))), "values must be"),
        (dict(weights=np.ones((10, 11))), "weights must have shape"),
        (dict(weights=np.ones((10, 12, 3))), "weights must have shape"),
        (dict(weights=-np.ones((10, 12))), "finite and >= 0"),
        (dict(weights=np.full((10, 12), np.nan)), "finite and >= 0"),
        (dict(weights=np.zeros((10, 12))), "all weights are zero"),
        (dict(weights=np.eye(10, 12)), "lie on one line"),
        (dict(knot_spacing_px=0.0), "knot_spacing_px"),
        (dict(knot_spacing_px=-4.0), "knot_spacing_px"),
        (dict(knot_spacing_px=np.inf), "knot_spacing_px"),
        (dict(smoothness=0.0), "smoothness"),
        (dict(values=np.full((10, 12, 2), np.nan)), "finite wherever"),
    ],
)
def test_bad_input(change, message):
    args = dict(values=np.zeros((10, 12, 2)), weights=np.ones((10, 12)), knot_spacing_px=4.0, smoothness=1e-6)
    args.update(change)
    with pytest.raises(ValueError, match=message):
        fit_bspline_field(**args)


def test_bad_channel_and_field_shape():
    weights = np.ones((10, 12, 2))
    weights[..., 1] = 0
    with pytest.raises(ValueError, match="in channel 1"):
        fit_bspline_field(np.zeros((10, 12, 2)), weights, 4.0)
    BSplineField((12, 10), 4.0, np.zeros((6, 6, 1)))  # 3 x 3 cells of 4 px cover 12 x 10 px
    with pytest.raises(ValueError, match="do not cover"):
        BSplineField((12, 10), 4.0, np.zeros((5, 7, 1)))


@pytest.mark.slow
def test_full_resolution_budget():
    """4056 x 3040 x 4 channels, shared weights, 32 px knots: fit + evaluate_grid < 60 s, < 3 GB."""
    import resource
    import time
    import tracemalloc

    W, H = 4056, 3040
    u = np.arange(W, dtype=float)[None, :, None]
    v = np.arange(H, dtype=float)[:, None, None]
    values = np.sin(u / 700.0 + np.array([0.0, 1.0, 2.0, 3.0])) + np.cos(v / 500.0) + 600.0 * (np.arange(4) == 3)
    values += np.random.default_rng(0).normal(0, 1e-3, values.shape)
    weights = np.full((H, W), 1e6)
    with open("/proc/self/statm") as f:
        rss_before = int(f.read().split()[1]) * resource.getpagesize()
    tracemalloc.start()
    t0 = time.perf_counter()
    field = fit_bspline_field(values, weights, 32.0)
    grid_values = field.evaluate_grid()
    elapsed = time.perf_counter() - t0
    traced_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    rss_peak_extra = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - rss_before
    print(f"\nfull resolution: {elapsed:.1f} s, traced peak {traced_peak / 1e9:.2f} GB, "
          f"peak RSS above start {rss_peak_extra / 1e9:.2f} GB")
    assert grid_values.shape == (H, W, 4)
    assert np.abs(grid_values - values).max() < 0.01
    assert elapsed < 60
    assert traced_peak < 3e9 and rss_peak_extra < 3e9


def test_surface_variance_matches_monte_carlo():
    """The variance the spline reports at every pixel against the scatter of the fitted surface
    over 300 draws of values with variances 1 / w (a hole of zero weight filled by the spline):
    mean ratio within 5 % (the draws' own scatter, per pixel ~8 %, averages over 1230 pixels),
    and no pixel beyond the draws' 5-sigma band."""
    from calib.intrinsic_generic.smooth import fit_bspline_field_with_variance

    rng = np.random.default_rng(0)
    H, W = 30, 41
    w = rng.uniform(0.5, 2.0, (H, W))
    w[5:9, 10:20] = 0.0
    truth = (np.sin(np.arange(W) / 9.0)[None, :] * np.cos(np.arange(H) / 7.0)[:, None])[..., None]
    _, var = fit_bspline_field_with_variance(truth, w, knot_spacing_px=8)
    noise = np.where(w > 0, 1.0 / np.sqrt(np.where(w > 0, w, 1.0)), 0.0)[..., None]
    draws = np.array([fit_bspline_field(truth + rng.normal(size=(H, W, 1)) * noise, w, knot_spacing_px=8).evaluate_grid()[..., 0]
                      for _ in range(300)])
    ratio = draws.var(axis=0) / var
    assert abs(ratio.mean() - 1) < 0.05, ratio.mean()
    assert np.all(np.abs(ratio - 1) < 5 * np.sqrt(2 / 300)), (ratio.min(), ratio.max())
    # fewer coefficients than the cap: the variance; more: None (the caller keeps a larger one)
    assert fit_bspline_field_with_variance(truth, w, knot_spacing_px=8, max_coefficients=10)[1] is None
