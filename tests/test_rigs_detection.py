"""The one target detector: every target kind, the TargetDetection contract, the corners it rejects."""

import numpy as np
import pytest

from rigs import PinholeCamera, make_transform, rotvec_to_matrix, transform_points
from rigs.detection import DetectionOptions, TargetDetection, detect_target, refine_quad_edges
from rigs.simulate import Sensor, render, view_plane
from rigs.target import parse_target, render_target
from rigs.transforms import invert

CAMERA = PinholeCamera((640, 480), [[600, 0, 322], [0, 601, 238], [0, 0, 1]], [-0.2, 0.08, 0.001, -0.0005, -0.01])


def _shot(target, T, rng, dpi=400.0):
    r = render_target(target, dpi)
    view = view_plane(CAMERA, T @ invert(r.plane_from_target), r.plane, supersample=3)
    return render(view, r.texture, Sensor(blur_sigma_px=0.6), rng)


def _facing(target, distance=450.0, tilt=(0.25, -0.15, 0.1)):
    x0, y0, x1, y1 = target.extent_mm
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    R = rotvec_to_matrix(tilt)
    return make_transform(R, np.array([0, 0, distance]) - R @ centre)


@pytest.mark.parametrize("spec, tol_px", [
    ("chessboard:9x6:25mm", 0.15),
    ("charuco:7x5:30mm:22mm:DICT_5X5_100", 0.3),
    ("aruco:4x3:40mm:10mm:DICT_4X4_50", 0.1),
])
def test_every_kind_is_found_where_the_truth_projects(spec, tol_px, rng):
    target = parse_target(spec)
    T = _facing(target)
    det = detect_target(_shot(target, T, rng), target)
    assert isinstance(det, TargetDetection)
    assert len(det) >= 0.9 * len(target.features()[0])
    truth = CAMERA.project(transform_points(T, det.object_points(target)))
    err = np.linalg.norm(det.uv - truth, axis=1)
    assert err.max() < tol_px, err.max()
    assert det.sigma_px.shape == det.ids.shape and (det.sigma_px > 0).all() and np.isfinite(det.sigma_px).all()
    assert np.all(np.diff(det.ids) > 0)
    # it reads as {feature_id: uv}
    fid = int(det.ids[0])
    assert fid in det and np.array_equal(det[fid], det.uv[0]) and det.as_dict().keys() == set(det.ids.tolist())


def test_nothing_found_is_an_empty_detection():
    blank = np.full((240, 320), 128, np.uint8)
    for spec in ("chessboard:9x6:25mm", "charuco:5x7:40mm:20mm:DICT_6X6_250", "aruco:5x7:40mm:10mm:DICT_6X6_250"):
        det = detect_target(blank, parse_target(spec))
        assert len(det) == 0 and det.uv.shape == (0, 2) and det.rejected == {}
    with pytest.raises(ValueError, match="refine must be one of"):
        detect_target(blank, parse_target("aruco:2x2:40mm:10mm:DICT_4X4_50"), options=DetectionOptions(refine="magic"))


def test_flat_quad_cannot_be_refined():
    assert refine_quad_edges(np.zeros((50, 50), np.float32), np.array([[10, 10], [30, 10], [30, 30], [10, 30.0]])) is None
