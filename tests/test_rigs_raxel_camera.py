"""The raxel model (rigs.RaxelCamera): interpolation, projection, files - against closed forms."""

import json

import h5py
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rigs import PinholeCamera, PupilShiftCamera, RaxelCamera, load_camera, load_rig
from rigs.raxel_camera import lines_from_rays


def truth_lens(size=(160, 120)):
    w, h = size
    K = np.array([[150.0, 0, (w - 1) / 2 + 1.3], [0, 151.0, (h - 1) / 2 - 0.7], [0, 0, 1]])
    return PupilShiftCamera(PinholeCamera(size, K, np.array([-0.25, 0.08, 3e-4, -2e-4, -0.01])), 0.6)


def field_of(model, hole=None):
    w, h = model.image_size
    o, d = model.pixel_to_ray(model.pixel_grid())
    lines = lines_from_rays(o, d).reshape(h, w, 4)
    valid = np.ones((h, w), bool)
    if hole is not None:
        valid[hole] = False
    return RaxelCamera(lines, valid, np.full((h, w), 0.003), None, {"source": "test"})


@pytest.fixture(scope="module")
def lens():
    return truth_lens()


@pytest.fixture(scope="module")
def cam(lens):
    return field_of(lens, hole=(slice(50, 56), slice(70, 80)))


def test_rays_at_pixel_centres_are_the_field(lens, cam):
    uv = lens.pixel_grid()
    o, d = cam.pixel_to_ray(uv)
    o0, d0 = lens.pixel_to_ray(uv)
    ok = cam.valid.ravel()
    assert np.allclose(d[ok], d0[ok], atol=1e-12)
    # canonical origins on z = 0, on the true rays
    assert np.allclose(o[ok, 2], 0)
    s = -o0[ok, 2] / d0[ok, 2]
    assert np.allclose(o[ok, :2], o0[ok, :2] + s[:, None] * d0[ok, :2], atol=1e-12)
    assert np.isnan(d[~ok]).all() and np.isnan(o[~ok]).all()


def test_subpixel_interpolation_follows_the_lens(lens, cam, rng):
    uv = rng.uniform([5, 5], [150, 110], (4000, 2))
    o, d = cam.pixel_to_ray(uv)
    _, d0 = lens.pixel_to_ray(uv)
    ok = np.isfinite(d[:, 0])
    # bicubic of a smooth field: error ~ h^4 f'''' - far below a micro-radian here
    assert np.nanmax(np.linalg.norm(d - d0, axis=1)) < 2e-6
    assert np.allclose(np.linalg.norm(d[ok], axis=1), 1)


def test_outside_and_holes_are_nan(cam):
    w, h = cam.image_size
    uv = np.array([[-0.6, 10], [w - 0.4, 10], [10, h], [np.nan, 3], [75, 53], [-0.5, -0.5], [w - 0.5, h - 0.5]])
    o, d = cam.pixel_to_ray(uv)
    assert np.isnan(d[:5]).all()
    assert np.isfinite(d[5:]).all()  # image corners (pixel edges) extrapolate from the border pixels


def test_jacobian_matches_finite_differences(cam, rng):
    uv = rng.uniform([5, 5], [150, 45], (200, 2))
    _, du, dv = cam.interpolate(uv, derivatives=True)
    e = 1e-6
    fd_u = (cam.interpolate(uv + [e, 0]) - cam.interpolate(uv - [e, 0])) / (2 * e)
    fd_v = (cam.interpolate(uv + [0, e]) - cam.interpolate(uv - [0, e])) / (2 * e)
    scale = np.abs(fd_u).max(axis=0)
    assert np.allclose(du, fd_u, atol=1e-6 * scale.max()) and np.allclose(dv, fd_v, atol=1e-6 * scale.max())


def test_project_round_trip(cam, rng):
    uv = rng.uniform([-0.5, -0.5], [159.5, 119.5], (20000, 2))
    o, d = cam.pixel_to_ray(uv)
    ok = np.isfinite(d[:, 0])
    P = o + d * rng.uniform(50, 900, (len(uv), 1))
    back = cam.project(P)
    err = np.linalg.norm(back - uv, axis=1)
    assert np.isfinite(err[ok]).mean() > 0.999
    # README (bench_raxel_camera): round trip 1e-12 px; measured here 6-9e-14 px (seeds 1, 2, 12345).
    # Newton stops once its step is below 1e-9 px and converges quadratically, so the error is far
    # below the step; 1e-12 px is the README's figure (a stalled or linear iteration misses it by
    # orders of magnitude)
    assert np.nanmax(err[ok]) < 1e-12
    assert np.isnan(back[~ok]).all()


@given(st.floats(0, 159), st.floats(0, 119), st.floats(30, 3000))
def test_project_inverts_pixel_to_ray(u, v, depth):
    cam = _CAM
    o, d = cam.pixel_to_ray(np.array([[u, v]]))
    if np.isnan(d).any():
        return
    back = cam.project(o + depth * d)
    assert np.linalg.norm(back - [u, v]) < 1e-12  # as test_project_round_trip, anywhere in the image


_CAM = field_of(truth_lens())


def test_points_outside_the_field_are_nan(cam):
    P = np.array([[0, 0, -10.0], [5000, 0, 100], [0, 0, 0], [np.nan, 0, 100], [0, 0, 300]])
    uv = cam.project(P)
    assert np.isnan(uv[:4]).all()
    assert np.isfinite(uv[4]).all()


def test_save_load_round_trip(cam, tmp_path):
    C = np.zeros(cam.lines.shape[:2] + (4, 4), np.float32)
    C[..., 0, 0] = C[..., 1, 1] = 1e-6
    C[..., 2, 2] = C[..., 3, 3] = 1e-10
    C[..., 0, 2] = C[..., 2, 0] = -2e-9
    model = RaxelCamera(cam.lines, cam.valid, cam.rms_mm, C, {"pitch_mm": 0.1554, "poses": ["a", "b"]})
    path = tmp_path / "cam.h5"
    model.save(path)
    back = load_camera(path)
    assert isinstance(back, RaxelCamera)
    assert np.array_equal(back.valid, model.valid)
    assert np.allclose(back.lines[model.valid], model.lines[model.valid], atol=1e-12)
    assert back.metadata == model.metadata
    assert np.allclose(back.line_covariance([[3, 4]])[0], C[4, 3])
    assert list(tmp_path.iterdir()) == [path]
    info = back.to_dict()
    assert info["format"] == "raxel.camera.raxel" and info["version"] == 1
    json.dumps(info)


def test_rig_toml_with_an_h5_model(cam, tmp_path):
    cam.save(tmp_path / "cam0.h5")
    (tmp_path / "rig.toml").write_text('format = "raxel.rig"\nversion = 1\n[cameras.cam0]\nmodel = "cam0.h5"\n'
                                       "rig_from_camera = [[1,0,0,10],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n")
    rig = load_rig(tmp_path / "rig.toml")
    o, d = rig.rays("cam0", [[40.0, 30.0]])
    o0, d0 = cam.pixel_to_ray([[40.0, 30.0]])
    assert np.allclose(o, o0 + [10, 0, 0]) and np.allclose(d, d0)


@pytest.mark.parametrize("change, message", [
    (lambda f: f.attrs.__setitem__("format", "raxel.registration"), "expected 'raxel.camera.raxel'"),
    (lambda f: f.attrs.__setitem__("version", 7), "version 7 is not supported"),
    (lambda f: f.__delitem__("directions"), "lacks datasets"),
    (lambda f: f.attrs.__setitem__("image_size", [3, 3]), "does not match"),
])
def test_bad_files_are_refused(cam, tmp_path, change, message):
    path = tmp_path / "cam.h5"
    cam.save(path)
    with h5py.File(path, "a") as f:
        change(f)
    with pytest.raises(ValueError, match=message):
        load_camera(path)


def test_truncated_file_is_refused(cam, tmp_path):
    path = tmp_path / "cam.h5"
    cam.save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match="cam.h5"):
        load_camera(path)


def line_fit_covariance(rng, n):
    """(n, 4, 4) covariances of ``(ox, oy, a, b)`` as a line fit to 6 points at 150-450 mm with a
    lateral noise of 1-5 um (x and y coupled at random) gives them: origin and slope strongly
    anti-correlated (the origin lies at z = 0, far from the data)."""
    out = np.empty((n, 4, 4))
    for i in range(n):
        c, s = np.cos(t := rng.uniform(0, np.pi)), np.sin(t)
        Q = np.array([[c, -s], [s, c]])
        S_inv = np.linalg.inv(Q @ np.diag(rng.uniform(1e-3, 5e-3, 2) ** 2) @ Q.T)
        F = np.zeros((4, 4))
        for z in rng.uniform(150, 450, 6):
            A = np.array([[1, 0, z, 0], [0, 1, 0, z]])
            F += A.T @ S_inv @ A
        out[i] = np.linalg.inv(F)
    return out


def test_ray_sigma_at_matches_the_scatter_of_drawn_lines(cam, rng):
    """Monte Carlo: lines drawn from each pixel's 4 x 4 covariance cross the plane of the point's
    depth with a 2D scatter whose mean square is 2 ray_sigma_at^2 (the isotropic sigma is the RMS
    over the two axes), at depths within and beyond the calibrated range.

    Margin: 4000 draws per point give the mean square to <= sqrt(2 / 4000) = 2.2 % (one axis
    dominant), the sigma to 1.1 %: 5 % per point is 4.5 standard errors, 1.5 % pooled over the 60
    points."""
    h, w = cam.lines.shape[:2]
    uv = np.column_stack([rng.permutation(60), rng.integers(0, 50, 60)]).astype(float)
    C = random_covariance(rng, h, w).astype(float)
    C[uv[:, 1].astype(int), uv[:, 0].astype(int)] = line_fit_covariance(rng, len(uv))
    model = RaxelCamera(cam.lines, cam.valid, None, C)
    z = rng.uniform(50, 900, len(uv))
    lines = model.interpolate(uv)
    X = np.column_stack([lines[:, 0] + lines[:, 2] * z, lines[:, 1] + lines[:, 3] * z, z])  # on the rays
    draws = np.array([rng.multivariate_normal(np.zeros(4), c, 4000) for c in model.line_covariance(uv)])
    lateral = draws[..., :2] + draws[..., 2:] * z[:, None, None]  # (60, 4000, 2) offset at depth z
    ms = np.mean(np.sum(lateral**2, axis=2), axis=1)
    sigma = model.ray_sigma_at(uv, X)
    ratio = np.sqrt(ms / (2 * sigma**2))
    assert np.all(np.abs(ratio - 1) < 0.05), ratio
    assert abs(np.sqrt(np.mean(ms) / np.mean(2 * sigma**2)) - 1) < 0.015
    # the test has the power to tell: without the origin-slope cross terms sigma is 2.1-2.5x off (seeds 1, 2, 12345)
    Cu = model.line_covariance(uv)
    naive = np.sqrt((Cu[:, 0, 0] + Cu[:, 1, 1] + z**2 * (Cu[:, 2, 2] + Cu[:, 3, 3])) / 2)
    assert np.median(naive / sigma) > 1.5


def test_scaled_keeps_the_lens(lens):
    full = field_of(lens)
    half = full.scaled(0.5)
    assert half.image_size == (80, 60)
    uv = np.array([[10.0, 10.0], [40.0, 30.0], [70.0, 50.0]])
    _, d = half.pixel_to_ray(uv)
    _, d0 = lens.pixel_to_ray((uv + 0.5) * 2 - 0.5)
    assert np.allclose(d, d0, atol=1e-5)


def random_covariance(rng, h, w):
    """(h, w, 4, 4) positive-definite line covariances that differ from pixel to pixel."""
    G = rng.normal(size=(h, w, 4, 4)) * np.array([3e-3, 3e-3, 1e-5, 1e-5])[:, None]
    return (G @ np.swapaxes(G, -1, -2)).astype(np.float32)


@pytest.mark.parametrize("factor", [3.0, 1 / 3])
def test_scaled_keeps_the_covariance_at_coincident_centres(lens, rng, factor, tmp_path):
    """Up by 3 every third new centre is an old one, down by 3 every new centre is; there the
    covariance is the original one, bit for bit, and it survives save/load."""
    w, h = 60, 45  # divisible by 3: the pixel edges of both grids align
    base = field_of(truth_lens((w, h)), hole=(slice(20, 24), slice(30, 33)))
    C = random_covariance(rng, h, w)
    model = RaxelCamera(base.lines, base.valid, base.rms_mm, C)
    scaled = model.scaled(factor)
    W, H = scaled.image_size
    assert (W, H) == (round(w * factor), round(h * factor)) and scaled.covariance is not None
    if factor > 1:
        new = np.mgrid[1:H:3, 1:W:3].reshape(2, -1)[::-1].T  # (u, v) of the coincident new centres
        old = (new - 1) // 3
    else:
        new = np.mgrid[0:H, 0:W].reshape(2, -1)[::-1].T
        old = 3 * new + 1
    keep = model.valid[old[:, 1], old[:, 0]]
    assert keep.mean() > 0.9
    np.testing.assert_array_equal(scaled.line_covariance(new[keep]), model.line_covariance(old[keep]))
    path = tmp_path / "scaled.h5"
    scaled.save(path)
    back = load_camera(path)
    np.testing.assert_array_equal(back.covariance, scaled.covariance)
    np.testing.assert_array_equal(back.line_covariance(new[keep]), model.line_covariance(old[keep]))


def test_scaled_covariance_between_centres_is_the_mean_not_shrunk(lens, rng):
    """Halving: each new pixel covers 2 x 2 old ones and gets their mean covariance (not a quarter
    of it), which is positive definite; pixels next to the hole average only the valid ones."""
    w, h = 40, 30
    base = field_of(truth_lens((w, h)), hole=(slice(10, 12), slice(20, 22)))
    C = random_covariance(rng, h, w).astype(float)
    model = RaxelCamera(base.lines, base.valid, None, C)
    half = model.scaled(0.5)
    got = half.line_covariance([[4, 3]])[0]
    np.testing.assert_allclose(got, C[6:8, 8:10].mean(axis=(0, 1)), rtol=1e-5)
    assert np.all(np.linalg.eigvalsh(got) > 0)
    assert not half.valid[5, 10]  # the hole: no line, no covariance
    assert np.isnan(half.line_covariance([[10, 5]])).all()
    # (20, 10) is in the hole: the other three neighbours share the weight
    packed = model._covariance_at([[19.5, 9.5]])[0]
    three = np.array([C[9, 19], C[9, 20], C[10, 19]]).mean(axis=0)
    np.testing.assert_allclose(packed, three[np.triu_indices(4)], rtol=1e-5)


def test_bad_arrays_are_refused(cam):
    with pytest.raises(ValueError, match="lines must be"):
        RaxelCamera(np.zeros((4, 4, 3)), np.ones((4, 4), bool))
    with pytest.raises(ValueError, match="valid must be"):
        RaxelCamera(np.zeros((4, 4, 4)), np.ones((4, 5), bool))
