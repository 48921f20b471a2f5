"""Eye-in-hand (calib/extrinsic_icp/hand_eye.py): truth recovery on projected corners with known
noise, two cameras on one flange, the leave-one-out comparison with OpenCV's solvers (simulated
and on the real UR5e set), and the command on the real set's own files."""

import json

import numpy as np
import pytest

import cli
from calib.extrinsic_icp.hand_eye import (HAND_EYE_METHODS, calibrate_eye_in_hand, leave_one_out, opencv_hand_eye,
                                          predict_view, view_poses)
from calib.extrinsic_icp.hand_eye_synthetic import hand_eye_cell, observe
from calib.extrinsic_icp.synthetic import perturb_poses, pose_errors
from conftest import shared_data
from rigs import PinholeCamera, Rig, RigCamera, invert, load_rig, parse_target, save_rig

UR5E_BOARD = "charuco:7x5:25.62mm:20.56mm:generated-17-5x5-seed42"
UPSTREAM_K = [[922.41770926, 0, 619.18681009], [0, 922.41770926, 356.45980936], [0, 0, 1]]
UPSTREAM_DIST = [0.803864759, 29.0457877, 1.47496025e-03, -7.24355893e-04, 100.284872, 0.826320117, 27.6013510,
                 102.548027]


@pytest.fixture(autouse=True)
def quiet(monkeypatch):
    monkeypatch.setenv("RAXEL_PROGRESS", "0")


def test_noise_free_corners_and_poses_give_the_truth_by_every_solver():
    cell = hand_eye_cell(8, seed=3)
    obs = observe(cell, 1e-9, rng=0)
    res = calibrate_eye_in_hand(cell.rig, cell.target, cell.poses, obs)
    assert pose_errors(cell.ee_from_camera("cam"), res.ee_from_camera["cam"])[0] < 1e-4
    assert pose_errors(cell.base_from_target, res.base_from_target)[1] < 1e-5
    assert res.rms_px["cam"] < 1e-5
    assert set(res.seeds["cam"]) == set(HAND_EYE_METHODS)
    for seed in res.seeds["cam"].values():  # OpenCV's closed forms are exact on exact data too
        assert pose_errors(cell.ee_from_camera("cam"), seed.ee_from_camera)[0] < 1e-3, seed.method


def test_pixel_noise_only_raxel_is_far_closer_to_the_truth_than_opencv():
    # 0.1 px on 24 corners x 12 views: the joint fit uses every corner where OpenCV's closed forms
    # use one PnP pose per view; measured 0.02 mm / 0.003 deg against OpenCV's best 0.2 mm
    cell = hand_eye_cell(12, seed=0)
    obs = observe(cell, 0.1, rng=1)
    res = calibrate_eye_in_hand(cell.rig, cell.target, cell.poses, obs)
    dt, dr = pose_errors(cell.ee_from_camera("cam"), res.ee_from_camera["cam"])
    best = min(pose_errors(cell.ee_from_camera("cam"), s.ee_from_camera)[0] for s in res.seeds["cam"].values())
    assert dt < 0.06 and dr < 0.01
    assert dt < best / 3
    # in-sample reprojection RMS: sqrt(2) x 0.1 px less the 12 fitted parameters' share
    assert 0.12 < res.rms_px["cam"] < 0.15


@pytest.mark.slow
def test_two_cameras_on_one_flange_share_the_target():
    cell = hand_eye_cell(10, seed=2, baseline_mm=50.0)
    obs = observe(cell, 0.05, rng=4)
    res = calibrate_eye_in_hand(cell.rig, cell.target, cell.poses, obs)
    for name in ("cam", "right"):
        dt, dr = pose_errors(cell.ee_from_camera(name), res.ee_from_camera[name])
        assert dt < 0.05 and dr < 0.01, name
    stereo = invert(res.ee_from_camera["cam"]) @ res.ee_from_camera["right"]
    assert abs(np.linalg.norm(stereo[:3, 3]) - 50.0) < 0.03
    rig = res.rig(cell.rig)
    assert np.allclose(rig.rig_from_camera("right"), res.ee_from_camera["right"])


def test_opencv_seed_and_prediction_of_one_view_agree_with_the_truth():
    cell = hand_eye_cell(6, seed=5)
    obs = observe(cell, 1e-9, rng=0)
    model = cell.rig["cam"].model
    vp = view_poses(model, cell.target, obs["cam"])
    X, W = opencv_hand_eye(cell.poses.base_from_ee, np.array([vp[i] for i in cell.poses.indices]), "park")
    px, mm = predict_view(model, X, W, cell.poses.pose(2), cell.target.features()[1], obs["cam"][2].uv)
    assert px.max() < 1e-4 and mm.max() < 1e-4
    with pytest.raises(ValueError, match="hand-eye method must be one of"):
        opencv_hand_eye(cell.poses.base_from_ee, np.array([vp[i] for i in cell.poses.indices]), "zhang")


def test_robot_pose_corrections_bring_the_hand_eye_closer_and_name_a_bad_pose():
    # robot 0.05 mm / 0.01 deg per axis, pose 4 off by 1 mm more: trusting the robot puts the
    # pose errors into the camera; with the prior it is closer, and pose 4 is named (bad poses by
    # the eye-to-hand rule, the correction's 6-dof length beyond the 3-sigma quantile 4.57: a
    # 0.6 mm shift reaches 4.1 here, flagged only by the per-axis rule of the former eye-in-hand solver)
    cell = hand_eye_cell(12, seed=0)
    rng = np.random.default_rng(1)
    obs = observe(cell, 0.1, rng)
    noisy = perturb_poses(cell.poses, rng, translation_mm=0.05, rotation_rad=np.deg2rad(0.01))
    B = noisy.base_from_ee.copy()
    B[4, :3, 3] += [1.0, 0.0, 0.0]
    noisy = type(noisy)(noisy.indices, B, noisy.ee_from_target)
    plain = calibrate_eye_in_hand(cell.rig, cell.target, noisy, obs)
    fixed = calibrate_eye_in_hand(cell.rig, cell.target, noisy, obs, robot_sigma=(0.05, 0.01))
    e_plain = pose_errors(cell.ee_from_camera("cam"), plain.ee_from_camera["cam"])
    e_fixed = pose_errors(cell.ee_from_camera("cam"), fixed.ee_from_camera["cam"])
    assert e_fixed[1] < 0.7 * e_plain[1] and e_fixed[0] < e_plain[0]
    assert fixed.bad_poses == (4,)
    # a flange shift at 450 mm looks like a flange turn: the prior takes the cheaper mix of both
    assert max(fixed.pose_corrections, key=lambda i: fixed.pose_corrections[i][1]) == 4
    assert plain.pose_corrections == {} and plain.bad_poses == ()


@pytest.mark.slow
def test_leave_one_out_with_robot_noise_beats_opencv_and_nears_the_noise_floor():
    # 0.1 px corners, robot 0.05 mm / 0.01 deg per axis: the held-out views' corners cannot be
    # predicted better than the truth predicts them through the noisy poses (the floor)
    cell = hand_eye_cell(10, seed=0)
    rng = np.random.default_rng(1)
    obs = observe(cell, 0.1, rng)
    noisy = perturb_poses(cell.poses, rng, translation_mm=0.05, rotation_rad=np.deg2rad(0.01))
    loo = leave_one_out(cell.rig, cell.target, noisy, obs, robot_sigma=(0.05, 0.01))
    ids, X = cell.target.features()
    floor = np.sqrt(np.mean(np.concatenate([
        predict_view(cell.rig["cam"].model, cell.ee_from_camera("cam"), cell.base_from_target, noisy.pose(i), X,
                     obs["cam"][i].uv)[0] for i in noisy.indices]) ** 2))
    ratio_px, ratio_mm = loo.ratio("cam")
    assert ratio_px < 0.95 and ratio_mm < 1.0
    assert loo.rms_px["raxel"]["cam"] < 1.4 * floor  # measured 1.28x at 10 views (1.13x at 12, the bench)


def _real_rig():
    return Rig({"realsense": RigCamera("realsense", PinholeCamera((1280, 720), UPSTREAM_K, UPSTREAM_DIST))})


@pytest.mark.slow
def test_real_ur5e_set_through_the_command_as_exported(tmp_path, capsys):
    folder = shared_data("ur5e-eye-in-hand")
    save_rig(_real_rig(), tmp_path / "rig.toml")
    out = tmp_path / "hand_eye.toml"
    code = cli.main(["calib", "extrinsic", "--eye-in-hand", str(folder / "images"), "--rig", str(tmp_path / "rig.toml"),
                     "--target", UR5E_BOARD, "--robot-poses", str(folder / "images_transformation_info.txt"),
                     "-o", str(out)])
    assert code == 0
    summary = json.loads((tmp_path / "hand_eye-report" / "summary.json").read_text())
    loo = summary["leave_one_out"]
    assert loo["folds"] == 41
    # the robot's own poses limit this set: every solver predicts held-out views to ~7 px / ~3 mm
    # (per-view PnP fits to 0.1-0.4 px); raxel is at least as good as OpenCV's best within 3 %
    assert loo["ratio_to_best_opencv"]["realsense"]["px"] < 1.03
    assert loo["rms_px"]["raxel"]["realsense"] < 8.0
    cam = summary["cameras"]["realsense"]
    assert cam["views"] >= 40 and cam["rms_px"] < 7.0
    rig = load_rig(out)
    t = rig.rig_from_camera("realsense")[:3, 3]
    assert 60 < np.linalg.norm(t) < 110  # the D415 sits ~85 mm off the flange centre
    text = capsys.readouterr().out
    assert "leave-one-pose-out" in text
    assert text.strip().splitlines()[-1] == f"verdict: {summary['verdict']['text']}"


def test_eye_in_hand_refuses_mount_options(tmp_path):
    code = cli.main(["calib", "extrinsic", "--eye-in-hand", str(tmp_path), "--rig", "r.toml", "--target", UR5E_BOARD,
                     "--robot-poses", "p.txt", "--estimate-mount", "-o", str(tmp_path / "o.toml")])
    assert code == 2


def test_one_camera_reads_suffixed_images_directly_in_the_capture_folder(tmp_path):
    from calib.extrinsic_icp.detect import capture_paths

    for i in (0, 1, 12):
        (tmp_path / f"{i}_Color.png").write_bytes(b"")
    paths = capture_paths(tmp_path, ["realsense"], indices=[0, 1, 12])
    assert sorted(paths["realsense"]) == [0, 1, 12] and paths["realsense"][12].name == "12_Color.png"
    (tmp_path / "12_Depth.png").write_bytes(b"")
    with pytest.raises(ValueError, match="two images for one pose index"):
        capture_paths(tmp_path, ["realsense"])
    with pytest.raises(ValueError, match="no folder"):  # two cameras need their folders
        capture_paths(tmp_path, ["left", "right"])
