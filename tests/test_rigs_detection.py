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


# -- accuracy on held-out-style renders (tests/heldout_render.py, independent of rigs.simulate) ---------


@pytest.fixture(scope="module")
def heldout_shots():
    """The held-out set (other seeds, blur 0.8 px, noise 2.5 DN, grazing views at 58 / 66 / 74 deg):
    not the tuning set that DetectionOptions.min_aspect was chosen on (bench/bench_corners.py)."""
    from heldout_render import HELDOUT_SET

    return HELDOUT_SET.shots(16)


def _heldout_errors(shots, use_model: bool, options=None):
    from heldout_render import HeldoutCamera

    cam = HeldoutCamera()
    target = parse_target("aruco:4x3:40mm:10mm:DICT_4X4_50")
    model = PinholeCamera(cam.size, cam.K, cam.dist) if use_model else None
    errors, sigma, rejected = [], [], {}
    for img, truth, _ in shots:
        det = detect_target(img, target, model, options)
        errors.append(np.linalg.norm(det.uv - truth[det.ids], axis=1))
        sigma.append(det.sigma_px)
        for reason in det.rejected.values():
            rejected[reason.split(":")[0]] = rejected.get(reason.split(":")[0], 0) + 1
    return np.concatenate(errors), np.concatenate(sigma), rejected, len(shots)


def test_heldout_corners_are_accurate_or_rejected(heldout_shots):
    """Views up to 55 degrees off axis and grazing ones at 58-74, on the held-out set: every corner
    of the views up to 55 degrees is kept; grazing markers are rejected with the reason, not
    returned wrong; the predicted sigma is honest on the rest.

    Measured on this set (bench/bench_corners.py, min_aspect 0.65 as tuned on the tuning set):
    with the model 832 corners, median 0.020 px, p99 0.087 px, max 0.123 px, |e| / sigma ratio
    0.90; with the sigma limit 828, p99 0.084, max 0.123 px. Margins: 1.3x each figure (a tail of
    a few corners moves by ~20 % from one render seed to another), sigma ratio 0.75-1.25 (832
    corners: a sampling error of 2.5 %, the rest for the sigma model), so a 3x regression fails."""
    e, s, rejected, views = _heldout_errors(heldout_shots, True)
    ratio = np.sqrt(np.mean(e**2 / (2 * s**2)))  # sigma is per axis: |e|^2 has mean 2 sigma^2 for unbiased corners
    print("with the model", len(e), np.median(e), np.percentile(e, 99), e.max(), rejected, ratio)
    assert len(e) >= 48 * (views - 3)  # all but the three grazing views' corners survive
    assert np.median(e) < 1.3 * 0.020 and np.percentile(e, 99) < 1.3 * 0.087 and e.max() < 1.3 * 0.123, \
        (np.median(e), np.percentile(e, 99), e.max())
    assert 0.75 < ratio < 1.25, ratio
    # with an absolute sigma limit (for images whose markers are large enough) the tail goes too
    strict, *_ = _heldout_errors(heldout_shots, True, options=DetectionOptions(max_sigma_px=0.04, min_border_px=3.0))
    print("strict", len(strict), np.percentile(strict, 99), strict.max())
    assert len(strict) > 0.8 * 48 * views
    assert np.percentile(strict, 99) < 1.3 * 0.084 and strict.max() < 1.3 * 0.123, (np.percentile(strict, 99), strict.max())
    assert rejected.get("foreshortened", 0) >= 16  # the 74-degree view
    assert set(rejected) <= {"foreshortened", "predicted sigma too large", "marker side shorter than 6 px", "low contrast",
                             "refinement moved a corner by more than 3 px"}


def test_heldout_corners_without_the_model(heldout_shots):
    """Measured on the held-out set: median 0.042 px, p99 0.115 px, max 0.137 px (the lens's
    curvature of the sides is left in); 1.3x each."""
    e, _, _, _ = _heldout_errors(heldout_shots, False)
    print("without the model", len(e), np.median(e), np.percentile(e, 99), e.max())
    assert np.median(e) < 1.3 * 0.042 and np.percentile(e, 99) < 1.3 * 0.115 and e.max() < 1.3 * 0.137


def test_invalid_pixels_of_a_per_pixel_model_do_not_break_the_side_fits(rng):
    """A per-pixel model with invalid pixels (NaN rays) where marker sides pass once made calib
    extrinsic fail with 'SVD did not converge': those sides are fitted in the image alone."""
    from rigs import RaxelCamera

    w, h = CAMERA.image_size
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    _, d = CAMERA.pixel_to_ray(np.column_stack([uu.ravel(), vv.ravel()]))
    lines = np.zeros((h, w, 4))
    lines[..., 2:] = (d[:, :2] / d[:, 2:3]).reshape(h, w, 2)
    valid = np.ones((h, w), bool)
    valid[h // 2 - 40:h // 2 + 40, w // 2] = False     # a column through the centre: it crosses marker sides
    valid[h // 2, w // 2 - 40:w // 2 + 40] = False
    lines[~valid] = np.nan
    model = RaxelCamera(lines, valid)
    target = parse_target("aruco:4x3:40mm:10mm:DICT_4X4_50")
    T = _facing(target)
    image = _shot(target, T, rng)
    det = detect_target(image, target, model)
    assert len(det) >= 0.9 * len(target.features()[0])
    truth = CAMERA.project(transform_points(T, det.object_points(target)))
    assert np.linalg.norm(det.uv - truth, axis=1).max() < 0.15
