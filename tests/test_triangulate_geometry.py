"""Consumer geometry: curves through keypoints, end tangents, frames, grasp poses, rotations, PnP."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rigs import load_rig, rotvec_to_matrix
from triangulate import (
    curve_from_keypoints, curve_through, end_tangent, grasp_pose, rotation_between, solve_pnp, tangent_angles,
    wire_end_frame,
)


def helix(s):
    return np.column_stack([40 * np.cos(s / 40), 40 * np.sin(s / 40), 0.3 * s + 50])


def test_curve_from_keypoints_of_the_simulated_rig():
    rig = load_rig().scaled(0.25)
    s = np.linspace(0, 60, 4)
    keypoints = helix(s)
    curve = curve_from_keypoints(rig, {n: rig.project(n, keypoints) for n in rig.names})
    np.testing.assert_allclose(curve.points, keypoints, atol=1e-6)
    np.testing.assert_allclose(curve(curve.s), keypoints, atol=1e-6)
    # natural spline: zero second derivative at both ends
    np.testing.assert_allclose(curve.derivative(curve.s[[0, -1]], 2), 0, atol=1e-9)
    dense = helix(np.linspace(0, 60, 200))
    true_len = np.linalg.norm(np.diff(dense, axis=0), axis=1).sum()
    assert curve.length_mm == pytest.approx(true_len, rel=0.01)
    bad = {n: rig.project(n, keypoints) for n in rig.names}
    bad["cam1"][2] = bad["cam2"][2] = np.nan
    with pytest.raises(ValueError, match=r"keypoint\(s\) \[2\] could not be triangulated"):
        curve_from_keypoints(rig, bad)


def test_curve_through_checks_its_points():
    with pytest.raises(ValueError, match="needs >= 2 finite points"):
        curve_through([[0, 0, 0], [np.nan, 0, 0]])
    with pytest.raises(ValueError, match="consecutive curve points coincide"):
        curve_through([[0, 0, 0], [0, 0, 0], [1, 0, 0]])
    c = curve_through([[0, 0, 0], [10, 0, 0]])
    np.testing.assert_allclose(c([5.0]), [[5, 0, 0]])
    assert np.isnan(c.rmse).all() and c.length_mm == pytest.approx(10)


def test_end_tangent_of_a_parabola_is_exact():
    x = np.linspace(0, 30, 7)
    pts = np.column_stack([x, 0.02 * x**2, -0.01 * x**2 + 5])
    t = end_tangent(pts, "last")
    expected = np.array([1, 0.04 * 30, -0.02 * 30])
    np.testing.assert_allclose(t, expected / np.linalg.norm(expected), atol=1e-9)
    t0 = end_tangent(pts, "first")
    np.testing.assert_allclose(t0, [-1, 0, 0], atol=1e-9)
    alpha, beta = tangent_angles(t)
    assert alpha == pytest.approx(np.arctan(1.2)) and beta == pytest.approx(np.arctan(-0.6))
    with pytest.raises(ValueError, match=">= 3 points"):
        end_tangent(pts[:2])


def test_end_tangent_on_a_noisy_helix_is_close(rng):
    s = np.linspace(0, 30, 12)
    pts = helix(s) + rng.normal(0, 0.02, (12, 3))
    d = helix(np.array([30.0 + 1e-4]))[0] - helix(np.array([30.0]))[0]
    t = end_tangent(pts, "last", n_fit=6)
    assert np.degrees(np.arccos(np.dot(t, d / np.linalg.norm(d)))) < 2.0


def test_wire_end_frame_and_grasp_pose_are_right_handed():
    T = wire_end_frame([1, 2, 3], [0, 0, 2], [1, 0, 1])
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1)
    np.testing.assert_allclose(R[:, 0], [0, 0, 1]) and np.testing.assert_allclose(R[:, 2], [1, 0, 0], atol=1e-12)
    with pytest.raises(ValueError, match="parallel to the tangent"):
        wire_end_frame([0, 0, 0], [0, 0, 1], [0, 0, 5])
    G = grasp_pose([0, 0, 10], [30, 0, 40])
    np.testing.assert_allclose(G[:3, 3], [20, 0, 30])
    np.testing.assert_allclose(G[:3, :3], np.eye(3), atol=1e-12)
    with pytest.raises(ValueError, match="aligned with base z"):
        grasp_pose([0, 0, 0], [0, 0, 5])


@given(a=st.lists(st.floats(-1, 1), min_size=3, max_size=3), b=st.lists(st.floats(-1, 1), min_size=3, max_size=3))
def test_rotation_between_takes_a_onto_b(a, b):
    a, b = np.array(a), np.array(b)
    if np.linalg.norm(a) < 1e-3 or np.linalg.norm(b) < 1e-3:
        return
    r = rotation_between(a, b)
    np.testing.assert_allclose(rotvec_to_matrix(r) @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-9)
    assert np.linalg.norm(r) <= np.pi + 1e-12


def test_rotation_between_opposite_and_equal():
    r = rotation_between([1, 0, 0], [-2, 0, 0])
    assert np.linalg.norm(r) == pytest.approx(np.pi)
    np.testing.assert_allclose(rotvec_to_matrix(r) @ [1, 0, 0], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rotation_between([0, 1, 0], [0, 3, 0]), 0)


def test_solve_pnp_is_re_exported_from_rigs():
    import rigs.pnp

    assert solve_pnp is rigs.pnp.solve_pnp
