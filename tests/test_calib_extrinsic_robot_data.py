"""Robot data that cannot be silently wrong, leave-one-pose-out cross-validation and the robot
kinematic correction, on the simulated cell (three non-central Pi HQ cameras at 1/4 scale, a
robot-held 4 x 3 grid of 40 mm markers, 14 poses; corners projected through the true models).
The truth is the cell's; the misreadings are written here from the true poses."""

from dataclasses import replace

import numpy as np
import pytest

from calib.extrinsic_icp import ExtrinsicOptions, calibrate_extrinsics
from calib.extrinsic_icp.calibrate import _rows, icp_fit
from calib.extrinsic_icp.refine import refine_rig_extrinsics
from calib.extrinsic_icp.robot_checks import diagnose, expected_variance_mm2
from calib.extrinsic_icp.synthetic import perturb_poses, pose_errors, project_corners, robot_cell
from rigs import invert, make_transform, rotvec_to_matrix
from rigs.robot_poses import matrix_to_quaternion, quaternion_to_matrix

SIGMA_MM, SIGMA_DEG = 0.2, 0.05   # the robot error of the done-when figure


@pytest.fixture(scope="module")
def cell():
    return robot_cell(scale=0.25, n_poses=14, seed=0)


@pytest.fixture(scope="module")
def obs(cell):
    return project_corners(cell, 0.1, rng=1)


def _misread(cell, case):
    """(poses, target) as a user would hand them over with mistake ``case``."""
    p, T = cell.poses, cell.poses.base_from_ee
    if case == "metres":       # a file in metres read as mm
        return replace(p, base_from_ee=np.array([make_transform(t[:3, :3], t[:3, 3] / 1000) for t in T])), cell.target
    if case == "index":        # the file's pose i is the true pose i - 1: image i matches the file's pose i + 1
        return replace(p, base_from_ee=np.roll(T, 1, axis=0)), cell.target
    if case == "inverse":
        return replace(p, base_from_ee=np.array([invert(t) for t in T])), cell.target
    if case == "xyzw":         # the quaternion's components written x, y, z, w but read w, x, y, z
        wrong = np.array([make_transform(quaternion_to_matrix(np.roll(matrix_to_quaternion(t[:3, :3]), -1)), t[:3, 3])
                          for t in T])
        return replace(p, base_from_ee=wrong, rotation="quaternion"), cell.target
    if case == "target45":
        return p, replace(cell.target, marker_mm=45.0)
    if case == "mount":
        return replace(p, ee_from_target=p.ee_from_target @ make_transform(rotvec_to_matrix([0.02, -0.03, 0.05]),
                                                                           [4.0, -3.0, 6.0])), cell.target
    raise KeyError(case)


EXPLAINED_BY = {"metres": "metres", "index": "index +1", "inverse": "inverse", "xyzw": "quaternion x,y,z,w",
                "target45": "target size", "mount": "mount"}


def test_expected_variance_is_the_simulated_scatter():
    """The prediction against a Monte Carlo of the robot-error model (independent of the fit)."""
    rng = np.random.default_rng(0)
    rho = rng.normal(size=(5, 3)) * 80.0
    d = rng.normal(size=(5, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    s_mm, s_rad, scale = 0.2, np.radians(0.05), np.array([0.03, 0.05, 0.0, 0.1, 0.02])
    n = 200_000
    w = rng.normal(scale=s_rad, size=(n, 3))
    shift = rng.normal(scale=s_mm, size=(n, 1, 3)) + np.cross(w[:, None, :], rho[None]) \
        + rng.normal(size=(n, 5, 3)) * scale[None, :, None]
    across = shift - np.sum(shift * d, -1, keepdims=True) * d
    mc = np.mean(np.sum(across ** 2, -1), 0)
    # the pixel noise drawn 3D isotropic: its across-ray share is 2 of its 3 axes, as the model's 2 scale^2
    assert np.allclose(expected_variance_mm2(scale, rho, d, s_mm, s_rad), mc, rtol=0.02)


def test_correct_data_pass_the_consistency_test(cell, obs):
    noisy = perturb_poses(cell.poses, 7, translation_mm=SIGMA_MM, rotation_rad=np.radians(SIGMA_DEG))
    res = calibrate_extrinsics(cell.rig, cell.target, noisy, obs,
                               ExtrinsicOptions(robot_sigma_mm=SIGMA_MM, robot_sigma_deg=SIGMA_DEG, cross_validate=False))
    assert res.consistent
    for c in res.cameras.values():
        t = c.consistency
        # the stated accuracy is the true one: chi2 / dof = (RMSE / expected)^2 below 1 by what the
        # camera pose absorbs of the robot error (measured 0.54-0.58), far below the refusal bound
        assert 0.4 < t.chi2 / t.dof < 1.2 and t.chi2 < t.limit / 4, t
        assert np.isclose(t.chi2 / t.dof, (t.rmse_mm / t.expected_rmse_mm) ** 2)


@pytest.mark.parametrize("case", list(EXPLAINED_BY))
def test_each_misreading_is_refused_and_named(cell, obs, case):
    poses, target = _misread(cell, case)
    # the test runs on the ICP result (no joint refinement: fast); the CLI tests run it whole
    res = calibrate_extrinsics(cell.rig, target, poses, obs, ExtrinsicOptions(refine=False))
    assert not res.consistent
    for c in res.cameras.values():
        assert c.consistency.rmse_mm > 10 * c.consistency.expected_rmse_mm or case in ("mount", "target45")
    limits = {n: c.consistency.rmse_limit_mm for n, c in res.cameras.items()}
    d = diagnose(icp_fit(cell.rig, target, obs), poses, limits, marker_side=True, target_mm=target.marker_mm)
    assert d.explains is not None and d.explains.name == EXPLAINED_BY[case], d.text()
    if case == "target45":
        # markers of 40 mm where the file says 45: the marker side alone fits, by 40 / 45
        assert d.explains.marker_only and abs(d.explains.target_scale - 40 / 45) < 2e-4, d.text()
        assert "40.00 mm where the file says 45 mm" in d.text()


def test_no_mount_given_is_seeded_and_estimated(cell, obs):
    given = replace(cell.poses, ee_from_target=np.eye(4), mount_given=False)
    with pytest.raises(ValueError, match="no mount ee_from_target: give it or estimate it"):
        calibrate_extrinsics(cell.rig, cell.target, given, obs, ExtrinsicOptions(cross_validate=False))
    res = calibrate_extrinsics(cell.rig, cell.target, given, obs, ExtrinsicOptions(estimate_mount=True, cross_validate=False))
    dt, dr = pose_errors(cell.poses.ee_from_target, res.ee_from_target)
    assert dt < 0.1 and dr < 0.01 and res.consistent, (dt, dr)
    for name, c in res.cameras.items():
        assert pose_errors(cell.rig.rig_from_camera(name), c.base_from_camera)[0] < 0.2


def _mm_per_px(cell, name):
    f = cell.rig[name].model.pinhole.K[0, 0]
    return np.linalg.norm(cell.rig.rig_from_camera(name)[:3, 3] - cell.base_from_target(0)[:3, 3]) / f


def test_leave_one_pose_out_follows_the_noise(cell, obs):
    """Pixel noise only: the in-sample RMSE is the noise's minus the 6 fitted dof per camera, the
    held-out one plus them (a linear model's sqrt(1 -+ p / n)); in pixels sqrt(2) sigma alike."""
    res = calibrate_extrinsics(cell.rig, cell.target, cell.poses, obs)
    assert res.cv_folds == 14
    for name, c in res.cameras.items():
        cv = c.cross_validation
        noise = np.sqrt(2.0) * 0.1 * _mm_per_px(cell, name)
        n = 2 * c.n_corners
        assert cv["folds"] == 14 and cv["corners"] == c.n_corners
        assert 0.85 < cv["in_sample_rmse_mm"] / (noise * np.sqrt(1 - 6 / n)) < 1.15, cv
        assert 0.85 < cv["rmse_mm"] / (noise * np.sqrt(1 + 6 / n)) < 1.15, cv
        assert cv["rmse_mm"] > cv["in_sample_rmse_mm"]
        assert 0.85 < cv["rmse_px"] / (np.sqrt(2) * 0.1) < 1.15 and abs(cv["noise_rmse_px"] - np.sqrt(2) * 0.1) < 1e-9


def test_linearised_folds_match_full_refits(cell, obs):
    """The one-step leave-out refits against refitting each fold to convergence (LM), with robot noise
    (where the held-out error is largest); the camera poses within 5 % of their fold displacement
    (measured up to 2.2 %: the robust loss's weights move within the fold)."""
    noisy = perturb_poses(cell.poses, 7, translation_mm=SIGMA_MM, rotation_rad=np.radians(SIGMA_DEG))
    from calib.extrinsic_icp import calibrate as C

    res = calibrate_extrinsics(cell.rig, cell.target, noisy, obs, ExtrinsicOptions(cross_validate=False))
    names = list(res.cameras)
    cams = [C._gather(n, obs[n], cell.rig, cell.target, noisy, ExtrinsicOptions()) for n in names]
    T = np.array([invert(res.cameras[n].base_from_camera) for n in names])
    keep = [np.ones(len(c.index), bool) for c in cams]
    scales = []
    for j, c in enumerate(cams):
        _, _, s, _ = C._icp(c, cell.rig[c.name].model, C._points_base(c, noisy, noisy.ee_from_target), ExtrinsicOptions())
        scales.append(s * res.cameras[names[j]].noise_scale)
    rows = _rows(cams, noisy, scales, keep)
    fast = C.leave_out_refits(rows, T, noisy.ee_from_target, rows.pose)
    for held in (0, 5, 11):
        slow = refine_rig_extrinsics(_rows(cams, noisy, scales, keep, held_out=held), T, noisy.ee_from_target)
        for j in range(len(names)):
            moved = pose_errors(invert(T[j]), invert(slow.camera_from_base[j]))[0]
            assert moved > 1e-3
            assert pose_errors(invert(fast[held].camera_from_base[j]), invert(slow.camera_from_base[j]))[0] < 0.05 * moved


def test_kinematic_correction_halves_the_camera_error(cell, obs):
    """Done when: with robot pose errors of 0.2 mm / 0.05 deg the correction brings the cameras at
    least 2x closer to the truth (measured 0.11-0.19 mm against 0.44-0.64 mm here)."""
    noisy = perturb_poses(cell.poses, 7, translation_mm=SIGMA_MM, rotation_rad=np.radians(SIGMA_DEG))
    opts = ExtrinsicOptions(robot_sigma_mm=SIGMA_MM, robot_sigma_deg=SIGMA_DEG, cross_validate=False)
    plain = calibrate_extrinsics(cell.rig, cell.target, noisy, obs, opts)
    fixed = calibrate_extrinsics(cell.rig, cell.target, noisy, obs, replace(opts, correct_robot_poses=True))
    err = lambda r: np.sqrt(np.mean([pose_errors(cell.rig.rig_from_camera(n), c.base_from_camera)[0] ** 2  # noqa: E731
                                     for n, c in r.cameras.items()]))
    assert err(fixed) < 0.5 * err(plain), (err(fixed), err(plain))
    k = fixed.kinematic
    assert not k.bad_poses, k.bad_poses
    # Table 1 before is the plain fit; after, the residuals are the corner noise's
    for name, c in fixed.cameras.items():
        assert np.isclose(k.before[name]["rmse_mm"], plain.cameras[name].rmse_mm, rtol=1e-6)
        assert c.rmse_mm < 0.5 * plain.cameras[name].rmse_mm
        assert 0.8 < c.rmse_mm / (np.sqrt(2.0) * 0.1 * _mm_per_px(cell, name)) < 1.2
    # the corrections follow the injected errors (the flange translations within half their sigma, RMS)
    true_dt = np.array([t[:3, 3] - n[:3, 3] for t, n in zip(cell.poses.base_from_ee, noisy.base_from_ee)])
    assert np.sqrt(np.mean((k.translation_mm - true_dt) ** 2)) < 0.5 * SIGMA_MM


@pytest.mark.slow
def test_a_bad_robot_pose_is_reported(cell, obs):
    noisy = perturb_poses(cell.poses, 7, translation_mm=0.05, rotation_rad=np.radians(0.01))
    T = noisy.base_from_ee.copy()
    T[9, :3, 3] += [1.5, -1.0, 0.5]  # 1.9 mm off: 19 sigma of a 0.1 mm robot
    res = calibrate_extrinsics(cell.rig, cell.target, replace(noisy, base_from_ee=T), obs,
                               ExtrinsicOptions(robot_sigma_mm=0.1, robot_sigma_deg=0.02, correct_robot_poses=True,
                                                cross_validate=False))
    assert list(res.kinematic.bad_poses) == [9], res.kinematic.bad_poses
    assert np.linalg.norm(res.kinematic.translation_mm[9] + [1.5, -1.0, 0.5]) < 0.3
