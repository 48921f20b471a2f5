"""The monitor as a physical object in generic calibration: cover glass and bow estimated with
the poses, the stage axis from the lens's radial symmetry, and refusals of what the poses cannot
determine. Truth: synthetic registrations traced through the glass onto the bowed panel
(:func:`rigs.screen_optics.trace_to_emitter`), not the image simulator."""

import numpy as np
import pytest

from calib.intrinsic_generic.estimate import GenericOptions, calibrate_generic
from calib.intrinsic_generic.evaluate import ray_errors
from calib.intrinsic_generic.observations import read_observations
from calib.intrinsic_generic.screen_model import ScreenParams
from calib.intrinsic_generic.synthetic import stage_scene_poses, tilted_poses, wavy_pupil_lens, write_registration
from rigs import load_camera, load_screen

SIGMA_PX = 0.02
PLANE = load_screen("monitor-27in-4k")
PHYSICAL = PLANE.replace(glass_mm=0.9, bow_mm=(0.4, 0.2))
DECLARED = ScreenParams.from_plane(PLANE)  # what the user declares: a flat screen without glass
LENS = wavy_pupil_lens((320, 240))


def _calibrate(tmp_path_factory, name, plane, **options):
    path = tmp_path_factory.mktemp(name) / "registration.h5"
    write_registration(path, LENS, plane, tilted_poses(PLANE, 10), SIGMA_PX, seed=1)
    obs = read_observations(path, PLANE.pitch_mm)
    result = calibrate_generic(obs, GenericOptions(compare=(), screen=DECLARED, **options))
    return obs, result, ray_errors(result.camera, LENS, step_px=4).summary()


@pytest.fixture(scope="module")
def ideal(tmp_path_factory):
    return _calibrate(tmp_path_factory, "ideal", PLANE)


@pytest.fixture(scope="module")
def physical(tmp_path_factory):
    return _calibrate(tmp_path_factory, "physical", PHYSICAL)


@pytest.mark.slow  # > 100 s of a worker in the default suite (make test-slow)
def test_glass_and_bow_are_estimated_and_the_rays_reach_the_ideal_screens_accuracy(ideal, physical):
    _, result, err = physical
    _, _, floor = ideal
    screen = result.info["screen"]
    assert screen["fitted"] == ["glass", "bow"]
    assert screen["glass_mm"] == pytest.approx(0.9, abs=0.05)
    assert screen["bow_mm"] == pytest.approx([0.4, 0.2], abs=0.05)
    # the reported sigmas are honest to a factor of ~4 (the data alone; 4 sigma significance rule)
    assert abs(screen["glass_mm"] - 0.9) < 5 * screen["glass_mm_sigma"] + 0.01
    assert 0.9 < result.variants["per-pixel"].normalized_rms < 1.1
    assert err["median_um"] <= 1.3 * floor["median_um"] and err["p95_um"] <= 1.3 * floor["p95_um"]


@pytest.mark.slow  # a full calibration more (make test-slow)
def test_the_same_screen_taken_as_ideal_is_far_off_and_says_so(physical, tmp_path_factory):
    obs, _, fitted = physical
    result = calibrate_generic(obs, GenericOptions(compare=(), screen=DECLARED, fit_screen=()))
    err = ray_errors(result.camera, LENS, step_px=4).summary()
    assert result.info["screen"]["fitted"] == []
    assert err["median_um"] > 5 * fitted["median_um"]
    assert result.variants["per-pixel"].normalized_rms > 2  # the fit does not reach the noise


def test_auto_fits_nothing_on_an_ideal_screen(ideal):
    _, result, _ = ideal
    assert result.info["screen"]["fitted"] == []
    assert result.info["screen_auto"]["tried"] == ["glass", "bow"]
    assert result.info["screen"]["glass_mm"] == 0.0 and result.info["screen"]["bow_mm"] == [0.0, 0.0]


def test_what_the_poses_cannot_determine_is_refused(ideal):
    obs = ideal[0]
    with pytest.raises(ValueError, match="pitch.*similarity"):
        calibrate_generic(obs, GenericOptions(fit_screen=("pitch",)))
    with pytest.raises(ValueError, match="fit_screen"):
        GenericOptions(fit_screen="glass")


# --- linear stage ---------------------------------------------------------------------------

POSITIONS = tuple(np.linspace(0.0, 200.0, 10))
TRUE_AXIS_DEG = (3.2, -1.8)


@pytest.fixture(scope="module")
def stage_obs(tmp_path_factory):
    lens = load_camera("rigs/models/rpi_hq_cam0.json").scaled(1 / 10)
    a = np.array([*np.tan(np.radians(TRUE_AXIS_DEG)), 1.0])
    path = tmp_path_factory.mktemp("stage") / "registration.h5"
    write_registration(path, lens, PLANE, stage_scene_poses(PLANE, POSITIONS, axis=a), SIGMA_PX, seed=2)
    return lens, read_observations(path, PLANE.pitch_mm)


@pytest.mark.slow  # a full calibration more (make test-slow)
def test_stage_axis_is_estimated_from_the_lens(stage_obs):
    lens, obs = stage_obs
    result = calibrate_generic(obs, GenericOptions(stage_positions_mm=POSITIONS, compare=()))
    axis = result.info["stage_axis"]
    assert axis["estimated"]
    assert axis["angles_deg"] == pytest.approx(TRUE_AXIS_DEG, abs=0.1)
    assert all(s > 0 for s in axis["angles_deg_sigma"])
    assert axis["lens_fit_rms_px"] < 0.5 * axis["lens_fit_rms_px_along_normal"]
    err = ray_errors(result.camera, lens, step_px=4).summary()
    assert err["median_um"] <= 6 and err["p95_um"] <= 30  # the stage bar (3.8 / 11.0 um at 1/8 scale)


def test_stage_positions_in_cm_are_refused(stage_obs):
    _, obs = stage_obs
    with pytest.raises(ValueError, match="unit is mm"):
        calibrate_generic(obs, GenericOptions(stage_positions_mm=tuple(p / 10 for p in POSITIONS), compare=()))


def test_stage_refuses_glass_and_pitch(stage_obs):
    _, obs = stage_obs
    for name, why in (("glass", "same angle"), ("pitch", "maps lines to lines")):
        with pytest.raises(ValueError, match=why):
            calibrate_generic(obs, GenericOptions(stage_positions_mm=POSITIONS, fit_screen=(name,)))


@pytest.mark.slow
def test_monte_carlo_ray_scatter_matches_the_covariance_with_poses_and_screen_estimated(tmp_path):
    """Free poses, glass and bow estimated: over 12 noise draws the scatter of each ray at 600 mm
    (after the best rigid alignment, as the camera frame is the rays' own) matches the stored
    covariance, which includes the poses' and the screen's uncertainty."""
    truth = wavy_pupil_lens((64, 48), hfov_deg=50)
    poses = tilted_poses(PLANE, 10)
    uv = truth.pixel_grid()
    o0, d0 = truth.pixel_to_ray(uv)
    z = 600.0
    X = o0 + d0 * ((z - o0[:, 2]) / d0[:, 2])[:, None]
    offsets, predicted, pose_part = [], [], []
    for draw in range(12):
        path = tmp_path / f"reg{draw}.h5"
        write_registration(path, truth, PHYSICAL, poses, 0.05, seed=200 + draw)
        result = calibrate_generic(read_observations(path, PLANE.pitch_mm),
                                   GenericOptions(compare=(), screen=DECLARED, fit_screen=("glass", "bow")))
        err = ray_errors(result.camera, truth, uv=uv, depths_mm=(z,))
        T = err.truth_from_estimated
        Xe = (X - T[:3, 3]) @ T[:3, :3]
        offsets.append(err.distance_mm[:, 0])
        predicted.append(result.camera.ray_sigma_at(uv, Xe))
        pose_part.append(result.info["pose_uncertainty"]["modes"])
    offsets, predicted = np.array(offsets), np.array(predicted)
    ratio = np.sqrt(np.nanmean(offsets**2) / np.nanmean(2 * predicted**2))
    assert min(pose_part) > 0
    assert 0.8 < ratio < 1.25


def test_axis_in_the_list_is_for_a_stage_and_not_beside_a_given_axis(ideal):
    with pytest.raises(ValueError, match="give one of them"):
        GenericOptions(stage_positions_mm=POSITIONS, stage_axis=(0, 0, 1), fit_screen=("axis",))
    with pytest.raises(ValueError, match="linear stage"):
        calibrate_generic(ideal[0], GenericOptions(fit_screen=("axis", "glass")))
