"""Simulator: geometry against the analytic ray-plane intersection, sensor statistics, sampling."""

import numpy as np
import pytest

from rigs import PinholeCamera, PupilShiftCamera, load_rig, make_transform, rotvec_to_matrix
from rigs.screens import Plane, load_screen
from rigs.simulate import Sensor, pixel_rays, render, stage_poses, texture_luminance, view_plane

K = np.array([[500.0, 0, 159.5], [0, 505.0, 119.5], [0, 0, 1]])
CAM = PinholeCamera((320, 240), K)
SCREEN = Plane("test", (400, 300), 0.5)


def test_plane_coordinates_match_homography():
    R = rotvec_to_matrix([0.1, -0.15, 0.05])
    T = make_transform(R, [-90.0, -70.0, 400.0])
    view = view_plane(CAM, T, SCREEN)
    # Closed form: pixel ~ K [r1 r2 t] (X, Y, 1) with X = x * pitch.
    H = K @ np.column_stack([R[:, 0], R[:, 1], T[:3, 3]]) @ np.diag([SCREEN.pitch_mm, SCREEN.pitch_mm, 1])
    uv = CAM.pixel_grid()
    q = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(H).T
    expected = (q[:, :2] / q[:, 2:]).reshape(240, 320, 2)
    inside = (expected[..., 0] >= -0.5) & (expected[..., 0] <= 399.5) & (expected[..., 1] >= -0.5) & (expected[..., 1] <= 299.5)
    np.testing.assert_array_equal(view.hit, inside)
    np.testing.assert_allclose(view.screen_xy[inside], expected[inside], atol=1e-9)
    assert 0.2 < inside.mean() < 1.0


def test_non_central_hits_lie_on_each_pixel_ray():
    cam = PupilShiftCamera(PinholeCamera((320, 240), K, [-0.2, 0.1, 0, 0, 0]), shift_mm=3.0)
    T = stage_poses(SCREEN, [120.0])[0]
    view = view_plane(cam, T, SCREEN)
    hit = view.hit
    o, d = cam.pixel_to_ray(cam.pixel_grid()[hit.ravel()])
    p_screen = np.column_stack([view.screen_xy[hit] * SCREEN.pitch_mm, np.zeros(hit.sum())])
    p_cam = p_screen @ T[:3, :3].T + T[:3, 3]
    # distance of each hit point from its pixel's ray
    v = p_cam - o
    dist = np.linalg.norm(v - np.sum(v * d, axis=1, keepdims=True) * d, axis=1)
    assert dist.max() < 1e-9
    # the test lens is really non-central: origins spread along z
    assert np.ptp(o[:, 2]) > 0.3


def test_background_where_the_ray_misses():
    T = make_transform(np.eye(3), [-50.0, -40.0, 3000.0])  # far away: small screen in the middle
    view = view_plane(CAM, T, SCREEN)
    img = view.sample(np.ones((300, 400)), background=0.25)
    assert np.all(img[~view.hit] == 0.25) and np.all(img[view.hit] == 1.0)
    T_behind = make_transform(np.eye(3), [0.0, 0.0, -100.0])
    assert not view_plane(CAM, T_behind, SCREEN).hit.any()


def test_bilinear_sampling_reproduces_a_ramp():
    T = make_transform(rotvec_to_matrix([0.0, 0.2, 0.0]), [-100.0, -75.0, 350.0])
    view = view_plane(CAM, T, SCREEN)
    ramp = np.add.outer(0.5 * np.arange(300), 0.25 * np.arange(400)).astype(np.float32)
    img = view.sample(ramp)
    x, y = view.screen_xy[..., 0], view.screen_xy[..., 1]
    inner = view.hit & (x > 0) & (x < 399) & (y > 0) & (y < 299)
    np.testing.assert_allclose(img[inner], (0.5 * y + 0.25 * x)[inner], atol=1e-3)
    with pytest.raises(ValueError, match="texture must be"):
        view.sample(np.zeros((10, 10)))


def test_gamma_and_black_level():
    plane = Plane("m", (2, 2), 1.0, gamma=2.2, black=0.01)
    lum = texture_luminance(np.array([[0, 255], [128, 64]], dtype=np.uint8), plane)
    np.testing.assert_allclose(lum, 0.01 + 0.99 * (np.array([[0, 255], [128, 64]]) / 255) ** 2.2, rtol=1e-6)


@pytest.mark.parametrize("level", [0.6, 0.004])  # 3000 e- (Gaussian limit) and 20 e- (exact Poisson)
def test_sensor_noise_is_poisson_gaussian(rng, level):
    sensor = Sensor(exposure=0.5, full_well_e=10000, read_noise_e=5.0, bit_depth=16, vignetting=0.0)
    flat = np.full((400, 400), level, dtype=np.float32)
    img = sensor.capture(flat, rng).astype(float)
    k = sensor.max_dn / sensor.full_well_e
    electrons = 0.5 * 10000 * level
    assert img.mean() == pytest.approx(electrons * k, rel=2e-3)
    expected_sigma = sensor.sigma_dn(np.array(electrons * k))
    assert img.std() == pytest.approx(expected_sigma, rel=0.02)


def test_sensor_saturates_and_quantises():
    sensor = Sensor(exposure=2.0, bit_depth=12, noise=False, vignetting=0.0)
    img = sensor.capture(np.array([[1.0, 0.1]], dtype=np.float32))
    assert img[0, 0] == 4095 and img.dtype == np.uint16
    assert img[0, 1] == round(0.2 * 4095)


def test_vignetting_darkens_corners():
    sensor = Sensor(vignetting=0.3, noise=False)
    e = sensor.electrons(np.ones((101, 201), dtype=np.float32))
    assert e[50, 100] == pytest.approx(0.8 * 10000)
    assert e[0, 0] == pytest.approx(0.8 * 10000 * 0.7, rel=1e-5)


def test_stage_poses_follow_the_rail():
    screen = load_screen("monitor-27in-4k")
    poses = stage_poses(screen, [200.0, 300.0, 400.0])
    centres = [T[:3, :3] @ np.array([*screen.centre_mm, 0.0]) + T[:3, 3] for T in poses]
    steps = np.diff(np.array(centres), axis=0)
    np.testing.assert_allclose(steps[0], steps[1], atol=1e-9)
    assert steps[0][2] == pytest.approx(100.0)
    np.testing.assert_allclose(poses[0][:3, :3], poses[2][:3, :3])


def test_shipped_rig_sees_the_bin():
    rig = load_rig()
    assert rig.names == ["cam0", "cam1", "cam2"]
    centre = np.array([[0.0, 0.0, 60.0]])
    for name in rig.names:
        uv = rig.project(name, centre)[0]
        w, h = rig[name].model.image_size
        assert (w, h) == (4056, 3040)
        assert abs(uv[0] - w / 2) < 100 and abs(uv[1] - h / 2) < 100
        o, d = rig.rays(name, uv[None])
        # the ray of that pixel passes through the bin centre
        v = centre - o
        assert np.linalg.norm(v - (v @ d[0]) * d) < 1e-6


def test_supersampling_integrates_an_edge():
    # A vertical black/white edge on the plane; a fronto-parallel view maps plane x to pixel u linearly.
    T = make_transform(np.eye(3), [-100.0, -75.0, 500.0])  # pitch 0.5 mm, f 500: 1 pixel = 2 texels
    texture = np.zeros((300, 400), np.float32)
    texture[:, 200:] = 1.0
    view = view_plane(CAM, T, SCREEN, supersample=4)
    img = view.sample(texture)
    row = img[120]
    x = view.screen_xy[120, :, 0]
    # the pixel straddling the edge (x = 199.5 between texels 199 and 200) sees a partial value
    i = int(np.nanargmin(np.abs(x - 199.5)))
    # sub-samples at x = 198.25 ... 199.75 see 0, 0, 0.25, 0.75 of the bilinear ramp
    assert row[i] == pytest.approx(0.25)
    assert row[i - 3] == 0.0 and row[i + 3] == 1.0
    # the central ray is the same with and without supersampling
    np.testing.assert_allclose(view.screen_xy, view_plane(CAM, T, SCREEN).screen_xy)
    assert view.sample_xy.shape == (16, 240, 320, 2)


def test_precomputed_rays_give_the_same_view():
    T = make_transform(rotvec_to_matrix([0.05, 0.1, 0.0]), [-100.0, -75.0, 450.0])
    rays = pixel_rays(CAM, supersample=2)
    a = view_plane(rays, T, SCREEN)
    b = view_plane(CAM, T, SCREEN, supersample=2)
    np.testing.assert_array_equal(a.screen_xy, b.screen_xy)
    np.testing.assert_array_equal(a.sample_xy, b.sample_xy)
    with pytest.raises(ValueError, match="supersample must be >= 1"):
        pixel_rays(CAM, 0)


def test_disk_kernel_area_and_radius():
    """The pillbox PSF has the disk's second moment r^2 / 2 per axis and sums to 1."""
    from rigs.simulate import disk_kernel

    for r in (4.0, 7.5, 12.0):
        k = disk_kernel(r).astype(float)
        n = k.shape[0] // 2
        x = np.arange(-n, n + 1)
        assert k.sum() == pytest.approx(1.0, abs=1e-6)
        assert (k * x[None, :] ** 2).sum() == pytest.approx(r * r / 4 + 1 / 12, rel=0.01)  # disk: r^2/4 per axis, + the binning's 1/12


def test_rgb_stripe_channels_see_emitters_a_third_of_a_pixel_apart():
    """On a horizontal ramp, the red channel of an RGB-stripe panel reads the ramp 1/3 px further
    right than the green (its emitters sit 1/3 px left), the blue 1/3 px less."""
    plane = Plane("stripe", (400, 300), 0.5, gamma=1.0, black=0.0, subpixels="rgb-stripe")
    cam = PinholeCamera((64, 48), np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]]))
    view = view_plane(cam, make_transform(np.eye(3), np.array([-100.0, -75.0, 300.0])), plane)
    ramp = np.tile(np.arange(400, dtype=float) / 400, (300, 1))
    sensor = Sensor(noise=False, vignetting=0.0, bit_depth=16)
    level = {c: render(view, ramp, sensor, channel=c, background=0).astype(float) for c in "rgb"}
    step = sensor.exposure * sensor.max_dn / 400  # DN per texture column
    inner = np.s_[5:-5, 5:-5]
    assert np.median((level["r"] - level["g"])[inner]) == pytest.approx(step / 3, rel=0.02)
    assert np.median((level["b"] - level["g"])[inner]) == pytest.approx(-step / 3, rel=0.02)
