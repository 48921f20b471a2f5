"""closest_point / point_covariance (rigs.rays, re-exported by triangulate) against closed forms,
brute-force minimisation and Monte Carlo."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.optimize import minimize

from rigs.rays import STATUS, closest_point, point_covariance


def rays_through(points, origins, rng=None, sigma_mm=0.0):
    """Rays from ``origins`` (N, C, 3) through ``points`` (N, 3), optionally displaced by sigma_mm."""
    d = points[:, None, :] - origins
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    o = origins.copy()
    if sigma_mm:
        o = o + rng.normal(0, sigma_mm, o.shape)  # lateral offset of the lines (along-ray part is harmless)
    return o, d


def cameras_around(n, c, rng, radius=600.0):
    """(n, c, 3) camera centres on a sphere cap above the origin."""
    az = rng.uniform(0, 2 * np.pi, (n, c))
    el = rng.uniform(np.deg2rad(35), np.deg2rad(80), (n, c))
    return radius * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=2)


def test_exact_rays_meet_at_the_point(rng):
    X = rng.uniform(-100, 100, (500, 3))
    o, d = rays_through(X, cameras_around(500, 3, rng), rng)
    x, rmse = closest_point(o, d)
    np.testing.assert_allclose(x, X, atol=1e-9)
    assert np.all(rmse < 1e-9)


def test_matches_brute_force_minimisation(rng):
    X = rng.uniform(-100, 100, (20, 3))
    o, d = rays_through(X, cameras_around(20, 4, rng), rng, sigma_mm=0.5)
    w = rng.uniform(0.2, 3.0, (20, 4))
    x, rmse = closest_point(o, d, w)
    for i in range(20):
        def cost(p):
            v = p - o[i]
            r = v - (v * d[i]).sum(1)[:, None] * d[i]
            return (w[i] * (r * r).sum(1)).sum()
        best = minimize(cost, X[i], method="BFGS", options={"gtol": 1e-12}).x
        np.testing.assert_allclose(x[i], best, atol=1e-6)
        assert rmse[i] == pytest.approx(np.sqrt(cost(x[i]) / w[i].sum()), rel=1e-9)


def test_rmse_matches_injected_noise(rng):
    # lateral noise sigma per axis on each line: E[distance^2 to the lines] ~ 2 sigma^2 (C - 3/2) / C ... use
    # the exact statistic: the mean squared residual of a 3-parameter LS fit with 2 constraints per ray
    n, c, sigma = 20000, 4, 0.3
    X = rng.uniform(-100, 100, (n, 3))
    o, d = rays_through(X, cameras_around(n, c, rng), rng, sigma_mm=sigma)
    x, rmse = closest_point(o, d)
    dof = 2 * c - 3
    assert np.mean(rmse**2) * c == pytest.approx(sigma**2 * dof, rel=0.03)
    cov = point_covariance(o, d, x, sigma_mm=sigma)
    err = x - X
    # Mahalanobis distances are chi2 with 3 dof: mean 3
    m = np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err)
    assert m.mean() == pytest.approx(3.0, rel=0.05)


def test_angular_sigma_covariance_matches_monte_carlo(rng):
    X = np.array([[10.0, -20.0, 50.0]])
    centres = cameras_around(1, 3, rng)
    sigma_rad = 2e-4
    trials = 4000
    pts = []
    for _ in range(trials):
        o, d = rays_through(X, centres, rng)
        d = d + rng.normal(0, sigma_rad, d.shape)
        pts.append(closest_point(o, d)[0][0])
    pts = np.array(pts)
    o, d = rays_through(X, centres, rng)
    cov = point_covariance(o, d, X, sigma_rad=sigma_rad)[0]
    emp = np.cov(pts.T)
    np.testing.assert_allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(cov)), rtol=0.1)


def test_weights_follow_the_trusted_ray(rng):
    X = np.zeros((1, 3))
    o, d = rays_through(X, cameras_around(1, 3, rng), rng)
    o[0, 0] += [0.0, 0.0, 1.0]  # move ray 0 by 1 mm (not along itself in general)
    x_even, _ = closest_point(o, d)
    x_trust, _ = closest_point(o, d, np.array([[1.0, 1e6, 1e6]]))
    assert np.linalg.norm(x_trust) < 1e-5 < np.linalg.norm(x_even)


def test_nan_rays_are_ignored_and_two_rays_suffice(rng):
    X = rng.uniform(-100, 100, (50, 3))
    o, d = rays_through(X, cameras_around(50, 4, rng), rng)
    o[:, 0] = np.nan
    d[::2, 3] = np.nan
    x, rmse, info = closest_point(o, d, return_info=True)
    np.testing.assert_allclose(x, X, atol=1e-9)
    assert list(np.unique(info.n_rays)) == [2, 3]
    assert not info.used[:, 0].any()


def test_single_ray_parallel_and_behind_are_nan_with_a_reason(rng):
    o = np.zeros((3, 2, 3))
    d = np.zeros((3, 2, 3))
    # point 0: only one ray
    o[0, 0], d[0, 0] = [0, 0, 0], [0, 0, 1]
    o[0, 1], d[0, 1] = np.nan, np.nan
    # point 1: parallel rays 10 mm apart
    o[1, 0], d[1, 0] = [0, 0, 0], [0, 0, 1]
    o[1, 1], d[1, 1] = [10, 0, 0], [0, 0, 1]
    # point 2: rays that meet behind their origins
    o[2, 0], d[2, 0] = [-10, 0, 0], [-1, 0, 1]
    o[2, 1], d[2, 1] = [10, 0, 0], [1, 0, 1]
    x, rmse, info = closest_point(o, d, return_info=True)
    assert np.isnan(x).all() and np.isnan(rmse).all()
    assert info.reasons == [STATUS[1], STATUS[2], STATUS[3]]
    assert info.n_rays.tolist() == [1, 2, 2]
    x2, _ = closest_point(o[2:], d[2:], allow_behind=True)
    np.testing.assert_allclose(x2[0], [0, 0, -10], atol=1e-12)


def test_min_angle_threshold_is_the_two_ray_angle():
    def two_rays(angle):
        o = np.array([[[0.0, 0, 0], [0.0, 0, 0]]])
        d = np.array([[[0.0, 0, 1], [np.sin(angle), 0, np.cos(angle)]]])
        o[0, 1] = -d[0, 1] * 100 + [0, 1e-3, 0]  # second ray starts 100 mm back, 1 um off
        return o, d
    ok, _, info_ok = closest_point(*two_rays(1.2e-3), return_info=True, min_angle=1e-3, allow_behind=True)
    bad, _, info_bad = closest_point(*two_rays(0.8e-3), return_info=True, min_angle=1e-3, allow_behind=True)
    assert np.isfinite(ok).all() and info_ok.status[0] == 0
    assert np.isnan(bad).all() and info_bad.status[0] == 2
    assert 0 < info_bad.conditioning[0] < info_ok.conditioning[0] < 1 / 3


def test_robust_drops_the_outlier_ray(rng):
    n = 300
    X = rng.uniform(-100, 100, (n, 3))
    o, d = rays_through(X, cameras_around(n, 4, rng), rng, sigma_mm=0.02)
    bad = rng.integers(0, 4, n)
    d[np.arange(n), bad] += rng.normal(0, 0.02, (n, 3))  # a wrong match: ~1 deg off
    x_plain, rmse_plain = closest_point(o, d)
    x, rmse, info = closest_point(o, d, return_info=True, max_rmse_mm=0.1)
    assert np.median(np.linalg.norm(x_plain - X, axis=1)) > 1.0
    assert np.all(~info.used[np.arange(n), bad])
    assert np.all(info.n_rays == 3)
    assert np.percentile(np.linalg.norm(x - X, axis=1), 99) < 0.2


def test_bad_input_raises():
    o = np.zeros((4, 2, 3))
    with pytest.raises(ValueError, match=r"origins must be \(N, C, 3\)"):
        closest_point(np.zeros((4, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="directions must have the shape"):
        closest_point(o, np.zeros((4, 3, 3)))
    with pytest.raises(ValueError, match=r"weights must be \(N, C\)"):
        closest_point(o, o + 1, np.ones(4))
    with pytest.raises(ValueError, match="weights must be >= 0"):
        closest_point(o, o + 1, -np.ones((4, 2)))
    with pytest.raises(ValueError, match="max_rmse_mm must be > 0"):
        closest_point(o, o + 1, max_rmse_mm=0)
    with pytest.raises(ValueError, match=r"points must be \(N, 3\)"):
        point_covariance(o, o + 1, np.zeros((3, 3)))


def test_empty_input_gives_empty_output():
    x, rmse = closest_point(np.zeros((0, 3, 3)), np.zeros((0, 3, 3)))
    assert x.shape == (0, 3) and rmse.shape == (0,)


@given(
    seed=st.integers(0, 2**32 - 1),
    n_rays=st.integers(2, 6),
    sigma=st.floats(0.0, 1.0),
    drop=st.floats(0.0, 0.6),
)
def test_property_random_geometry_noise_and_nan(seed, n_rays, sigma, drop):
    rng = np.random.default_rng(seed)
    n = 64
    X = rng.uniform(-150, 150, (n, 3))
    o, d = rays_through(X, cameras_around(n, n_rays, rng), rng, sigma_mm=sigma)
    mask = rng.random((n, n_rays)) < drop
    o[mask] = np.nan
    x, rmse, info = closest_point(o, d, return_info=True)
    usable = (~mask).sum(axis=1)
    assert np.array_equal(info.n_rays, usable)
    assert np.array_equal(info.status == 1, usable < 2)
    ok = info.status == 0
    assert np.isfinite(x[ok]).all() and np.isnan(x[~ok]).all()
    # the solution is a stationary point: the weighted sum of perpendicular residuals vanishes
    for i in np.flatnonzero(ok)[:10]:
        u = info.used[i]
        v = x[i] - o[i, u]
        r = v - (v * d[i, u]).sum(1)[:, None] * d[i, u]
        assert np.linalg.norm(r.sum(0)) < 1e-8 * (1 + np.abs(o[i, u]).max())
        assert rmse[i] == pytest.approx(np.sqrt((r * r).sum(1).mean()), rel=1e-9, abs=1e-12)
    # error bounded by noise over the geometry: cameras 600 mm away, >= 2 rays
    if sigma == 0:
        np.testing.assert_allclose(x[ok], X[ok], atol=1e-7)
