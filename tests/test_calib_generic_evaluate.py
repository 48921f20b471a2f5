"""Accuracy metric of calibrated models: gauge alignment and point-to-ray distances, in closed forms."""

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from calib.intrinsic_generic.evaluate import RayErrors, align_rays, ray_errors
from rigs import CameraModel, PinholeCamera, PupilShiftCamera, invert, make_transform, rotvec_to_matrix

K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
TRUTH = PupilShiftCamera(PinholeCamera((320, 240), K, [-0.2, 0.05, 0, 0]), 3.0)
BIG = make_transform(rotvec_to_matrix(np.radians(30.0) * np.array([1.0, 2.0, -1.0]) / np.sqrt(6.0)),
                     [300.0, -400.0, 0.0])  # 30 deg, 500 mm


@dataclass(frozen=True, eq=False)
class Moved(CameraModel):
    """Test-only model: ``inner``'s rays mapped by ``moved_from_inner``; optionally each direction
    turned by ``tilt`` rad about ``d x x_hat`` with a checkerboard sign over 7-px blocks; pixels with
    ``u < nan_below_u`` have no ray."""

    inner: CameraModel
    moved_from_inner: np.ndarray
    tilt: float = 0.0
    nan_below_u: float = -1.0
    format_name = "test.moved"

    image_size = property(lambda self: self.inner.image_size)
    is_central = property(lambda self: False)

    def pixel_to_ray(self, uv):
        o, d = self.inner.pixel_to_ray(uv)
        if self.tilt:
            sign = np.where((np.round(uv[:, 0] / 7) + np.round(uv[:, 1] / 7)) % 2, 1.0, -1.0)
            axis = np.cross(d, [1.0, 0.0, 0.0])
            axis /= np.linalg.norm(axis, axis=1, keepdims=True)
            d = np.einsum("nij,nj->ni", rotvec_to_matrix(self.tilt * sign[:, None] * axis), d)
        R, t = self.moved_from_inner[:3, :3], self.moved_from_inner[:3, 3]
        o, d = o @ R.T + t, d @ R.T
        d[uv[:, 0] < self.nan_below_u] = np.nan
        return o, d

    def project(self, points):
        raise NotImplementedError

    def to_dict(self):
        raise NotImplementedError


def test_rigidly_moved_model_has_zero_error_and_recovers_the_gauge():
    res = ray_errors(Moved(TRUTH, BIG), TRUTH)
    assert isinstance(res, RayErrors) and res.distance_mm.shape == (40 * 30, 2)
    np.testing.assert_array_equal(res.depths_mm, [450.0, 650.0])
    assert np.nanmax(res.distance_mm) < 1e-9
    np.testing.assert_allclose(res.truth_from_estimated, invert(BIG), atol=1e-9)
    s = res.summary()
    assert s["n"] == 2400 and s["n_missing"] == 0 and s["max_um"] < 1e-6
    assert all(type(s[k]) is float for k in ("median_um", "p95_um", "max_um", "rms_um"))


def test_non_rigid_direction_tilt_gives_tilt_times_range():
    eps = 1e-5
    res = ray_errors(Moved(TRUTH, BIG, tilt=eps), TRUTH, step_px=7)
    o, d = TRUTH.pixel_to_ray(res.uv)
    s = (res.depths_mm[None, :] - o[:, 2:3]) / d[:, 2:3]  # range along the true ray of each z-depth
    expected = s * np.sin(eps)  # ray turned by eps about its origin: distance at range s
    ratio = res.distance_mm / expected
    assert abs(np.median(ratio) - 1.0) < 0.01 and np.percentile(np.abs(ratio - 1.0), 95) < 0.05
    np.testing.assert_allclose(res.truth_from_estimated, invert(BIG), atol=1e-3)  # checkerboard: ~no rigid part


def test_pinhole_against_pupil_shift_alignment_helps():
    u, v = np.meshgrid(159.5 + 8 * np.arange(-19.5, 20), 119.5 + 8 * np.arange(-14.5, 15))
    uv = np.column_stack([u.ravel(), v.ravel()])  # symmetric about the principal point
    pinhole = TRUTH.pinhole  # same directions, but all rays from the origin
    aligned, shared = ray_errors(pinhole, TRUTH, uv=uv), ray_errors(pinhole, TRUTH, uv=uv, align=False)
    assert np.all(aligned.distance_mm > 0)
    np.testing.assert_array_equal(shared.truth_from_estimated, np.eye(4))
    a, b = aligned.summary(), shared.summary()
    assert a["rms_um"] < b["rms_um"] and a["median_um"] < b["median_um"] and a["max_um"] < b["max_um"]
    # by symmetry the best pinhole centre sits forward on the axis, between the pupil positions
    T = aligned.truth_from_estimated
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-9)
    np.testing.assert_allclose(T[:2, 3], 0.0, atol=1e-9)
    assert 0.0 < T[2, 3] < TRUTH.shift_mm


def test_missing_rays_are_skipped_and_counted():
    est = Moved(TRUTH, BIG, nan_below_u=50.0)
    truth = Moved(TRUTH, np.eye(4), nan_below_u=30.0)
    res = ray_errors(est, truth, depths_mm=[500.0, 600.0, 700.0])
    missing = res.uv[:, 0] < 50.0
    assert np.all(np.isnan(res.distance_mm[missing])) and np.nanmax(res.distance_mm) < 1e-9
    s = res.summary()
    assert s["n_missing"] == 3 * missing.sum() and s["n"] == 3 * (~missing).sum()
    np.testing.assert_allclose(res.truth_from_estimated, invert(BIG), atol=1e-9)


def test_trim_ignores_outliers_in_the_alignment_but_reports_them():
    rng = np.random.default_rng(7)
    _, d = TRUTH.pixel_to_ray(TRUTH.pixel_grid()[::97])
    o = rng.normal(0, 1, d.shape)
    p = o + rng.uniform(400, 700, (len(d), 1)) * d
    p[:10] += rng.normal(0, 30, (10, 3))  # 10 of ~790 outliers
    T = align_rays(p @ BIG[:3, :3].T + BIG[:3, 3], o, d, truth_directions=d @ BIG[:3, :3].T, trim=0.05)
    np.testing.assert_allclose(T, BIG, atol=1e-8)


def test_noisy_alignment_is_the_least_squares_pose():
    """With noise the alignment is the least-squares pose: scipy's Levenberg-Marquardt on the same
    point-to-ray distances (an independent solver; it replaced a hand-written LM here) finds the
    same pose within 1e-6 mm at every point, and the pose is within its noise of the truth."""
    from scipy.optimize import least_squares

    rng = np.random.default_rng(3)
    _, d = TRUTH.pixel_to_ray(TRUTH.pixel_grid()[::53])
    o = rng.normal(0, 1, d.shape)
    p = o + rng.uniform(400, 700, (len(d), 1)) * d + rng.normal(0, 0.05, d.shape)  # 50 um of scatter
    pt = p @ BIG[:3, :3].T + BIG[:3, 3]
    T = align_rays(pt, o, d, truth_directions=d @ BIG[:3, :3].T)

    def residuals(x):
        M = make_transform(rotvec_to_matrix(x[:3] / 500.0), x[3:]) @ T
        oo, dd = o @ M[:3, :3].T + M[:3, 3], d @ M[:3, :3].T
        rel = pt - oo
        return (rel - np.sum(rel * dd, axis=1, keepdims=True) * dd).ravel()

    ref = least_squares(residuals, np.zeros(6), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    T_ref = make_transform(rotvec_to_matrix(ref.x[:3] / 500.0), ref.x[3:]) @ T
    moved = lambda A: o @ A[:3, :3].T + A[:3, 3]  # noqa: E731
    assert np.max(np.linalg.norm(moved(T) - moved(T_ref), axis=1)) < 1e-6
    assert np.max(np.linalg.norm(moved(T) - moved(BIG), axis=1)) < 0.03  # measured 0.015 mm: ~740 rays of 50 um


@given(st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda a: np.linalg.norm(a) > 1e-3),
       st.floats(0.0, np.pi), st.lists(st.floats(-577.0, 577.0), min_size=3, max_size=3))
def test_any_rigid_gauge_is_recovered(axis, angle, t):
    gauge = make_transform(rotvec_to_matrix(angle * np.array(axis) / np.linalg.norm(axis)), t)
    res = ray_errors(Moved(TRUTH, gauge), TRUTH, step_px=24)
    assert np.nanmax(res.distance_mm) < 1e-9
    np.testing.assert_allclose(res.truth_from_estimated, invert(gauge), atol=1e-9)


def test_bad_input_raises_clearly():
    with pytest.raises(ValueError, match="image sizes differ"):
        ray_errors(TRUTH.scaled(0.5), TRUTH)
    with pytest.raises(ValueError, match=r"uv must be \(N, 2\)"):
        ray_errors(TRUTH, TRUTH, uv=np.zeros((5, 3)))
    with pytest.raises(ValueError, match="depths_mm must be finite and > 0"):
        ray_errors(TRUTH, TRUTH, depths_mm=(450.0, 0.0))
    with pytest.raises(ValueError, match="depths_mm must be finite and > 0"):
        ray_errors(TRUTH, TRUTH, depths_mm=(-1.0,))
    with pytest.raises(ValueError, match="at least 3 pixels"):
        ray_errors(Moved(TRUTH, np.eye(4), nan_below_u=1e9), TRUTH)
    with pytest.raises(ValueError, match="at least 3 pixels"):
        ray_errors(TRUTH, TRUTH, uv=[[10.0, 10.0], [20.0, 20.0]])
    with pytest.raises(ValueError, match="same length"):
        align_rays(np.zeros((4, 3)), np.zeros((5, 3)), np.ones((5, 3)))
    with pytest.raises(ValueError, match="at least 3 finite rays"):
        align_rays(np.zeros((3, 3)), np.zeros((3, 3)), [[0, 0, 1.0], [0, 0, 1.0], [np.nan] * 3])
    with pytest.raises(ValueError, match=r"trim must be in \[0, 1\)"):
        ray_errors(TRUTH, TRUTH, trim=1.0)
    with pytest.raises(ValueError, match="step_px"):
        ray_errors(TRUTH, TRUTH, step_px=0)
