"""Best pinhole approximation of any camera model, and undistortion / rectification maps."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.pinhole import ApproximationOptions, fit_pinhole, ideal_camera, rectify_stereo, undistort_maps
from calib.pinhole.plots import plot_error_map
from rigs import PinholeCamera, PupilShiftCamera, make_transform, rotvec_to_matrix

K = [[600.0, 0, 322.0], [0, 601.0, 238.0], [0, 0, 1]]
DISTORTIONS = {
    "opencv4": [0.1, -0.05, 0.0, 0.001],
    "opencv5": [-0.2, 0.08, 0.001, -0.0005, -0.01],
    "opencv8": [-0.2, 0.08, 0.001, -0.0005, -0.01, 0.05, 0.01, 0.002],
    "opencv12": [-0.2, 0.08, 0.001, -0.0005, -0.01, 0.05, 0.01, 0.002, 0.001, -0.001, 0.002, 0.0005],
}


@pytest.mark.parametrize("model", list(DISTORTIONS))
def test_distorted_pinhole_is_recovered_exactly(model):
    truth = PinholeCamera((640, 480), K, DISTORTIONS[model])
    fit = fit_pinhole(truth, ApproximationOptions(model=model, grid=(48, 36)))
    np.testing.assert_allclose(fit.camera.K, truth.K, atol=1e-8)
    np.testing.assert_allclose(fit.camera.dist, truth.dist, atol=1e-8)
    assert fit.max_px < 1e-8 and fit.error_px.shape == (36, 48)


@settings(max_examples=15)
@given(k1=st.floats(-0.3, 0.3), k2=st.floats(-0.1, 0.1), p1=st.floats(-0.002, 0.002), f=st.floats(300, 3000))
def test_recovery_property(k1, k2, p1, f):
    truth = PinholeCamera((400, 300), [[f, 0, 201.0], [0, f * 1.001, 148.0], [0, 0, 1]], [k1, k2, p1, 0.0005, 0.0])
    fit = fit_pinhole(truth, ApproximationOptions(model="opencv5", grid=(20, 15)))
    assert fit.max_px < 1e-6


def test_pupil_shift_lens():
    """The non-central test lens: its directions are exactly its inner pinhole's, so the fit at
    infinity recovers that pinhole; at a working distance the fit can only do better than the
    inner pinhole, whose error there is the parallax of the moving pupil."""
    inner = PinholeCamera((507, 380), [[485.25, 0, 254.8], [0, 485.06, 188.7], [0, 0, 1]], [-0.045, 0.087, 0.0002, -0.0003, -0.041])
    lens = PupilShiftCamera(inner, 1.3)
    at_infinity = fit_pinhole(lens, ApproximationOptions(model="opencv5", grid=(40, 30)))
    np.testing.assert_allclose(at_infinity.camera.K, inner.K, atol=1e-6)
    depths = (150.0, 600.0)
    near = fit_pinhole(lens, ApproximationOptions(model="opencv5", grid=(40, 30), depths_mm=depths))
    # closed form: a ray from (0, 0, dz) reaches depth z at lateral offset (z - dz) tan(theta),
    # which the inner pinhole maps to f (z - dz) / z tan(theta): an error of f * dz / z * tan(theta)
    uv = near.uv.reshape(-1, 2)
    o, d = lens.pixel_to_ray(uv)
    tan = np.hypot(d[:, 0], d[:, 1]) / d[:, 2]
    parallax = np.max([485.0 * o[:, 2] / z * tan for z in depths], axis=0)
    inner_rms = np.sqrt(np.mean(parallax**2))
    assert inner_rms > 0.05  # the lens is measurably non-central at 150 mm
    assert near.rms_px <= inner_rms
    assert near.max_px < 1.5 * parallax.max()


def test_free_centre_absorbs_most_of_the_pupil_shift():
    """Over a range of depths a pinhole placed a little forward of the model's origin (where the
    moving pupil sits on average) fits the non-central lens better than one at the origin."""
    inner = PinholeCamera((507, 380), [[485.25, 0, 254.8], [0, 485.06, 188.7], [0, 0, 1]], [-0.045, 0.087, 0.0002, -0.0003, -0.041])
    lens = PupilShiftCamera(inner, 3.0)
    opts = dict(model="opencv5", grid=(40, 30), depths_mm=(150.0, 300.0, 600.0))
    fixed = fit_pinhole(lens, ApproximationOptions(**opts))
    free = fit_pinhole(lens, ApproximationOptions(**opts, fit_centre=True))
    assert free.rms_px < 0.5 * fixed.rms_px
    # the pupil moves from 0 on the axis to 3 mm * sin^2 of the corner angle (~0.28 -> 0.8 mm)
    assert 0.0 < free.centre_mm[2] < 0.85 and np.abs(free.centre_mm[:2]).max() < 1e-3
    np.testing.assert_allclose(free.model_from_pinhole[:3, 3], free.centre_mm)
    assert np.all(fixed.centre_mm == 0)
    with pytest.raises(ValueError, match="fit_centre needs depths_mm"):
        ApproximationOptions(fit_centre=True)
    for one in ((300.0,), (300.0, 300.0)):  # at one depth any centre on the axis fits
        with pytest.raises(ValueError, match="two or more different depths_mm"):
            ApproximationOptions(fit_centre=True, depths_mm=one)


def test_lower_order_fit_reports_its_error(tmp_path):
    truth = PinholeCamera((640, 480), K, DISTORTIONS["opencv5"])
    fit = fit_pinhole(truth, ApproximationOptions(model="pinhole", grid=(32, 24)))
    assert fit.camera.dist.size == 0
    # k1 = -0.2 moves the corners by tens of pixels; a plain pinhole cannot follow
    assert fit.max_px > 10 and np.argmax(fit.error_px) in {0, 31, 32 * 23, 32 * 24 - 1}
    plot_error_map(fit, tmp_path / "err.png")
    assert (tmp_path / "err.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = fit.summary()
    assert summary["model"] == "pinhole" and summary["max_px"] == pytest.approx(fit.max_px)


def test_bad_approximation_options():
    with pytest.raises(ValueError, match="unknown distortion model"):
        ApproximationOptions(model="fisheye")
    with pytest.raises(ValueError, match="at least 3x3"):
        ApproximationOptions(grid=(2, 10))
    with pytest.raises(ValueError, match="positive distances"):
        ApproximationOptions(depths_mm=(0.0,))


def test_undistortion_maps_match_opencv():
    import cv2

    cam = PinholeCamera((640, 480), K, DISTORTIONS["opencv8"])
    ideal = ideal_camera(cam, alpha=0.0)
    mx, my = undistort_maps(cam, ideal)
    rx, ry = cv2.initUndistortRectifyMap(cam.K, cam.dist, None, ideal.K, (640, 480), cv2.CV_32FC1)
    ok = mx >= 0
    assert ok.mean() > 0.99
    assert np.abs(mx - rx)[ok].max() < 1e-3 and np.abs(my - ry)[ok].max() < 1e-3


def test_undistorted_image_is_a_pinhole_image():
    """A point projected by the real lens lands, after remapping, where the ideal pinhole puts it."""
    import cv2

    cam = PinholeCamera((320, 240), [[300, 0, 161], [0, 300, 119], [0, 0, 1]], [-0.25, 0.07, 0, 0, 0])
    ideal = ideal_camera(cam)
    mx, my = undistort_maps(cam, ideal)
    point = np.array([[30.0, -20.0, 200.0]])
    u, v = cam.project(point)[0]
    img = np.zeros((240, 320), np.float32)
    yy, xx = np.mgrid[:240, :320]
    img[:] = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 1.5**2))
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR)
    centroid = np.array([(out * xx).sum(), (out * yy).sum()]) / out.sum()
    np.testing.assert_allclose(centroid, ideal.project(point)[0], atol=0.1)


def test_stereo_rectification_aligns_rows():
    cam1 = PinholeCamera((640, 480), K, DISTORTIONS["opencv5"])
    cam2 = PinholeCamera((640, 480), [[610, 0, 315], [0, 611, 245], [0, 0, 1]], [-0.18, 0.06, 0, 0, 0])
    c2_from_c1 = make_transform(rotvec_to_matrix([0.01, -0.03, 0.02]), [-100.0, 1.5, 0.8])
    rect = rectify_stereo(cam1, cam2, c2_from_c1)
    points = np.random.default_rng(0).uniform([-150, -100, 500], [150, 100, 900], (40, 3))
    uv1 = rect.ideal1.project(points @ rect.rect1_from_camera1.T)
    p2 = points @ c2_from_c1[:3, :3].T + c2_from_c1[:3, 3]
    uv2 = rect.ideal2.project(p2 @ rect.rect2_from_camera2.T)
    np.testing.assert_allclose(uv1[:, 1], uv2[:, 1], atol=1e-6)  # same row
    # and the maps send a rectified pixel back to where the real lens saw the point
    u, v = np.round(uv1[0]).astype(int)
    assert rect.maps1[0].shape == (480, 640)
    _, d = rect.ideal1.pixel_to_ray(np.array([[u, v]], float))
    expected = cam1.project((d @ rect.rect1_from_camera1) * 1000)
    np.testing.assert_allclose([rect.maps1[0][v, u], rect.maps1[1][v, u]], expected[0], atol=1e-3)
    with pytest.raises(ValueError, match="equal image sizes"):
        rectify_stereo(cam1, PinholeCamera((320, 240), K), c2_from_c1)


def test_a_fit_that_does_not_cover_the_field_is_failed():
    """The demo's 12-coefficient fit once reported 'RMS 0.034 px' while projecting 0.7 % of the
    field (its rational distortion folded over): the coverage decides, not the RMS of what is left."""
    from calib.pinhole.approximate import MIN_COVERAGE, ApproximationResult

    truth = PinholeCamera((64, 48), np.array([[60.0, 0, 32], [0, 60, 24], [0, 0, 1]]), np.zeros(5))
    fit = fit_pinhole(truth, ApproximationOptions(model="opencv5", grid=(20, 15)))
    assert fit.coverage == 1.0 and not fit.failed and fit.summary()["status"] == "ok"
    error = np.full((15, 20), np.nan)
    error[7, 9:11] = 0.03                      # 2 of 300 samples project, very well
    folded = ApproximationResult(fit.camera, fit.uv, error, fit.centre_mm, np.ones((15, 20), bool))
    assert folded.coverage == pytest.approx(2 / 300) and folded.failed
    assert folded.summary()["status"] == "failed" and folded.rms_px == pytest.approx(0.03)
    no_ray = np.ones((15, 20), bool)
    no_ray[:, :3] = False                      # outside the model's field: not the pinhole's fault
    edge = np.where(no_ray, 0.05, np.nan)
    assert ApproximationResult(fit.camera, fit.uv, edge, fit.centre_mm, no_ray).coverage == 1.0
    one_off = edge.copy()
    one_off[5, 5] = np.nan
    assert ApproximationResult(fit.camera, fit.uv, one_off, fit.centre_mm, no_ray).coverage > MIN_COVERAGE - 0.01
