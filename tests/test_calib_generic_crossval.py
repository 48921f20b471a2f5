"""Cross-validation of the generic model on synthetic registrations (closed-form hits, known
noise): an ideal screen is predicted to the noise; a screen with cover glass and bow calibrated
as if ideal is a model error that the signatures trace back to the screen; the CLI writes it."""

import contextlib
import io
import json

import numpy as np
import pytest

from calib.intrinsic_generic.crossval import PLOTS, cross_validate, default_folds, pose_subset, strided
from calib.intrinsic_generic.estimate import GenericOptions, calibrate_generic
from calib.intrinsic_generic.observations import read_observations
from calib.intrinsic_generic.synthetic import tilted_poses, wavy_pupil_lens, write_registration
from rigs import load_screen
from conftest import run_cli as _run

SCREEN = "monitor-27in-4k"
PLANE = load_screen(SCREEN)
LENS = wavy_pupil_lens((160, 120))
POSES = 8
FOLDS = 4  # the glass scene: every training set has 6 poses
SIGMA_PX = 0.02



@pytest.fixture(scope="module")
def ideal(tmp_path_factory):
    """The CLI on an ideal screen: (summary, printed text, report folder)."""
    folder = tmp_path_factory.mktemp("xval-ideal")
    write_registration(folder / "reg.h5", LENS, PLANE, tilted_poses(PLANE, POSES), SIGMA_PX, seed=1)
    code, text, err = _run(["calib", "generic", str(folder / "reg.h5"), "--screen", SCREEN, "--no-compare",
                            "-o", str(folder / "cam.h5")])  # on by default with >= 6 poses: 5 folds
    assert code == 0, err
    report = folder / "cam-report"
    return json.loads((report / "summary.json").read_text()), text, report


@pytest.fixture(scope="module")
def glassy(tmp_path_factory):
    """0.9 mm of cover glass and a 0.4 / 0.2 mm bow, calibrated as an ideal screen."""
    path = tmp_path_factory.mktemp("xval-glass") / "reg.h5"
    screen = PLANE.replace(glass_mm=0.9, bow_mm=(0.4, 0.2))
    write_registration(path, LENS, screen, tilted_poses(PLANE, POSES), SIGMA_PX, seed=1)
    obs = read_observations(path, PLANE.pitch_mm)
    as_ideal = GenericOptions(compare=(), fit_screen=())
    fitted = GenericOptions(compare=())  # fit_screen="auto": glass and bow estimated
    return ((r := calibrate_generic(obs, as_ideal)), cross_validate(obs, r, as_ideal, folds=FOLDS),
            (f := calibrate_generic(obs, fitted)), cross_validate(obs, f, fitted, folds=FOLDS))


@pytest.mark.slow  # the module's ideal-screen calibration with its folds (~200-500 s; make test-slow)
def test_ideal_screen_is_noise_limited(ideal):
    summary, text, _ = ideal
    cv = summary["cross_validation"]
    # the decoder's sigma is exact: the held-out chi2 of ~3e5 residuals has a relative spread of
    # ~0.3 %; the band leaves room for the first-order covariances of lines fitted to 3-6 poses
    assert 0.9 <= cv["normalised_rms"] <= 1.15
    assert cv["verdict"] == "noise-limited" and cv["match"] == "none"
    # the halves differ by what their covariances predict (E d^2 = tr Ca + tr Cb)
    assert 0.7 <= cv["diff_normalised"] <= 1.3
    assert cv["model_error_um"] < 0.3 * cv["predicted_rms_um"]
    assert "verdict: noise-limited" in text and "cross-validation (5 folds" in text


@pytest.mark.slow  # ten calibrations at 160x120 (make test-slow)
def test_glass_and_bow_are_a_model_error_of_the_screen(glassy):
    result, cv, _, _ = glassy
    assert cv.verdict.startswith("model error of") and not cv.noise_limited
    assert cv.normalised_rms > 1.5 and cv.diff_normalised > 1.5
    # the error (tens of um at the screens) is far above the noise (~6 um)
    assert cv.model_error_um > 3 * 6.0
    assert cv.match in ("glass", "bow")
    assert cv.fractions[cv.match] >= 0.5
    # the estimate has the sign and size of the truth (bow 0.4 / 0.2 mm, glass 0.9 mm; both present)
    value = cv.estimates[cv.match]
    assert (0.3 < value[0] < 0.6 and 0.15 < value[1] < 0.3) if cv.match == "bow" else 0.6 < value < 4
    from calib.intrinsic_generic.commands import _print_cross_validation

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        _print_cross_validation(cv)
    assert f"verdict: {cv.verdict}" in out.getvalue() and f"best match: {cv.match}" in out.getvalue()


@pytest.mark.slow  # ten calibrations at 160x120 (make test-slow)
def test_the_same_screen_with_glass_and_bow_estimated_is_noise_limited(glassy):
    _, _, result, cv = glassy
    assert result.info["screen"]["fitted"] == ["glass", "bow"]
    assert cv.noise_limited and 0.9 <= cv.normalised_rms <= 1.15
    assert 0.7 <= cv.diff_normalised <= 1.3


@pytest.mark.slow  # shares the ideal-screen calibration above
def test_cli_writes_the_summary_fields_and_maps(ideal):
    summary, text, report = ideal
    cv = summary["cross_validation"]
    for key in ("folds", "normalised_rms", "diff_um_median", "diff_um_p95", "predicted_um_median", "verdict", "match"):
        assert key in cv, key
    assert cv["folds"] == 5 and cv["working_distance_mm"] == 600.0
    assert 0 < cv["diff_um_median"] < cv["diff_um_p95"] and cv["predicted_um_median"] > 0
    for name in PLOTS:
        assert (report / name).read_bytes()[:4] == b"\x89PNG", name
        assert name in text


def test_fold_helpers_and_defaults(tmp_path):
    assert default_folds(5) == 0 and default_folds(6) == 5 and default_folds(12) == 5
    assert default_folds(8, 0) == 0 and default_folds(8, 20) == 8 and default_folds(8, 3) == 3
    lens = wavy_pupil_lens((40, 30))
    write_registration(tmp_path / "r.h5", lens, PLANE, tilted_poses(PLANE, 4), SIGMA_PX, seed=2)
    obs = read_observations(tmp_path / "r.h5", PLANE.pitch_mm)
    sub = pose_subset(obs, [3, 1])
    assert sub.pose_names == ("pose_03", "pose_01") and np.array_equal(sub.valid[0], obs.valid[3])
    s = strided(obs, 3)
    assert s.image_size == (14, 10) and np.array_equal(s.screen_mm[2], obs.screen_mm[2, ::3, ::3], equal_nan=True)
    code, _, err = _run(["calib", "generic", str(tmp_path / "r.h5"), "--pitch-mm", "0.15", "--cross-validate", "1",
                         "-o", str(tmp_path / "c.h5")])
    assert code == 2 and "--cross-validate 1" in err
    code, _, err = _run(["calib", "generic", str(tmp_path / "r.h5"), "--pitch-mm", "0.15", "--cross-validate", "3",
                         "--working-distance-mm", "-5", "-o", str(tmp_path / "c.h5")])
    assert code == 2 and "--working-distance-mm" in err


def test_noise_free_observations_on_the_lines():
    """_on_lines inverts the screen model: the emitters a glass-covered, bowed screen shows to rays."""
    from types import SimpleNamespace

    from calib.intrinsic_generic.crossval import _on_lines
    from calib.intrinsic_generic.screen_model import ScreenParams
    from calib.intrinsic_generic.synthetic import registration_arrays
    from rigs.raxel_camera import lines_from_rays

    lens = wavy_pupil_lens((40, 30))
    screen = PLANE.replace(glass_mm=0.9, bow_mm=(0.4, 0.2))
    T = tilted_poses(PLANE, 3)[2]
    xy, _, valid = registration_arrays(lens, screen, T, 0.0, np.random.default_rng(0))
    S = xy.reshape(-1, 2)[valid.ravel()] * np.array(screen.pitch_xy)
    o, d = lens.pixel_to_ray(lens.pixel_grid())
    L = lines_from_rays(o, d)[valid.ravel()]
    got = _on_lines(SimpleNamespace(screen=ScreenParams.from_plane(screen)), np.asarray(T), L, S + 0.3)
    assert np.abs(got - S).max() < 1e-4  # mm: the registration stores float32 screen pixels (~2e-5 mm here)
