"""from_pixels on the simulated rig (non-central truth models) and on the real caliscope 4-camera data."""

import csv
import tomllib
from collections import defaultdict

import numpy as np
import pytest

from conftest import shared_data
from rigs import PinholeCamera, Rig, RigCamera, invert, load_rig, make_transform
from triangulate import covariance_from_pixels, from_pixels, pixel_ray_sigma, rays_from_pixels


@pytest.fixture(scope="module")
def rig():
    return load_rig().scaled(0.25)


def bin_points(rng, n):
    return np.column_stack([rng.uniform(-150, 150, n), rng.uniform(-100, 100, n), rng.uniform(0, 150, n)])


def test_projected_points_come_back(rig, rng):
    X = bin_points(rng, 400)
    kp = {n: rig.project(n, X) for n in rig.names}
    x, rmse, info = from_pixels(rig, kp, return_info=True)
    seen = info.n_rays >= 2
    assert seen.mean() > 0.9
    np.testing.assert_allclose(x[seen], X[seen], atol=1e-6)
    assert np.nanmax(rmse) < 1e-6


def test_unseen_rows_and_one_camera(rig, rng):
    X = bin_points(rng, 10)
    kp = {n: rig.project(n, X) for n in rig.names}
    kp["cam1"][:5] = np.nan
    kp["cam2"][:5] = np.nan
    x, rmse, info = from_pixels(rig, kp, return_info=True)
    assert np.isnan(x[:5]).all() and (info.status[:5] == 1).all()
    assert np.isfinite(x[5:]).all()
    o, d = rays_from_pixels(rig, kp)
    assert o.shape == (10, 3, 3) and np.isnan(d[:5, 1:]).all()


def test_pixel_noise_covariance_matches_monte_carlo(rig, rng):
    X = bin_points(rng, 1)
    clean = {n: rig.project(n, X) for n in rig.names}
    sigma = 0.3
    trials = np.array([from_pixels(rig, {n: uv + rng.normal(0, sigma, uv.shape) for n, uv in clean.items()})[0][0]
                       for _ in range(1500)])
    cov = covariance_from_pixels(rig, clean, X, sigma, calibration=False)[0]
    np.testing.assert_allclose(np.std(trials, axis=0), np.sqrt(np.diag(cov)), rtol=0.12)
    s_rad, s_mm = pixel_ray_sigma(rig["cam0"].model, clean["cam0"], 1.0)
    f = rig["cam0"].model.pinhole.K[0, 0]
    assert s_rad[0] == pytest.approx(1 / f, rel=0.1) and s_mm[0] < 1e-3


def test_covariance_counts_only_the_rays_used(rig, rng):
    X = bin_points(rng, 20)
    kp = {n: rig.project(n, X) for n in rig.names}
    kp["cam2"] = kp["cam2"] + 40.0  # a gross outlier in one camera: the robust solve drops it
    x, _, info = from_pixels(rig, kp, return_info=True, max_rmse_mm=0.5)
    ok = info.n_rays == 2
    assert ok.mean() > 0.8 and not info.used[ok, 2].any()
    used = covariance_from_pixels(rig, kp, x, 0.3, weights=info.used.astype(float), calibration=False)
    all_rays = covariance_from_pixels(rig, kp, x, 0.3, calibration=False)
    # two rays constrain the point less than three: the honest covariance is larger
    assert np.all(np.trace(used[ok], axis1=1, axis2=2) > np.trace(all_rays[ok], axis1=1, axis2=2))
    clean = {n: uv for n, uv in kp.items() if n != "cam2"}
    np.testing.assert_allclose(used[ok], covariance_from_pixels(rig, {**clean, "cam2": np.full_like(kp["cam2"], np.nan)}, x, 0.3,
                                                                calibration=False)[ok])


def test_bad_keypoints_raise(rig):
    with pytest.raises(KeyError, match="rig has no camera 'camX'"):
        from_pixels(rig, {"camX": np.zeros((2, 2))})
    with pytest.raises(ValueError, match="same number of keypoints"):
        from_pixels(rig, {"cam0": np.zeros((2, 2)), "cam1": np.zeros((3, 2))})
    with pytest.raises(ValueError, match=r"keypoints\['cam0'\] must be \(N, 2\)"):
        from_pixels(rig, {"cam0": np.zeros((2, 3))})
    with pytest.raises(ValueError, match="no keypoints"):
        from_pixels(rig, {})
    w, h = rig["cam0"].model.image_size
    with pytest.raises(ValueError, match=rf"camera 'cam0': 2 outside its {w}x{h} image: row 0 at \(-3.0, -2.0\), row 2"):
        from_pixels(rig, {"cam0": np.array([[-3.0, -2.0], [10, 10], [w + 5.0, 3], [np.nan, np.nan]]),
                          "cam1": np.full((4, 2), 10.0)})


def test_cli_refuses_keypoints_outside_the_image(rig, tmp_path, capsys):
    """Full-resolution keypoints given to a 1/4-scale rig used to give '0/3 triangulated', exit 0."""
    import json

    import cli
    from rigs import save_rig

    save_rig(rig, tmp_path / "rig.toml")
    w, h = rig["cam0"].model.image_size
    cameras = {"cam0": {"a": [5000.0, 3000.0], "b": [10.0, 10.0]}, "cam1": {"a": [100.0, 100.0], "b": [20.0, 20.0]}}
    (tmp_path / "kp.json").write_text(json.dumps({"format": "raxel.keypoints", "version": 1, "cameras": cameras}))
    assert cli.main(["triangulate", "--rig", str(tmp_path / "rig.toml"), str(tmp_path / "kp.json"), "-o", str(tmp_path / "p.json")]) == 2
    err = capsys.readouterr().err
    assert f"'a' at (5000.0, 3000.0)" in err and f"{w}x{h}" in err and "cam0" in err and "kp.json" in err
    assert not (tmp_path / "p.json").exists()


def caliscope_rig(folder):
    """Caliscope's calibration as pinhole models; its rotation/translation are camera_from_world in metres."""
    data = tomllib.loads((folder / "camera_array.toml").read_text())
    cams = {}
    for key, c in data["cameras"].items():
        model = PinholeCamera(tuple(c["size"]), np.array(c["matrix"]), np.array(c["distortions"]))
        camera_from_world = make_transform(np.array(c["rotation"]), 1000.0 * np.array(c["translation"]))
        cams[f"cam{key}"] = RigCamera(f"cam{key}", model, invert(camera_from_world))
    return Rig(cams)


def test_caliscope_real_charuco_lengths_match_the_published_figure():
    folder = shared_data("caliscope-4cam")
    rig = caliscope_rig(folder)
    obs = defaultdict(dict)
    with open(folder / "xy_CHARUCO.csv") as f:
        for r in csv.DictReader(f):
            obs[(int(r["sync_index"]), int(r["keypoint_id"]))][f"cam{r['cam_id']}"] = (float(r["img_loc_x"]), float(r["img_loc_y"]))
    keys = sorted(obs)
    kp = {n: np.full((len(keys), 2), np.nan) for n in rig.names}
    for i, k in enumerate(keys):
        for n, uv in obs[k].items():
            kp[n][i] = uv
    x, rmse, info = from_pixels(rig, kp, return_info=True)
    index = {k: i for i, k in enumerate(keys)}
    lengths = []
    for (sync, corner), i in index.items():  # 3 x 4 inner corners, row-major: neighbours +1 (same row) and +3
        for nb in ([corner + 1] if corner % 3 != 2 else []) + [corner + 3]:
            j = index.get((sync, nb))
            if j is not None and np.isfinite(x[i]).all() and np.isfinite(x[j]).all():
                lengths.append(np.linalg.norm(x[i] - x[j]))
    lengths = np.array(lengths)
    # published (PROVENANCE.md): 923 adjacent pairs, 53.85 +- 0.81 mm, RMSE against 54 mm 0.82 mm
    assert len(lengths) == 923
    assert lengths.mean() == pytest.approx(53.85, abs=0.01)
    assert lengths.std() == pytest.approx(0.81, abs=0.01)
    assert np.sqrt(np.mean((lengths - 54.0) ** 2)) == pytest.approx(0.82, abs=0.01)
    assert (info.status == 0).all()


class UncertainPinhole(PinholeCamera):
    """A pinhole that reports its calibration uncertainty per ray (the ray_sigma protocol)."""

    def ray_sigma(self, uv):
        return np.full(len(uv), 1e-4), np.full(len(uv), 0.05)


def test_model_ray_uncertainty_enters_the_covariance(rig, rng):
    X = bin_points(rng, 3)
    cams = {n: RigCamera(n, UncertainPinhole(c.model.image_size, c.model.pinhole.K, c.model.pinhole.dist), c.rig_from_camera)
            for n, c in rig.cameras.items()}
    urig = Rig(cams)
    kp = {n: urig.project(n, X) for n in urig.names}
    cov_model = covariance_from_pixels(urig, kp, X)
    cov_both = covariance_from_pixels(urig, kp, X, 0.5)
    cov_pixels = covariance_from_pixels(rig, kp, X, 0.5, calibration=False)
    tr = lambda c: np.trace(c, axis1=1, axis2=2)  # noqa: E731
    assert np.all(tr(cov_model) > 0)
    np.testing.assert_allclose(tr(cov_both), tr(cov_model) + tr(cov_pixels), rtol=0.05)
    with pytest.raises(ValueError, match="no ray uncertainty"):
        covariance_from_pixels(rig, kp, X, calibration=False)


def test_raxel_line_covariance_enters_the_covariance(rig, rng):
    """A raxel model's per-ray line covariance is taken at each point's depth (ray_sigma_at)."""
    from rigs import RaxelCamera
    from rigs.raxel_camera import lines_from_rays
    from triangulate import point_covariance

    cams = {}
    for n, c in rig.cameras.items():
        w, h = c.model.image_size
        o, d = c.model.pixel_to_ray(c.model.pixel_grid())
        C = np.zeros((h, w, 4, 4))
        C[..., 0, 0] = C[..., 1, 1] = 1e-4      # 10 um at z = 0 ...
        C[..., 2, 2] = C[..., 3, 3] = 1e-10     # ... and 10 urad
        cams[n] = RigCamera(n, RaxelCamera(lines_from_rays(o, d).reshape(h, w, 4), np.ones((h, w), bool), None, C),
                            c.rig_from_camera)
    rrig = Rig(cams)
    X = bin_points(rng, 4)
    kp = {n: rrig.project(n, X) for n in rrig.names}
    points, _ = from_pixels(rrig, kp)
    cov = covariance_from_pixels(rrig, kp, points)
    origins, directions = rays_from_pixels(rrig, kp)
    z = np.stack([(X - rrig.rig_from_camera(n)[:3, 3]) @ rrig.rig_from_camera(n)[:3, :3][:, 2] for n in rrig.names], 1)
    # the line moves by 10 um + 10 urad * z in the camera's x and y at the point's depth z (not along z)
    R = np.stack([rrig.rig_from_camera(n)[:3, :3] for n in rrig.names])
    S = (1e-4 + 1e-10 * z**2)[:, :, None, None] * (R @ np.diag([1.0, 1.0, 0.0]) @ np.swapaxes(R, 1, 2))[None]
    expected = point_covariance(origins, directions, points, ray_covariance=S)
    np.testing.assert_allclose(cov, expected, rtol=1e-5)
    # a tilted ray moved sideways in the camera plane moves less perpendicular to itself: the
    # isotropic sigma of ray_sigma_at, taken perpendicular to the ray, overstates the covariance
    isotropic = point_covariance(origins, directions, points, sigma_mm=np.sqrt(1e-4 + 1e-10 * z**2))
    assert np.all(np.trace(cov, axis1=1, axis2=2) < np.trace(isotropic, axis1=1, axis2=2))
    # a raxel model without a covariance is refused by name, not taken as perfect
    bare = rrig.with_cameras(cam1=RigCamera("cam1", RaxelCamera(rrig["cam1"].model.lines, rrig["cam1"].model.valid),
                                            rrig.rig_from_camera("cam1")))
    with pytest.raises(ValueError, match="camera 'cam1' \\(RaxelCamera\\) has no calibration covariance"):
        covariance_from_pixels(bare, kp, points, 0.5)


def test_expected_rmse_matches_the_noise(rig, rng):
    """With keypoint noise sigma alone, the mean squared RMSE is the expected RMSE squared."""
    from triangulate import expected_rmse_mm

    X = bin_points(rng, 2000)
    sigma = 0.5
    kp = {n: rig.project(n, X) + rng.normal(0, sigma, (len(X), 2)) for n in rig.names}
    x, rmse, info = from_pixels(rig, kp, return_info=True)
    expected = expected_rmse_mm(rig, kp, x, sigma, used=info.used)
    ok = np.isfinite(expected) & (info.status == 0)
    assert ok.mean() > 0.8
    assert np.mean(rmse[ok] ** 2) / np.mean(expected[ok] ** 2) == pytest.approx(1.0, abs=0.1)
    assert np.quantile(rmse[ok] / expected[ok], 0.999) < 5  # the command's default limit
    with pytest.raises(ValueError, match="sigma_px must be > 0"):
        expected_rmse_mm(rig, kp, x, 0.0)
