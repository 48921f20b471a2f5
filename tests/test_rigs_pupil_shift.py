"""The non-central test lens: round trips and the pupil moving with field angle."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from rigs import PinholeCamera, PupilShiftCamera, load_camera

K = np.array([[800.0, 0, 399.5], [0, 800.0, 299.5], [0, 0, 1]])


@given(st.floats(-5.0, 5.0), st.floats(-0.3, 0.1))
def test_round_trip(shift, k1):
    cam = PupilShiftCamera(PinholeCamera((800, 600), K, [k1, 0.02, 0, 0]), shift)
    rng = np.random.default_rng(3)
    uv = rng.uniform([20, 20], [780, 580], (300, 2))
    o, d = cam.pixel_to_ray(uv)
    ok = np.isfinite(d[:, 0])
    assert ok.mean() > 0.95
    for depth in (30.0, 300.0, 3000.0):
        back = cam.project(o[ok] + depth * d[ok])
        assert np.max(np.linalg.norm(back - uv[ok], axis=1)) < 1e-8


def test_origin_moves_with_field_angle(tmp_path):
    cam = PupilShiftCamera(PinholeCamera((800, 600), K), 2.0)
    o, d = cam.pixel_to_ray(np.array([[399.5, 299.5], [799.0, 299.5]]))
    assert o[0, 2] == 0.0
    theta = np.arccos(d[1, 2])
    np.testing.assert_allclose(o[1], [0, 0, 2.0 * np.sin(theta) ** 2], atol=1e-12)
    assert not cam.is_central
    cam.save(tmp_path / "lens.json")
    back = load_camera(tmp_path / "lens.json")
    assert isinstance(back, PupilShiftCamera) and back.shift_mm == 2.0
