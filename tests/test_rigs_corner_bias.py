"""Corner accuracy against sources of truth that are not ``rigs.simulate``: closed-form edges
(``rigs.marker_edges.fit_edge``), the two independent renderers of ``tests/render_targets.py``
(marker corners, dot gain, extrinsics against an oracle, validation lengths) and the real
chessboard / ChArUco sets of ``../shared/data`` (calibration RMS against OpenCV)."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.special import erf

from rigs.detection import DetectionOptions
from rigs.marker_edges import fit_edge


@settings(max_examples=25, deadline=None)
@given(angle=st.floats(0, np.pi), offset=st.floats(-0.5, 0.5), sigma=st.floats(0.5, 1.5),
       dark=st.floats(5, 60), contrast=st.floats(60, 180), seed=st.integers(0, 1000))
def test_fit_edge_finds_a_closed_form_edge_at_any_level_and_blur(angle, offset, sigma, dark, contrast, seed):
    """An erf edge sampled at the pixel centres with 1 DN noise: the fit's offset is within 5 of
    its own predicted sigma (and 0.02 px) of the truth, whatever the levels, blur and angle."""
    rng = np.random.default_rng(seed)
    n = np.array([np.cos(angle), np.sin(angle)])
    c = np.array([20.0, 20.0])
    yy, xx = np.mgrid[0:41, 0:41]
    s = (xx - c[0]) * n[0] + (yy - c[1]) * n[1] - offset
    img = dark + contrast * 0.5 * (1 + erf(s / (np.sqrt(2) * sigma))) + rng.normal(scale=1.0, size=s.shape)
    t = np.array([-n[1], n[0]])
    fit = fit_edge(img, c - 12 * t, c + 12 * t, n, 3.5)
    err = float(fit.offset(0.5) - offset)
    assert abs(err) < max(5 * np.sqrt(fit.cov[0, 0]), 1e-3) and abs(err) < 0.02, (err, np.sqrt(fit.cov[0, 0]))
    assert abs(fit.sigma - sigma) < 0.1 and abs(fit.dark - dark) < 2 and abs(fit.dark + (fit.bright - fit.dark) - dark - contrast) < 2


@pytest.fixture(scope="module")
def cell():
    from calib.extrinsic_icp.synthetic import robot_cell

    return robot_cell(n_poses=14, seed=0)


@pytest.mark.slow
def test_printed_dot_gain_is_measured_and_corrected(cell):
    """A print whose ink spreads by 30 um (area-coverage renderer, Gaussian blur, two views of one
    camera): the growth is measured within 5 um in each image and the corners' outward bias is
    below 0.003 px after the correction; without it the markers are seen 0.07 px larger.
    Measured: 29.3-30.1 um; bias +0.0003 px corrected, +0.069 px not."""
    from render_targets import AreaRenderer, Look, outward_errors
    from rigs import invert
    from rigs.detection import detect_target

    cam = cell.rig.names[0]
    model = cell.rig[cam].model
    r = AreaRenderer(model, cell.target)
    look = Look(blur=0.7, ink_mm=0.03, noise_dn=1.0)
    fixed, raw, growth = [], [], []
    for i in cell.poses.indices[:2]:
        T = invert(cell.rig.rig_from_camera(cam)) @ cell.base_from_target(int(i))
        img = r.render(T, np.random.default_rng(int(i)), look)
        det = detect_target(img, cell.target, model)
        growth.append(det.edge_growth_mm)
        fixed += list(outward_errors(det, r.truth(T))[0])
        raw += list(outward_errors(detect_target(img, cell.target, model, DetectionOptions(edge_growth_mm=0.0)), r.truth(T))[0])
    assert np.all(np.abs(np.array(growth) - 0.030) < 0.005), growth
    assert abs(np.mean(fixed)) < 0.003, np.mean(fixed)
    assert np.mean(raw) > 0.04, np.mean(raw)


@pytest.mark.slow
@pytest.mark.parametrize("renderer", ["area", "jitter"])
def test_cell_extrinsics_reach_the_oracle_on_independent_renders(renderer):
    """The robot cell (3 cameras x 14 poses) rendered by each independent renderer (area coverage
    + Gaussian PSF; rotated jittered samples + defocus disk, pedestal): corners' mean outward
    bias < 0.003 px, every camera within 1.5x of the oracle (true projections + the corners' own
    noise) and <= 0.05 mm, validation side errors' mean within +-0.005 mm on 40 mm. Figures in
    docs/EXTRINSICS.md ("Corners without edge bias")."""
    from corner_cell import run_cell

    run = run_cell(renderer)
    bias, se, n = run.outward_bias()
    assert abs(bias) < 0.003, (bias, se, n)
    ext, orc = run.extrinsics(), run.oracle()
    for cam in ext:
        assert ext[cam] <= max(1.5 * orc[cam], 0.01) and ext[cam] <= 0.05, (cam, ext[cam], orc[cam])
    side = run.side_errors_mm()
    assert abs(side.mean()) < 0.005, side.mean()


@pytest.mark.slow
def test_cell_with_ink_spread_and_gamma():
    """The cell printed with +30 um ink spread, seen by a camera with gamma 1.6 (jitter renderer):
    the growth the markers measure is dot gain plus the response's pull (the same for every
    edge, so it is corrected with it); the validation lengths come out within +-0.005 mm."""
    from corner_cell import LOOKS, run_cell
    from dataclasses import replace

    run = run_cell("jitter", replace(LOOKS["jitter"], ink_mm=0.03, gamma=1.6), poses=6)
    side = run.side_errors_mm()
    assert abs(side.mean()) < 0.005, side.mean()
    assert abs(run.outward_bias()[0]) < 0.004


# -- real sets ------------------------------------------------------------------------------------

from real_corner_sets import METHODS, calibration_rms, real_sets  # noqa: E402

SETS = real_sets()
#: calibration RMS (px) measured through raxel's corners on each set (bench/bench_corners.py --real)
MEASURED = {"opencv-stereo-left": 0.165, "opencv-stereo-right": 0.163, "opencv-aruco-tutorial": 0.158,
            "ur5e-eye-in-hand": 0.244}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n == "ur5e-eye-in-hand" else n
                                  for n in MEASURED])
def test_real_set_corners_at_least_as_good_as_opencv(name):
    """On every real set, the calibration RMS through raxel's corners is at most that through
    ``findChessboardCornersSB`` (and, ChArUco, OpenCV's ``CharucoDetector``) + 2 %, and within
    10 % of the figure measured when the saddle fit was written (so a regression fails)."""
    if name not in SETS:
        pytest.skip(f"{name} is not in ../shared/data")
    files, target = SETS[name]
    ours, views = calibration_rms(files, target, METHODS["raxel"])
    for other in ("findChessboardCornersSB", "CharucoDetector"):
        if other == "CharucoDetector" and target.type != "charuco":
            continue
        theirs = calibration_rms(files, target, METHODS[other])
        if theirs is not None and theirs[1] >= 0.8 * views:
            assert ours <= 1.02 * theirs[0], (other, ours, theirs)
    assert ours <= 1.1 * MEASURED[name], ours


# -- the print's verification strip -----------------------------------------------------------------


def test_rendered_target_carries_a_true_scale_bar_and_still_detects(tmp_path):
    """``raxel target render`` adds a strip under the sheet: the scale bar is its stated length in
    pixels at the render dpi (within one pixel), the text names the dictionary, sizes and ids,
    and the target is still found in the printed image (all 48 corners)."""
    import cv2

    import cli
    from rigs.detection import detect_target
    from rigs.print_strip import STRIP_MM, scale_bar_mm, strip_text
    from rigs.target import parse_target, save_target

    target = parse_target("aruco:4x3:40mm:10mm:DICT_4X4_50")
    save_target(target, tmp_path / "t.toml")
    assert cli.main(["target", "render", str(tmp_path / "t.toml"), "-o", str(tmp_path / "t.png"), "--dpi", "200"]) == 0
    assert cli.main(["target", "render", str(tmp_path / "t.toml"), "-o", str(tmp_path / "n.png"), "--dpi", "200", "--no-strip"]) == 0
    img = cv2.imread(str(tmp_path / "t.png"), cv2.IMREAD_GRAYSCALE)
    sheet_h = cv2.imread(str(tmp_path / "n.png"), cv2.IMREAD_GRAYSCALE).shape[0]
    pitch = 1000.0 / round(200 / 0.0254)  # mm per pixel of the PNG (whole pixels per metre)
    assert img.shape[0] == sheet_h + round(STRIP_MM / pitch)
    bar = scale_bar_mm(img.shape[1] * pitch)
    row = img[sheet_h + round(1.0 / pitch) + 3].astype(float)
    ink = (255 - row) / 255  # the bar's ends are anti-aliased: its ink sums to its length
    first = int(np.argmax(ink > 0.5))
    length_px = float(ink[max(first - 2, 0): first + int(bar / pitch) + 3].sum())
    assert abs(length_px - bar / pitch) < 1.0, (length_px, bar / pitch)
    text = strip_text(target, bar, 200)
    assert img[sheet_h:].min() < 50 and "DICT_4X4_50" in text and "ids 0-11" in text and "marker 40 mm" in text
    assert len(detect_target(img, target)) == 48
