"""Pinhole model with every OpenCV distortion variant: round trips and agreement with OpenCV."""

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rigs import PinholeCamera, load_camera
from rigs.pinhole import distort_normalized, undistort_normalized

SIZE = (1280, 960)
K = np.array([[1000.0, 0.0, 641.3], [0.0, 1002.5, 478.9], [0.0, 0.0, 1.0]])

# Realistic coefficient ranges for a normal (non-fisheye) lens, OpenCV order.
RANGES = {
    "k1": (-0.3, 0.3), "k2": (-0.2, 0.2), "p1": (-2e-3, 2e-3), "p2": (-2e-3, 2e-3), "k3": (-0.1, 0.1),
    "k4": (-0.05, 0.05), "k5": (-0.02, 0.02), "k6": (-0.01, 0.01),
    "s1": (-2e-3, 2e-3), "s2": (-1e-3, 1e-3), "s3": (-2e-3, 2e-3), "s4": (-1e-3, 1e-3),
    "tx": (-0.02, 0.02), "ty": (-0.02, 0.02),
}
NAMES = list(RANGES)


def coefficients(n):
    return st.tuples(*[st.floats(*RANGES[NAMES[i]]) for i in range(n)]).map(np.array)


def image_pixels(rng, n=400, margin=0.05):
    w, h = SIZE
    return rng.uniform([margin * w, margin * h], [(1 - margin) * w, (1 - margin) * h], size=(n, 2))


def pixels_in_field(cam, rng, n=400):
    """Image pixels whose ray exists; the distortion may fold inside the corners for extreme draws."""
    uv = image_pixels(rng, n)
    _, d = cam.pixel_to_ray(uv)
    return uv[np.isfinite(d[:, 0])]


@pytest.mark.parametrize("n", [4, 5, 8, 12, 14])
@given(dist=st.data())
def test_round_trip_every_variant(n, dist):
    coeffs = dist.draw(coefficients(n))
    cam = PinholeCamera(SIZE, K, coeffs)
    rng = np.random.default_rng(n)
    uv = pixels_in_field(cam, rng)
    assert len(uv) > 300
    origins, d = cam.pixel_to_ray(uv)
    np.testing.assert_array_equal(origins, 0.0)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    back = cam.project(d * rng.uniform(10, 5000, size=(len(d), 1)))
    assert np.max(np.linalg.norm(back - uv, axis=1)) < 1e-9


@pytest.mark.parametrize("n", [0, 4, 5, 8, 12, 14])
@given(dist=st.data())
def test_matches_cv2_project_points(n, dist):
    coeffs = dist.draw(coefficients(n)) if n else np.zeros(0)
    cam = PinholeCamera(SIZE, K, coeffs)
    rng = np.random.default_rng(100 + n)
    pts = np.column_stack([rng.uniform(-0.5, 0.5, (300, 2)), np.ones(300)]) * rng.uniform(50, 3000, (300, 1))
    ours = cam.project(pts)
    ok = np.isfinite(ours[:, 0])
    ref, _ = cv2.projectPoints(pts[ok].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, coeffs if n else None)
    assert ok.mean() > 0.9
    assert np.max(np.abs(ours[ok] - ref.reshape(-1, 2))) < 1e-9


def test_undistort_agrees_with_cv2_on_mild_distortion():
    dist = np.array([-0.12, 0.05, 1e-3, -5e-4, -0.01])
    cam = PinholeCamera(SIZE, K, dist)
    uv = image_pixels(np.random.default_rng(1), 200)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist, None, None, None, crit).reshape(-1, 2)
    _, d = cam.pixel_to_ray(uv)
    np.testing.assert_allclose(d[:, :2] / d[:, 2:], ref, atol=1e-9)


def test_behind_camera_and_beyond_fold_are_nan():
    # k1 < 0 strong enough that r * (1 + k1 r^2) folds at r = 1/sqrt(3 |k1|) ~ 1.29.
    cam = PinholeCamera(SIZE, K, [-0.2, 0.0, 0.0, 0.0])
    assert cam.valid_radius == pytest.approx(1 / np.sqrt(0.6), rel=1e-3)
    uv = cam.project(np.array([[0.0, 0.0, -100.0], [150.0, 0.0, 100.0], [10.0, 5.0, 100.0]]))
    assert np.isnan(uv[:2]).all() and np.isfinite(uv[2]).all()


def test_distort_undistort_inverse_closed_form():
    # With only k1 the forward map is r_d = r (1 + k1 r^2): check one value by hand.
    xy = np.array([[0.3, 0.4]])  # r = 0.5
    d = distort_normalized(xy, [0.1, 0, 0, 0])
    np.testing.assert_allclose(d, xy * (1 + 0.1 * 0.25), rtol=1e-15)
    np.testing.assert_allclose(undistort_normalized(d, [0.1, 0, 0, 0]), xy, atol=1e-15)


def test_scaled_keeps_pixel_centre_convention():
    cam = PinholeCamera((4056, 3040), [[3871.0, 0, 2027.5], [0, 3871.0, 1519.5], [0, 0, 1]], [-0.05, 0.08, 0, 0, -0.04])
    small = cam.scaled(0.125)
    assert small.image_size == (507, 380)
    pts = np.array([[10.0, -20.0, 500.0], [-150.0, 90.0, 700.0]])
    np.testing.assert_allclose((cam.project(pts) + 0.5) * 0.125 - 0.5, small.project(pts), atol=1e-9)


def test_save_load_round_trip(tmp_path):
    cam = PinholeCamera(SIZE, K, np.arange(1, 15) * 1e-3)
    cam.save(tmp_path / "cam.json")
    back = load_camera(tmp_path / "cam.json")
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.dist, cam.dist)
    assert back.image_size == SIZE and back.distortion_model == "opencv14"


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(K=np.eye(2)), "K must be a finite 3x3"),
        (dict(K=[[-1.0, 0, 1], [0, 1, 1], [0, 0, 1]]), "fx, fy > 0"),
        (dict(dist=np.zeros(6)), "dist must have one of"),
        (dict(image_size=(0, 10)), "image_size"),
    ],
)
def test_invalid_parameters(kwargs, match):
    args = dict(image_size=SIZE, K=K, dist=np.zeros(5)) | kwargs
    with pytest.raises(ValueError, match=match):
        PinholeCamera(**args)


def test_bad_shapes_are_named():
    cam = PinholeCamera(SIZE, K)
    with pytest.raises(ValueError, match=r"uv must be \(N, 2\)"):
        cam.pixel_to_ray(np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"points must be \(N, 3\)"):
        cam.project(np.zeros(3))
