"""calibrate_extrinsics against the truth of a simulated robot cell: three non-central (pupil-shift)
Pi HQ cameras at 1/4 scale around the bin, a robot-held 4 x 3 grid of 40 mm markers, 14 poses."""

import numpy as np
import pytest

from calib.extrinsic_icp import CornerObservation, ExtrinsicOptions, calibrate_extrinsics
from calib.extrinsic_icp.synthetic import perturb_poses, pose_errors, project_corners, robot_cell
from rigs import make_transform, rotvec_to_matrix
from rigs.transforms import matrix_to_rotvec


@pytest.fixture(scope="module")
def cell():
    return robot_cell(scale=0.25, n_poses=14, seed=0)


def _mm_per_px(cell, name):
    """Lateral mm per pixel at the target's typical distance from camera ``name``."""
    f = cell.rig[name].model.pinhole.K[0, 0]
    centre = cell.base_from_target(0)[:3, 3]
    return np.linalg.norm(cell.rig.rig_from_camera(name)[:3, 3] - centre) / f


def test_noise_free_corners_give_the_true_poses(cell):
    assert not any(c.model.is_central for c in cell.rig.cameras.values())  # non-central lenses
    res = calibrate_extrinsics(cell.rig, cell.target, cell.poses, project_corners(cell))
    for name, c in res.cameras.items():
        dt, dr = pose_errors(cell.rig.rig_from_camera(name), c.base_from_camera)
        assert dt < 1e-6 and dr < 1e-7, (name, dt, dr)
        assert c.rmse_mm < 1e-6 and c.max_mm < 1e-6
        # the paper's ICP alone, from the PnP seed, converges to the same poses in <= 30 iterations
        assert c.icp_converged and c.icp_iterations <= 30
        assert pose_errors(cell.rig.rig_from_camera(name), c.icp_base_from_camera)[0] < 1e-6
        # the pinhole-approximation PnP seed of the non-central lens is close but not exact
        assert 1e-4 < pose_errors(cell.rig.rig_from_camera(name), c.seed_base_from_camera)[0] < 1.0
        assert c.n_views == 14 and c.n_corners == 14 * 48 and not c.outliers
    assert res.refine_converged


def pose_covariance(cell, name, sigma_px):
    """(6, 6) Cramer-Rao covariance of camera ``name``'s pose from its corners with Gaussian pixel
    noise ``sigma_px`` per axis: the reprojection Jacobian (central differences through the
    camera's own model) of the camera centre in the base frame (mm, first 3) and a rotation vector
    (rad, last 3; base_from_camera = true @ rot(v)), ``sigma^2 (J^T J)^-1``. Independent of the
    estimator (point-to-ray distances, ICP, Huber)."""
    ids, X = cell.target.features()
    Xb = np.concatenate([X @ cell.base_from_target(int(i))[:3, :3].T + cell.base_from_target(int(i))[:3, 3]
                         for i in cell.poses.indices])
    T0 = cell.rig.rig_from_camera(name)
    model = cell.rig[name].model

    def uv(p):
        return model.project((Xb - T0[:3, 3] - p[:3]) @ T0[:3, :3] @ rotvec_to_matrix(p[3:])).ravel()

    J = np.empty((2 * len(Xb), 6))
    for k, h in enumerate((1e-4,) * 3 + (1e-7,) * 3):
        e = np.zeros(6)
        e[k] = h
        J[:, k] = (uv(e) - uv(-e)) / (2 * h)
    return sigma_px ** 2 * np.linalg.inv(J.T @ J)


def test_pixel_noise_within_tolerance_and_rmse_matches_it(cell):
    """README: with 0.15 px corner noise within 0.3 mm / 0.02 deg. The pose errors are held to their
    Cramer-Rao covariance (RMS 0.068-0.071 mm, 0.0067-0.0070 deg here; the README's bound is 4x
    that): the Mahalanobis distance of each camera's 6-vector error is chi-square with 6 dof
    (< 22.5 at 99.9 %), the three pooled chi-square 18 (< 42.3 at 99.9 %; measured 13.9 / 16.4 /
    19.0 for noise seeds 3 / 4 / 5). A 3x larger error puts the pooled sum at ~160."""
    sigma = 0.15
    res = calibrate_extrinsics(cell.rig, cell.target, cell.poses, project_corners(cell, sigma, rng=3))
    pooled = 0.0
    for name, c in res.cameras.items():
        T0 = cell.rig.rig_from_camera(name)
        dt, dr = pose_errors(T0, c.base_from_camera)
        assert dt < 0.3 and dr < 0.02, (name, dt, dr)  # the README's figure
        e = np.r_[c.base_from_camera[:3, 3] - T0[:3, 3], matrix_to_rotvec(T0[:3, :3].T @ c.base_from_camera[:3, :3])]
        m = float(e @ np.linalg.solve(pose_covariance(cell, name, sigma), e))
        assert m < 22.5, (name, m, dt, dr)
        pooled += m
        # point-to-ray distance of 2D Gaussian pixel noise: RMS sqrt(2) sigma (in mm at the corner)
        expected = np.sqrt(2.0) * sigma * _mm_per_px(cell, name)
        assert 0.8 < c.rmse_mm / expected < 1.2, (name, c.rmse_mm, expected)
        assert c.icp_converged and c.icp_iterations <= 30
        assert not c.outliers and c.noise_scale < 1.1
    assert pooled < 42.3, pooled


def test_robot_noise_rmse_matches_its_sigma(cell):
    sigma_t = 0.2  # mm per axis on every reported flange position
    noisy = perturb_poses(cell.poses, 7, translation_mm=sigma_t)
    res = calibrate_extrinsics(cell.rig, cell.target, noisy, project_corners(cell, 0.02, rng=8))
    ratios = []
    for name, c in res.cameras.items():
        # a flange shift moves all 48 corners of a view alike; the cameras see the board under a
        # small angle, so per view it has 2 components across the rays: 28 per camera, 6 absorbed by the pose
        expected = np.sqrt(2.0 * sigma_t ** 2 * (1.0 - 6.0 / 28.0) + 2.0 * (0.02 * _mm_per_px(cell, name)) ** 2)
        ratios.append(c.rmse_mm / expected)
        assert 0.6 < ratios[-1] < 1.4, (name, c.rmse_mm, expected)
        assert c.noise_scale > 2.0  # the loss scale follows the robot noise, not the pixel sigma
        # the camera centre sits 600 mm from a target spread over +-70 mm: its error is several sigma_t
        assert pose_errors(cell.rig.rig_from_camera(name), c.base_from_camera)[0] < 8 * sigma_t
    assert 0.8 < np.sqrt(np.mean(np.square(ratios))) < 1.2, ratios  # 84 noise components pooled: +- 8 %


@pytest.mark.slow
def test_robot_noise_estimates_are_unbiased(cell):
    obs = project_corners(cell)
    errors = {n: [] for n in cell.rig.names}
    for draw in range(20):
        noisy = perturb_poses(cell.poses, 100 + draw, translation_mm=0.3, rotation_rad=2e-4)
        res = calibrate_extrinsics(cell.rig, cell.target, noisy, obs)
        for name, c in res.cameras.items():
            errors[name].append(c.base_from_camera[:3, 3] - cell.rig.rig_from_camera(name)[:3, 3])
    for name, e in errors.items():
        e = np.array(e)
        spread = np.sqrt(np.mean(np.sum(e ** 2, axis=1)))  # single-draw position error, RMS
        assert np.linalg.norm(e.mean(axis=0)) < 0.5 * spread, (name, e.mean(axis=0), spread)


def test_estimate_mount_recovers_a_perturbed_mount(cell):
    truth = cell.poses.ee_from_target
    wrong = truth @ make_transform(rotvec_to_matrix([0.01, -0.02, 0.015]), [1.5, -2.0, 1.0])
    given = perturb_poses(cell.poses, 0, ee_from_target=wrong)
    obs = project_corners(cell, 0.05, rng=4)
    fixed = calibrate_extrinsics(cell.rig, cell.target, given, obs)
    est = calibrate_extrinsics(cell.rig, cell.target, given, obs, ExtrinsicOptions(estimate_mount=True))
    dt, dr = pose_errors(truth, est.ee_from_target)
    assert est.mount_estimated and dt < 0.1 and dr < 0.01, (dt, dr)
    for name in cell.rig.names:
        assert pose_errors(cell.rig.rig_from_camera(name), est.cameras[name].base_from_camera)[0] < 0.15
        assert est.cameras[name].rmse_mm < 0.5 * fixed.cameras[name].rmse_mm  # a wrong mount shows in the RMSE


def test_one_camera_and_the_mount_are_separable(cell):
    truth = cell.poses.ee_from_target
    wrong = truth @ make_transform(rotvec_to_matrix([0.0, 0.01, -0.01]), [1.0, 1.0, -1.0])
    one = cell.rig.with_cameras()
    one = type(one)({"cam1": one["cam1"]})
    obs = {"cam1": project_corners(cell, 0.0)["cam1"]}
    est = calibrate_extrinsics(one, cell.target, perturb_poses(cell.poses, 0, ee_from_target=wrong), obs,
                               ExtrinsicOptions(estimate_mount=True))
    assert pose_errors(truth, est.ee_from_target)[0] < 1e-5
    assert pose_errors(cell.rig.rig_from_camera("cam1"), est.cameras["cam1"].base_from_camera)[0] < 1e-5


def test_outlier_view_is_flagged_and_left_out(cell):
    obs = project_corners(cell, 0.1, rng=5)
    bad = obs["cam2"][6]
    obs["cam2"][6] = CornerObservation(bad.ids, bad.uv + [6.0, -4.0], bad.sigma_px)  # a view 7 px off
    res = calibrate_extrinsics(cell.rig, cell.target, cell.poses, obs)
    c = res.cameras["cam2"]
    assert list(c.outliers) == [6] and "median" in c.outliers[6]
    assert c.n_views == 13 and c.corners_rejected["outlier view"] == 48
    assert pose_errors(cell.rig.rig_from_camera("cam2"), c.base_from_camera)[0] < 0.3


def test_bad_observations_name_the_camera_and_pose(cell):
    obs = project_corners(cell)
    v = obs["cam0"][3]
    dup = {**obs, "cam0": {**obs["cam0"], 3: CornerObservation(np.r_[v.ids[:-1], v.ids[0]], v.uv, v.sigma_px)}}
    with pytest.raises(ValueError, match=r"camera 'cam0', pose 3: duplicate feature id"):
        calibrate_extrinsics(cell.rig, cell.target, cell.poses, dup)
    unknown = {**obs, "cam1": {**obs["cam1"], 2: CornerObservation(v.ids + 1000, v.uv, v.sigma_px)}}
    with pytest.raises(ValueError, match=r"camera 'cam1', pose 2: feature id.*not on the target"):
        calibrate_extrinsics(cell.rig, cell.target, cell.poses, unknown)
    no_pose = {**obs, "cam2": {**obs["cam2"], 99: v}}
    with pytest.raises(ValueError, match=r"camera 'cam2': pose index 99 has no robot pose"):
        calibrate_extrinsics(cell.rig, cell.target, cell.poses, no_pose)
    few = {**obs, "cam1": {i: obs["cam1"][i] for i in (0, 1)}}
    with pytest.raises(ValueError, match=r"camera 'cam1': too few detections: 96 corners in 2 views"):
        calibrate_extrinsics(cell.rig, cell.target, cell.poses, few)
    with pytest.raises(ValueError, match=r"camera 'camX' is not in the rig"):
        calibrate_extrinsics(cell.rig, cell.target, cell.poses, {"camX": obs["cam0"]})
