"""``raxel simulate`` in every mode, end to end through the command that consumes it: monitor poses
(stage or free) -> decode -> calib generic, a robot-held target -> calib extrinsic (with robot
noise: the robot checks), validation shots -> validate aruco; what each prints, its time and size
estimate, Ctrl-C leaving nothing behind, paths printed without ``//``.

The truths compared with are the scene's own (the true camera poses, models and target poses that
were rendered); the tolerances come from the noise each consumer reports (its residuals or its
predicted sigma), so that a 3x regression fails.
"""

import json
import os
import re
import signal
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import cli
from calib.extrinsic_icp.simulate_command import read_cell_truth
from calib.extrinsic_icp.synthetic import pose_errors
from rigs import load_rig, load_screen, make_transform, rotvec_to_matrix
from rigs.capture import read_truth
from rigs.simulate import stage_poses
from rigs.simulate_runs import cost_lines, estimate_cost, parse_pose_spec, stage_geometry
from conftest import ROOT

SCREEN = "monitor-27in-fhd"


@pytest.fixture(autouse=True)
def quiet(monkeypatch):
    monkeypatch.setenv("RAXEL_PROGRESS", "0")


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """A short phase sequence for the FHD monitor (periods 1, 8, 64; 4 shifts: 24 frames)."""
    folder = tmp_path_factory.mktemp("frames") / "frames"
    assert cli.main(["patterns", "generate", "--screen", "1920x1080", "--periods", "1,8,64", "--shifts", "4",
                     "-o", str(folder)]) == 0
    return folder


# ----------------------------------------------------------------------------------------------
# the pieces, against closed forms


@settings(max_examples=60, deadline=None)
@given(kind=st.sampled_from(["stage", "free"]), n=st.integers(1, 1000), case=st.sampled_from(["lower", "upper"]))
def test_pose_spec_is_a_kind_and_a_count(kind, n, case):
    text = f"{kind}:{n}"
    assert parse_pose_spec(text.upper() if case == "upper" else text) == (kind, n)
    assert parse_pose_spec(str(n)) == ("stage", n)
    assert parse_pose_spec(kind) == (kind, 10)


@pytest.mark.parametrize("text, match", [("0", "between 1 and 1000, got 0"), ("free:0", "between 1 and 1000"),
                                         ("tilted", "expected a count N"), ("free:x", "whole number"),
                                         ("1e3", "whole number"), ("", "expected a count N")])
def test_pose_spec_refusals_name_the_option(text, match):
    with pytest.raises(ValueError, match=match) as err:
        parse_pose_spec(text)
    assert str(err.value).startswith("--poses")


def test_stage_geometry_is_the_rail_in_the_screen_frame():
    """Positions and axis against the closed form of a rail (0.01, -0.02, 1) per mm of depth."""
    screen = load_screen(SCREEN)
    d = np.array([220.0, 250.0, 300.0, 420.0])
    poses = stage_poses(screen, d, tilt_deg=(2.0, -3.0, 1.0), rail_direction=(0.01, -0.02, 1.0))
    positions, axis = stage_geometry(poses)
    rail = np.array([0.01, -0.02, 1.0])
    np.testing.assert_allclose(positions, (d - d[0]) * np.linalg.norm(rail), atol=1e-9)
    R = rotvec_to_matrix(np.radians([2.0, -3.0, 1.0]))
    np.testing.assert_allclose(axis, R.T @ rail / np.linalg.norm(rail), atol=1e-12)


def test_full_resolution_estimate_warns():
    """The demo-sized monitor session at full resolution (3 Pi HQ cameras, 10 poses x 98 frames)
    is announced as large: at the measured 1.8 bytes per pixel, 3 x 980 images of 12.3 Mpx are 65 GB."""
    jobs = [(980, (4056, 3040), 10)] * 3
    seconds, size = 0.0, 0.0
    for n, wh, views in jobs:
        t, b = estimate_cost(n, wh, n_views=views, texture_px=3840 * 2160)
        seconds, size = seconds + t, size + b
    assert 60e9 < size < 70e9 and 3600 < seconds < 4 * 3600
    lines = cost_lines(jobs, texture_px=3840 * 2160)
    assert lines[0].startswith("2940 images of 4056x3040 px: about") and "GB on disk" in lines[0]
    assert lines[1].startswith("warning: a large run") and "--scale 0.125" in lines[1]
    assert len(cost_lines([(24, (254, 190), 1)])) == 1  # a small run: no warning


# ----------------------------------------------------------------------------------------------
# monitor poses


def test_stage_mode_prints_the_stage_and_estimates_its_size(frames, tmp_path, capsys):
    out = tmp_path / "cap"
    assert cli.main(["simulate", "--frames", str(frames), "--screen", SCREEN, "--camera", "cam0", "--poses", "3",
                     "--scale", "0.0625", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    truth = read_truth(out / "cam0" / "truth.h5")
    positions, axis = stage_geometry([truth[p]["camera_from_screen"] for p in sorted(truth)])
    assert "linear stage: 3 positions, 220.0-420.0 mm from the camera" in text
    # the options calib generic takes, as the truth has them
    m = re.search(r"--stage-positions-mm (\S+) --stage-axis (\S+)", text)
    np.testing.assert_allclose([float(v) for v in m.group(1).split(",")], positions, atol=1e-4)
    np.testing.assert_allclose([float(v) for v in m.group(2).split(",")], axis, atol=1e-6)
    import h5py

    with h5py.File(out / "cam0" / "truth.h5") as h5:
        assert h5.attrs["poses"] == "stage"
        np.testing.assert_allclose(h5.attrs["stage_positions_mm"], positions)
    assert "sensor: 12-bit, Poisson shot noise" in text
    # the size estimate against what was written (12-bit noisy PNGs): within 30 %
    est = float(re.search(r"72 images of 254x190 px: about \d+ s and (\d+) MB", text).group(1)) * 1e6
    written = sum(p.stat().st_size for p in (out / "cam0").rglob("*.png"))
    assert 0.7 < written / est < 1.3, (written, est)


def test_free_mode_writes_tilted_poses_with_their_truth(frames, tmp_path, capsys):
    out = tmp_path / "cap"
    assert cli.main(["simulate", "--frames", str(frames), "--screen", SCREEN, "--camera", "cam1", "--poses", "free:3",
                     "--max-tilt", "25", "--scale", "0.03125", "--no-noise", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "free poses: 3 tilted monitor poses, distance 220.0-420.0 mm" in text and "no noise" in text
    truth = read_truth(out / "cam1" / "truth.h5")
    assert sorted(truth) == ["pose_00", "pose_01", "pose_02"]
    screen = load_screen(SCREEN)
    centre = np.array([*screen.centre_mm, 0.0, 1.0])
    for k, name in enumerate(sorted(truth)):
        T = truth[name]["camera_from_screen"]
        z = (T @ centre)[2]
        tilt = np.degrees(np.arccos(T[2, 2]))        # the screen normal against the optical axis
        assert 12.5 - 1e-9 <= tilt <= 25.0 + 1e-9     # tilted_poses: 0.5-1 x the largest tilt
        assert f"pose_{k:02d}: {z:7.1f} mm, tilt {tilt:5.1f} deg" in text
        assert np.isfinite(truth[name]["screen_xy"][..., 0]).mean() > 0.5
    assert sorted(p.name for p in (out / "cam1" / "pose_00").iterdir()) == sorted(p.name for p in frames.glob("*.png"))


@pytest.mark.slow  # decode + calib generic of 5 poses at 1/16 scale: ~80 s of CPU
def test_free_poses_decode_and_calibrate_to_the_true_rays(frames, tmp_path, capsys):
    """simulate --poses free -> decode -> calib generic (no stage): the rays within 2x the RMS the
    decoder's sigma predicts of the true camera's (the whole-chain test measured 1.2x)."""
    from calib.intrinsic_generic import ray_errors
    from rigs import load_camera

    out = tmp_path / "cap"
    assert cli.main(["simulate", "--frames", str(frames), "--screen", SCREEN, "--camera", "cam0", "--poses", "free:5",
                     "--scale", "0.0625", "-o", str(out)]) == 0
    assert cli.main(["decode", str(out / "cam0"), "--sequence", str(frames / "sequence.json"),
                     "-o", str(tmp_path / "reg.h5")]) == 0
    assert cli.main(["calib", "generic", str(tmp_path / "reg.h5"), "--screen", SCREEN, "--no-compare",
                     "--cross-validate", "0", "-o", str(tmp_path / "cam0.h5")]) == 0
    assert "free (tilted) poses" in capsys.readouterr().out
    summary = json.loads((tmp_path / "cam0-report" / "summary.json").read_text())
    s = ray_errors(load_camera(tmp_path / "cam0.h5"), load_camera(out / "cam0" / "camera.json"), step_px=2).summary()
    assert s["median_um"] < 2.0 * summary["predicted_rms_um"], (s, summary["predicted_rms_um"])


# ----------------------------------------------------------------------------------------------
# robot-held target -> calib extrinsic


@pytest.fixture(scope="module")
def target_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("simtarget")
    out = root / "cell"
    assert cli.main(["simulate", "target", "--scale", "0.125", "--robot-poses", "8", "--supersample", "1",
                     "--seed", "1", "-o", str(out)]) == 0
    return out


@pytest.mark.slow  # calib extrinsic of 3 cameras x 8 poses: ~40 s of CPU (jax compilation, 8-fold cross-validation)
def test_target_scene_is_what_calib_extrinsic_reads(target_scene, tmp_path, capsys):
    out = target_scene
    truth = read_cell_truth(out / "truth.json")
    poses = json.loads((out / "poses.json").read_text())
    assert poses["format"] == "raxel.robot-poses" and len(poses["poses"]) == 8
    for p in poses["poses"]:  # no robot noise: the reported poses are the true ones
        np.testing.assert_allclose(p["base_from_ee"], truth["base_from_ee"][p["index"]], atol=1e-9)
    rig = load_rig(out / "rig.toml")
    assert rig.names == ["cam0", "cam1", "cam2"] and rig["cam0"].model.image_size == (507, 380)
    assert sorted(p.name for p in (out / "cam2").iterdir()) == [f"{i:04d}.png" for i in range(8)]
    cal = tmp_path / "cal.toml"
    assert cli.main(["calib", "extrinsic", str(out), "--rig", str(out / "rig.toml"), "--target", str(out / "target.toml"),
                     "--robot-poses", str(out / "poses.json"), "-o", str(cal)]) == 0
    summary = json.loads((tmp_path / "cal-report" / "summary.json").read_text())
    calibrated = load_rig(cal)
    for name in rig.names:
        dt, dr = pose_errors(truth["rig_from_camera"][name], calibrated.rig_from_camera(name))
        rmse = summary["cameras"][name]["rmse_mm"]
        print(f"{name}: position error {dt:.4f} mm, rotation error {dr:.5f} deg, corner RMSE {rmse:.4f} mm")
        # 1/8 scale, 30 px markers, 8 poses, 1 ray per pixel: the position within 5x the corners' RMSE
        # on the target (measured 0.1-1.0x: 0.006-0.117 mm against 0.06-0.12 mm) and the rotation
        # within 0.03 deg (measured 0.0007-0.012 deg)
        assert dt < 5 * rmse and dr < 0.03, (name, dt, dr, rmse)


def test_robot_noise_is_added_as_asked(tmp_path, capsys):
    """--robot-noise-mm / -deg: the reported poses differ from the truth by Gaussian errors of that
    size per axis (30 poses x 3 axes: the RMS within 30 % of the asked)."""
    out = tmp_path / "cell"
    assert cli.main(["simulate", "target", "--scale", "0.0625", "--robot-poses", "30", "--supersample", "1",
                     "--no-noise", "--robot-noise-mm", "2", "--robot-noise-deg", "0.5", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "robot noise in poses.json: 2 mm and 0.5 deg per axis" in text
    assert "--robot-sigma-mm 2 --robot-sigma-deg 0.5" in text   # the next command, with matching sigmas
    truth = read_cell_truth(out / "truth.json")
    assert truth["robot_noise_mm"] == 2 and truth["robot_noise_deg"] == 0.5
    dt, dr = [], []
    for p in json.loads((out / "poses.json").read_text())["poses"]:
        T, R = np.asarray(p["base_from_ee"]), truth["base_from_ee"][p["index"]]
        dt.append(T[:3, 3] - R[:3, 3])
        c = np.clip((np.trace(R[:3, :3].T @ T[:3, :3]) - 1) / 2, -1, 1)
        dr.append(np.degrees(np.arccos(c)))
    assert 0.7 < np.sqrt(np.mean(np.square(dt))) / 2.0 < 1.3
    assert 0.7 < np.sqrt(np.mean(np.square(dr)) / 3) / 0.5 < 1.3   # |rotation| = 3 axes of 0.5 deg


@pytest.mark.slow  # two calib extrinsic runs (~40 s of CPU each)
def test_robot_checks_react_to_robot_noise(tmp_path, capsys):
    """Robot noise of 3 mm / 0.5 deg against the default accuracy (0.5 mm, 0.1 deg): refused, naming
    the poses file; with the accuracy given as simulated: accepted."""
    out = tmp_path / "cell"
    assert cli.main(["simulate", "target", "--scale", "0.125", "--robot-poses", "8", "--supersample", "1", "--seed", "1",
                     "--robot-noise-mm", "3", "--robot-noise-deg", "0.5", "-o", str(out)]) == 0
    capsys.readouterr()
    args = ["calib", "extrinsic", str(out), "--rig", str(out / "rig.toml"), "--target", str(out / "target.toml"),
            "--robot-poses", str(out / "poses.json"), "-o", str(tmp_path / "cal.toml")]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert "poses.json: the robot poses do not fit the images" in err and not (tmp_path / "cal.toml").exists()
    assert cli.main(args + ["--robot-sigma-mm", "3", "--robot-sigma-deg", "0.5"]) == 0
    summary = json.loads((tmp_path / "cal-report" / "summary.json").read_text())
    assert summary["consistent"] and summary["robot_sigma_mm"] == 3


# ----------------------------------------------------------------------------------------------
# validation shots -> validate aruco


def test_validation_shots_validate_within_their_sigma(tmp_path, capsys):
    """Length errors against the point errors measured with the truth: a side's length error is the
    difference of two corners' errors along it, sqrt(2/3) x their 3D RMS (measured 1.1x that)."""
    out = tmp_path / "shots"
    assert cli.main(["simulate", "validation", "--scale", "0.125", "--shots", "2", "--seed", "7", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "shot_01: target centre" in text and "6 images of 507x380 px" in text
    assert json.loads((out / "truth.json").read_text())["format"] == "raxel.validation-truth"
    report = tmp_path / "report"
    assert cli.main(["validate", "aruco", "--rig", str(out / "rig.toml"), "--target", str(out / "target.toml"),
                     str(out), "-o", str(report)]) == 0
    v = json.loads((report / "validation.json").read_text())
    le, pe = v["length_error_mm"], v["point_error_mm"]
    assert v["points"] >= 0.9 * 2 * 48
    assert pe["rms"] < 0.1                                            # 1/8 scale, 32 px markers
    assert le["rmse"] < 2 * np.sqrt(2 / 3) * pe["rms"] + 0.005, (le, pe)
    assert abs(le["mean"]) < 4 * le["std"] / np.sqrt(v["edges"]) + 0.005


# ----------------------------------------------------------------------------------------------
# Ctrl-C, and how outputs print


class _Interrupt:
    """A progress-bar factory whose ``after``-th update raises KeyboardInterrupt (Ctrl-C there)."""

    def __init__(self, after):
        self.after, self.count = after, 0

    def __call__(self, *args, **kwargs):
        return self

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def update(self, n=1):
        self.count += n
        if self.count >= self.after:
            raise KeyboardInterrupt


@pytest.mark.parametrize("mode", ["stage", "target", "validation"])
def test_ctrl_c_leaves_no_output(mode, frames, tmp_path, monkeypatch, capsys):
    out = tmp_path / "new" / "sim"
    args = {"stage": ["simulate", "--frames", str(frames), "--screen", SCREEN, "--camera", "cam0", "--camera", "cam1",
                      "--poses", "2", "--scale", "0.03125"],
            "target": ["simulate", "target", "--scale", "0.0625", "--robot-poses", "3", "--supersample", "1"],
            "validation": ["simulate", "validation", "--scale", "0.0625", "--shots", "2", "--supersample", "1"]}[mode]
    # interrupted in the second camera (the first camera's folder is complete by then)
    after = {"stage": 2 * 24 + 3, "target": 4, "validation": 3}[mode]
    monkeypatch.setattr(cli.CommandLine, "progress", staticmethod(_Interrupt(after)))
    assert cli.main(args + ["-o", str(out)]) == 130
    assert not (tmp_path / "new").exists()                  # nor the parent the run created
    # an existing output folder keeps what was there, and only that
    out.mkdir(parents=True)
    (out / "notes.txt").write_text("mine")
    monkeypatch.setattr(cli.CommandLine, "progress", staticmethod(_Interrupt(after)))
    assert cli.main(args + ["-o", str(out), "--overwrite"]) == 130
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert not [p for p in tmp_path.rglob("*") if ".part" in p.name]


def test_sigint_to_a_running_simulation_leaves_nothing(tmp_path):
    """Ctrl-C (SIGINT) in a subprocess rendering robot-held target captures: exit 130, no folder."""
    out = tmp_path / "cell"
    env = dict(os.environ, RAXEL_PROGRESS="0")
    proc = subprocess.Popen([sys.executable, "-m", "cli", "simulate", "target", "--scale", "0.125", "--robot-poses", "60",
                             "-o", str(out)], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        import time

        from process_wait import wait_for

        wait_for(lambda: (tmp_path / ".cell.part").is_dir(), proc)
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        stdout, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert "60 robot poses over the bin" in stdout            # what it was simulating, printed before it started
    assert list(tmp_path.iterdir()) == []


def test_output_paths_print_without_double_slashes(frames, tmp_path, capsys):
    base = str(tmp_path) + "//a//"
    runs = [["simulate", "--frames", str(frames) + "//", "--screen", SCREEN, "--camera", "cam0", "--poses", "1",
             "--scale", "0.03125", "-o", base + "stage/"],
            ["simulate", "target", "--scale", "0.0625", "--robot-poses", "3", "--supersample", "1", "-o", base + "cell//"],
            ["simulate", "validation", "--scale", "0.0625", "--shots", "1", "--supersample", "1", "-o", base + "val/"]]
    for argv in runs:
        assert cli.main(argv) == 0
        text = capsys.readouterr().out
        assert "//" not in text, text
        assert str(tmp_path / "a") in text


@pytest.mark.parametrize("argv, match", [
    (["simulate", "target", "--robot-poses", "2"], "--robot-poses must be a count between 3 and 500"),
    (["simulate", "target", "--robot-noise-mm", "nan"], "--robot-noise-mm must be between 0 and 50"),
    (["simulate", "target", "--robot-noise-deg", "-1"], "--robot-noise-deg must be between 0 and 10"),
    (["simulate", "target", "--scale", "0"], "--scale must be a resolution factor"),
    (["simulate", "target", "--supersample", "9"], "--supersample must be between 1 and 4"),
    (["simulate", "validation", "--shots", "0"], "--shots must be a count between 1 and 500"),
    (["simulate", "validation", "--dpi", "1e9"], "--dpi must be a print resolution"),
    (["simulate", "--poses", "free:x"], "--frames and -o/--output are required"),
])
def test_bad_options_are_one_line_before_anything_is_written(argv, match, tmp_path, capsys):
    assert cli.main(argv + ["-o", str(tmp_path / "x" / "out")] if "--poses" not in argv else argv) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and err.count("\n") == 0
    assert not (tmp_path / "x").exists()


def test_a_rig_that_cannot_see_the_bin_is_refused(tmp_path, capsys):
    """Cameras looking away from the bin: no robot pose shows them the target - one line, no loop."""
    (tmp_path / "cam.json").write_text(json.dumps({"format": "raxel.camera.pinhole", "version": 1, "image_size": [64, 48],
                                                   "K": [[60, 0, 31.5], [0, 60, 23.5], [0, 0, 1]], "dist": []}))
    up = make_transform(np.eye(3), [0.0, 0.0, 500.0])   # z up: looking away from the bin below
    rows = ",\n  ".join("[" + ", ".join(f"{v:g}" for v in r) + "]" for r in up)
    (tmp_path / "rig.toml").write_text(f'format = "raxel.rig"\nversion = 1\n[cameras.a]\nmodel = "cam.json"\n'
                                       f"rig_from_camera = [\n  {rows},\n]\n")
    assert cli.main(["simulate", "target", "--rig", str(tmp_path / "rig.toml"), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "of 14 robot poses over the bin show the whole 190 x 140 mm target to every camera (a)" in err
    assert not (tmp_path / "out").exists()


def test_help_says_poses_is_a_count_and_names_the_scenes(capsys):
    with pytest.raises(SystemExit):
        cli.main(["simulate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "N (a count, 1-1000; default 10) positions of a linear stage" in text and "'free' or 'free:N'" in text
    assert "target robot-held target captures" in text and "validation validation shots" in text


def test_a_large_run_warns_before_it_starts(frames, tmp_path, monkeypatch, capsys):
    """The warning is printed before the first image (interrupted there: nothing was written)."""
    import rigs.simulate_runs

    monkeypatch.setattr(rigs.simulate_runs, "LARGE_SECONDS", 0.0)
    monkeypatch.setattr(cli.CommandLine, "progress", staticmethod(_Interrupt(1)))
    out = tmp_path / "sim"
    assert cli.main(["simulate", "--frames", str(frames), "--screen", SCREEN, "--camera", "cam0", "--poses", "1",
                     "--scale", "0.03125", "-o", str(out)]) == 130
    text = capsys.readouterr().out
    assert "24 images of 127x95 px: about" in text and "warning: a large run" in text
    assert not out.exists()


def test_validate_undoes_a_given_camera_gamma(tmp_path, capsys):
    """Shots encoded with gamma 2.2 after rendering: fitted as they are, the marker sides move
    towards the dark, which the edge growth reports (about -0.15 mm apparent here); with
    ``--response-gamma 2.2`` the sides are fitted in linear light and the growth is the print's (0)."""
    import cv2

    out = tmp_path / "shots"
    assert cli.main(["simulate", "validation", "--scale", "0.125", "--shots", "2", "--seed", "3", "-o", str(out)]) == 0
    for png in out.glob("*/*.png"):
        img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        full = 65535.0 if img.dtype == np.uint16 else 255.0
        cv2.imwrite(str(png), np.round(full * (img / full) ** (1 / 2.2)).astype(img.dtype))
    growth = {}
    for gamma in ("1", "2.2"):
        report = tmp_path / f"report_{gamma}"
        assert cli.main(["validate", "aruco", "--rig", str(out / "rig.toml"), "--target", str(out / "target.toml"),
                         str(out), "-o", str(report), "--response-gamma", gamma]) == 0
        growth[gamma] = json.loads((report / "validation.json").read_text())["edge_growth"]["median_mm"]
    capsys.readouterr()
    assert growth["1"] < -0.05, growth  # the response's pull, read as a print that shrank
    assert abs(growth["2.2"]) < 0.01, growth  # linear light: no growth (the simulated print has none)
