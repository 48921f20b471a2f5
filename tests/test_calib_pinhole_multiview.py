"""Stereo and multi-camera board calibration: simulated rigs against the truth, OpenCV's real
stereo pair (Bouguet's published numbers) and bad input."""


import numpy as np
import pytest

from calib.pinhole import CalibrationOptions, Detection, RigOptions, calibrate_rig, detect_files, frame_key, parse_board
from calib.pinhole.synthetic import observe_board, relative_pose_errors, ring_rig
from rigs import PinholeCamera, invert, make_transform, split_transform
from conftest import shared_data

BOARD = parse_board("charuco:8x6:30mm:22mm:DICT_5X5_100")



def _rig(n_cameras):
    return ring_rig(n_cameras)


def _observe(cams, rig_from_camera, frames, rng, noise_px=0.1):
    return observe_board(cams, rig_from_camera, BOARD.object_points, frames, rng, noise_px=noise_px)


def _pose_errors(result, rig_from_camera):
    return relative_pose_errors(result.rig_from_camera, rig_from_camera)


@pytest.mark.parametrize("n_cameras", [2, 3])
def test_simulated_rig_is_recovered(n_cameras):
    cams, rig_from_camera = _rig(n_cameras)
    dets = _observe(cams, rig_from_camera, 12, np.random.default_rng(n_cameras))
    result = calibrate_rig(dets, {n: c.image_size for n, c in cams.items()}, RigOptions(intrinsics=CalibrationOptions(model="opencv5")))
    assert result.method.startswith("cv2.stereoCalibrate" if n_cameras == 2 else "bundle")
    assert result.rms_px == pytest.approx(0.1 * np.sqrt(2), rel=0.15)  # 0.1 px per coordinate
    err = _pose_errors(result, rig_from_camera)
    # the relative rotation is as uncertain as the principal points (1 px ~ 1/f rad), the
    # position as that angle at the ~430 mm working distance: 4 sigma of the single-camera fits
    sigma_c = max(max(r.std["cx"], r.std["cy"]) / r.camera.K[0, 0] for r in result.single.values())
    assert err[:, 0].max() < np.rad2deg(4 * sigma_c) and err[:, 1].max() < 4 * sigma_c * 430 + 0.2
    for n, cam in cams.items():
        for i, j, p in ((0, 0, "fx"), (1, 1, "fy"), (0, 2, "cx"), (1, 2, "cy")):
            assert abs(result.cameras[n].K[i, j] - cam.K[i, j]) < 4 * result.single[n].std[p], (n, p)
    rig = result.to_rig("test")
    assert rig.names == list(cams) and np.allclose(rig.rig_from_camera("c0"), np.eye(4))


def test_bundle_adjustment_agrees_with_stereo_calibrate():
    cams, rig_from_camera = _rig(2)
    dets = _observe(cams, rig_from_camera, 10, np.random.default_rng(5))
    sizes = {n: c.image_size for n, c in cams.items()}
    stereo = calibrate_rig(dets, sizes)
    bundle = calibrate_rig(dets, sizes, RigOptions(method="bundle"))
    assert bundle.method.startswith("bundle")
    # stereoCalibrate uses only corners seen by both cameras; the bundle uses every corner
    assert np.abs(bundle.rig_from_camera["c1"][:3, 3] - stereo.rig_from_camera["c1"][:3, 3]).max() < 0.5
    assert bundle.rms_px == pytest.approx(stereo.rms_px, rel=0.1)


@pytest.fixture(scope="module")
def full_views():
    """Two cameras with complete board views (every method applies), and their image sizes."""
    cams, rig_from_camera = _rig(2)
    dets = observe_board(cams, rig_from_camera, BOARD.object_points, 10, np.random.default_rng(7), full_views=True)
    return dets, {n: c.image_size for n, c in cams.items()}


@pytest.mark.parametrize("method", ["stereo", "bundle", "multiview"])
@pytest.mark.parametrize("option", ["zero_tangent", "fix_aspect", "fix_principal_point"])
def test_every_method_honours_the_intrinsics_options(full_views, method, option):
    """zero_tangent keeps p1 = p2 = 0, fix_aspect the single-camera fx / fy, fix_principal_point
    the single-camera (cx, cy) - in the joint solve of every method, not only the single fits."""
    dets, sizes = full_views
    result = calibrate_rig(dets, sizes, RigOptions(method=method, intrinsics=CalibrationOptions(model="opencv5", **{option: True})))
    for n, cam in result.cameras.items():
        seed = result.single[n].camera
        if option == "zero_tangent":
            assert np.all(cam.dist[2:4] == 0), (n, cam.dist)
        elif option == "fix_aspect":
            assert cam.K[0, 0] / cam.K[1, 1] == pytest.approx(seed.K[0, 0] / seed.K[1, 1], rel=1e-9), n
        else:
            np.testing.assert_allclose(cam.K[:2, 2], seed.K[:2, 2], rtol=0, atol=1e-9, err_msg=n)
    free = calibrate_rig(dets, sizes, RigOptions(method=method))  # without the option the joint solve moves them
    cam, seed = free.cameras["c1"], free.single["c1"].camera
    moved = {"zero_tangent": np.abs(cam.dist[2:4]).max() > 0,
             "fix_aspect": abs(cam.K[0, 0] / cam.K[1, 1] - seed.K[0, 0] / seed.K[1, 1]) > 1e-9,
             "fix_principal_point": np.abs(cam.K[:2, 2] - seed.K[:2, 2]).max() > 1e-9}[option]
    assert moved or method == "multiview"  # calibrateMultiview keeps the intrinsics it is given


def test_fixed_intrinsics_keep_the_single_camera_models():
    cams, rig_from_camera = _rig(3)
    dets = _observe(cams, rig_from_camera, 10, np.random.default_rng(9))
    result = calibrate_rig(dets, {n: c.image_size for n, c in cams.items()}, RigOptions(refine_intrinsics=False))
    for n in cams:
        np.testing.assert_array_equal(result.cameras[n].K, result.single[n].camera.K)
    assert _pose_errors(result, rig_from_camera)[:, 1].max() < 2.0


def test_rig_errors():
    cams, rig_from_camera = _rig(2)
    dets = _observe(cams, rig_from_camera, 6, np.random.default_rng(1))
    sizes = {n: c.image_size for n, c in cams.items()}
    with pytest.raises(ValueError, match="at least 2 cameras"):
        calibrate_rig({"c0": dets["c0"]}, sizes)
    apart = {"c0": dets["c0"], "c1": {f"other{k}": d for k, d in dets["c1"].items()}}
    with pytest.raises(ValueError, match="camera 'c1' shares 0 usable frames"):
        calibrate_rig(apart, sizes)
    with pytest.raises(ValueError, match="camera 'c1': too few views"):
        calibrate_rig({"c0": dets["c0"], "c1": dict(list(dets["c1"].items())[:2])}, sizes)


def test_multiview_method_on_full_views_and_its_limits():
    """OpenCV 5 calibrateMultiview on complete board views recovers the rig; partial views that
    share too few points are refused with a pointer to the bundle method."""
    cams, rig_from_camera = _rig(3)
    dets = observe_board(cams, rig_from_camera, BOARD.object_points, 10, np.random.default_rng(4), full_views=True)
    sizes = {n: c.image_size for n, c in cams.items()}
    result = calibrate_rig(dets, sizes, RigOptions(method="multiview"))
    assert result.method.startswith("cv2.calibrateMultiview")
    assert result.rms_px == pytest.approx(0.1 * np.sqrt(2), rel=0.15)
    sigma_c = max(max(r.std["cx"], r.std["cy"]) / r.camera.K[0, 0] for r in result.single.values())
    err = _pose_errors(result, rig_from_camera)
    assert err[:, 0].max() < np.rad2deg(4 * sigma_c) and err[:, 1].max() < 4 * sigma_c * 430 + 0.2
    partial = _observe(cams, rig_from_camera, 8, np.random.default_rng(1))
    with pytest.raises(ValueError, match="needs the same board points in every view"):
        calibrate_rig(partial, sizes, RigOptions(method="multiview"))
    with pytest.raises(ValueError, match="stereo method needs exactly 2 cameras"):
        calibrate_rig(partial, sizes, RigOptions(method="stereo"))
    with pytest.raises(ValueError, match="unknown rig calibration method"):
        RigOptions(method="magic")


def test_caliscope_four_cameras_with_their_intrinsics():
    """caliscope's real 4-camera ChArUco detections with its intrinsics held fixed: our
    extrinsics (PnP seeds + bundle) agree with caliscope's own within a degree and a centimetre
    at ~1 m (its webcams are not hardware-synchronised: the joint RMS is ~1.7 px)."""
    import csv
    import tomllib

    folder = shared_data("caliscope-4cam")
    rows = list(csv.DictReader(open(folder / "xy_CHARUCO.csv")))
    table = tomllib.loads((folder / "camera_array.toml").read_text())["cameras"]
    dets, known, camera_from_world = {}, {}, {}
    for k in sorted(table):
        name = f"cam{k}"
        known[name] = PinholeCamera(tuple(table[k]["size"]), table[k]["matrix"], table[k]["distortions"])
        camera_from_world[name] = make_transform(np.array(table[k]["rotation"]), np.array(table[k]["translation"]) * 1000)
        frames = {}
        for r in rows:
            if r["cam_id"] == k:
                frames.setdefault(r["sync_index"], []).append(
                    [int(r["keypoint_id"]), float(r["img_loc_x"]), float(r["img_loc_y"]), 1000 * float(r["obj_loc_x"]), 1000 * float(r["obj_loc_y"])])
        dets[name] = {f: Detection(a[:, 0].astype(int), a[:, 1:3].copy(), np.column_stack([a[:, 3:5], np.zeros(len(a))]))
                      for f, a in ((f, np.array(v)) for f, v in frames.items())}
    sizes = {n: c.image_size for n, c in known.items()}
    result = calibrate_rig(dets, sizes, known=known)
    for n in list(known)[1:]:
        true = camera_from_world["cam0"] @ invert(camera_from_world[n])  # cam0_from_camN
        est = result.rig_from_camera[n]
        dR = est[:3, :3] @ true[:3, :3].T
        assert np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 1.0
        assert np.linalg.norm(est[:3, 3] - true[:3, 3]) < 10.0
        np.testing.assert_array_equal(result.cameras[n].K, known[n].K)
    with pytest.raises(ValueError, match="must cover every camera or none"):
        calibrate_rig(dets, sizes, known={"cam0": known["cam0"]})


def test_frame_key():
    assert frame_key("left07") == frame_key("right07") == "7"
    assert frame_key("cam0_frame0012") == "12" and frame_key("view") == "view"


def test_opencv_stereo_pair_reproduces_bouguet():
    folder = shared_data("opencv-stereo-left-right")
    board = parse_board("chessboard:9x6:30mm")
    dets, sizes = {}, {}
    for side in ("left", "right"):
        found = detect_files(board, sorted(folder.glob(f"{side}*.jpg")))
        dets[side] = {frame_key(k): d for k, d in found.detections.items()}
        sizes[side] = found.image_size
    result = calibrate_rig(dets, sizes)
    right_from_left = invert(result.rig_from_camera["right"])
    _, t = split_transform(right_from_left)
    # Bouguet: T = (-99.80, 1.12, 0.05) mm; left f 533.5, c (341.6, 235.2); right f (536.8, 536.5), c (326.3, 250.1)
    assert np.linalg.norm(t) == pytest.approx(100.0, abs=1.0)
    np.testing.assert_allclose(t, [-99.80, 1.12, 0.05], atol=1.0)
    left, right = result.cameras["left"].K, result.cameras["right"].K
    np.testing.assert_allclose([left[0, 0], left[1, 1], left[0, 2], left[1, 2]], [533.5, 533.5, 341.6, 235.2], atol=3.0)
    np.testing.assert_allclose([right[0, 0], right[1, 1], right[0, 2], right[1, 2]], [536.8, 536.5, 326.3, 250.1], atol=3.0)
    assert result.rms_px < 0.25
    # the same pair through OpenCV 5's multiview solver (full chessboards, so it applies)
    multi = calibrate_rig(dets, sizes, RigOptions(method="multiview"))
    np.testing.assert_allclose(multi.rig_from_camera["right"][:3, 3], result.rig_from_camera["right"][:3, 3], atol=1.0)
