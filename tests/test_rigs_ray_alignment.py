"""Kabsch registration and point-to-line ICP (rigs.ray_alignment): closed-form, property and
convergence tests against the truth and against an independent least-squares solver."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from rigs import make_transform, rotvec_to_matrix
from rigs.ray_alignment import perpendicular_basis, point_to_line_icp, ray_offsets, rigid_fit
from icp_cell import cell, max_displacement, pose_from_vector

vec3 = st.tuples(*[st.floats(-1.0, 1.0)] * 3)
CHI2_6_99_99 = 27.86  # 99.99 % quantile of chi-square with 6 degrees of freedom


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


# --- convergence at every working distance -----------------------------------------------------


def _pose_vector(T, T0, p):
    """(6,) mm: T relative to T0 as (RMS radius x rotation vector about the points' centroid, centroid shift)."""
    from rigs import matrix_to_rotvec

    c0 = T0[:3, :3] @ p.mean(0) + T0[:3, 3]
    L = np.sqrt(np.mean(np.sum((p - p.mean(0)) ** 2, axis=1)))
    return np.concatenate([L * matrix_to_rotvec(T[:3, :3] @ T0[:3, :3].T), T[:3, :3] @ p.mean(0) + T[:3, 3] - c0])


@pytest.mark.parametrize("distance_mm", [200.0, 500.0, 1000.0, 2000.0])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_icp_converges_to_the_truth_at_every_distance(distance_mm, seed):
    """From a start 0.57 deg and 1 % of the distance off, the ICP converges in <= 22 steps (measured
    <= 19; before the pose was scaled to millimetres it took up to 54, and 30 did not suffice at
    750 mm and beyond) to the exact weighted least-squares pose (scipy's Levenberg-Marquardt on
    the same distances, an independent solver), within 1e-3 of the noise; that pose is within
    the noise-derived tolerance of the truth (its Mahalanobis distance under the Gauss-Newton
    covariance sigma^2 (J^T W J)^-1 below the 99.99 % quantile of chi-square, 6 dof)."""
    o, d, p, w, truth, start = cell(distance_mm, seed)
    res = point_to_line_icp(o, d, p, start, w)
    assert res.converged and res.iterations <= 22, res.iterations

    basis = perpendicular_basis(d)

    def residuals(x):
        T = pose_from_vector(x, truth, p)
        return (ray_offsets(p @ T[:3, :3].T + T[:3, 3], o, basis) * np.sqrt(w)[:, None]).ravel()

    ref = least_squares(residuals, _pose_vector(start, truth, p), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    cov = np.linalg.inv(ref.jac.T @ ref.jac)  # the weights are 1 / sigma^2: no further scale
    x = _pose_vector(res.camera_from_points, truth, p)
    sd_mm = np.sqrt(np.max(np.diag(cov)))
    assert np.max(np.abs(x - ref.x)) < 1e-3 * sd_mm, (np.abs(x - ref.x), sd_mm)
    assert x @ np.linalg.solve(cov, x) < CHI2_6_99_99
    assert max_displacement(res.camera_from_points, truth, p) < 10 * sd_mm


def test_icp_is_the_same_in_metres_and_millimetres():
    """The stopping rule is a displacement: the same problem in metres (tolerance 1e-3 x) takes the same steps."""
    o, d, p, w, truth, start = cell(1500.0, 0)
    mm = point_to_line_icp(o, d, p, start, w)
    s = np.diag([1e-3, 1e-3, 1e-3, 1.0])
    m = point_to_line_icp(o * 1e-3, d, p * 1e-3, s @ start @ np.linalg.inv(s), w * 1e6, tolerance_mm=1e-12)
    assert m.iterations == mm.iterations
    np.testing.assert_allclose(np.linalg.inv(s) @ m.camera_from_points @ s, mm.camera_from_points, atol=1e-8)


def test_non_finite_and_zero_weight_rows_are_left_out():
    o, d, p, w, truth, start = cell(500.0, 3)
    o, d, w = o.copy(), d.copy(), w.copy()
    full = point_to_line_icp(o[5:], d[5:], p[5:], start, w[5:])
    o[0], d[1], w[2:5] = np.nan, np.nan, [0.0, np.nan, 0.0]
    holed = point_to_line_icp(o, d, p, start, w)
    np.testing.assert_allclose(holed.camera_from_points, full.camera_from_points, atol=1e-9)


def test_ray_offsets_are_the_same_in_jax():
    """The residual the jax refinement of the extrinsics evaluates is this one, on jax arrays."""
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    p, o, d = rng.normal(size=(3, 50, 3))
    basis = perpendicular_basis(d)
    r = ray_offsets(p, o, basis)
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    rel = p - o
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), np.linalg.norm(rel - (rel * dn).sum(1)[:, None] * dn, axis=1),
                               atol=1e-12)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", basis, dn), 0.0, atol=1e-12)
    with jax.enable_x64(True):
        rj = jax.jit(ray_offsets)(*(jnp.asarray(a, dtype=jnp.float64) for a in (p, o, basis)))
        assert rj.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(rj), r, atol=1e-12)


def test_rigid_fit_rejects_bad_input():
    with pytest.raises(ValueError, match="N >= 3"):
        rigid_fit(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="acceleration"):
        point_to_line_icp(np.zeros((3, 3)), np.eye(3), np.eye(3), np.eye(4), acceleration="magic")
    with pytest.raises(ValueError, match="at least 3 finite rays"):
        point_to_line_icp(np.zeros((3, 3)), np.eye(3), np.eye(3), np.eye(4), [1.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="same length"):
        point_to_line_icp(np.zeros((4, 3)), np.eye(3), np.eye(3), np.eye(4))
    with pytest.raises(ValueError, match="weights must be >= 0"):
        point_to_line_icp(np.zeros((3, 3)), np.eye(3), np.eye(3), np.eye(4), [1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match=r"trim must be in \[0, 1\)"):
        point_to_line_icp(np.zeros((3, 3)), np.eye(3), np.eye(3), np.eye(4), trim=1.0)
