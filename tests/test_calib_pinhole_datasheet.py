"""Pinhole models from sensor datasheets: focal length, principal point, binning and crop."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from calib.pinhole import SENSORS, SensorSpec, datasheet_camera, pi_hq_camera


def test_pi_hq_6mm_closed_form():
    cam = pi_hq_camera()
    assert cam.image_size == (4056, 3040)
    np.testing.assert_allclose(cam.K[0, 0], 6 / 0.00155, rtol=1e-12)
    np.testing.assert_allclose(cam.K[1, 1], 6 / 0.00155, rtol=1e-12)
    assert (cam.K[0, 2], cam.K[1, 2]) == (2027.5, 1519.5)  # centre of pixels 0..4055, 0..3039
    assert cam.dist.size == 0
    # a point on the axis at any depth lands on the principal point; one 1 mm off at 6 mm depth
    # (the sensor plane scaled) lands 1 / 0.00155 px away
    uv = cam.project(np.array([[0.0, 0.0, 500.0], [1.0, 0.0, 6.0]]))
    np.testing.assert_allclose(uv, [[2027.5, 1519.5], [2027.5 + 1 / 0.00155, 1519.5]], rtol=1e-12)


def test_binning_equals_scaling():
    binned = pi_hq_camera(binning=2)
    scaled = pi_hq_camera().scaled(0.5)
    assert binned.image_size == (2028, 1520)
    np.testing.assert_allclose(binned.K, scaled.K, rtol=1e-12)


@given(
    b=st.integers(1, 4),
    x0=st.integers(0, 800), y0=st.integers(0, 600),
    w=st.integers(64, 3000), h=st.integers(64, 2400),
    i=st.floats(0, 1), j=st.floats(0, 1),
)
def test_binned_crop_pixel_sees_the_ray_of_its_full_resolution_pixels(b, x0, y0, w, h, i, j):
    sensor = SENSORS["rpi-hq"]
    full = datasheet_camera(sensor, 6.0)
    cam = datasheet_camera(sensor, 6.0, binning=b, crop=(x0, y0, w, h))
    assert cam.image_size == (w // b, h // b)
    # binned pixel (u, v) is the mean of full pixels x0 + b*u .. x0 + b*u + b - 1
    uv = np.array([[i * (cam.image_size[0] - 1), j * (cam.image_size[1] - 1)]])
    uv_full = np.array([[x0 + b * uv[0, 0] + (b - 1) / 2, y0 + b * uv[0, 1] + (b - 1) / 2]])
    _, d = cam.pixel_to_ray(uv)
    _, d_full = full.pixel_to_ray(uv_full)
    np.testing.assert_allclose(d, d_full, atol=1e-12)


def test_other_sensor_and_focal_length():
    spec = SensorSpec(name="test", resolution=(1000, 800), pixel_pitch_mm=0.005)
    cam = datasheet_camera(spec, 25.0)
    assert cam.K[0, 0] == pytest.approx(5000.0) and cam.K[0, 2] == 499.5 and cam.K[1, 2] == 399.5


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"focal_length_mm": 0.0}, "focal_length_mm must be > 0"),
        ({"focal_length_mm": 6.0, "binning": 0}, "binning must be a positive integer"),
        ({"focal_length_mm": 6.0, "binning": 1.5}, "binning must be a positive integer"),
        ({"focal_length_mm": 6.0, "crop": (4000, 0, 100, 100)}, "does not fit"),
        ({"focal_length_mm": 6.0, "crop": (0, 0, 2, 2), "binning": 4}, "smaller than the binning"),
    ],
)
def test_bad_datasheet_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        datasheet_camera(SENSORS["rpi-hq"], **kwargs)
