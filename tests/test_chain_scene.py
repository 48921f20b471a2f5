"""The whole chain from rendered images to rays (issue 17), on a small copy of the scene.

``rigs.chain_scene`` renders 16-bit PNG captures of the 27-inch 4K monitor at tilted poses; here
they are decoded (``patterns.decode_pose_folder``) and calibrated (``calibrate_generic``) and the
rays are scored against the true camera - the first test that goes from images all the way to
rays. The physical screen's truth is checked against the glass trace and its closed form.
"""

import cv2
import numpy as np
import pytest

from rigs import invert, rotate_vectors, transform_points
from rigs.chain_scene import ChainScene, glass_displacement_mm, read_chain_truth, render_chain_scene, tilted_poses
from rigs.screen_optics import trace_to_emitter
from rigs.simulate import PlaneView, pixel_rays, texture_luminance, view_plane
from patterns import make_sequence, render_frame
from conftest import ray_error_over_sigma

SMALL = dict(image_size=(160, 120), poses=6, shifts=8)


def test_scene_parameters():
    scene = ChainScene()
    plane = scene.plane()
    assert (plane.glass_mm, plane.glass_index, plane.bow_mm, plane.gamma) == (0.9, 1.52, (0.4, 0.2), 2.4)
    seq = make_sequence(**scene.sequence_args())
    assert seq.gamma == 2.2 and seq.bit_depth == 8 and len(seq.frames) == 2 * 4 * 12 and seq.screen_size == (3840, 2160)
    assert scene.sensor().defocus_radius_px == pytest.approx(1.2)
    assert ChainScene(image_size=(4056, 3040)).defocus_px == pytest.approx(7.6, abs=0.01)
    assert scene.camera().image_size == (640, 480)
    ideal = scene.ideal()
    assert ideal.plane().is_ideal and ideal.plane().gamma == 2.2 and ideal.sensor().defocus_radius_px == 0
    assert ideal.supersample == 3 and ideal.noise
    with pytest.raises(ValueError, match="4:3"):
        ChainScene(image_size=(640, 400))


@pytest.mark.slow  # renders, decodes and calibrates the whole chain (~70-170 s; make test-slow)
def test_ideal_screen_from_images_to_rays(tmp_path):
    """Ideal screen, 160x120, 6 poses x 64 frames: the decoder's sigma is honest against the truth,
    the line fit agrees with it, and the calibrated rays at 450-650 mm scatter about the truth as
    the covariance propagated from that sigma predicts."""
    from calib.intrinsic_generic import GenericOptions, calibrate_generic, ray_errors, read_observations
    from patterns import RegistrationWriter, decode_pose_folder, pose_folders

    scene = ChainScene(**SMALL).ideal()
    truth = render_chain_scene(scene, tmp_path / "cap", make_sequence(**scene.sequence_args()), render_frame)
    reread = read_chain_truth(tmp_path / "cap")
    np.testing.assert_array_equal(reread.screen_xy, truth.screen_xy.astype(np.float32))
    assert reread.scene == scene

    seq = truth.sequence
    reg = tmp_path / "registration.h5"
    z = []
    with RegistrationWriter(reg, seq) as out:
        for k, pose in enumerate(pose_folders(tmp_path / "cap")):
            dec = decode_pose_folder(pose, seq)
            out.add(pose.name, dec)
            hit = np.isfinite(truth.screen_xy[k][..., 0])
            ok = dec.valid & hit
            assert ok.sum() > 0.97 * hit.sum()
            # valid beyond the screen's edge: only pixels whose area reaches onto it (next to a hit)
            near = cv2.dilate(hit.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            assert not (dec.valid & ~near).any()
            z.append((dec.screen_xy[ok] - truth.screen_xy[k][ok]) / dec.sigma[ok])
    z = np.concatenate(z)
    spread = np.median(np.abs(z), axis=0) / 0.6745
    assert np.all((spread > 0.85) & (spread < 1.2)), spread           # the decoder's sigma is honest

    result = calibrate_generic(read_observations(reg, scene.declared_plane().pitch_mm), GenericOptions(compare=()))
    fit = result.variants["per-pixel"]
    assert 0.9 < fit.normalized_rms < 1.15                               # the lines fit to the decoder's noise
    assert 0.85 < fit.rms_um / result.predicted_rms_um < 1.15
    assert fit.valid_fraction > 0.9

    # the rays against the truth, at each depth against the covariance the decoder's sigma predicts
    cam, true_cam = result.camera, truth.camera
    for depth in (450.0, 650.0):
        _, ratio = ray_error_over_sigma(cam, true_cam, depth)
        assert 0.8 < ratio < 1.25, (depth, ratio)
    s = ray_errors(cam, true_cam, step_px=2).summary()
    assert s["median_um"] < 2.0 * result.predicted_rms_um, (s, result.predicted_rms_um)   # measured 1.2x


def _frame_dn(path, bit_depth):
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED) >> (16 - bit_depth)


def test_physical_screen_is_rendered_through_the_glass(tmp_path):
    """The captures of a glass-covered flat screen are the ideal screen's sampled at the emitters
    the closed-form refraction names (``glass_displacement_mm``), pixel for pixel; with the bow,
    the truth is the glass trace of every pixel's ray."""
    # glass only, one ray per pixel, no noise, no defocus: each image is a function of screen_xy
    scene = ChainScene(image_size=(160, 120), poses=3, shifts=3, periods=(1, 64), supersample=1, noise=False,
                       defocus_radius_px=0.0, bow_mm=(0.0, 0.0))
    truth = render_chain_scene(scene, tmp_path / "glass", make_sequence(**scene.sequence_args()), render_frame)
    plane, ideal_plane = scene.plane(), scene.ideal().plane()
    o, d = pixel_rays(truth.camera).centre
    pitch = np.array(plane.pitch_xy)
    seq = truth.sequence
    frame = next(f for f in seq.frames if f.axis == "x" and f.periods == 64)
    lum = texture_luminance(render_frame(seq, frame), plane)
    for k, T in enumerate(truth.camera_from_screen):
        ideal_xy = view_plane(truth.camera, T, ideal_plane).screen_xy
        ds = rotate_vectors(invert(T), d.reshape(-1, 3))
        shift = glass_displacement_mm(ds, plane.glass_mm, plane.glass_index).reshape(ideal_xy.shape) / pitch
        hit = np.isfinite(truth.screen_xy[k][..., 0]) & np.isfinite(ideal_xy[..., 0])
        np.testing.assert_allclose(truth.screen_xy[k][hit], (ideal_xy + shift)[hit], atol=2e-4)   # float32 truth
        # what a pose cannot absorb (the part nonlinear in tan(theta)) is a sizeable part of it
        tan_t = np.linalg.norm(ds[:, :2], axis=1) / ds[:, 2]
        linear = plane.glass_mm * (1 - 1 / plane.glass_index) * tan_t
        bend = np.abs(np.linalg.norm(shift.reshape(-1, 2) * pitch, axis=1) - linear).reshape(hit.shape)
        assert 0.05 < bend[hit].max() < 0.5
        # the captured image is the texture sampled at the displaced emitters, not at the ideal points
        refracted = np.where(hit[..., None], ideal_xy + shift, np.nan)
        want = scene.sensor().capture(PlaneView(plane, T, refracted, refracted[None]).sample(lum, 0.02)).astype(int)
        unrefracted = scene.sensor().capture(PlaneView(plane, T, ideal_xy, ideal_xy[None]).sample(lum, 0.02)).astype(int)
        got = _frame_dn(truth.folder / f"pose_{k:02d}" / f"{frame.index:04d}.png", scene.bit_depth).astype(int)
        assert np.abs(got - want)[hit].max() <= 1
        assert np.abs(got - unrefracted)[hit].max() > 20

    # glass and bow: the truth written is the trace of each pixel's ray onto the bowed emitters
    scene = ChainScene(image_size=(160, 120), poses=3)
    plane = scene.plane()
    o, d = pixel_rays(scene.camera()).centre
    for T in scene.camera_from_screen()[:2]:
        view = view_plane(scene.camera(), T, plane)
        S = invert(T)
        xy = trace_to_emitter(transform_points(S, o.reshape(-1, 3)), rotate_vectors(S, d.reshape(-1, 3)),
                              pitch_mm=plane.pitch_xy, **plane.optics()).reshape(view.screen_xy.shape)
        hit = view.hit
        assert hit.mean() > 0.5
        np.testing.assert_allclose(view.screen_xy[hit], xy[hit], atol=1e-9)
        flat = view_plane(scene.camera(), T, scene.ideal().plane()).screen_xy
        both = hit & np.isfinite(flat[..., 0])
        moved = np.linalg.norm(view.screen_xy[both] - flat[both], axis=1) * plane.pitch_mm
        assert 0.05 < np.median(moved) < 1.0   # glass + bow move the emitter seen by tenths of a mm


def test_defocus_blurs_what_lies_beyond_the_image_border(tmp_path):
    """The defocused captures are rendered beyond the image and cropped: inside they are the plain
    render of the true camera (same rays, same vignetting), at the border they are not its
    reflection at the image edge."""
    scene = ChainScene(image_size=(160, 120), poses=3, shifts=3, periods=(1, 64), supersample=1, noise=False,
                       defocus_radius_px=2.0)
    seq = make_sequence(**scene.sequence_args())
    truth = render_chain_scene(scene, tmp_path / "cap", seq, render_frame)
    frame = next(f for f in seq.frames if f.axis == "x" and f.periods == 64)
    lum = texture_luminance(render_frame(seq, frame), scene.plane())
    T = truth.camera_from_screen[0]
    view = view_plane(scene.camera(), T, scene.plane())
    np.testing.assert_allclose(truth.screen_xy[0], view.screen_xy, atol=1e-4, equal_nan=True)
    plain = scene.sensor().capture(view.sample(lum, 0.02)).astype(int)
    got = _frame_dn(truth.folder / "pose_00" / f"{frame.index:04d}.png", scene.bit_depth).astype(int)
    inner = (slice(3, -3), slice(3, -3))
    assert np.abs(got - plain)[inner].max() <= 1
    assert np.abs(got - plain)[:, 0].max() > 5        # the reflected border is not what the lens sees
