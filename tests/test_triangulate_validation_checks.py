"""raxel validate aruco checks everything the target defines: all pairs of corners against their
nominal distance (a scale error is the slope of length error against length), the board's shape
against the corners' covariance (the verdict), the declared layout against the detections, and
the dictionary when nothing is found."""

import json
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import cli
from rigs import load_rig, save_rig
from rigs.simulate import Sensor
from rigs.target import Target, render_target, save_target
from triangulate.board_fit import board_shape_fit
from triangulate.length_checks import all_pairs, fit_scale
from triangulate.shots import simulate_validation_shots, target_poses_in_bin

TARGET = Target(type="aruco-grid", dictionary="DICT_4X4_50", markers=(4, 3), marker_mm=40.0, separation_mm=10.0, name="t")


pytestmark = pytest.mark.usefixtures("quiet")   # conftest.quiet: no progress bars in the output read


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The demo-sized truth rig (1/8 scale, 507x380) and 3 simulated shots of the 4 x 3 grid."""
    root = tmp_path_factory.mktemp("checks")
    rig = load_rig().scaled(0.125)
    save_rig(rig, root / "rig.toml")
    save_target(TARGET, root / "target.toml")
    fx = rig["cam0"].model.pinhole.K[0, 0]
    rng = np.random.default_rng(7)
    simulate_validation_shots(rig, render_target(TARGET, 2 * 25.4 * fx / 600.0), target_poses_in_bin(TARGET, 3, rng),
                              root / "cap", rng, sensor=Sensor(blur_sigma_px=0.5), target_text=TARGET.to_toml())
    return root


def _validate(root, target_path, out):
    return cli.main(["validate", "aruco", "--rig", str(root / "rig.toml"), "--target", str(target_path),
                     str(root / "cap"), "-o", str(out)])


# -- the statistics against closed forms / Monte Carlo ------------------------------------------


def _board(n_shots=2):
    ids, pts = TARGET.features()
    shot = np.repeat([f"s{k}" for k in range(n_shots)], len(pts))
    return shot, np.tile(pts, (n_shots, 1))


def test_slope_and_its_sigma_against_monte_carlo():
    """Points with a known anisotropic covariance (depth 3x the lateral sigma), scaled by 1 + k:
    the fitted slope is k, and its standard error (propagated through the correlated pairs) is the
    Monte-Carlo scatter of the slope within 10 %."""
    rng = np.random.default_rng(0)
    shot, nom = _board()
    C = np.diag([0.02, 0.02, 0.06]) ** 2
    cov = np.broadcast_to(C, (len(nom), 3, 3))
    k = -0.003
    slopes, sigmas = [], []
    for _ in range(300):
        xyz = nom * (1 + k) + rng.normal(size=nom.shape) * np.sqrt(np.diag(C))
        fit = fit_scale(all_pairs(shot, xyz, nom), cov)
        slopes.append(fit.slope)
        sigmas.append(fit.slope_sigma)
    slopes = np.array(slopes)
    assert abs(slopes.mean() - k) < 4 * slopes.std() / np.sqrt(len(slopes))
    assert 0.9 < np.median(sigmas) / slopes.std() < 1.1, (np.median(sigmas), slopes.std())


def test_shape_fit_chi_square_follows_its_dof():
    """A rigidly moved board with correlated-axis noise of known covariance: chi2 / dof about 1
    (within 4 sigma of its chi-square spread), the similarity fit's scale unbiased; a 0.3 % scaled
    board inflates the rigid fit only."""
    from rigs import make_transform, rotvec_to_matrix, transform_points

    rng = np.random.default_rng(1)
    shot, nom = _board(3)
    A = rng.normal(size=(3, 3)) * 0.02
    C = A @ A.T + np.eye(3) * 1e-4
    L = np.linalg.cholesky(C)
    T = make_transform(rotvec_to_matrix([0.3, -0.2, 1.0]), [10.0, -20.0, 300.0])
    cov = np.broadcast_to(C, (len(nom), 3, 3))
    q = []
    for _ in range(40):
        xyz = transform_points(T, nom) + rng.normal(size=nom.shape) @ L.T
        fit = board_shape_fit(shot, xyz, nom, cov)
        q.append(fit.chi2 / fit.dof)
    dof = fit.dof
    assert abs(np.mean(q) - 1) < 4 * np.sqrt(2 / dof) / np.sqrt(len(q)), np.mean(q)
    scaled = board_shape_fit(shot, transform_points(T, nom * 1.003) + rng.normal(size=nom.shape) @ L.T, nom, cov)
    assert scaled.normalized_rms > 3 and scaled.normalized_rms_similarity < 1.3
    assert all(abs(s - 1.003) < 1e-4 for s in scaled.scale.values())


@settings(max_examples=30, deadline=None)
@given(st.floats(-0.02, 0.02), st.tuples(*[st.floats(-3.0, 3.0)] * 3), st.integers(2, 6), st.integers(1, 4),
       st.integers(0, 1000))
def test_noise_free_scaled_boards_give_their_scale_exactly(k, rvec, cols, rows, seed):
    """Any board layout, any pose, scale 1 + k, no noise: the slope of length error against length
    is k (the intercept 0), the similarity fit gives 1 + k with chi-square 0, the rigid fit k^2 sum |X - X0|^2 / sigma^2."""
    from rigs import make_transform, rotvec_to_matrix, transform_points

    t = replace(TARGET, markers=(cols, rows))
    _, nom = t.features()
    rng = np.random.default_rng(seed)
    T = make_transform(rotvec_to_matrix(np.array(rvec)), rng.uniform(-200, 200, 3))
    shot = np.full(len(nom), "s")
    xyz = transform_points(T, nom * (1 + k))
    cov = np.broadcast_to(np.eye(3) * 1e-4, (len(nom), 3, 3))
    fit = fit_scale(all_pairs(shot, xyz, nom), cov)
    assert abs(fit.slope - k) < 1e-9 and abs(fit.intercept_mm) < 1e-7
    shape = board_shape_fit(shot, xyz, nom, cov)
    assert abs(shape.scale["s"] - (1 + k)) < 1e-9 and shape.chi2_similarity < 1e-6
    # the rigid fit cannot take the scale: residuals k (X - centroid), chi-square in closed form
    closed = k ** 2 * np.sum((nom - nom.mean(axis=0)) ** 2) / 1e-4
    assert shape.chi2 == pytest.approx(closed, rel=1e-3, abs=1e-6)


# -- the command on rendered shots ------------------------------------------------------------


def test_correct_target_slope_within_3_sigma_and_within_the_noise(scene, tmp_path, capsys):
    out = tmp_path / "r"
    assert _validate(scene, scene / "target.toml", out) == 0
    text = capsys.readouterr().out
    s = json.loads((out / "validation.json").read_text())
    fit = s["scale_fit"]
    assert abs(fit["slope_ppm"]) < 3 * fit["slope_sigma_ppm"] and not fit["significant"], fit
    assert fit["slope_sigma_ppm"] < 100  # 3 shots of 48 corners, ~0.02 mm each, 236 mm diagonal: measured 15 ppm
    pe = s["pair_length_error_mm"]
    assert pe["pairs"] == 3 * 48 * 47 // 2 and abs(pe["max_nominal_mm"] - np.hypot(190, 140)) < 1e-3
    assert s["edges"] == 3 * 48 and "length_error_mm" in s  # the per-side statistics stay
    assert (out / "length_error_vs_length.png").stat().st_size > 1000
    v = s["verdict"]
    assert v["status"] == "within the noise" and v["dof"] == 3 * (3 * 48 - 6) and 0.7 < v["normalized_rms"] < 1.5, v
    assert text.strip().splitlines()[-1] == f"verdict: {v['text']}"
    # the correct layout passes its check: raw OpenCV marker corners (refined later), about a pixel
    check = s["layout_check"]
    assert check["images"] == 9 and check["images_checked"] == 9 and check["max_residual_px"] < 3.0, check


@pytest.mark.parametrize("what", ["board", "marker"])
def test_target_file_0p3_percent_off_is_a_significant_slope(scene, tmp_path, capsys, what):
    """The TOML says 0.3 % more than the print: every length comes out 0.3 % short of nominal
    (the slope 1 / 1.003 - 1 = -2991 ppm within 3 sigma + 100 ppm; marker side only: the pairs
    across markers see less of it), flagged, and the verdict names the scale error."""
    f = 1.003
    t = replace(TARGET, marker_mm=40.0 * f, separation_mm=10.0 * f if what == "board" else 10.0)
    save_target(t, tmp_path / "t.toml")
    out = tmp_path / "r"
    assert _validate(scene, tmp_path / "t.toml", out) == 0
    text = capsys.readouterr().out
    s = json.loads((out / "validation.json").read_text())
    fit = s["scale_fit"]
    assert fit["significant"] and fit["n_sigma"] > 10, fit
    if what == "board":
        assert abs(fit["slope_ppm"] - (1 / f - 1) * 1e6) < 3 * fit["slope_sigma_ppm"] + 100, fit
    else:
        assert -3100 < fit["slope_ppm"] < -1500, fit
    v = s["verdict"]
    assert v["status"] == "beyond the noise" and "scale error" in v["cause"], v
    last = text.strip().splitlines()[-1]
    assert last.startswith("verdict: ") and "x beyond the noise" in last and "scale error" in last


# -- the declared layout against the detections -----------------------------------------------


def _fails(capsys, code, *phrases):
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    for p in phrases:
        assert p in err[0], (p, err[0])
    return err[0]


def test_wrong_layout_with_every_id_declared_is_refused_by_the_markers_places(scene, tmp_path, capsys):
    """5 x 7 declared for the rendered 4 x 3: ids 0-11 all exist in the declaration, but marker 4
    sits where the 4 x 3 grid puts it (row 1), not where 5 x 7 does (row 0, column 4)."""
    t = replace(TARGET, markers=(5, 7))
    save_target(t, tmp_path / "t57.toml")
    out = tmp_path / "r"
    err = _fails(capsys, _validate(scene, tmp_path / "t57.toml", out), f"{tmp_path / 't57.toml'}: the declared aruco-grid "
                 "5x7 (markers = [5, 7]) does not fit the detections", "px from where it puts them",
                 "every marker fits 4x3 (markers = [4, 3])")
    assert " 4," in err.split("markers")[2] and not out.exists()


def test_ids_beyond_the_declared_grid_are_refused(scene, tmp_path, capsys):
    save_target(replace(TARGET, markers=(3, 3)), tmp_path / "t33.toml")
    _fails(capsys, _validate(scene, tmp_path / "t33.toml", tmp_path / "r"), "markers 9, 10, 11 of DICT_4X4_50 are seen",
           "not on the declared aruco-grid 3x3 (markers = [3, 3]) (ids 0..8)")


def test_image_layout_on_a_closed_form_projection():
    """A 6 x 4 grid seen through a known homography (with 0.3 px noise): every marker in place; two
    markers' ids swapped: both misplaced by about a grid pitch (pixels), the rest in place."""
    from types import SimpleNamespace

    from rigs.target_layout import image_layout

    t = replace(TARGET, markers=(6, 4), dictionary="DICT_4X4_50")
    H = np.array([[2.1, 0.3, 120.0], [-0.2, 1.9, 80.0], [4e-4, -3e-4, 1.0]])
    xy = t.marker_corners[:, :, :2].reshape(-1, 2)
    p = np.column_stack([xy, np.ones(len(xy))]) @ H.T
    uv = (p[:, :2] / p[:, 2:]).reshape(-1, 4, 2) + np.random.default_rng(0).normal(scale=0.3, size=(len(t.marker_ids), 4, 2))
    ids = t.marker_ids.copy()
    det = SimpleNamespace(marker_ids=ids, marker_corners=uv, foreign_marker_ids=np.zeros(0, int))
    ok = image_layout(t, det)
    assert ok.misplaced == {} and ok.residual_px < 1.5
    ids = ids.copy()
    ids[[3, 10]] = ids[[10, 3]]
    bad = image_layout(t, SimpleNamespace(marker_ids=ids, marker_corners=uv, foreign_marker_ids=np.zeros(0, int)))
    pitch_px = 2.0 * 50.0
    assert set(bad.misplaced) == {3, 10} and all(v > 0.5 * pitch_px for v in bad.misplaced.values()), bad
    assert bad.residual_px < 1.5


# -- nothing found: which dictionary was searched, which one finds markers -----------------------


def test_wrong_dictionary_names_the_one_that_finds_markers(scene, tmp_path, capsys):
    save_target(replace(TARGET, dictionary="DICT_6X6_250"), tmp_path / "t66.toml")
    _fails(capsys, _validate(scene, tmp_path / "t66.toml", tmp_path / "r"),
           "no DICT_6X6_250 marker found in any of the 9 images of cam0, cam1, cam2; DICT_4X4_50 finds 36 markers in 3 "
           "images: is the target TOML's dictionary right?")
    assert not (tmp_path / "r").exists()


def test_probe_names_the_smallest_dictionary_holding_the_ids_and_ignores_blank_images():
    """Markers drawn by OpenCV (an independent renderer): ids 60-70 of the 4x4 family are in
    DICT_4X4_100, not DICT_4X4_50; AprilTag 36h11 markers are named so; a blank image finds nothing."""
    import cv2

    from rigs.dictionary_probe import no_marker_message, probe_dictionaries

    def sheet(name, ids):
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        img = np.full((400, 900), 255, np.uint8)
        for k, i in enumerate(ids):
            img[100:260, 40 + 170 * k:200 + 170 * k] = cv2.aruco.generateImageMarker(d, int(i), 160, borderBits=1)
        return img

    found = probe_dictionaries([sheet("DICT_4X4_1000", [60, 65, 70])], exclude="DICT_6X6_250")
    assert [f.name for f in found] == ["DICT_4X4_100"] and found[0].ids == (60, 65, 70) and found[0].markers == 3
    found = probe_dictionaries([sheet("DICT_APRILTAG_36h11", [1, 2, 3, 4, 5])])
    assert found and found[0].name == "DICT_APRILTAG_36h11" and found[0].markers == 5
    assert probe_dictionaries([sheet("DICT_4X4_50", [1, 2])], exclude="DICT_4X4_50") == []
    blank = probe_dictionaries([np.full((300, 300), 128, np.uint8)])
    assert blank == [] and "nor markers of any other" in no_marker_message("DICT_4X4_50", "any image of cam0", blank, 1)


def test_a_camera_moved_since_calibration_is_named_by_its_rays(scene):
    """cam1 0.5 mm off where the rig says it is: the board comes out bent and scaled (measured 2.6x
    the noise, a -412 ppm slope), and the verdict names the rays that do not meet (9.6x) first."""
    from rigs import RigCamera, load_rig, make_transform
    from triangulate.validation import detect_shots, validate_target
    from triangulate.validation_verdict import validation_verdict

    rig = load_rig(scene / "rig.toml")
    detections = detect_shots(scene / "cap", rig.names, TARGET)
    c = rig["cam1"]
    moved = rig.with_cameras(cam1=RigCamera("cam1", c.model, make_transform(np.eye(3), [0.5, 0, 0]) @ c.rig_from_camera))
    v = validation_verdict(validate_target(moved, TARGET, detections))
    assert v["status"] == "beyond the noise" and v["normalized_rms"] > 2.0, v["text"]
    assert v["cause"].startswith("the rays do not meet") and "not of this rig" in v["cause"], v["cause"]
