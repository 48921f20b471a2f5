"""Straight lines: RANSAC + least-squares image lines under outliers, and ranging a 3D line from two views."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rigs import PinholeCamera, make_transform, rotvec_to_matrix
from triangulate import fit_line_3d, fit_line_ransac, line_from_parallel_views, line_from_views

CAM = PinholeCamera((800, 600), [[900.0, 0, 399.5], [0, 900.0, 299.5], [0, 0, 1]])


@given(angle=st.floats(0, np.pi), offset=st.floats(-50, 50), outliers=st.floats(0.0, 0.6), seed=st.integers(0, 10**6))
def test_ransac_line_under_outliers(angle, offset, outliers, seed):
    rng = np.random.default_rng(seed)
    d = np.array([np.cos(angle), np.sin(angle)])
    n = np.array([-d[1], d[0]])
    k = 300
    t = rng.uniform(-200, 200, k)
    inl = np.array([400.0, 300.0]) + offset * n + t[:, None] * d + rng.normal(0, 1.0, (k, 1)) * n
    out = rng.uniform([0, 0], [800, 600], (int(outliers * k), 2))
    line = fit_line_ransac(np.vstack([inl, out]), 4.0, rng=rng)
    # 1 px noise on 300 points: the direction to ~1/sqrt(300) / 200 rad; outliers within 4 px add a little
    assert abs(line.direction @ n) < 0.01
    assert abs(line.distance(np.array([[400.0, 300.0]]) + offset * n)[0]) < 0.5
    assert line.inliers[:k].mean() > 0.99


def test_ransac_rejects_too_few_points():
    with pytest.raises(ValueError, match="needs >= 10 points"):
        fit_line_ransac(np.zeros((3, 2)), 1.0)


@given(rv=st.tuples(st.floats(-1.2, 1.2), st.floats(-0.3, 0.3)), dist=st.floats(800, 3000), b=st.floats(50, 300))
def test_parallel_ranging_equals_general_stereo(rv, dist, b):
    """Triangle similarity (Z = f b / d on matched rows) and the plane intersection agree on an ideal parallel rig."""
    d = rotvec_to_matrix(np.array([rv[0], 0.0, rv[1]])) @ np.array([0.0, 1.0, 0.0])
    z = np.array([0.0, 0.0, 1.0])
    foot = z - (z @ d) * d
    foot *= dist / np.linalg.norm(foot)
    pts = foot + np.linspace(-300, 300, 2)[:, None] * d
    lines = []
    for cx in (0.0, b):
        uv = CAM.project(pts - [cx, 0, 0])
        lines.append(fit_line_ransac(np.vstack([uv, uv.mean(0)] * 5), 0.1, min_inliers=2))
    general = line_from_views(CAM, CAM, make_transform(np.eye(3), [b, 0, 0]), *lines)
    parallel, _ = line_from_parallel_views(*lines, np.linspace(100, 500, 20), focal_px=900.0, principal_point=(399.5, 299.5),
                                           baseline_mm=b)
    assert abs(abs(general.direction @ parallel.direction) - 1) < 1e-9
    assert general.distance_to(np.zeros(3)) == pytest.approx(dist, rel=1e-6)
    assert parallel.distance_to(np.zeros(3)) == pytest.approx(dist, rel=1e-6)


def test_line_3d_and_errors(rng):
    d = np.array([1.0, 2.0, 2.0]) / 3
    p = np.array([10.0, -5.0, 300.0]) + np.linspace(-100, 100, 50)[:, None] * d
    line = fit_line_3d(p + rng.normal(0, 0.1, p.shape))
    assert abs(abs(line.direction @ d) - 1) < 1e-5  # 0.1 mm over 200 mm
    assert line.distance_to(p[0]) < 0.1 and line.rms_mm == pytest.approx(0.1 * np.sqrt(2), rel=0.3)
    with pytest.raises(ValueError, match="needs >= 2 finite points"):
        fit_line_3d(np.full((3, 3), np.nan))
    horizontal = fit_line_ransac(np.column_stack([np.arange(20.0), np.full(20, 5.0)]), 1.0)
    with pytest.raises(ValueError, match="lies in an epipolar plane"):
        line_from_views(CAM, CAM, make_transform(np.eye(3), [100.0, 0, 0]), horizontal, horizontal)
    with pytest.raises(ValueError, match="only 0 rows with positive disparity"):
        line_from_parallel_views(horizontal, horizontal, [1.0, 2.0], focal_px=900.0, principal_point=(0, 0), baseline_mm=1.0)


def test_band_fit_leaves_out_a_blob_touching_the_band():
    """A 12 px wide band (a thick object's mask) with a 30 px blob on one side near its end: the plain
    refit is pulled towards the blob (0.5 px at the end), the band refit drops the blob's stretch."""
    vv, uu = np.mgrid[0:600, 0:400].astype(float)
    band = np.abs(uu - (100 + 0.3 * vv)) <= 6
    blob = (uu - (100 + 0.3 * 100 + 20)) ** 2 + (vv - 100) ** 2 <= 15**2
    m = band | blob
    uv = np.column_stack([uu[m], vv[m]])
    truth_n = np.array([1.0, -0.3]) / np.hypot(1.0, 0.3)
    axis = np.array([[100 + 0.3 * v, v] for v in (0.0, 300.0, 600.0)])  # points on the true axis
    plain = fit_line_ransac(uv, 12.0)
    banded = fit_line_ransac(uv, 12.0, band_bin_px=6.0)
    assert np.abs(banded.distance(axis)).max() < 0.1 < 0.3 < np.abs(plain.distance(axis)).max()
    assert abs(banded.direction @ truth_n) < 2e-4 < 5e-4 < abs(plain.direction @ truth_n)
    with pytest.raises(ValueError, match="band_bin_px must be > 0"):
        fit_line_ransac(uv, 12.0, band_bin_px=0.0)
