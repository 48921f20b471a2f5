"""Metrology validation end to end on the simulator, edge refinement, and the CLI commands."""

import json

import numpy as np
import pytest

import cli
from rigs import load_rig, save_rig
from rigs.simulate import Sensor, render, view_plane
from rigs.target import Target, render_target, save_target
from triangulate import covariance_from_pixels
from triangulate.shots import read_truth_poses, simulate_validation_shots, target_poses_in_bin
from triangulate.validation import detect_features, detect_shots, refine_quad_edges, validate_target

TARGET = Target(type="aruco-grid", dictionary="DICT_4X4_50", markers=(4, 3), marker_mm=40.0, separation_mm=10.0, name="t")
SCALE = 0.125


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The demo-sized truth rig (1/8 scale, 507x380) saved as TOML, and 3 simulated validation shots."""
    root = tmp_path_factory.mktemp("validation")
    rig = load_rig().scaled(SCALE)
    save_rig(rig, root / "rig.toml")
    save_target(TARGET, root / "target.toml")
    fx = rig["cam0"].model.pinhole.K[0, 0]
    rendered = render_target(TARGET, 2 * 25.4 * fx / 600.0)
    rng = np.random.default_rng(7)
    poses = target_poses_in_bin(TARGET, 3, rng)
    sensor = Sensor(blur_sigma_px=0.5)
    simulate_validation_shots(rig, rendered, poses, root / "cap", rng, sensor=sensor, target_text=TARGET.to_toml())
    return root, rig, rendered, poses


def test_simulated_lengths_within_the_noise_bound(scene):
    root, rig, _, poses = scene
    detections = detect_shots(root / "cap", rig.names, TARGET)
    truth = read_truth_poses(root / "cap")
    assert set(truth) == {"shot_00", "shot_01", "shot_02"}
    result = validate_target(rig, TARGET, detections, truth=truth)
    assert len(result.xyz) == 3 * 48 and len(result.length_mm) == 3 * 48
    # corner noise measured against the true projections, propagated to the triangulated points
    ids, pts = TARGET.features()
    errs = []
    for shot, per_cam in detections.items():
        for cam, found in per_cam.items():
            from rigs import transform_points
            truth_uv = rig.project(cam, transform_points(truth[shot], pts))
            errs += [found[i] - truth_uv[k] for k, i in enumerate(ids) if i in found]
    sigma_px = float(np.sqrt(np.mean(np.square(errs))))
    assert sigma_px < 0.1  # edge refinement on 32 px markers
    kp = {n: rig.project(n, result.xyz) for n in rig.names}
    cov = covariance_from_pixels(rig, kp, result.xyz, sigma_px, calibration=False)
    sigma_point = np.sqrt(np.median(np.trace(cov, axis1=1, axis2=2)))
    e = result.length_error_mm
    assert np.sqrt(np.mean(e**2)) < 3 * np.sqrt(2 / 3) * sigma_point + 0.01
    assert abs(e.mean()) < 4 * e.std() / np.sqrt(len(e)) + 0.01
    assert np.sqrt(np.nanmean(result.error_mm**2)) < 3 * sigma_point + 0.01
    s = result.summary()
    assert s["length_error_mm"]["max_abs"] == pytest.approx(np.abs(e).max(), abs=1e-6)


def test_edge_refinement_is_unbiased_where_corner_detectors_are_not(scene):
    _, rig, rendered, poses = scene
    from rigs import invert, transform_points
    cam = rig["cam0"]
    camera_from_target = invert(cam.rig_from_camera) @ poses[0]
    view = view_plane(cam.model, camera_from_target @ invert(rendered.plane_from_target), rendered.plane, supersample=2)
    img = render(view, rendered.texture, Sensor(blur_sigma_px=0.5, noise=False))
    ids, pts = TARGET.features()
    truth = cam.model.project(transform_points(camera_from_target, pts))
    from triangulate.validation import DetectionOptions
    out = {}
    for refine in ("edges", "subpix"):
        found = detect_features(img, TARGET, DetectionOptions(refine=refine))
        k = [j for j, i in enumerate(ids) if i in found]
        centre = np.array([truth[(j // 4) * 4:(j // 4) * 4 + 4].mean(0) for j in k])
        outward = truth[k] - centre
        outward /= np.linalg.norm(outward, axis=1, keepdims=True)
        err = np.array([found[ids[j]] for j in k]) - truth[k]
        out[refine] = (np.mean((err * outward).sum(1)), np.sqrt(np.mean(err**2)))
    assert abs(out["edges"][0]) < 0.03 and out["edges"][1] < 0.08
    assert out["subpix"][0] < -0.1  # OpenCV's corner refinement pulls convex corners inwards
    assert refine_quad_edges(np.zeros((50, 50), np.float32), np.array([[10, 10], [30, 10], [30, 30], [10, 30.0]])) is None


def test_cli_validate_aruco_writes_the_report(scene, tmp_path):
    root, *_ = scene
    out = tmp_path / "report"
    assert cli.main(["validate", "aruco", "--rig", str(root / "rig.toml"), "--target", str(root / "target.toml"),
                     str(root / "cap"), "-o", str(out)]) == 0
    for name in ("validation.json", "points.csv", "edges.csv", "rmse_scatter.png", "length_error_hist.png"):
        assert (out / name).stat().st_size > 0
    summary = json.loads((out / "validation.json").read_text())
    assert summary["format"] == "raxel.validation" and summary["edges"] == 3 * 48
    assert abs(summary["length_error_mm"]["mean"]) < 0.05
    lines = (out / "edges.csv").read_text().splitlines()
    assert lines[0] == "shot,feature_a,feature_b,length_mm,nominal_mm,error_mm" and len(lines) == 1 + 3 * 48
    # pinhole models carry no calibration covariance: corner-sigma weights, no covariance, said so
    assert summary["uncertainty"] == {"weights": "corner sigma", "covariance_includes": [],
                                      "cameras_without_covariance": ["cam0", "cam1", "cam2"]}
    assert (out / "points.csv").read_text().splitlines()[0].endswith("n_cameras,error_mm")


def raxel_copy(rig, C, folder=None):
    """``rig`` with every model turned into a raxel model (exact lines) carrying the line covariance C (4, 4)."""
    from rigs import RaxelCamera, Rig, RigCamera
    from rigs.raxel_camera import lines_from_rays

    cams = {}
    for n, c in rig.cameras.items():
        w, h = c.model.image_size
        o, d = c.model.pixel_to_ray(c.model.pixel_grid())
        model = RaxelCamera(lines_from_rays(o, d).reshape(h, w, 4), np.ones((h, w), bool), None, np.broadcast_to(C, (h, w, 4, 4)))
        if folder is not None:
            model.save(folder / f"{n}.h5")
        cams[n] = RigCamera(n, model, c.rig_from_camera, None if folder is None else folder / f"{n}.h5")
    return Rig(cams)


def test_cli_validate_aruco_with_calibration_covariance(scene, tmp_path, capsys):
    """Raxel models with a line covariance: rays weighted by it plus the corner sigma, each corner's
    covariance in points.csv, and the truth's errors consistent with it (chi-square per point)."""
    root, rig, *_ = scene
    C = np.zeros((4, 4))
    C[0, 0] = C[1, 1] = 0.02**2   # 20 um at z = 0 ...
    C[2, 2] = C[3, 3] = 5e-5**2    # ... and 50 urad
    C[0, 2] = C[2, 0] = -0.5 * 0.02 * 5e-5
    save_rig(raxel_copy(rig, C, tmp_path), tmp_path / "raxel.toml")
    out = tmp_path / "report"
    assert cli.main(["validate", "aruco", "--rig", str(tmp_path / "raxel.toml"), "--target", str(root / "target.toml"),
                     str(root / "cap"), "-o", str(out)]) == 0
    assert "per-corner covariance in points.csv" in capsys.readouterr().out
    summary = json.loads((out / "validation.json").read_text())
    assert summary["format"] == "raxel.validation" and summary["version"] == 1
    assert summary["uncertainty"] == {"weights": "calibration", "covariance_includes": ["calibration", "corner sigma"],
                                      "cameras_without_covariance": []}
    lines = (out / "points.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[-7:] == ["cov_xx_mm2", "cov_xy_mm2", "cov_xz_mm2", "cov_yy_mm2", "cov_yz_mm2", "cov_zz_mm2", "error_chi2"]
    rows = [dict(zip(header, line.split(","))) for line in lines[1:]]
    assert len(rows) == summary["points"] == len(summary["points_detail"]["sigma_mm"])
    axes = "xyz"
    for r, sigma in zip(rows, summary["points_detail"]["sigma_mm"]):
        full = np.zeros((3, 3))
        for i in range(3):
            for j in range(i, 3):
                full[i, j] = full[j, i] = float(r[f"cov_{axes[i]}{axes[j]}_mm2"])
        assert np.all(np.linalg.eigvalsh(full) > 0)
        assert np.sqrt(np.trace(full)) == pytest.approx(sigma, rel=1e-3, abs=1e-6)
    # the truth errors are corner noise only (the lines are exact), so at most the 3 of a covariance
    # that is right (the claimed calibration part comes on top), and not far below it. Measured 1.0-1.1
    # with the interpolated-profile corners, 0.77 with the blurred-step side fits (rigs/marker_edges.py),
    # whose sigma from the fit's residual is about 1.15x pessimistic on this scene (blur 0.5 px): the
    # corner-sigma model is to be calibrated against the truth (issue 19 note); 0.7 still fails a
    # covariance 1.2x too large in sigma
    chi2 = summary["point_error_chi2"]
    assert chi2["points"] == summary["points"] and 0.7 < chi2["mean"] < 3 + 4 * np.sqrt(6 / chi2["points"])
    # the calibration part counts: a 100x smaller line covariance leaves a smaller point covariance
    detections = detect_shots(root / "cap", rig.names, TARGET)
    big = validate_target(load_rig(tmp_path / "raxel.toml"), TARGET, detections)
    small = validate_target(raxel_copy(rig, C / 100), TARGET, detections)
    tr = lambda c: np.trace(c, axis1=1, axis2=2)  # noqa: E731
    assert big.covariance_mm2.shape == (len(big.xyz), 3, 3)
    assert np.median(tr(big.covariance_mm2)) > 1.5 * np.median(tr(small.covariance_mm2))


def test_cli_validate_errors_exit_2(scene, tmp_path, capsys):
    root, *_ = scene
    (tmp_path / "empty").mkdir()
    code = cli.main(["validate", "aruco", "--rig", str(root / "rig.toml"), "--target", str(root / "target.toml"),
                     str(tmp_path / "empty"), "-o", str(tmp_path / "r")])
    assert code == 2 and "no camera folder named like the rig's cameras" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text('format = "raxel.target"\nversion = 2\n')
    code = cli.main(["validate", "aruco", "--rig", str(root / "rig.toml"), "--target", str(bad), str(root / "cap"), "-o", str(tmp_path / "r")])
    assert code == 2 and "version 2 is not supported" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_cli_validate_refuses_images_of_another_size(scene, tmp_path, capsys):
    """Full-size (4056x3040) models on 1/8-scale shots, and one resized shot among a camera's."""
    import shutil

    import cv2

    root, *_ = scene
    code = cli.main(["validate", "aruco", "--rig", "rigs/rpi_hq_3cam.toml", "--target", str(root / "target.toml"),
                     str(root / "cap"), "-o", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert code == 2 and "is 507x380 pixels" in err and "4056x3040" in err and "cam0" in err and "shot_00.png" in err
    assert not (tmp_path / "r").exists()
    cap = tmp_path / "cap"
    shutil.copytree(root / "cap", cap)
    small = cap / "cam1" / "shot_01.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(small), cv2.IMREAD_UNCHANGED), (300, 200)))
    code = cli.main(["validate", "aruco", "--rig", str(root / "rig.toml"), "--target", str(root / "target.toml"),
                     str(cap), "-o", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert code == 2 and "cam1/shot_01.png: image is 300x200 pixels but camera model 'cam1'" in err and "507x380" in err


def test_cli_target_render(tmp_path, capsys):
    save_target(TARGET, tmp_path / "t.toml")
    assert cli.main(["target", "render", str(tmp_path / "t.toml"), "-o", str(tmp_path / "t.png"), "--dpi", "100"]) == 0
    import cv2
    img = cv2.imread(str(tmp_path / "t.png"), cv2.IMREAD_UNCHANGED)
    from rigs.print_strip import STRIP_MM
    assert img.shape == (round((140 + 20) / 0.254) + round(STRIP_MM / 0.254), round((190 + 20) / 0.254))
    out = capsys.readouterr().out
    assert "aruco-grid 4x3" in out and "at 100 dpi" in out


def test_cli_triangulate(scene, tmp_path, rng):
    root, rig, *_ = scene
    X = np.column_stack([rng.uniform(-100, 100, 5), rng.uniform(-80, 80, 5), rng.uniform(0, 100, 5)])
    cams = {}
    for n in rig.names:
        uv = rig.project(n, X)
        cams[n] = {f"p{i}": uv[i].tolist() for i in range(5) if not (n == "cam2" and i == 0)}
    cams["cam1"].pop("p0")  # p0 only in cam0: cannot be triangulated
    kp = tmp_path / "kp.json"
    kp.write_text(json.dumps({"format": "raxel.keypoints", "version": 1, "cameras": cams}))
    out = tmp_path / "points.json"
    assert cli.main(["triangulate", "--rig", str(root / "rig.toml"), str(kp), "-o", str(out), "--pixel-sigma", "0.1"]) == 0
    data = json.loads(out.read_text())
    assert data["format"] == "raxel.points" and data["frame"] == "rig"
    assert data["points"]["p0"]["xyz"] is None and data["points"]["p0"]["status"] == "fewer than 2 usable rays"
    for i in range(1, 5):
        p = data["points"][f"p{i}"]
        np.testing.assert_allclose(p["xyz"], X[i], atol=1e-4)
        assert p["cameras"] == rig.names and np.all(np.linalg.eigvalsh(p["covariance_mm2"]) > 0)
    kp.write_text(json.dumps({"format": "raxel.keypoints", "version": 1, "cameras": {"cam0": {"a": [1]}}}))
    assert cli.main(["triangulate", "--rig", str(root / "rig.toml"), str(kp), "-o", str(out)]) == 2


def test_cli_triangulate_flags_keypoints_that_do_not_correspond(scene, tmp_path, rng, capsys):
    root, rig, *_ = scene
    X = np.column_stack([rng.uniform(-80, 80, 6), rng.uniform(-60, 60, 6), rng.uniform(0, 100, 6)])
    cams = {}
    for n in rig.names:
        uv = rig.project(n, X) + rng.normal(0, 0.3, (6, 2))
        cams[n] = {f"p{i}": uv[i].tolist() for i in range(6)}
    cams["cam1"]["p4"], cams["cam1"]["p5"] = cams["cam1"]["p5"], cams["cam1"]["p4"]  # swapped in one camera
    kp = tmp_path / "kp.json"
    kp.write_text(json.dumps({"format": "raxel.keypoints", "version": 1, "cameras": cams}))
    out = tmp_path / "points.json"
    assert cli.main(["triangulate", "--rig", str(root / "rig.toml"), str(kp), "-o", str(out), "--pixel-sigma", "0.3"]) == 0
    text = capsys.readouterr().out
    assert "4/6 points triangulated, 2 inconsistent" in text and "p4 (RMSE" in text and "p5 (RMSE" in text
    data = json.loads(out.read_text())
    assert data["max_rmse_ratio"] == 5.0
    for i in range(4):
        p = data["points"][f"p{i}"]
        assert p["status"] == "ok" and p["rmse_ratio"] < 5 and p["rmse_expected_mm"] > 0
    for i in (4, 5):
        p = data["points"][f"p{i}"]
        assert p["status"] == "inconsistent" and p["rmse_ratio"] > 20 and p["xyz"] is not None
    # the noise-only ratios scatter around 1 (the expected RMSE is the noise's)
    ratios = [data["points"][f"p{i}"]["rmse_ratio"] for i in range(4)]
    assert 0.2 < np.median(ratios) < 2.5
    assert cli.main(["triangulate", "--rig", str(root / "rig.toml"), str(kp), "-o", str(out), "--max-rmse-ratio", "0"]) == 2
    assert "--max-rmse-ratio must be > 0" in capsys.readouterr().err


def test_demo_validation_stage(tmp_path):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--only", "validation", "-o", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    rigs = report["stages"]["validation"]["rigs"]
    truth, datasheet = rigs["truth"], rigs["datasheet pinhole"]
    assert truth["edges"] >= 300 and abs(truth["length_error_mm"]["mean"]) < 0.03
    assert truth["length_error_mm"]["std"] < 0.1 and truth["point_error_mm"]["rms"] < 0.1
    # a wrong model shows up in the ray RMSE and the point positions
    assert datasheet["rmse_mm"]["median"] > 10 * truth["rmse_mm"]["median"]
    assert datasheet["point_error_mm"]["rms"] > 10 * truth["point_error_mm"]["rms"]
    for folder in ("truth", "central", "datasheet"):
        assert (out / "validation" / folder / "rmse_scatter.png").exists()
        assert (out / "validation" / folder / "length_error_hist.png").exists()


@pytest.mark.slow
def test_quarter_scale_validation_is_tighter(tmp_path):
    """1/4 scale (1014x760) from the full-resolution rig: 64 px markers, smaller length errors."""
    rig = load_rig().scaled(0.25)
    fx = rig["cam0"].model.pinhole.K[0, 0]
    rendered = render_target(TARGET, 2 * 25.4 * fx / 600.0)
    rng = np.random.default_rng(3)
    truth = simulate_validation_shots(rig, rendered, target_poses_in_bin(TARGET, 3, rng), tmp_path / "cap", rng)
    result = validate_target(rig, TARGET, detect_shots(tmp_path / "cap", rig.names, TARGET), truth=truth)
    e = result.length_error_mm
    assert len(e) == 3 * 48
    assert abs(e.mean()) < 0.02 and e.std() < 0.03
    assert np.sqrt(np.mean(result.error_mm**2)) < 0.04


def _plane_of_squares_rms(quads: list) -> float:
    """RMS (px) of the corners ``quads`` (list of (4, 2)) about the best single plane of equal
    squares seen through one homography (each square at its own place and angle on the plane):
    an independent check of corners that have no ground truth - 8 + 3 per square parameters for
    8 per square measurements."""
    import cv2
    from scipy.optimize import least_squares

    sq = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])

    def residuals(p):
        H = np.append(p[:8], 1.0).reshape(3, 3)
        out = []
        for i, quad in enumerate(quads):
            a, tx, ty = p[8 + 3 * i:11 + 3 * i]
            R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
            h = np.column_stack([sq @ R.T + [tx, ty], np.ones(4)]) @ H.T
            out.append(h[:, :2] / h[:, 2:] - quad)
        return np.concatenate(out).ravel()

    H0 = cv2.getPerspectiveTransform(sq.astype(np.float32), np.asarray(quads[0], np.float32))
    p0 = list((H0 / H0[2, 2]).ravel()[:8])
    for quad in quads:  # each square's place and angle on the first square's plane
        h = np.column_stack([quad, np.ones(4)]) @ np.linalg.inv(H0).T
        q = h[:, :2] / h[:, 2:]
        p0 += [np.arctan2(*(q[1] - q[0])[::-1]), *q.mean(axis=0)]
    r = least_squares(residuals, np.array(p0), method="lm").fun
    return float(np.sqrt(np.sum(r**2) / (len(r) - len(p0))))


def test_edge_refinement_on_real_markers_matches_opencv_gold_corners():
    """OpenCV's aruco tutorial photo (six 6x6 markers of ~40 px, 5 px per cell, JPEG): every marker
    found. Its gold corners are OpenCV's unrefined contour corners (CORNER_REFINE_NONE reproduces
    them exactly; OpenCV's own SUBPIX and CONTOUR refinements move them by up to 0.92 and 1.0 px):
    raxel's within 1.5 px of them, and - a check with its own truth - consistent with one plane of
    equal squares to within 1.5x of OpenCV's SUBPIX corners (measured: 0.28 px, SUBPIX 0.21 px,
    CONTOUR 0.30 px, gold 0.27 px)."""
    import cv2

    from conftest import shared_data

    folder = shared_data("opencv-aruco-tutorial")
    gold = json.loads((folder / "gold_corners.json").read_text())["singlemarkersoriginal.jpg"]
    any_id = Target(type="aruco-grid", dictionary=gold["dictionary"], markers=(25, 10), marker_mm=10.0, separation_mm=1.0)
    img = cv2.imread(str(folder / "singlemarkersoriginal.jpg"), cv2.IMREAD_GRAYSCALE)
    found = detect_features(img, any_id)
    ours = []
    for mid, corners in zip(gold["ids"], gold["corners_px"]):
        assert all(4 * mid + k in found for k in range(4)), f"marker {mid} not found"
        ours.append(np.array([found[4 * mid + k] for k in range(4)]))
        assert np.max(np.linalg.norm(ours[-1] - np.array(corners), axis=1)) < 1.5 * gold["tolerance_px"]
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, gold["dictionary"]))
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, params).detectMarkers(img)
    subpix = {int(i): c.reshape(4, 2).astype(float) for i, c in zip(ids.ravel(), corners)}
    reference = _plane_of_squares_rms([subpix[m] for m in gold["ids"]])
    assert _plane_of_squares_rms(ours) < 1.5 * reference, (_plane_of_squares_rms(ours), reference)


def test_charuco_target_validates_adjacent_corner_distances(scene, tmp_path):
    _, rig, *_ = scene
    board = Target(type="charuco", dictionary="DICT_4X4_50", markers=(5, 4), marker_mm=30.0, square_mm=40.0)
    fx = rig["cam0"].model.pinhole.K[0, 0]
    rng = np.random.default_rng(1)
    truth = simulate_validation_shots(rig, render_target(board, 2 * 25.4 * fx / 600.0),
                                      target_poses_in_bin(board, 2, rng), tmp_path / "cap", rng)
    result = validate_target(rig, board, detect_shots(tmp_path / "cap", rig.names, board), truth=truth)
    assert len(result.xyz) == 2 * 12 and (result.nominal_mm == 40.0).all()
    e = result.length_error_mm
    assert abs(e.mean()) < 0.05 and e.std() < 0.15 and np.sqrt(np.mean(result.error_mm**2)) < 0.2


def test_validation_on_heldout_renders_with_the_true_rig():
    """Three distorted cameras (OpenCV k1 = -0.2) around a board tilted up to 30 degrees at
    ~650 mm, rendered outside raxel's simulator (tests/heldout_render.py), one shot grazing for a
    camera: marker sides within +-0.03 mm mean and 0.06 mm std with the true rig; the grazing
    corners are rejected and counted."""
    from heldout_render import HeldoutCamera, Renderer
    from rigs import PinholeCamera, Rig, RigCamera, invert, look_at, make_transform, rotvec_to_matrix
    from rigs.detection import detect_target
    from rigs.target import parse_target

    hc = HeldoutCamera()
    renderer = Renderer(hc, "DICT_4X4_50")
    target = parse_target("aruco:4x3:40mm:10mm:DICT_4X4_50")
    model = PinholeCamera(hc.size, hc.K, hc.dist)
    eyes = {"a": (0.0, 0.0, 650.0), "b": (380.0, 0.0, 530.0), "c": (-190.0, 330.0, 530.0)}
    rig = Rig({n: RigCamera(n, model, look_at(np.array(e), np.zeros(3), up=(0, 1, 0))) for n, e in eyes.items()})
    rng = np.random.default_rng(5)
    centre = np.array([95.0, 70.0, 0.0])
    detections, truth = {}, {}
    tilts = [(0, 0), (0.35, 0), (0, 0.45), (-0.4, 0.2), (0.2, -0.5), (0.0, 1.2)]  # the last: grazing for camera b
    for k, (ax, ay) in enumerate(tilts):
        R = rotvec_to_matrix([ax, ay, rng.uniform(-np.pi, np.pi)]) @ np.diag([1.0, -1.0, -1.0])
        T = make_transform(R, rng.uniform(-20, 20, 3) - R @ centre)
        shot = f"s{k}"
        truth[shot] = T
        detections[shot] = {}
        for n in rig.names:
            cam_from_board = invert(rig.rig_from_camera(n)) @ T
            uv = renderer.truth(cam_from_board)
            if not ((uv > 5).all() and (uv < np.array(hc.size) - 6).all()):
                continue
            detections[shot][n] = detect_target(renderer.render(cam_from_board, rng), target, model)
    result = validate_target(rig, target, detections, truth=truth)
    e = result.length_error_mm
    assert len(e) > 150
    assert abs(e.mean()) < 0.03 and e.std(ddof=1) < 0.06, (e.mean(), e.std(ddof=1), np.abs(e).max())
    s = result.summary()
    assert s["rejected_corners"]["total"] == sum(result.rejected.values())
