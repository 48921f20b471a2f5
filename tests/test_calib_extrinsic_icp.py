"""Kabsch registration and point-to-line ICP: closed-form and property tests."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.extrinsic_icp import point_to_line_icp, rigid_fit
from rigs import make_transform, rotvec_to_matrix

vec3 = st.tuples(*[st.floats(-1.0, 1.0)] * 3)


def _transform(rvec, t):
    return make_transform(rotvec_to_matrix(np.array(rvec) * 3.0), np.array(t) * 500.0)


@settings(max_examples=50, deadline=None)
@given(vec3, vec3, st.integers(0, 10_000))
def test_rigid_fit_recovers_random_transforms(rvec, t, seed):
    T = _transform(rvec, t)
    src = np.random.default_rng(seed).uniform(-100, 100, (20, 3))
    dst = src @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(rigid_fit(src, dst), T, atol=1e-8)


@settings(max_examples=25, deadline=None)
@given(vec3, vec3, st.integers(0, 10_000))
def test_icp_recovers_a_perturbed_pose_of_non_central_rays(rvec, t, seed):
    """Rays with scattered origins (non-central) through known points; ICP from a start up to
    ~1.7 degrees and 5 mm off returns the true pose."""
    rng = np.random.default_rng(seed)
    camera_from_points = make_transform(rotvec_to_matrix([2.5, 0.1, -0.2]), [10.0, -20.0, 600.0])
    points = np.column_stack([rng.uniform(-150, 150, (60, 2)), rng.uniform(-50, 80, 60)])
    pc = points @ camera_from_points[:3, :3].T + camera_from_points[:3, 3]
    origins = rng.normal(scale=2.0, size=(60, 3))
    d = pc - origins
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    start = make_transform(rotvec_to_matrix(np.array(rvec) * 0.03), np.array(t) * 5.0) @ camera_from_points
    res = point_to_line_icp(origins, d, points, start, max_iterations=200)
    assert res.converged
    assert np.allclose(res.camera_from_points, camera_from_points, atol=1e-6)
    assert res.rmse_mm < 1e-6


def test_anderson_acceleration_reaches_the_plain_fixed_point_sooner():
    rng = np.random.default_rng(1)
    T = make_transform(rotvec_to_matrix([3.0, 0.0, 0.0]), [0.0, 0.0, 600.0])
    points = np.column_stack([rng.uniform(-100, 100, (80, 2)), rng.uniform(0, 100, 80)])
    pc = points @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.05, size=(80, 3))
    d = pc / np.linalg.norm(pc, axis=1, keepdims=True)
    start = make_transform(rotvec_to_matrix([0.002, -0.001, 0.003]), [0.5, -0.3, 2.0]) @ T
    plain = point_to_line_icp(np.zeros((80, 3)), d, points, start, max_iterations=5000, acceleration=None)
    fast = point_to_line_icp(np.zeros((80, 3)), d, points, start, max_iterations=5000)
    assert plain.converged and fast.converged and fast.iterations < plain.iterations / 5
    assert np.allclose(plain.camera_from_points, fast.camera_from_points, atol=1e-6)


def test_rigid_fit_rejects_bad_input():
    with pytest.raises(ValueError, match="N >= 3"):
        rigid_fit(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="acceleration"):
        point_to_line_icp(np.zeros((3, 3)), np.eye(3), np.eye(3), np.eye(4), acceleration="magic")
