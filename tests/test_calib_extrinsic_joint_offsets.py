"""Robot joint-offset correction (``ExtrinsicOptions.correct_joint_offsets``, refine.py's "joints"
model) on a simulated UR5e: the cells' true flange poses are reached by joint angles q_true (an
inverse kinematics written here, numerically, on rigs.kinematics' forward model, which
tests/test_rigs_kinematics.py holds to an independent product of exponentials); the robot's encoders
are off by fixed offsets, so it reports joints q_true - offsets and the poses of those joints. The
corners are projected through the true poses with 0.1 px noise.

Gauge: an offset of joint 1 turns the whole arm about the base z axis, which the data cannot tell
from a turn of every camera about it (eye-to-hand) or of the static target (eye-in-hand); an offset
of the last joint turns the flange about its own axis, which eye-in-hand cannot tell from a turn of
the cameras on it. The prior keeps such an offset at 0 (its sigma stays the prior's) and the cameras
take the turn: they are compared with the truth in that gauge."""

from dataclasses import replace

import numpy as np
import pytest

from calib.extrinsic_icp import ExtrinsicOptions, calibrate_extrinsics
from calib.extrinsic_icp.hand_eye import calibrate_eye_in_hand
from calib.extrinsic_icp.hand_eye_synthetic import hand_eye_cell, observe
from calib.extrinsic_icp.joint_synthetic import with_joint_offsets
from calib.extrinsic_icp.synthetic import pose_errors, project_corners, robot_cell
from rigs import make_transform, rotvec_to_matrix
from rigs.kinematics import BUILT_IN

UR5E = BUILT_IN["ur5e"]
OFFSETS_DEG = np.array([0.08, -0.06, 0.1, -0.07, 0.09, -0.05])


def _rz(deg) -> np.ndarray:
    return make_transform(rotvec_to_matrix([0.0, 0.0, np.radians(deg)]), np.zeros(3))


@pytest.fixture(scope="module")
def ur5e_cell():
    """(cell in the UR5e's base frame, reported poses with joints, observations)."""
    sim = with_joint_offsets(robot_cell(scale=0.25, n_poses=14, seed=0), UR5E, OFFSETS_DEG)
    return sim.cell, sim.reported, project_corners(sim.cell, 0.1, rng=1)


def test_joint_offsets_are_recovered_and_the_cameras_are_2x_closer(ur5e_cell):
    truth, reported, obs = ur5e_cell
    opts = ExtrinsicOptions(robot_sigma_mm=0.2, robot_sigma_deg=0.05, cross_validate=False)
    plain = calibrate_extrinsics(truth.rig, truth.target, reported, obs, opts)
    fixed = calibrate_extrinsics(truth.rig, truth.target, reported, obs,
                                 replace(opts, correct_joint_offsets=True, kinematics=UR5E, joint_sigma_deg=0.1,
                                         cross_validate=True))
    k = fixed.kinematic
    est, sig = k.joint_offsets_deg, k.joint_offsets_sigma_deg
    # joint 1 is the gauge: kept at 0 by the prior, its sigma the prior's
    assert abs(est[0]) < 1e-3 and sig[0] > 0.09
    # joints 2-6 within 4 sigma of the injected offsets, and sigma small enough for that to mean something
    z = (est[1:] - OFFSETS_DEG[1:]) / sig[1:]
    assert np.all(np.abs(z) < 4.0), (est, sig)
    assert np.all(sig[1:] < 0.3 * np.abs(OFFSETS_DEG[1:])), sig
    gauge = _rz(-OFFSETS_DEG[0])  # base_from_camera as the data determine it

    def err(res):
        return np.sqrt(np.mean([pose_errors(gauge @ truth.rig.rig_from_camera(n), c.base_from_camera)[0] ** 2
                                for n, c in res.cameras.items()]))

    assert err(fixed) < 0.5 * err(plain), (err(fixed), err(plain))
    # Table 1 before is the plain fit; after, the residuals are the corner noise's (sqrt(2) 0.1 px)
    for name, c in fixed.cameras.items():
        assert np.isclose(k.before[name]["rmse_mm"], plain.cameras[name].rmse_mm, rtol=1e-6)
        assert c.rmse_mm < 0.8 * plain.cameras[name].rmse_mm
        assert 0.85 < c.rmse_px / (np.sqrt(2.0) * 0.1) < 1.1, c.rmse_px
        # a held-out pose is predicted through its joints plus the fold's offsets: at the noise, not
        # at the uncorrected fit's residuals (the parameters are few: held-out / in-sample ~ 1 + p / n)
        cv = c.cross_validation
        assert cv["rmse_mm"] < 1.15 * cv["in_sample_rmse_mm"], cv
    s = k.summary()
    assert s["model"] == "joint offsets" and s["joint_offsets"]["kinematics"] == "ur5e"
    assert len(s["joint_offsets"]["sigma_deg"]) == 6


def test_a_mismatched_joint_column_is_refused_naming_the_pose(ur5e_cell):
    truth, reported, obs = ur5e_cell
    q = reported.joints_rad.copy()
    q[5, 2] += np.radians(1.0)  # one joint of pose 5 read 1 deg off
    opts = ExtrinsicOptions(cross_validate=False, correct_joint_offsets=True, kinematics=UR5E)
    with pytest.raises(ValueError, match=r"pose 5: the reported pose is .* from the pose of its joint angles"):
        calibrate_extrinsics(truth.rig, truth.target, replace(reported, joints_rad=q), obs, opts)
    with pytest.raises(ValueError, match="no joint angles"):
        calibrate_extrinsics(truth.rig, truth.target, replace(reported, joints_rad=None), obs, opts)


@pytest.mark.slow
def test_eye_in_hand_joint_offsets_bring_the_camera_2x_closer():
    # joints 2-5 identifiable; joint 1 turns the static target, joint 6 the camera on the flange
    sim = with_joint_offsets(hand_eye_cell(12, seed=0), UR5E, OFFSETS_DEG)
    cell = sim.cell
    obs = observe(cell, 0.1, rng=1)
    opts = ExtrinsicOptions(robot_sigma_mm=0.2, robot_sigma_deg=0.05)
    plain = calibrate_eye_in_hand(cell.rig, cell.target, sim.reported, obs, opts)
    fixed = calibrate_eye_in_hand(cell.rig, cell.target, sim.reported, obs,
                                  replace(opts, correct_joint_offsets=True, kinematics=UR5E, joint_sigma_deg=0.1))
    k = fixed.extrinsics.kinematic
    est, sig = k.joint_offsets_deg, k.joint_offsets_sigma_deg
    assert abs(est[0]) < 1e-3 and abs(est[5]) < 1e-3 and sig[0] > 0.09 and sig[5] > 0.09
    z = (est[1:5] - OFFSETS_DEG[1:5]) / sig[1:5]
    assert np.all(np.abs(z) < 4.0), (est, sig)
    truth = _rz(OFFSETS_DEG[5]) @ cell.ee_from_camera("cam")  # for the UR's last link Rz(d6) commutes
    e_plain = pose_errors(truth, plain.ee_from_camera["cam"])
    e_fixed = pose_errors(truth, fixed.ee_from_camera["cam"])
    assert e_fixed[0] < 0.5 * e_plain[0] and e_fixed[1] < 0.5 * e_plain[1], (e_fixed, e_plain)
    assert pose_errors(_rz(-OFFSETS_DEG[0]) @ cell.base_from_target, fixed.base_from_target)[0] < \
        0.5 * pose_errors(_rz(-OFFSETS_DEG[0]) @ cell.base_from_target, plain.base_from_target)[0]
    assert fixed.summary()["kinematic_correction"]["joint_offsets"]["kinematics"] == "ur5e"


@pytest.mark.parametrize("extra, message", [
    (["--correct-robot-poses"], "--correct-robot-poses and --correct-joint-offsets are alternatives"),
    (["--kinematics", "ur7"], "ur7: not a built-in robot"),
    (["--joint-sigma-deg", "0"], "--joint-sigma-deg must be > 0")])
@pytest.mark.parametrize("mode", [[], ["--eye-in-hand"]])
def test_the_command_refuses_bad_joint_options_first(tmp_path, capsys, extra, message, mode):
    import cli

    code = cli.main(["calib", "extrinsic", *mode, str(tmp_path), "--rig", "r.toml", "--target", "t.toml",
                     "--robot-poses", "p.csv", "--correct-joint-offsets", *extra, "-o", str(tmp_path / "o.toml")])
    assert code == 2 and message in capsys.readouterr().err
