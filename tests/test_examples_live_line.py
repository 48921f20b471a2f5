"""live-line: RANSAC line fit under outliers, binocular ranging of a line (two ways), rotation, EPnP."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from examples import live_line
from rigs import PinholeCamera, make_transform, rotvec_to_matrix
from triangulate import fit_line_ransac, line_from_parallel_views, line_from_views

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


def test_live_line_against_truth():
    result = live_line.run(2)
    rep = live_line.report(result)
    t = rep["truth"]
    assert 55 < t["rotvec_x_deg"] < 70 and 10 < t["rotvec_z_deg"] < 20  # the paper's kind of angles (63.21, 15.02)
    for name, m in rep["methods"].items():
        # the masks' boundary noise (~0.5 px) over a ~500 px line: direction to ~0.1 deg, distance to ~1 %
        assert abs(m["distance_err_mm"]) < 0.01 * t["distance_mm"], name
        assert m["direction_err_deg"] < 0.5, name
    # 0.3 px on 4 points 200 mm apart at ~600 mm: ~1 mm in depth, 1-2 deg in rotation
    assert rep["epnp"]["translation_err_mm"] < 15 and rep["epnp"]["rotation_err_deg"] < 5
