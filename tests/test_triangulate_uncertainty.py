"""Calibration covariance of rays into the weighted triangulation and its point covariance, against
Monte Carlo over ray perturbations and finite differences."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rigs import RaxelCamera, Rig, RigCamera, invert, load_rig, make_transform, transform_points
from rigs.raxel_camera import lines_from_rays
from triangulate import (
    closest_point, covariance_from_pixels, point_covariance, ray_covariances, rays_from_pixels, weighted_from_pixels,
)


def random_line_covariance(rng, shape, scale=(0.03, 0.003, 6e-5, 6e-6)):
    """(*shape, 4, 4) random positive-definite covariances of (ox, oy, a, b) (mm^2, mm, 1), position
    and slope correlated, ~10x larger in x than in y (anisotropic, as a screen's pitch error can make it)."""
    G = rng.normal(size=shape + (4, 4)) * np.asarray(scale)[:, None]
    return G @ np.swapaxes(G, -1, -2)


@pytest.fixture(scope="module")
def raxel_rig():
    """The simulated truth rig at 1/4 scale as raxel models, with a different covariance at every pixel."""
    rng = np.random.default_rng(3)
    rig = load_rig().scaled(0.25)
    cams = {}
    for n, c in rig.cameras.items():
        w, h = c.model.image_size
        o, d = c.model.pixel_to_ray(c.model.pixel_grid())
        model = RaxelCamera(lines_from_rays(o, d).reshape(h, w, 4), np.ones((h, w), bool), None,
                            random_line_covariance(rng, (h, w)))
        cams[n] = RigCamera(n, model, c.rig_from_camera)
    return Rig(cams)


def perturbed_rays(rig, keypoints, rng, trials):
    """Rays (trials * N, C, 3) of ``keypoints`` with each line moved by a draw from its pixel's covariance."""
    origins, directions = [], []
    for name, uv in keypoints.items():
        model, T = rig[name].model, rig.rig_from_camera(name)
        L = model.interpolate(uv)
        C = model.line_covariance(uv)
        dL = np.einsum("nij,tnj->tni", np.linalg.cholesky(C), rng.normal(size=(trials, len(uv), 4)))
        ox, oy, a, b = np.moveaxis(L[None] + dL, -1, 0)
        o_cam = np.stack([ox, oy, np.zeros_like(ox)], -1)
        d_cam = np.stack([a, b, np.ones_like(a)], -1)
        origins.append(o_cam @ T[:3, :3].T + T[:3, 3])
        directions.append(d_cam @ T[:3, :3].T)
    return np.stack(origins, -2).reshape(-1, len(keypoints), 3), np.stack(directions, -2).reshape(-1, len(keypoints), 3)


def test_point_scatter_matches_the_reported_covariance(raxel_rig, rng):
    """Monte Carlo: rays drawn from their line covariances scatter the weighted points as reported,
    chi-square consistent: E[e^T C^-1 e] = 3 per point and the whitened scatter is the identity."""
    X = np.array([[-60.0, 30, 40], [0, 0, 80], [50, -20, 120], [90, 60, 20], [-100, -50, 100]])
    kp = {n: raxel_rig.project(n, X) for n in raxel_rig.names}
    result = weighted_from_pixels(raxel_rig, kp)
    np.testing.assert_allclose(result.points, X, atol=1e-6)
    assert (result.info.n_rays == 3).all()
    trials = 3000
    o, d = perturbed_rays(raxel_rig, kp, rng, trials)
    x, _ = closest_point(o, d, np.tile(result.weights, (trials, 1)))
    e = (x.reshape(trials, len(X), 3) - X)
    Cinv = np.linalg.inv(result.covariance)
    d2 = np.einsum("tni,nij,tnj->tn", e, Cinv, e)
    # each point: mean of a chi-square(3) over 3000 draws, sd sqrt(6 / 3000) = 0.045
    np.testing.assert_allclose(d2.mean(axis=0), 3.0, atol=4 * np.sqrt(6 / trials))
    L = np.linalg.cholesky(Cinv)
    for i in range(len(X)):
        white = e[:, i] @ L[i]
        eig = np.linalg.eigvalsh(white.T @ white / trials)
        assert np.all(np.abs(eig - 1) < 5 * np.sqrt(2 / trials)), eig
    # the test has the power to tell: an isotropic sigma per ray (ray_sigma_at) misses the anisotropy
    o0, d0 = rays_from_pixels(raxel_rig, kp)
    s = np.stack([raxel_rig[n].model.ray_sigma_at(kp[n], transform_points(invert(raxel_rig.rig_from_camera(n)), X))
                  for n in raxel_rig.names], 1)
    iso = np.linalg.inv(point_covariance(o0, d0, X, result.weights, sigma_mm=s))
    assert np.all(np.abs(np.einsum("tni,nij,tnj->tn", e, iso, e).mean(axis=0) - 3) > 10 * np.sqrt(6 / trials))


def test_the_weighting_beats_equal_weights_when_one_camera_is_worse(raxel_rig):
    """A camera whose calibration is 100x more uncertain gets less weight: the weighted point's
    covariance is smaller than the equal-weight one's (which covariance_from_pixels gives too)."""
    rng = np.random.default_rng(5)
    worse = raxel_rig["cam1"].model
    C = worse.covariance.astype(float) * 100.0
    rig = raxel_rig.with_cameras(cam1=RigCamera("cam1", RaxelCamera(worse.lines, worse.valid, None, C),
                                                raxel_rig.rig_from_camera("cam1")))
    X = np.column_stack([rng.uniform(-80, 80, 20), rng.uniform(-60, 60, 20), rng.uniform(20, 120, 20)])
    kp = {n: rig.project(n, X) for n in rig.names}
    result = weighted_from_pixels(rig, kp)
    equal = covariance_from_pixels(rig, kp, result.points)
    tr = lambda c: np.trace(c, axis1=1, axis2=2)  # noqa: E731
    ok = result.info.n_rays == 3
    assert ok.mean() > 0.8
    assert np.all(tr(result.covariance[ok]) < tr(equal[ok]))
    assert np.all(result.weights[ok, 1] < result.weights[ok, 0] / 10)
    # keypoint noise adds to every ray: the covariance grows, the points stay
    noisy = weighted_from_pixels(rig, kp, 0.5)
    np.testing.assert_allclose(noisy.points[ok], result.points[ok], atol=1e-6)
    assert np.all(tr(noisy.covariance[ok]) > tr(result.covariance[ok]))


def test_missing_covariance_is_refused_by_name(raxel_rig):
    X = np.array([[0.0, 0, 80]])
    kp = {n: raxel_rig.project(n, X) for n in raxel_rig.names}
    model = raxel_rig["cam2"].model
    C = model.covariance.astype(float)
    uv = np.rint(kp["cam2"][0]).astype(int)
    C[uv[1], uv[0]] = np.nan  # unknown at the keypoint's pixel
    holed = raxel_rig.with_cameras(cam2=RigCamera("cam2", RaxelCamera(model.lines, model.valid, None, C),
                                                  raxel_rig.rig_from_camera("cam2")))
    with pytest.raises(ValueError, match=r"camera 'cam2' \(RaxelCamera\): no calibration covariance at 1 of its keypoints"):
        weighted_from_pixels(holed, kp)
    pinhole = load_rig().scaled(0.25)
    with pytest.raises(ValueError, match="'cam0' .*'cam1' .*'cam2' .* have no calibration covariance"):
        weighted_from_pixels(pinhole, kp)
    with pytest.raises(ValueError, match="sigma_px must be a number or"):
        ray_covariances(raxel_rig, kp, X, np.ones(5))


def constant_camera(rig_from_camera, X, C, tilt):
    """A 4 x 4 raxel model whose every pixel holds one line through the rig-frame point X, with
    covariance C (4, 4); ``tilt`` (2,) moves its slopes off the camera centre (a non-central line)."""
    Xc = np.linalg.solve(rig_from_camera, np.append(X, 1.0))[:3]
    ab = Xc[:2] / Xc[2] + tilt
    line = np.concatenate([Xc[:2] - ab * Xc[2], ab])  # passes through Xc
    return RaxelCamera(np.broadcast_to(line, (4, 4, 4)).copy(), np.ones((4, 4), bool), None, np.broadcast_to(C, (4, 4, 4, 4)))


@settings(max_examples=25)
@given(st.integers(2, 4), st.integers(0, 2**31 - 1))
def test_covariance_is_the_first_order_propagation(n_cams, seed):
    """Property: for any cameras, line covariances and weights, the reported covariance is
    sum_i J_i C_i J_i^T with J_i = d(point) / d(line_i) by central differences of the solve."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-50, 50, 3) + [0, 0, 300]
    cams, Cs = {}, []
    for i in range(n_cams):
        centre = rng.uniform(-200, 200, 3) * [1, 1, 0.3]
        z = X - centre
        z /= np.linalg.norm(z)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(z, x), z])
        R = R @ make_transform(_small_rotation(rng), np.zeros(3))[:3, :3]  # the point off the optical axis
        T = make_transform(R, centre)
        Cs.append(random_line_covariance(rng, ()))
        cams[f"c{i}"] = RigCamera(f"c{i}", constant_camera(T, X, Cs[-1], rng.uniform(-0.02, 0.02, 2)), T)
    rig = Rig(cams)
    kp = {n: np.array([[1.5, 1.5]]) for n in rig.names}
    o, d = rays_from_pixels(rig, kp)
    w = rng.uniform(0.2, 5.0, (1, n_cams))
    x0, _ = closest_point(o, d, w, allow_behind=True)
    assert np.allclose(x0[0], X, atol=1e-6)
    cov = covariance_from_pixels(rig, kp, x0, weights=w)[0]
    expected = np.zeros((3, 3))
    for i, name in enumerate(rig.names):
        model, T = rig[name].model, rig.rig_from_camera(name)
        L = model.lines[0, 0]
        J = np.zeros((3, 4))
        for k in range(4):
            h = 1e-6 * max(1.0, abs(L[k]))
            xs = []
            for sign in (1, -1):
                Lk = L.copy()
                Lk[k] += sign * h
                oi = T[:3, :3] @ [Lk[0], Lk[1], 0.0] + T[:3, 3]
                di = T[:3, :3] @ [Lk[2], Lk[3], 1.0]
                o2, d2 = o.copy(), d.copy()
                o2[0, i], d2[0, i] = oi, di / np.linalg.norm(di)
                xs.append(closest_point(o2, d2, w, allow_behind=True)[0][0])
            J[:, k] = (xs[0] - xs[1]) / (2 * h)
        expected += J @ Cs[i] @ J.T
    np.testing.assert_allclose(cov, expected, rtol=1e-4, atol=1e-12 * np.abs(expected).max())


def _small_rotation(rng):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rng.uniform(-0.3, 0.3, 3)).as_matrix()


def _keypoints_file(path, rig, X):
    import json

    cams = {n: {f"p{i}": uv.tolist() for i, uv in enumerate(rig.project(n, X))} for n in rig.names}
    path.write_text(json.dumps({"format": "raxel.keypoints", "version": 1, "cameras": cams}))
    return path


def test_cli_triangulate_weights_by_the_calibration_covariance(raxel_rig, tmp_path, capsys):
    """Raxel models with covariance: points.json says how the rays were weighted and holds the
    covariance of the weighted solution, even without --pixel-sigma; pinhole models: equal weights,
    keypoint noise only, and both the file and the output say so."""
    import json

    import cli
    from rigs import save_rig

    cams = {}
    for n in raxel_rig.names:
        raxel_rig[n].model.save(tmp_path / f"{n}.h5")
        cams[n] = RigCamera(n, raxel_rig[n].model, raxel_rig.rig_from_camera(n), tmp_path / f"{n}.h5")
    save_rig(Rig(cams), tmp_path / "raxel.toml")
    X = np.array([[-60.0, 30, 40], [0, 0, 80], [50, -20, 120]])
    kp = _keypoints_file(tmp_path / "kp.json", raxel_rig, X)
    out = tmp_path / "points.json"
    assert cli.main(["triangulate", "--rig", str(tmp_path / "raxel.toml"), str(kp), "-o", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["format"] == "raxel.points" and data["version"] == 1
    assert data["uncertainty"] == {"weights": "calibration", "covariance_includes": ["calibration"], "pixel_sigma": None,
                                   "cameras_without_covariance": []}
    expected = weighted_from_pixels(raxel_rig, {n: raxel_rig.project(n, X) for n in raxel_rig.names})
    for i in range(3):
        p = data["points"][f"p{i}"]
        np.testing.assert_allclose(p["xyz"], X[i], atol=1e-4)
        np.testing.assert_allclose(p["covariance_mm2"], expected.covariance[i], rtol=1e-4)
    assert "calibration only: give --pixel-sigma" in capsys.readouterr().out
    assert cli.main(["triangulate", "--rig", str(tmp_path / "raxel.toml"), str(kp), "-o", str(out), "--pixel-sigma", "0.2"]) == 0
    data = json.loads(out.read_text())
    assert data["uncertainty"]["covariance_includes"] == ["calibration", "keypoint noise"]
    assert np.trace(data["points"]["p0"]["covariance_mm2"]) > np.trace(expected.covariance[0])

    pinhole = load_rig().scaled(0.25)
    save_rig(pinhole, tmp_path / "pinhole.toml")
    kp = _keypoints_file(tmp_path / "kp2.json", pinhole, X)
    assert cli.main(["triangulate", "--rig", str(tmp_path / "pinhole.toml"), str(kp), "-o", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["uncertainty"]["weights"] == "equal" and data["uncertainty"]["covariance_includes"] == []
    assert data["uncertainty"]["cameras_without_covariance"] == pinhole.names
    assert all("covariance_mm2" not in p for p in data["points"].values())
    assert "no calibration covariance in the model, rays equally weighted" in capsys.readouterr().out
    assert cli.main(["triangulate", "--rig", str(tmp_path / "pinhole.toml"), str(kp), "-o", str(out), "--pixel-sigma", "0.2"]) == 0
    data = json.loads(out.read_text())
    assert data["uncertainty"]["covariance_includes"] == ["keypoint noise"]
    assert all(np.all(np.linalg.eigvalsh(p["covariance_mm2"]) > 0) for p in data["points"].values())
    assert "from the 0.2 px keypoint noise only" in capsys.readouterr().out


def test_keypoints_at_the_edge_of_the_field_get_their_noise_sigma(raxel_rig):
    """A keypoint on the last calibrated column: the pixel one on has no ray, the one before does."""
    model = raxel_rig["cam0"].model
    w, h = model.image_size
    valid = model.valid.copy()
    valid[:, w // 2:] = False
    half = RaxelCamera(model.lines, valid, None, model.covariance)
    uv = np.array([[w // 2 - 1.0, h / 2], [w // 4, h / 2]])
    from triangulate import pixel_ray_sigma

    rad, mm = pixel_ray_sigma(half, uv, 1.0)
    rad0, mm0 = pixel_ray_sigma(model, uv, 1.0)
    assert np.all(np.isfinite(rad)) and np.all(np.isfinite(mm))
    np.testing.assert_allclose(rad, rad0, rtol=0.02)
