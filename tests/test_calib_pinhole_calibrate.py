"""Single-camera calibration: simulated boards against the truth, view rejection, bad input, and
the published numbers of OpenCV's stereo set, Zhang's 1998 data and the ChArUco tutorial."""


import numpy as np
import pytest

from calib.pinhole import (
    CalibrationOptions,
    Detection,
    calibrate_camera,
    detect_files,
    parse_board,
    pi_hq_camera,
)
from calib.pinhole.synthetic import board_poses, render_boards
from rigs import PinholeCamera, transform_points
from conftest import shared_data

TRUTH = PinholeCamera((640, 480), [[600, 0, 322], [0, 601, 238], [0, 0, 1]], [-0.2, 0.08, 0.001, -0.0005, -0.01])



@pytest.fixture(scope="module")
def rendered_chessboard():
    board = parse_board("chessboard:9x6:25mm")
    rng = np.random.default_rng(7)
    poses = board_poses(TRUTH, board, 12, distance_mm=450, rng=rng)
    images = render_boards(TRUTH, board, poses, rng=rng)
    return {f"view{k:02d}": board.detect(img) for k, img in enumerate(images)}, poses


def _image_difference(a, b, uv):
    """RMS and max |a.project - b.project| at pixels ``uv`` (N, 2) for the rays of ``b``, pixels."""
    _, d = b.pixel_to_ray(uv)
    err = np.linalg.norm(a.project(d * 1000.0) - uv, axis=1)
    return float(np.sqrt(np.nanmean(err**2))), float(np.nanmax(err))


def test_rendered_chessboard_recovers_the_truth(rendered_chessboard):
    dets, poses = rendered_chessboard
    result = calibrate_camera(dets, TRUTH.image_size, CalibrationOptions(model="opencv5"))
    assert not result.rejected and len(result.views) == 12
    assert result.rms_px < 0.06  # rendered corners carry ~0.03 px of noise
    for name, (i, j) in {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}.items():
        assert abs(result.camera.K[i, j] - TRUTH.K[i, j]) < 4 * result.std[name] + 1e-3, name
    # where the corners fell, the rays agree with the truth within the intrinsics' uncertainty
    # (1 sigma of fx and cx moves a ray by ~ r * sigma_f / f + sigma_c ~ 0.3 px here)
    uv = np.concatenate([v.uv for v in result.views])
    rms, worst = _image_difference(result.camera, TRUTH, uv)
    r = np.sqrt(np.mean(np.sum((uv - TRUTH.K[:2, 2]) ** 2, axis=1)))
    sigma = r * result.std["fx"] / result.camera.K[0, 0] + np.hypot(result.std["cx"], result.std["cy"])
    assert rms < 2 * sigma and worst < 4 * sigma
    # per-view poses against the truth: millimetres at 450 mm
    for view, T in zip(result.views, poses):
        assert np.abs(view.camera_from_board[:3, 3] - T[:3, 3]).max() < 1.0
    assert result.coverage.shape == (12, 16) and result.coverage.sum() == 12 * 54
    assert 0.2 < result.coverage_fraction <= 1.0


@pytest.mark.parametrize("model, n", [("pinhole", 0), ("opencv4", 4), ("opencv8", 8), ("opencv12", 12), ("opencv14", 14)])
def test_every_variant_calibrates(rendered_chessboard, model, n):
    dets, _ = rendered_chessboard
    result = calibrate_camera(dets, TRUTH.image_size, CalibrationOptions(model=model, outlier_factor=None))
    assert result.camera.dist.size == n and result.camera.distortion_model == model
    if n:  # every variant contains the true opencv5 lens up to its own terms
        assert result.rms_px < 0.1
    else:
        assert result.rms_px > 0.3  # no distortion cannot explain a -0.2 k1 (noise ~0.03 px)


def test_outlier_view_is_rejected_with_reason(rendered_chessboard):
    dets, _ = rendered_chessboard
    dets = dict(dets)
    bad = dets["view03"]
    shifted = bad.uv + np.random.default_rng(0).normal(0, 2.0, bad.uv.shape)
    dets["view03"] = Detection(bad.ids, shifted, bad.object_points)
    result = calibrate_camera(dets, TRUTH.image_size)
    assert list(result.rejected) == ["view03"] and "x median" in result.rejected["view03"]
    assert result.rms_px < 0.06
    limited = calibrate_camera(dict(rendered_chessboard[0]), TRUTH.image_size, CalibrationOptions(max_view_rms_px=1e-4, min_views=10))
    assert len(limited.views) == 10 and all("limit" in r for r in limited.rejected.values())


def test_seeded_calibration_with_fixed_principal_point():
    """The Pi HQ datasheet model seeds a fixed-principal-point calibration of a full-size lens."""
    seed = pi_hq_camera().scaled(0.125)
    truth = PinholeCamera(seed.image_size, [[490.0, 0, seed.K[0, 2]], [0, 489.0, seed.K[1, 2]], [0, 0, 1]], [-0.05, 0.09, 0, 0, -0.04])
    board = parse_board("chessboard:9x6:20mm")
    rng = np.random.default_rng(2)
    poses = board_poses(truth, board, 8, distance_mm=400, rng=rng)
    dets = {}
    for k, T in enumerate(poses):
        uv = truth.project(transform_points(T, board.object_points)) + rng.normal(0, 0.05, (54, 2))
        dets[f"v{k}"] = Detection(np.arange(54), uv, board.object_points)
    opts = CalibrationOptions(initial=seed, fix_principal_point=True)
    result = calibrate_camera(dets, seed.image_size, opts)
    assert result.camera.K[0, 2] == seed.K[0, 2] and result.camera.K[1, 2] == seed.K[1, 2]
    assert abs(result.camera.K[0, 0] - 490.0) < 4 * result.std["fx"] and "cx" in result.std
    with pytest.raises(ValueError, match="initial model is"):
        calibrate_camera(dets, (100, 100), opts)


def test_too_few_views_and_bad_options(rendered_chessboard):
    dets, _ = rendered_chessboard
    two = dict(list(dets.items())[:2])
    with pytest.raises(ValueError, match="too few views to calibrate: 2 usable, need 3"):
        calibrate_camera(two, TRUTH.image_size)
    tiny = {"a": Detection(np.arange(3), np.zeros((3, 2)), np.zeros((3, 3)))}
    with pytest.raises(ValueError, match=r"rejected: a: only 3 corners"):
        calibrate_camera(tiny, TRUTH.image_size)
    with pytest.raises(ValueError, match="unknown distortion model 'opencv6'"):
        CalibrationOptions(model="opencv6")


# ---------------------------------------------------------------------------------------------
# real data


def _zhang_detections(folder):
    model = np.loadtxt(folder / "Model.txt").reshape(-1, 2)
    obj = np.column_stack([model, np.zeros(len(model))])
    dets = {}
    for k in range(1, 6):
        uv = np.loadtxt(folder / f"data{k}.txt").reshape(-1, 2)
        dets[f"CalibIm{k}"] = Detection(np.arange(len(uv)), uv, obj)
    return dets


def test_zhang_1998_published_intrinsics():
    """Zhang's alpha, beta, u0, v0, k1, k2 with zero skew (his own solution has gamma = 0.2 px,
    so agreement is to the few-sigma level the zero-skew model allows)."""
    folder = shared_data("zhang1998")
    result = calibrate_camera(_zhang_detections(folder), (640, 480),
                              CalibrationOptions(model="opencv4", zero_tangent=True, outlier_factor=None))
    K, d, s = result.camera.K, result.camera.dist, result.std
    assert result.rms_px == pytest.approx(0.34, abs=0.02)
    assert abs(K[0, 0] - 832.5) < 3 * s["fx"] and abs(K[1, 1] - 832.53) < 3 * s["fy"]
    assert abs(K[0, 2] - 303.959) < 3 * s["cx"] and abs(K[1, 2] - 206.585) < 3 * s["cy"]
    assert abs(d[0] - (-0.228601)) < 3 * s["k1"] and abs(d[1] - 0.190353) < 3 * s["k2"]
    assert d[2] == 0 and d[3] == 0 and K[0, 1] == 0
    # view 1 translation (Zhang's units: inches)
    np.testing.assert_allclose(result.views[0].camera_from_board[:3, 3], [-3.84019, 3.65164, 12.791], atol=0.05)


def test_charuco_tutorial_calibration_near_published():
    folder = shared_data("opencv-aruco-tutorial")
    board = parse_board("charuco:5x7:40mm:20mm:DICT_6X6_250")
    found = detect_files(board, sorted(folder.glob("img_0*.jpg")))
    assert len(found.detections) == 4
    result = calibrate_camera(found.detections, found.image_size, CalibrationOptions(model="opencv5", outlier_factor=None))
    # 4 views leave f and k2/k3 trading: raxel's own standard deviation of fx is 11.5 px (2.5 %), so
    # the published values (OpenCV's corners on the same 4 views, as uncertain) are matched within 3
    # sigma of the difference of two such estimates, not the 2 % that only identical corners give.
    # Measured with raxel's saddle corners: fx 480.6, fy 481.3, cy 259.2, RMS 0.158 (OpenCV 0.182)
    std = result.std
    for value, published, name in ((result.camera.K[0, 0], 452.51, "fx"), (result.camera.K[1, 1], 456.77, "fy"),
                                   (result.camera.K[0, 2], 317.70, "cx"), (result.camera.K[1, 2], 277.75, "cy")):
        assert abs(value - published) < 3 * np.sqrt(2) * std[name], (name, value, published, std[name])
    assert 0.1 < result.rms_px <= 0.1823 * 1.05


@pytest.mark.slow
def test_full_resolution_pi_hq_charuco_calibration():
    """The shipped Pi HQ truth lens (4056x3040, non-central) seen through simulated ChArUco prints
    at the rig's working distance. Detection noise moves the intrinsics by less than their
    standard deviations away from the calibration on the exact (truth-projected) corners; the
    latter is not the inner pinhole, because the moving pupil is absorbed into f and the board
    distances (~1 px of f here) - the reason raxel models rays per pixel."""
    from rigs import load_rig

    truth = load_rig()["cam0"].model
    board = parse_board("charuco:11x8:30mm:22mm:DICT_5X5_100")
    rng = np.random.default_rng(21)
    poses = board_poses(truth, board, 8, distance_mm=550, rng=rng, spread=0.6, max_tilt_deg=40)
    dets = {f"v{k}": det for k, img in enumerate(render_boards(truth, board, poses, rng=rng))
            if (det := board.detect(img)) is not None}
    assert len(dets) == 8
    opts = CalibrationOptions(model="opencv5", initial=pi_hq_camera())
    result = calibrate_camera(dets, truth.image_size, opts)
    exact = {k: Detection(d.ids, truth.project(transform_points(T, d.object_points)), d.object_points)
             for (k, d), T in zip(dets.items(), poses)}
    reference = calibrate_camera(exact, truth.image_size, opts)
    assert result.rms_px < 0.1 and reference.rms_px < 0.02
    for name, (i, j) in {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}.items():
        assert abs(result.camera.K[i, j] - reference.camera.K[i, j]) < 4 * result.std[name], name
    assert abs(reference.camera.K[0, 0] - truth.pinhole.K[0, 0]) < 3.0
