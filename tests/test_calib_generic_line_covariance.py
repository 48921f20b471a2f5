"""The per-pixel line fit against Monte Carlo: its reported covariance, and its efficiency against
generalised least squares with the full 2x2 residual covariance of every observation.

A field-edge ray (slopes 0.55, 0.40) seen at 10 poses 250-650 mm away, the screens square to z
(0 deg) or all tilted by 30 deg about axes that turn from pose to pose, with independent decoder
noise in screen x and y (the registration stores no cross term: x and y are decoded from separate
fringe sequences). On a tilted screen each lateral residual sees both screen axes, so the x and y
residuals of one observation are correlated (here up to -0.54); the fit takes x and y separately,
and its covariance carries the x-y cross block those correlations induce.
"""

from __future__ import annotations

import numpy as np
import pytest

from calib.intrinsic_generic.lines import fit_lines, fit_round, residual_variance, screen_points
from rigs.transforms import rotvec_to_matrix

LINE = np.array([0.3, -0.2, 0.55, 0.40])  # (ox, oy) mm, (a, b)
SIGMA_MM = 0.01
TRIALS = 40_000
Z_MM = 600.0
AT_Z = np.array([[1.0, 0.0, Z_MM, 0.0], [0.0, 1.0, 0.0, Z_MM]])  # line -> lateral point at Z_MM


def _poses(tilt_deg: float, k: int = 10):
    rng = np.random.default_rng(0)
    R = np.stack([rotvec_to_matrix(np.radians(tilt_deg) * np.array([np.cos(2.4 * i), np.sin(2.4 * i), 0.0]))
                  for i in range(k)])
    t = np.column_stack([rng.uniform(-20, 20, k), rng.uniform(-20, 20, k), np.linspace(250, 650, k)])
    return R, t


def _screen_points_of_line(R, t):
    """(K, 2) mm where LINE crosses each screen, in the screen's frame."""
    o, d = np.array([LINE[0], LINE[1], 0.0]), np.array([LINE[2], LINE[3], 1.0])
    n = R[:, :, 2]
    X = o + (((t - o) * n).sum(axis=1) / (n @ d))[:, None] * d
    return np.einsum("kji,kj->ki", R, X - t)[:, :2]


def _gls(P, V):
    """Generalised least-squares lines (n, 4) and covariances (n, 4, 4) of points P (K, n, 3) with
    the 2x2 residual covariance V (K, n, 3) (x, y, xy) of every observation."""
    W = np.linalg.inv(np.stack([np.stack([V[..., 0], V[..., 2]], -1), np.stack([V[..., 2], V[..., 1]], -1)], -2))
    J = np.zeros(P.shape[:2] + (2, 4))
    J[..., 0, 0] = J[..., 1, 1] = 1.0
    J[..., 0, 2] = J[..., 1, 3] = P[..., 2]
    N = np.einsum("knai,knab,knbj->nij", J, W, J)
    rhs = np.einsum("knai,knab,knb->ni", J, W, P[..., :2])
    return np.linalg.solve(N, rhs[..., None])[..., 0], np.linalg.inv(N)


def _trial(tilt_deg: float):
    R, t = _poses(tilt_deg)
    k = len(R)
    rng = np.random.default_rng(7)
    S = _screen_points_of_line(R, t)[:, None, :] + rng.normal(0.0, SIGMA_MM, (k, TRIALS, 2))
    sig = np.full((k, TRIALS, 2), SIGMA_MM)
    P = screen_points(S, R, t)
    m = np.ones((k, TRIALS), bool)
    first = fit_round(P, sig, R, m)  # as calibrate_generic: the weights from the slopes of a first fit
    fit = fit_round(P, sig, R, m, first.lines[:, 2:])
    # the same fit from fit_lines, given the residuals' variances and xy covariance
    again = fit_lines(P, residual_variance(R, sig, first.lines[:, 2:], cross=True), m)
    assert np.allclose(again.covariance, fit.cov, rtol=1e-12, atol=0) and np.array_equal(again.lines, fit.lines)
    gls = None
    for _ in range(2):
        V = residual_variance(R, sig, fit.lines[:, 2:] if gls is None else gls[0][:, 2:], cross=True)
        gls = _gls(P, V)
    return fit, gls


def _lateral_cov(C):
    return AT_Z @ C @ AT_Z.T


@pytest.fixture(scope="module", params=[0.0, 30.0], ids=["square", "tilt30"])
def trial(request):
    return request.param, _trial(request.param)


def test_reported_covariance_matches_monte_carlo(trial):
    """The reported 2x2 covariance of the ray's point at 600 mm equals the Monte-Carlo one within
    4 standard errors of the Monte-Carlo estimate (its own sampling error), element by element;
    at 30 deg the x-y correlation is about -0.16, which a fit without the cross block reports as 0."""
    tilt, (fit, gls) = trial
    d = (fit.lines - LINE) @ AT_Z.T  # (TRIALS, 2) mm
    mc = np.cov(d.T)
    reported = _lateral_cov(np.median(fit.cov, axis=0))
    se = np.sqrt((np.outer(np.diag(mc), np.diag(mc)) + mc**2) / TRIALS)  # standard error of a sample covariance
    assert np.all(np.abs(reported - mc) < 4 * se), (tilt, reported, mc, se)
    rho = mc[0, 1] / np.sqrt(mc[0, 0] * mc[1, 1])
    if tilt == 0.0:
        assert abs(rho) < 4 / np.sqrt(TRIALS)  # square screens: x and y independent
    else:
        assert rho < -0.1  # the cross block matters here


def test_separate_fit_efficiency_against_gls(trial):
    """Efficiency of fitting x and y separately: the Monte-Carlo variance of the point at 600 mm
    against the generalised least-squares fit on the same draws. Square screens: the same estimate
    (no correlation); 30 deg: the separate fit's variance is 1.10x the GLS one (trace; measured
    1.099 at 100 000 draws), i.e. 4.7 % in sigma; asserted within [1.05, 1.15]."""
    tilt, (fit, gls) = trial
    sep = np.cov(((fit.lines - LINE) @ AT_Z.T).T)
    best = np.cov(((gls[0] - LINE) @ AT_Z.T).T)
    ratio = np.trace(sep) / np.trace(best)
    if tilt == 0.0:
        assert abs(ratio - 1) < 1e-9
        assert np.allclose(fit.lines, gls[0], rtol=0, atol=1e-9)
    else:
        assert 1.05 < ratio < 1.15, ratio
        # GLS's own reported covariance is honest too (the reference is right)
        mc_gls = best
        rep_gls = _lateral_cov(np.median(gls[1], axis=0))
        se = np.sqrt((np.outer(np.diag(mc_gls), np.diag(mc_gls)) + mc_gls**2) / TRIALS)
        assert np.all(np.abs(rep_gls - mc_gls) < 4 * se)
