"""raxel validate aruco checks everything the target defines: all pairs of corners against their
nominal distance (a scale error is the slope of length error against length), the board's shape
against the corners' covariance (the verdict), the declared layout against the detections, and
the dictionary when nothing is found."""

import json
from dataclasses import replace

import numpy as np
import pytest

import cli
from rigs import load_rig, save_rig
from rigs.simulate import Sensor
from rigs.target import Target, render_target, save_target
from triangulate.board_fit import board_shape_fit
from triangulate.length_checks import all_pairs, fit_scale
from triangulate.shots import simulate_validation_shots, target_poses_in_bin

TARGET = Target(type="aruco-grid", dictionary="DICT_4X4_50", markers=(4, 3), marker_mm=40.0, separation_mm=10.0, name="t")


@pytest.fixture(autouse=True)
def quiet(monkeypatch):
    monkeypatch.setenv("RAXEL_PROGRESS", "0")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The demo-sized truth rig (1/8 scale, 507x380) and 3 simulated shots of the 4 x 3 grid."""
    root = tmp_path_factory.mktemp("checks")
    rig = load_rig().scaled(0.125)
    save_rig(rig, root / "rig.toml")
    save_target(TARGET, root / "target.toml")
    fx = rig["cam0"].model.pinhole.K[0, 0]
    rng = np.random.default_rng(7)
    simulate_validation_shots(rig, render_target(TARGET, 2 * 25.4 * fx / 600.0), target_poses_in_bin(TARGET, 3, rng),
                              root / "cap", rng, sensor=Sensor(blur_sigma_px=0.5), target_text=TARGET.to_toml())
    return root


def _validate(root, target_path, out):
    return cli.main(["validate", "aruco", "--rig", str(root / "rig.toml"), "--target", str(target_path),
                     str(root / "cap"), "-o", str(out)])


# -- the statistics against closed forms / Monte Carlo ------------------------------------------


def _board(n_shots=2):
    ids, pts = TARGET.features()
    shot = np.repeat([f"s{k}" for k in range(n_shots)], len(pts))
    return shot, np.tile(pts, (n_shots, 1))


def test_slope_and_its_sigma_against_monte_carlo():
    """Points with a known anisotropic covariance (depth 3x the lateral sigma), scaled by 1 + k:
    the fitted slope is k, and its standard error (propagated through the correlated pairs) is the
    Monte-Carlo scatter of the slope within 10 %."""
    rng = np.random.default_rng(0)
    shot, nom = _board()
    C = np.diag([0.02, 0.02, 0.06]) ** 2
    cov = np.broadcast_to(C, (len(nom), 3, 3))
    k = -0.003
    slopes, sigmas = [], []
    for _ in range(300):
        xyz = nom * (1 + k) + rng.normal(size=nom.shape) * np.sqrt(np.diag(C))
        fit = fit_scale(all_pairs(shot, xyz, nom), cov)
        slopes.append(fit.slope)
        sigmas.append(fit.slope_sigma)
    slopes = np.array(slopes)
    assert abs(slopes.mean() - k) < 4 * slopes.std() / np.sqrt(len(slopes))
    assert 0.9 < np.median(sigmas) / slopes.std() < 1.1, (np.median(sigmas), slopes.std())


def test_shape_fit_chi_square_follows_its_dof():
    """A rigidly moved board with correlated-axis noise of known covariance: chi2 / dof about 1
    (within 4 sigma of its chi-square spread), the similarity fit's scale unbiased; a 0.3 % scaled
    board inflates the rigid fit only."""
    from rigs import make_transform, rotvec_to_matrix, transform_points

    rng = np.random.default_rng(1)
    shot, nom = _board(3)
    A = rng.normal(size=(3, 3)) * 0.02
    C = A @ A.T + np.eye(3) * 1e-4
    L = np.linalg.cholesky(C)
    T = make_transform(rotvec_to_matrix([0.3, -0.2, 1.0]), [10.0, -20.0, 300.0])
    cov = np.broadcast_to(C, (len(nom), 3, 3))
    q = []
    for _ in range(40):
        xyz = transform_points(T, nom) + rng.normal(size=nom.shape) @ L.T
        fit = board_shape_fit(shot, xyz, nom, cov)
        q.append(fit.chi2 / fit.dof)
    dof = fit.dof
    assert abs(np.mean(q) - 1) < 4 * np.sqrt(2 / dof) / np.sqrt(len(q)), np.mean(q)
    scaled = board_shape_fit(shot, transform_points(T, nom * 1.003) + rng.normal(size=nom.shape) @ L.T, nom, cov)
    assert scaled.normalized_rms > 3 and scaled.normalized_rms_similarity < 1.3
    assert all(abs(s - 1.003) < 1e-4 for s in scaled.scale.values())


# -- the command on rendered shots ------------------------------------------------------------


def test_correct_target_slope_within_3_sigma_and_within_the_noise(scene, tmp_path, capsys):
    out = tmp_path / "r"
    assert _validate(scene, scene / "target.toml", out) == 0
    text = capsys.readouterr().out
    s = json.loads((out / "validation.json").read_text())
    fit = s["scale_fit"]
    assert abs(fit["slope_ppm"]) < 3 * fit["slope_sigma_ppm"] and not fit["significant"], fit
    assert fit["slope_sigma_ppm"] < 100  # 3 shots of 48 corners, ~0.02 mm each, 236 mm diagonal: measured 15 ppm
    pe = s["pair_length_error_mm"]
    assert pe["pairs"] == 3 * 48 * 47 // 2 and abs(pe["max_nominal_mm"] - np.hypot(190, 140)) < 1e-3
    assert s["edges"] == 3 * 48 and "length_error_mm" in s  # the per-side statistics stay
    assert (out / "length_error_vs_length.png").stat().st_size > 1000
    v = s["verdict"]
    assert v["status"] == "within the noise" and v["dof"] == 3 * (3 * 48 - 6) and 0.7 < v["normalized_rms"] < 1.5, v
    assert text.strip().splitlines()[-1] == f"verdict: {v['text']}"


@pytest.mark.parametrize("what", ["board", "marker"])
def test_target_file_0p3_percent_off_is_a_significant_slope(scene, tmp_path, capsys, what):
    """The TOML says 0.3 % more than the print: every length comes out 0.3 % short of nominal
    (the slope 1 / 1.003 - 1 = -2991 ppm within 3 sigma + 100 ppm; marker side only: the pairs
    across markers see less of it), flagged, and the verdict names the scale error."""
    f = 1.003
    t = replace(TARGET, marker_mm=40.0 * f, separation_mm=10.0 * f if what == "board" else 10.0)
    save_target(t, tmp_path / "t.toml")
    out = tmp_path / "r"
    assert _validate(scene, tmp_path / "t.toml", out) == 0
    text = capsys.readouterr().out
    s = json.loads((out / "validation.json").read_text())
    fit = s["scale_fit"]
    assert fit["significant"] and fit["n_sigma"] > 10, fit
    if what == "board":
        assert abs(fit["slope_ppm"] - (1 / f - 1) * 1e6) < 3 * fit["slope_sigma_ppm"] + 100, fit
    else:
        assert -3100 < fit["slope_ppm"] < -1500, fit
    v = s["verdict"]
    assert v["status"] == "beyond the noise" and "scale error" in v["cause"], v
    last = text.strip().splitlines()[-1]
    assert last.startswith("verdict: ") and "x beyond the noise" in last and "scale error" in last
