"""Two-view stereo: parallel baseline (closed form), optimal correction vs OpenCV, rectification."""

import cv2
import numpy as np
import pytest

from rigs import PinholeCamera, PupilShiftCamera, invert, look_at, make_transform, rotvec_to_matrix, transform_points
from triangulate import moved_camera, parallel_baseline, rectify, two_view

K = np.array([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])
PIN = PinholeCamera((640, 480), K)
DIST = PinholeCamera((640, 480), K, [-0.2, 0.05, 0.001, -0.001, 0.0])


def scene_points(rng, n=200):
    return np.column_stack([rng.uniform(-80, 80, n), rng.uniform(-60, 60, n), rng.uniform(400, 700, n)])


def test_parallel_baseline_formula_is_exact_for_an_ideal_pinhole(rng):
    X = scene_points(rng)
    b = 50.0
    uv1 = PIN.project(X)
    uv2 = PIN.project(X - [b, 0, 0])  # camera moved by +b along its x axis
    P = parallel_baseline(uv1, uv2, focal_px=800.0, principal_point=(319.5, 239.5), baseline_mm=b)
    np.testing.assert_allclose(P, X, rtol=1e-12, atol=1e-9)
    with pytest.raises(ValueError, match="must be > 0"):
        parallel_baseline(uv1, uv2, focal_px=800.0, principal_point=(0, 0), baseline_mm=0)
    assert np.isnan(parallel_baseline(uv1[:1], uv1[:1], focal_px=800, principal_point=(0, 0), baseline_mm=1)).all()


def test_moved_camera_generalises_to_distorted_and_non_central_models(rng):
    X = scene_points(rng)
    t = np.array([40.0, 5.0, -3.0])
    for model in (DIST, PupilShiftCamera(DIST, 1.5)):
        uv1, uv2 = model.project(X), model.project(X - t)
        ok = np.isfinite(uv1).all(1) & np.isfinite(uv2).all(1)
        P, rmse = moved_camera(model, uv1[ok], uv2[ok], t)
        np.testing.assert_allclose(P, X[ok], atol=1e-6)
    # the plain formula is biased by distortion: that is what the generalisation fixes
    uv1, uv2 = DIST.project(X), DIST.project(X - [40, 0, 0])
    P_plain = parallel_baseline(uv1, uv2, focal_px=800, principal_point=(319.5, 239.5), baseline_mm=40)
    assert np.nanmax(np.linalg.norm(P_plain - X, axis=1)) > 5


def two_camera_pose():
    camera1_from_camera2 = invert(look_at([0, 0, 0], [0, 0, 1], up=[0, -1, 0])) @ look_at([120, 10, 30], [0, 0, 600], up=[0, -1, 0])
    return camera1_from_camera2


def test_two_view_optimal_correction_matches_opencv_and_beats_midpoint(rng):
    X = scene_points(rng, 2000)
    T = two_camera_pose()
    uv1 = PIN.project(X)
    uv2 = PIN.project(transform_points(invert(T), X))
    sigma = 0.5
    n1, n2 = uv1 + rng.normal(0, sigma, uv1.shape), uv2 + rng.normal(0, sigma, uv2.shape)
    P_opt, _ = two_view(PIN, PIN, T, n1, n2)
    P_mid, _ = two_view(PIN, PIN, T, n1, n2, optimal=False)
    # OpenCV: correctMatches + triangulatePoints (DLT) on the same data
    camera2_from_camera1 = invert(T)
    P1 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = K @ camera2_from_camera1[:3]
    F = np.linalg.inv(K).T @ _skew(camera2_from_camera1[:3, 3]) @ camera2_from_camera1[:3, :3] @ np.linalg.inv(K)
    c1, c2 = cv2.correctMatches(F, n1[None], n2[None])
    H = cv2.triangulatePoints(P1, P2, c1[0].T, c2[0].T)
    P_cv = (H[:3] / H[3]).T
    np.testing.assert_allclose(P_opt, P_cv, atol=1e-6)
    # Hartley-Sturm is the maximum-likelihood point for pixel noise: smallest reprojection error
    def reprojection(P):
        r1 = PIN.project(P) - n1
        r2 = PIN.project(transform_points(invert(T), P)) - n2
        return np.sum(r1**2 + r2**2, axis=1)
    assert np.all(reprojection(P_opt) <= reprojection(P_mid) + 1e-9)
    assert np.mean(reprojection(P_opt)) < np.mean(reprojection(P_mid))
    assert np.sqrt(np.mean(np.sum((P_opt - X) ** 2, axis=1))) < 4.0  # ~ sigma * depth^2 / (f * baseline)
    # noise-free: exact
    P, rmse = two_view(DIST, DIST, T, DIST.project(X), DIST.project(transform_points(invert(T), X)))
    ok = np.isfinite(P).all(1)
    np.testing.assert_allclose(P[ok], X[ok], atol=1e-6)
    with pytest.raises(ValueError, match="optimal correction needs central models"):
        two_view(PupilShiftCamera(PIN, 1.0), PIN, T, n1, n2)


def _skew(t):
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def test_rectification_aligns_rows_and_gives_depth(rng):
    X = scene_points(rng, 300)
    T = make_transform(rotvec_to_matrix([0.02, -0.05, 0.01]), [60.0, 2.0, 1.0])
    rect = rectify(DIST, DIST, T)
    R1, R2, Kr = rect.rect_from_camera1, rect.rect_from_camera2, rect.K
    np.testing.assert_allclose(R1 @ R1.T, np.eye(3), atol=1e-12)
    p1 = X @ R1.T
    p2 = transform_points(invert(T), X) @ R2.T
    uv1 = (p1 @ Kr.T)[:, :2] / p1[:, 2:3]
    uv2 = (p2 @ Kr.T)[:, :2] / p2[:, 2:3]
    np.testing.assert_allclose(uv1[:, 1], uv2[:, 1], atol=1e-9)  # same rows
    P = rect.points_from_disparity(uv1, uv1[:, 0] - uv2[:, 0])
    np.testing.assert_allclose(P, X, atol=1e-8)
    # the maps send rectified pixels to the real (distorted) pixels of the same ray
    h, w = rect.maps[0][0].shape
    i, j = 200, 300
    real = np.array([rect.maps[0][0][i, j], rect.maps[0][1][i, j]])
    ray_rect = np.array([(j - Kr[0, 2]) / Kr[0, 0], (i - Kr[1, 2]) / Kr[1, 1], 1.0])
    np.testing.assert_allclose(real, DIST.project((ray_rect @ R1)[None])[0], atol=1e-3)
    img1, img2 = rect.remap(np.zeros((480, 640), np.uint8), np.zeros((480, 640), np.uint8))
    assert img1.shape == (h, w)
    with pytest.raises(ValueError, match="no baseline"):
        rectify(PIN, PIN, np.eye(4))
