"""calib extrinsic's verdict (calib/extrinsic_icp/verdict.py) in both modes, on simulated cells
with known truth (corners projected through the true models, 0.1 px noise): a clean cell is within
the noise; robot poses with a 1 mm systematic error (the tool centre point 1 mm off along the
flange axis) or a target 1 % larger in its file than the print are beyond it, with the cause."""

from dataclasses import replace

import numpy as np
import pytest

from calib.extrinsic_icp import ExtrinsicOptions, calibrate_extrinsics
from calib.extrinsic_icp.hand_eye import calibrate_eye_in_hand
from calib.extrinsic_icp.hand_eye_synthetic import hand_eye_cell, observe
from calib.extrinsic_icp.synthetic import project_corners, robot_cell
from calib.extrinsic_icp.verdict import VERDICT_LIMIT, diagnose_beyond, extrinsic_verdict
from rigs import make_transform
from rigs.verdict import noise_verdict

SIGMA_MM, SIGMA_DEG = 0.05, 0.01  # the simulated robot is exact: a precise robot's accuracy
OPTIONS = ExtrinsicOptions(robot_sigma_mm=SIGMA_MM, robot_sigma_deg=SIGMA_DEG, cross_validate=False, refine=False)


@pytest.fixture(scope="module")
def cell():
    cell = robot_cell(scale=0.25, n_poses=14, seed=0)
    return cell, project_corners(cell, 0.1, rng=1)


def _verdict(cell, obs, poses, target):
    res = calibrate_extrinsics(cell.rig, target, poses, obs, OPTIONS)
    d = diagnose_beyond(res, cell.rig, target, poses, obs, OPTIONS)
    return res, extrinsic_verdict(res.cameras, SIGMA_MM, SIGMA_DEG, diagnosis=d)


def test_noise_verdict_record():
    v = noise_verdict(1.1, 1.5, chi2=121.0, dof=100, predicted_by="the corner noise")
    assert v["status"] == "within the noise" and v["cause"] is None and "chi-square 121 / 100 dof" in v["text"]
    v = noise_verdict(4.2, 1.5, cause="a scale error")
    assert v["status"] == "beyond the noise" and v["text"].startswith("4.2x beyond the noise")
    assert v["text"].endswith("likeliest cause: a scale error")
    with pytest.raises(ValueError, match="finite"):
        noise_verdict(float("nan"), 1.5)


def test_clean_cell_is_within_the_noise(cell):
    c, obs = cell
    res, v = _verdict(c, obs, c.poses, c.target)
    assert res.consistent and v["status"] == "within the noise", v["text"]
    # chi2 / dof = (RMSE / predicted)^2: pixel noise only, less what the camera pose absorbs (measured 0.76)
    assert 0.5 < v["normalized_rms"] < 1.1 and v["dof"] == 6 * 14 - 6 and v["limit"] == VERDICT_LIMIT
    assert set(v["cameras"]) == set(c.rig.names)


def test_robot_poses_with_a_1mm_systematic_error_are_beyond_the_noise(cell):
    """The TCP 1 mm off: measured 2.7x the noise, below the refusal bound (the rig is written) but
    beyond the verdict's 1.5, and the diagnosis names the mount."""
    c, obs = cell
    poses = replace(c.poses, ee_from_target=make_transform(np.eye(3), [0.0, 0.0, 1.0]) @ c.poses.ee_from_target)
    res, v = _verdict(c, obs, poses, c.target)
    assert v["status"] == "beyond the noise" and v["normalized_rms"] > 2.0, v["text"]
    assert "the mount ee_from_target is wrong" in v["cause"], v["cause"]
    assert f"{v['normalized_rms']:.1f}x beyond the noise" in v["text"]
    if res.consistent:
        assert "so the rig is written" in v["text"]


def test_scaled_target_is_refused_and_named(cell):
    c, obs = cell
    target = replace(c.target, marker_mm=c.target.marker_mm * 1.01, separation_mm=c.target.separation_mm * 1.01)
    res, v = _verdict(c, obs, c.poses, target)
    assert not res.consistent and v["status"] == "beyond the noise" and v["normalized_rms"] > 5, v["text"]
    assert v["cause"].startswith("the target size: the target is 0.990"), v["cause"]


def test_eye_in_hand_verdict():
    """A camera on the flange: clean -> within the noise; every other robot pose 1 mm off along
    the base x axis (a configuration-dependent systematic error) -> beyond it (measured 0.50 and 2.96x)."""
    hc = hand_eye_cell(10, seed=0)
    obs = observe(hc, 0.1, rng=0)
    clean = calibrate_eye_in_hand(hc.rig, hc.target, hc.poses, obs, OPTIONS)
    v = extrinsic_verdict(clean.extrinsics.cameras, SIGMA_MM, SIGMA_DEG)
    assert v["status"] == "within the noise" and v["normalized_rms"] < 1.2, v["text"]
    T = hc.poses.base_from_ee.copy()
    T[::2, 0, 3] += 1.0
    bad = calibrate_eye_in_hand(hc.rig, hc.target, replace(hc.poses, base_from_ee=T), obs, OPTIONS)
    v = extrinsic_verdict(bad.extrinsics.cameras, SIGMA_MM, SIGMA_DEG)
    assert v["status"] == "beyond the noise" and v["normalized_rms"] > 2.0, v["text"]
    assert "robot poses beyond the stated accuracy" in v["cause"], v["cause"]
