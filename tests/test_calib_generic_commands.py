"""raxel calib generic on small synthetic registrations, in-process: model, report, bad input."""

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from calib.intrinsic_generic.synthetic import registration_arrays, stage_scene_poses, tilted_poses, wavy_pupil_lens, write_registration
from patterns import PoseDecoding, make_sequence
from patterns.registration import RegistrationWriter
from rigs import RaxelCamera, load_camera, load_screen
from conftest import run_cli as _run

SCREEN = "monitor-27in-4k"
PLANE = load_screen(SCREEN)
LENS = wavy_pupil_lens((160, 120))
POSITIONS = (0.0, 40.0, 80.0, 120.0, 160.0, 200.0)
REPORT_FILES = ("summary.json", "rms.png", "pose_rms.png", "rms_histogram.png", "pinhole_difference.png")



@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("generic")
    write_registration(folder / "free.h5", LENS, PLANE, tilted_poses(PLANE, 6), sigma_px=0.02, seed=1)
    write_registration(folder / "stage.h5", LENS, PLANE, stage_scene_poses(PLANE, POSITIONS), sigma_px=0.02, seed=2)
    return folder


@pytest.fixture(scope="module")
def free_run(files, tmp_path_factory):
    out = tmp_path_factory.mktemp("free-out") / "camera.h5"
    code, text, err = _run(["calib", "generic", str(files / "free.h5"), "--pitch-mm", str(PLANE.pitch_mm),
                            "--cross-validate", "0", "-o", str(out)])  # cross-validation: test_calib_generic_crossval.py
    assert code == 0, err
    return out, text


def test_free_poses_model_report_and_table(free_run):
    out, text = free_run
    cam = load_camera(out)
    assert isinstance(cam, RaxelCamera) and cam.image_size == (160, 120)
    # the variant the data supports is the one written, and said so (issue 20)
    assert cam.valid.mean() > 0.9 and cam.metadata["variant"] == "smooth" and cam.covariance is not None
    report = out.with_name("camera-report")
    for name in REPORT_FILES:
        assert (report / name).is_file(), name
        if name.endswith(".png"):
            assert (report / name).read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in out.parent.iterdir()) == ["camera-report", "camera.h5"]  # no temporaries left
    summary = json.loads((report / "summary.json").read_text())
    assert set(summary["variants"]) == {"per-pixel", "central", "smooth"}
    assert len(summary["pose_depths_mm"]) == 6 and summary["cross_validation"] is None
    per_pixel = summary["variants"]["per-pixel"]
    # 0.02 screen px of noise, exact sigma: the normalised RMS is 1 (README: 1.00 +- 0.05; here 6
    # poses x 18000 pixels, its sampling scatter is < 0.5 %) and the RMS what the sigma predicts
    # (README: within 10 %)
    assert abs(per_pixel["normalized_rms"] - 1) < 0.05
    assert abs(per_pixel["rms_um"] / summary["predicted_rms_um"] - 1) < 0.1
    # the recommendation follows the documented rule on a lens whose answer is known (non-central:
    # the central variant cannot fit it, README 1.2; the smooth field can): the simplest variant
    # within 10 % of the per-pixel normalised RMS, i.e. smooth
    norm = {name: v["normalized_rms"] for name, v in summary["variants"].items()}
    assert norm["central"] > 1.1 * norm["per-pixel"] and norm["smooth"] <= 1.1 * norm["per-pixel"]
    assert summary["recommended"] == "smooth"
    # the best OpenCV pinhole of the written (smooth) field against the same fit to the TRUE lens in
    # that field's frame (the pupil shift and the 0.03 px wave no OpenCV model has): measured 0.054 px
    # over 99.97 % of the field (the 12-coefficient fit started from the 4-coefficient one folded over
    # the smooth field, 3.9 % covered; from the 8-coefficient one it does not). 0.5-2x the truth's: a
    # calibration 3x further from the lens fails, as does a report whose fit is degenerate
    best = summary["best_pinhole"]
    truth_rms = _truth_pinhole_rms(cam, best["depths_mm"])
    assert 0.5 * truth_rms < best["rms_px"] < 2.0 * truth_rms, (best["rms_px"], truth_rms)
    # the printed report: per-pose table, overall against predicted, variants, recommendation, seed
    assert "per-pose RMS (um)" in text
    for k in range(6):
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(f"pose_{k:02d}"))
        assert f"{per_pixel['per_pose_rms_um'][k]:.3f}" in line
    assert "predicted by the decoder's sigma" in text and "normalized RMS" in text
    assert all(f"  {v} " in text for v in ("per-pixel", "central", "smooth"))
    assert f"the data supports: {summary['recommended']} (the simplest variant within 10 % of the per-pixel normalized RMS); written" in text
    assert summary["variant"] == "smooth" and "raxel model (smooth) ->" in text
    assert "OpenCV 12-coefficient pinhole, RMS" in text and "variable projection" in text
    assert best["status"] == "ok" and best["coverage"] > 0.999, {k: best[k] for k in ("status", "coverage", "rms_px", "covering")}
    # the verdict: exact noise, a per-pixel fit - within the noise, but not cross-validated (said so)
    verdict = summary["verdict"]
    assert verdict["status"] == "within the noise" and abs(verdict["normalized_rms_fit"] - 1) < 0.05
    last = text.strip().splitlines()[-1]
    assert last.startswith("verdict: within the noise") and "not cross-validated" in last


def test_verdict_names_the_cause_beyond_the_noise():
    """A variant that cannot follow the lens (central, on the non-central test lens) is beyond the
    noise, and the verdict says that the per-pixel variant fits."""
    from types import SimpleNamespace

    from calib.intrinsic_generic.commands import generic_verdict

    variants = {"per-pixel": SimpleNamespace(normalized_rms=1.01), "central": SimpleNamespace(normalized_rms=3.4)}
    result = SimpleNamespace(variants=variants, info={"model_error": {"excluded": []}})
    v = generic_verdict(result, "central", None)
    assert v["status"] == "beyond the noise" and v["text"].startswith("3.4x beyond the noise")
    assert "central variant cannot follow" in v["cause"]
    assert generic_verdict(result, "per-pixel", None)["status"] == "within the noise"
    cv = SimpleNamespace(normalised_rms=2.5, diff_normalised=1.0, match="bow")
    v = generic_verdict(result, "per-pixel", cv)
    assert v["status"] == "beyond the noise" and "bow" in v["cause"] and v["normalized_rms_held_out"] == 2.5
    assert v["text"].startswith("2.5x beyond the noise") and "held-out poses 2.50 > 1.2 allowed" in v["text"]


@given(fit=st.floats(0.5, 3.0), held=st.floats(0.5, 3.0), halves=st.floats(0.5, 3.0), cross=st.booleans())
def test_generic_verdict_is_the_one_noise_verdict(fit, held, halves, cross):
    """calib generic's verdict is rigs.verdict.noise_verdict's record (the one calib extrinsic and
    validate aruco write: same keys, same "N x beyond the noise" text), with the rule of
    calib.intrinsic_generic.crossval: within the noise exactly when the fit and the held-out poses
    are within NOISE_RMS and the even/odd halves within NOISE_DIFF; N is the worst figure beyond."""
    from types import SimpleNamespace

    from calib.intrinsic_generic.commands import generic_verdict
    from calib.intrinsic_generic.crossval import NOISE_DIFF, NOISE_RMS
    from rigs.verdict import noise_verdict

    result = SimpleNamespace(variants={"per-pixel": SimpleNamespace(normalized_rms=fit)}, info={})
    cv = SimpleNamespace(normalised_rms=held, diff_normalised=halves, match="none") if cross else None
    v = generic_verdict(result, "per-pixel", cv)
    assert set(noise_verdict(1.0, 1.5)) <= set(v) and v["limit"] == NOISE_RMS
    within = fit <= NOISE_RMS and (not cross or (held <= NOISE_RMS and halves <= NOISE_DIFF))
    assert v["status"] == ("within the noise" if within else "beyond the noise")
    figures = [(fit, NOISE_RMS)] + ([(held, NOISE_RMS), (halves, NOISE_DIFF)] if cross else [])
    if within:
        assert v["text"].startswith("within the noise (") and v["cause"] is None
    else:
        worst = max(x for x, lim in figures if x > lim)
        assert v["text"].startswith(f"{worst:.1f}x beyond the noise (") and "likeliest cause: " in v["text"]
        assert v["normalized_rms"] == pytest.approx(worst)
    assert ("not cross-validated" in v["text"]) is (not cross)


def _truth_pinhole_rms(cam, depths_mm) -> float:
    """RMS (px) of the best OpenCV 12-coefficient pinhole of the TRUE lens, fitted as ``calib generic``
    fits it to its model (same depths), with the true rays expressed in ``cam``'s frame."""
    from calib.intrinsic_generic.evaluate import ray_errors
    from calib.pinhole import ApproximationOptions, fit_pinhole
    from rigs.raxel_camera import lines_from_rays

    T = ray_errors(cam, LENS, step_px=4).truth_from_estimated
    o, d = LENS.pixel_to_ray(LENS.pixel_grid())
    o, d = (o - T[:3, 3]) @ T[:3, :3], d @ T[:3, :3]  # estimated_from_truth applied to the true rays
    w, h = LENS.image_size
    truth = RaxelCamera(lines_from_rays(o, d).reshape(h, w, 4), np.ones((h, w), bool))
    fit = fit_pinhole(truth, ApproximationOptions(model="opencv12", depths_mm=tuple(depths_mm), fit_centre=len(depths_mm) > 1))
    return fit.rms_px


def test_convert_and_info_on_the_model(free_run, tmp_path):
    out, _ = free_run
    yml = tmp_path / "cam.yml"
    code, text, err = _run(["convert", str(out), str(yml), "--model", "opencv12", "--depth-mm", "250", "--depth-mm", "400",
                            "--error-map", str(tmp_path / "err.png")])
    assert code == 0, err
    assert "RaxelCamera -> opencv12" in text and yml.is_file() and (tmp_path / "err.png").is_file()
    assert load_camera(out).image_size == load_camera_yml(yml).image_size
    code, text, err = _run(["info", str(out)])
    assert code == 0, err
    assert "RaxelCamera 160x120 px" in text and "rays: " in text and "non-central" in text
    assert "covariance: per-ray" in text and "free.h5" in text and "focal length about" in text
    code, text, err = _run(["info", "--json", str(out)])
    assert code == 0, err
    info = json.loads(text)
    assert info["format"] == "raxel.camera.raxel" and info["image_size"] == [160, 120]
    assert info["metadata"]["registration"].endswith("free.h5")


def load_camera_yml(path):
    from calib.pinhole import load_pinhole

    return load_pinhole(path)


def test_stage_central_variant_with_screen(files, tmp_path):
    out = tmp_path / "stage.h5"
    code, text, err = _run(["calib", "generic", str(files / "stage.h5"), "--screen", SCREEN, "--stage-positions-mm",
                            ",".join(f"{p:g}" for p in POSITIONS), "--central", "--no-compare", "--cross-validate", "0", "-o", str(out),
                            "--plots", str(tmp_path / "plots")])
    assert code == 0, err
    cam = load_camera(out)
    assert isinstance(cam, RaxelCamera) and cam.metadata["variant"] == "central"
    assert cam.metadata["stage_positions_mm"] == list(POSITIONS)
    assert all((tmp_path / "plots" / n).is_file() for n in REPORT_FILES)
    summary = json.loads((tmp_path / "plots" / "summary.json").read_text())
    assert set(summary["variants"]) == {"per-pixel", "central"} and summary["variant"] == "central"
    assert "linear stage" in text and "<- written" in text
    depths = summary["pose_depths_mm"]
    assert np.allclose(np.diff(depths), 40.0, rtol=0.05)  # the screen moves away by the stage steps



def _write(path, arrays):
    """A registration file of poses given as (screen_xy, sigma, valid)."""
    with RegistrationWriter(path, make_sequence(PLANE.resolution)) as out:
        for k, (xy, sigma, valid) in enumerate(arrays):
            z = np.zeros(valid.shape, np.float32)
            out.add(f"pose_{k:02d}", PoseDecoding(xy, sigma, valid, z + 1, np.ones(xy.shape, np.float32), z))


@pytest.fixture(scope="module")
def bad_files(files, tmp_path_factory):
    folder = tmp_path_factory.mktemp("bad")
    rng = np.random.default_rng(3)
    poses = tilted_poses(PLANE, 4)
    small = wavy_pupil_lens((40, 30))
    arrays = [registration_arrays(small, PLANE, T, 0.02, rng) for T in poses]
    (folder / "text.h5").write_text("not a registration\n")
    _write(folder / "two-poses.h5", arrays[:2])
    _write(folder / "no-valid.h5", [(xy, s, np.zeros_like(v)) for xy, s, v in arrays])
    other = registration_arrays(wavy_pupil_lens((48, 36)), PLANE, poses[3], 0.02, rng)
    _write(folder / "sizes.h5", arrays[:3] + [other])
    write_registration(folder / "parallel.h5", small, PLANE, stage_scene_poses(PLANE, POSITIONS), seed=4)
    (folder / "fhd.toml").write_text('format = "raxel.screens"\nversion = 1\n[screens.fhd]\n'
                                     'resolution = [1920, 1080]\npitch_mm = 0.311\n')  # the registration: 4K
    free_model = folder / "model.h5"  # an HDF5 file of another kind: a camera model
    arr = np.zeros((30, 40, 4))
    arr[..., 2:] = 0.01
    RaxelCamera(arr, np.ones((30, 40), bool)).save(free_model)
    return folder


PITCH = ["--pitch-mm", str(PLANE.pitch_mm)]
BAD = {
    "missing pitch": ("stage.h5", [], "pitch"),
    "not a registration (text)": ("text.h5", PITCH, "not a readable HDF5 file"),
    "not a registration (camera model)": ("model.h5", PITCH, "expected 'raxel.registration'"),
    "missing file": ("absent.h5", PITCH, "no such registration file"),
    "no valid pixels": ("no-valid.h5", PITCH, "no pixel is valid"),
    "different image sizes": ("sizes.h5", PITCH, "different image sizes"),
    "fewer than 3 poses": ("two-poses.h5", PITCH, "at least 3"),
    "parallel poses without stage": ("parallel.h5", PITCH, "parallel"),
    "stage positions vs pose count": ("stage.h5", PITCH + ["--stage-positions-mm", "0,40,80,120,160"], "5 stage positions for 6 poses"),
    "unparseable stage positions": ("stage.h5", PITCH + ["--stage-positions-mm", "0,40,x,120"], "--stage-positions-mm"),
    "equal stage positions": ("stage.h5", PITCH + ["--stage-positions-mm", "5,5,5,5,5,5"], "all equal"),
    "bad stage axis": ("stage.h5", PITCH + ["--stage-positions-mm", ",".join(map(str, POSITIONS)), "--stage-axis", "0,1"], "--stage-axis"),
    "stage axis without positions": ("free.h5", PITCH + ["--stage-axis", "0,0,1"], "--stage-axis needs"),
    "negative pitch": ("free.h5", ["--pitch-mm", "-0.1"], "positive"),
    "zero bias ratio": ("free.h5", PITCH + ["--max-bias-ratio", "0"], "--max-bias-ratio 0: must be positive"),
    "unknown screen": ("free.h5", ["--screen", "nope"], "unknown screen"),
    "screen of another resolution": ("free.h5", ["--screen", "@bad/fhd.toml"], "1920x1080 screen, but the registration was decoded from a 3840x2160"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_one_line_exit_2_and_writes_nothing(case, files, bad_files, tmp_path):
    name, extra, expected = BAD[case]
    source = (files if (files / name).exists() or name == "absent.h5" else bad_files) / name
    extra = [str(bad_files / e[len("@bad/"):]) if e.startswith("@bad/") else e for e in extra]
    out = tmp_path / "out" / "camera.h5"
    code, text, err = _run(["calib", "generic", str(source), *extra, "-o", str(out)])
    assert code == 2, (case, text, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("raxel: error: "), err
    assert expected in lines[0], lines[0]
    assert str(source) in lines[0], lines[0]
    assert not (tmp_path / "out").exists()  # neither the model nor its report, nor a temporary


def test_unwritable_outputs_are_refused_before_the_work(files, tmp_path):
    (tmp_path / "afile").write_text("not a folder")
    code, text, err = _run(["calib", "generic", str(files / "free.h5"), "--pitch-mm", str(PLANE.pitch_mm),
                            "-o", str(tmp_path / "m.h5"), "--plots", str(tmp_path / "afile" / "report")])
    assert code == 2 and f"--plots {tmp_path / 'afile' / 'report'}: {tmp_path / 'afile'} is a file, not a folder" in err
    assert not (tmp_path / "m.h5").exists() and "RMS" not in text
    code, _, err = _run(["calib", "generic", str(files / "free.h5"), "--pitch-mm", str(PLANE.pitch_mm),
                         "-o", str(tmp_path / "afile" / "m.h5")])
    assert code == 2 and "-o " in err and "is a file, not a folder" in err
