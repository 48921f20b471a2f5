"""Generic calibration against ground truth: synthetic registrations from closed-form ray-plane
hits (not the image simulator) with known decoding noise, a lens no OpenCV model describes."""

import h5py
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from calib.intrinsic_generic.estimate import GenericOptions, calibrate_generic
from calib.intrinsic_generic.evaluate import ray_errors
from calib.intrinsic_generic.gauge import canonical_from_working
from calib.intrinsic_generic.lines import fit_lines, residual_variance, screen_points
from calib.intrinsic_generic.observations import read_observations
from calib.intrinsic_generic.synthetic import stage_scene_poses, tilted_poses, wavy_pupil_lens, write_registration
from rigs import RaxelCamera, load_screen

SIGMA_PX = 0.02
PLANE = load_screen("monitor-27in-4k")
POSITIONS = tuple(np.linspace(0.0, 200.0, 10))


def oracle(obs, poses, image_size):
    """Lines fitted with the TRUE poses in the true camera frame: what the noise alone allows."""
    w, h = image_size
    S, sig, m = obs.flat(np.arange(w * h))
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    P = screen_points(np.nan_to_num(S), R, t)
    f = fit_lines(P, residual_variance(R, sig, None), m)
    f = fit_lines(P, residual_variance(R, sig, f.lines[:, 2:]), m)
    return RaxelCamera(f.lines.reshape(h, w, 4), np.isfinite(f.lines).all(axis=1).reshape(h, w))


def scene(tmp_path_factory, name, poses, **options):
    truth = wavy_pupil_lens((640, 480))
    path = tmp_path_factory.mktemp(name) / "registration.h5"
    write_registration(path, truth, PLANE, poses, SIGMA_PX, seed=1)
    obs = read_observations(path, PLANE.pitch_mm)
    return truth, obs, calibrate_generic(obs, GenericOptions(**options)), oracle(obs, np.array(poses), truth.image_size)


@pytest.fixture(scope="module")
def free(tmp_path_factory):
    return scene(tmp_path_factory, "free", tilted_poses(PLANE, 10))


@pytest.fixture(scope="module")
def stage(tmp_path_factory):
    # the axis as measured (the screen normal); estimating it from the lens: test_stage_axis_*
    return scene(tmp_path_factory, "stage", stage_scene_poses(PLANE, POSITIONS), stage_positions_mm=POSITIONS,
                 stage_axis=(0.0, 0.0, 1.0))


@pytest.mark.parametrize("which", ["free", "stage"])
def test_rays_are_as_accurate_as_the_noise_allows(which, request):
    truth, obs, result, best = request.getfixturevalue(which)
    ours = ray_errors(result.camera, truth, step_px=4).summary()
    floor = ray_errors(best, truth, step_px=4).summary()
    opencv = ray_errors(result.seed.camera, truth, step_px=4).summary()
    assert ours["median_um"] <= 6 and ours["p95_um"] <= 30
    assert ours["median_um"] <= 1.5 * floor["median_um"] and ours["p95_um"] <= 1.5 * floor["p95_um"]
    assert ours["median_um"] <= 0.25 * opencv["median_um"]
    assert ours["n_missing"] == 0


@pytest.mark.parametrize("which", ["free", "stage"])
def test_fit_statistics_match_the_injected_noise(which, request):
    truth, obs, result, _ = request.getfixturevalue(which)
    per_pixel = result.variants["per-pixel"]
    # decoder sigma is exact here: the normalised RMS is 1 and the RMS is what it predicts
    assert abs(per_pixel.normalized_rms - 1) < 0.05
    assert abs(per_pixel.rms_um / result.predicted_rms_um - 1) < 0.1
    assert abs(result.info["noise_scale"] - 1) < 0.1
    assert per_pixel.valid_fraction > 0.99
    assert len(per_pixel.per_pose_rms_um) == 10 and np.all(per_pixel.per_pose_rms_um < 2 * per_pixel.rms_um)
    # the lens is non-central: a central model cannot fit it to the noise; the smooth field can
    assert result.variants["central"].normalized_rms > 1.1
    assert result.variants["smooth"].normalized_rms < 1.05
    assert result.recommended == "smooth"


def test_smooth_field_beats_the_per_pixel_one(free):
    truth, _, result, _ = free
    smooth = ray_errors(result.variants["smooth"].camera, truth, step_px=4).summary()
    per_pixel = ray_errors(result.camera, truth, step_px=4).summary()
    assert smooth["median_um"] < 0.5 * per_pixel["median_um"]


def test_camera_frame_is_the_documented_gauge(free):
    truth, _, result, _ = free
    cam = result.camera
    o, d = cam.pixel_to_ray(cam.pixel_grid())
    ok = np.isfinite(d[:, 0])
    mean_dir = d[ok].mean(axis=0)
    assert np.allclose(mean_dir / np.linalg.norm(mean_dir), [0, 0, 1], atol=1e-9)
    # rows run along +x, columns along +y (down)
    _, dd = cam.pixel_to_ray(np.array([[100.0, 240.0], [540.0, 240.0], [320.0, 40.0], [320.0, 440.0]]))
    assert dd[1, 0] > dd[0, 0] and dd[3, 1] > dd[2, 1]
    # the screen poses put the screens in front, at the simulated distances (the lens' pupil is ~ at 0)
    assert np.all(result.camera_from_screen[:, 2, 3] > 0)


def test_outliers_are_rejected(tmp_path):
    truth = wavy_pupil_lens((320, 240))
    poses = tilted_poses(PLANE, 8)
    path = tmp_path / "reg.h5"
    write_registration(path, truth, PLANE, poses, SIGMA_PX, seed=3)
    rng = np.random.default_rng(0)
    with h5py.File(path, "a") as f:  # 1 % of the observations 5-50 screen pixels off
        for name in f:
            xy = f[name]["screen_xy"][()]
            bad = rng.random(xy.shape[:2]) < 0.01
            xy[bad] += rng.uniform(5, 50, (bad.sum(), 2)) * rng.choice([-1, 1], (bad.sum(), 2))
            f[name]["screen_xy"][...] = xy
    obs = read_observations(path, PLANE.pitch_mm)
    result = calibrate_generic(obs, GenericOptions(compare=()))
    clean = ray_errors(oracle(read_observations(path, PLANE.pitch_mm), np.array(poses), truth.image_size), truth).summary()
    got = ray_errors(result.camera, truth, step_px=4).summary()
    assert got["p95_um"] < 40 and got["max_um"] < 1000
    assert abs(result.variants["per-pixel"].normalized_rms - 1) < 0.1
    assert clean["max_um"] > got["p95_um"]  # the plain fit is hurt by the outliers, ours is not


def test_covariance_is_honest(tmp_path):
    """Monte Carlo over noise draws: the scatter of each ray at mid depth matches ray_sigma_at."""
    truth = wavy_pupil_lens((48, 36), hfov_deg=50)
    positions = (0.0, 40.0, 80.0, 120.0, 160.0, 200.0)
    poses = stage_scene_poses(PLANE, positions)
    uv = truth.pixel_grid()
    o0, d0 = truth.pixel_to_ray(uv)
    z = 400.0
    X = o0 + d0 * ((z - o0[:, 2]) / d0[:, 2])[:, None]  # true points at depth z
    offsets, predicted = [], []
    for draw in range(12):
        path = tmp_path / f"reg{draw}.h5"
        write_registration(path, truth, PLANE, poses, 0.05, seed=100 + draw)
        result = calibrate_generic(read_observations(path, PLANE.pitch_mm),
                                   GenericOptions(stage_positions_mm=positions, stage_axis=(0, 0, 1), compare=()))
        err = ray_errors(result.camera, truth, uv=uv, depths_mm=(z,))
        T = err.truth_from_estimated
        Xe = (X - T[:3, 3]) @ T[:3, :3]  # the true points in the estimated frame
        offsets.append(err.distance_mm[:, 0])
        predicted.append(result.camera.ray_sigma_at(uv, Xe))
    offsets, predicted = np.array(offsets), np.array(predicted)
    # distance to the ray = |2D lateral offset|: E[d^2] = 2 sigma^2 for the isotropic sigma
    ratio = np.sqrt(np.mean(offsets**2) / np.mean(2 * predicted**2))
    assert 0.8 < ratio < 1.2


def test_parallel_poses_need_stage_positions(stage, tmp_path):
    _, obs, _, _ = stage
    with pytest.raises(ValueError, match="parallel.*--stage-positions-mm"):
        calibrate_generic(obs)


def test_stage_positions_with_tilted_poses_are_refused(free):
    _, obs, _, _ = free
    with pytest.raises(ValueError, match="not parallel"):
        calibrate_generic(obs, GenericOptions(stage_positions_mm=POSITIONS))


@pytest.mark.parametrize("positions, message", [
    (POSITIONS[:-1], "9 stage positions for 10 poses"),
    (POSITIONS[::-1], "reversed"),
    ((0, 20, 40, 60, 80, 100, 200, 300, 400, 500), "do not match the poses"),
])
def test_bad_stage_positions_are_refused(stage, positions, message):
    _, obs, _, _ = stage
    with pytest.raises(ValueError, match=message):
        calibrate_generic(obs, GenericOptions(stage_positions_mm=positions))


def _write_poses(path, arrays):
    from patterns import PoseDecoding, RegistrationWriter, make_sequence

    with RegistrationWriter(path, make_sequence(PLANE.resolution)) as out:
        for k, (xy, valid) in enumerate(arrays):
            z = np.zeros(valid.shape, np.float32)
            out.add(f"pose_{k:02d}", PoseDecoding(xy, np.full(xy.shape, 0.02, np.float32), valid, z, z[..., None].repeat(2, 2), z))


def test_unusable_registrations_are_refused(tmp_path):
    xy = np.full((20, 30, 2), 100.0, np.float32)
    ok = np.ones((20, 30), bool)
    cases = {
        "two.h5": ([(xy, ok)] * 2, "2 pose\\(s\\); generic calibration needs at least 3"),
        "sizes.h5": ([(xy, ok), (xy, ok), (xy[:10], ok[:10])], "different image sizes"),
        "empty.h5": ([(xy, ~ok)] * 4, "no pixel is valid in 3 or more poses"),
    }
    for name, (arrays, message) in cases.items():
        _write_poses(tmp_path / name, arrays)
        with pytest.raises(ValueError, match=message):
            read_observations(tmp_path / name, PLANE.pitch_mm)
    (tmp_path / "not.h5").write_text("hello")
    with pytest.raises(ValueError, match="not.h5"):
        read_observations(tmp_path / "not.h5", PLANE.pitch_mm)
    for pitch in (0, -1, float("nan"), None):
        with pytest.raises(ValueError, match="pitch"):
            read_observations(tmp_path / "two.h5", pitch)


@given(st.integers(0, 10_000))
def test_line_fit_recovers_exact_lines(seed):
    rng = np.random.default_rng(seed)
    n, k = 50, 5
    lines = np.column_stack([rng.uniform(-5, 5, (n, 2)), rng.uniform(-0.8, 0.8, (n, 2))])
    z = rng.uniform(100, 600, (k, n))
    P = np.stack([lines[:, 0] + lines[:, 2] * z, lines[:, 1] + lines[:, 3] * z, z], axis=2)
    var = rng.uniform(1e-6, 1e-4, (k, n, 2))
    fit = fit_lines(P, var, np.ones((k, n), bool))
    assert np.allclose(fit.lines, lines, atol=1e-8)
    centre = np.array([0.3, -0.2, 1.5])
    lines_c = lines.copy()
    lines_c[:, :2] = centre[:2] - lines[:, 2:] * centre[2]
    Pc = np.stack([lines_c[:, 0] + lines_c[:, 2] * z, lines_c[:, 1] + lines_c[:, 3] * z, z], axis=2)
    assert np.allclose(fit_lines(Pc, var, np.ones((k, n), bool), centre=centre).lines, lines_c, atol=1e-8)


@given(st.floats(-np.pi, np.pi), st.floats(-1, 1), st.floats(-1, 1), st.floats(-300, 300))
def test_gauge_does_not_depend_on_the_working_frame(angle, ax, ay, shift):
    from rigs import rotvec_to_matrix

    truth = wavy_pupil_lens((64, 48))
    o, d = truth.pixel_to_ray(truth.pixel_grid())
    axis = np.array([ax, ay, 1.0])
    R = rotvec_to_matrix(0.3 * np.tanh(angle) * axis / np.linalg.norm(axis))  # working frames within ~17 deg
    t = np.array([shift, -shift / 2, shift / 3])
    ow, dw = o @ R.T + t, d @ R.T

    def lines(o, d):
        a, b = d[:, 0] / d[:, 2], d[:, 1] / d[:, 2]
        return np.column_stack([o[:, 0] - a * o[:, 2], o[:, 1] - b * o[:, 2], a, b]).reshape(48, 64, 4)

    G0 = canonical_from_working(lines(o, d))
    G1 = canonical_from_working(lines(ow, dw))
    W = np.eye(4)
    W[:3, :3], W[:3, 3] = R, t
    assert np.allclose(G1 @ W, G0, atol=1e-8)
