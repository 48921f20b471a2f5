"""Defocus: the disk MTF model, the decoder's per-period modulation and blur radius, the plan.

Scene (as the fusion tests of test_patterns_decode.py and bench/bench_defocus.py): cam1 at 1/8
resolution, the half-size full-HD monitor at 300 mm tilted by 15 / 20 degrees, 12-bit sensor,
frames compensated for gamma 2.2, periods 1,4,16,64 x 8 shifts; the blur is the simulator's pillbox
``Sensor(defocus_radius_px=r)``. Radius 1.5 px at 1/8 scale is a 24 px disk at full resolution.
"""

import json

import numpy as np
import pytest

from patterns import DecodeOptions, decode_frames, make_sequence, render_frame
from patterns.defocus import FIRST_ZERO, MIN_MODULATION, disk_mtf, fit_blur_radius, phase_frequency, plan
from rigs import load_rig, load_screen
from rigs.simulate import Sensor, stage_poses, texture_luminance, view_plane

# ----------------------------------------------------------------------------------------------
# the model


def test_disk_mtf_closed_form():
    from scipy.special import j1

    assert disk_mtf(0.0) == 1.0
    assert abs(FIRST_ZERO - 0.6098) < 1e-4 and abs(1 / FIRST_ZERO - 1.64) < 0.01     # a fringe of 1.64 r px
    assert abs(disk_mtf(FIRST_ZERO)) < 1e-12
    x = np.linspace(1e-3, 1.5, 200)
    np.testing.assert_allclose(disk_mtf(x), 2 * j1(2 * np.pi * x) / (2 * np.pi * x), rtol=1e-12)
    assert np.all(disk_mtf(np.linspace(FIRST_ZERO + 1e-3, 1.116, 50)) < 0)   # inverted between the first two zeros
    # the disk's MTF is the 2-D Fourier transform of a uniform disk: check one value numerically
    r, nu = 3.0, 0.1
    g = np.linspace(-r, r, 1201)
    xx, yy = np.meshgrid(g, g)
    inside = xx**2 + yy**2 <= r**2
    assert abs(np.cos(2 * np.pi * nu * xx)[inside].mean() - disk_mtf(r * nu)) < 2e-3


def test_fit_blur_radius_recovers_a_known_radius(rng):
    n = 3000
    nu_ref = rng.uniform(1 / 1000, 1 / 800, n)
    nu = np.stack([nu_ref * 16, nu_ref * 64])
    for r in (0.8, 2.5, 5.0):
        ratio = np.abs(disk_mtf(r * nu)) / disk_mtf(r * nu_ref) + rng.normal(0, 0.01, nu.shape)
        assert abs(fit_blur_radius([(ratio, nu, nu_ref)]) - r) < 0.03 * r
    assert np.isnan(fit_blur_radius([(np.full((1, 5), np.nan), nu[:1, :5], nu_ref[:5])]))


def test_phase_frequency_of_a_tilted_fringe():
    v, u = np.mgrid[:60, :80]
    fu, fv = 0.07, -0.03
    theta = np.angle(np.exp(1j * 2 * np.pi * (fu * u + fv * v))).astype(np.float32)
    nu = phase_frequency(theta, np.array([0, 1, 2, 30, 57, 58]))
    assert np.isnan(nu[[0, 1, 5]]).all() and np.isnan(nu[:, :2]).all() and np.isnan(nu[:, -2:]).all()
    np.testing.assert_allclose(nu[3:5, 2:-2], np.hypot(fu, fv), rtol=1e-5)


def test_plan_flags_the_periods_the_mtf_kills():
    rows = {(r.axis, r.periods): r for r in plan((960, 540), (1, 4, 16, 64), 3.0, 1.0)}
    assert rows["x", 64].status == "ok" and abs(rows["x", 64].modulation - disk_mtf(3 / 15)) < 1e-12
    assert rows["y", 64].status == "weak" and rows["y", 64].camera_px == 540 / 64
    assert all(r.status == "ok" for k, r in rows.items() if k[1] < 64)
    # 128 periods over 540 px: 4.2 px fringes, beyond the first zero of a 3 px disk (1.64 x 3 = 4.9 px)
    inverted = {(r.axis, r.periods): r for r in plan((960, 540), (128,), 3.0, 1.0)}
    assert inverted["y", 128].status == "inverted" and inverted["y", 128].modulation < 0
    assert plan((960, 540), (64,), 4.8, 1.0, axes=("y",))[0].status == "dead"    # |M| < 0.1 before the zero
    assert plan((960, 540), (64,), 0.0, 1.0)[0].modulation == 1.0
    with pytest.raises(ValueError, match="camera px per screen px"):
        plan((960, 540), (64,), 1.0, 0.0)


def test_cli_plan_prints_and_writes_nothing(tmp_path, capsys):
    import cli

    out = tmp_path / "frames"
    assert cli.main(["patterns", "generate", "--screen", "960x540", "--periods", "1,4,16,64,128", "--plan",
                     "--blur-radius-px", "3", "--camera-px-per-screen-px", "1", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert not out.exists()
    lines = {tuple(line.split()[:2]): line.split()[-1] for line in text.splitlines() if line[:4].strip() in ("x", "y")}
    assert lines["x", "64"] == "ok" and lines["y", "64"] == "weak" and lines["y", "128"] == "inverted"
    assert "not surviving: x 128 (weak), y 64 (weak), y 128 (inverted)" in text
    assert cli.main(["patterns", "generate", "--screen", "3840x2160", "--plan", "--blur-radius-px", "7",
                     "--camera-px-per-screen-px", "2"]) == 0
    assert "not surviving" not in capsys.readouterr().out
    assert cli.main(["patterns", "generate", "--screen", "960x540", "--plan", "--blur-radius-px", "-1"]) == 2
    assert "--blur-radius-px" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# simulated captures


RADII = (0.0, 1.5, 3.0)


@pytest.fixture(scope="module")
def defocus_scene():
    """(screen, view, seq, {radius: (frames, decoding)}) for the sharp and three blurred captures
    (RADII, and 6 px, where y's 64-period fringes of 8.1 px are inverted over most of the view)."""
    screen = load_screen("monitor-27in-fhd").scaled(0.5)
    cam = load_rig()["cam1"].model.scaled(0.125)
    view = view_plane(cam, stage_poses(screen, [300.0], tilt_deg=(15.0, -20.0, 3.0))[0], screen)
    seq = make_sequence(screen.resolution, periods=(1, 4, 16, 64), shifts=8, gamma=screen.gamma, bit_depth=16)
    lums = [(f.index, view.sample(texture_luminance(render_frame(seq, f), screen), 0.02)) for f in seq.frames]
    rng = np.random.default_rng(17)
    out = {}
    for r in RADII + (6.0,):
        sensor = Sensor(defocus_radius_px=r)
        frames = [(i, sensor.capture(lum, rng)) for i, lum in lums]
        out[r] = frames, decode_frames(seq, frames, DecodeOptions(saturation=4095))
    return screen, view, seq, out


def _interior(view, margin=10):
    """Pixels 10+ px inside the screen's and the image's border (the simulator's blur reflects the
    image at its border, which a real camera does not)."""
    import cv2

    kernel = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    return cv2.erode(view.hit.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def _true_frequency(view, seq, axis, periods):
    gv, gu = np.gradient(view.screen_xy[..., "xy".index(axis)])
    return np.hypot(gu, gv) * periods / seq.length[axis]


def test_modulation_ratios_follow_the_disk_mtf(defocus_scene):
    """Reported per-period modulation (against the coarsest period), blurred over sharp, against the
    closed-form disk MTF at each pixel's true fringe frequency (median over the decoder's rows).
    Tolerance: 5 standard errors of the median ratio from the noise (per pixel sd ~ sqrt(2 / N)
    sigma_I / B x sqrt(1 + ratio^2)), plus 0.012 for what the simulator's discrete pillbox is not
    (a disk convolved with the pixel box, sampled: 0.01 below the disk at 8 px fringes, r = 3)."""
    screen, view, seq, caps = defocus_scene
    sharp = caps[0.0][1]
    rows = np.arange(0, view.hit.shape[0], -(-view.hit.shape[0] // 32))
    inner = _interior(view)[rows]
    for r in RADII[1:]:
        dec = caps[r][1]
        for axis in seq.axes:
            for p, value in dec.modulation_ratio[axis].items():
                measured = value / sharp.modulation_ratio[axis][p]
                nu = _true_frequency(view, seq, axis, p)[rows][inner]
                expected = np.median(disk_mtf(r * nu))
                b = dec.modulation[rows][inner]
                sd = np.sqrt(2 / 8) * dec.noise[rows][inner] / (b * max(expected, 0.05)) * np.sqrt(1 + expected**2)
                tol = 5 * 1.25 * np.median(sd) / np.sqrt(inner.sum()) + 0.012
                assert abs(measured - expected) < tol, (r, axis, p, measured, expected, tol)
    # sharp: every period keeps >= 0.95 of the coarse contrast (y's 8 px fringes lose 5 % to the
    # simulator's bilinear sampling of the screen)
    assert all(v > 0.94 for row in sharp.modulation_ratio.values() for v in row.values())
    assert sharp.fringe_px["x"][64] == pytest.approx(np.median(1 / _true_frequency(view, seq, "x", 64)[rows][inner]), rel=0.03)
    assert sharp.fringe_px["y"][64] == pytest.approx(np.median(1 / _true_frequency(view, seq, "y", 64)[rows][inner]), rel=0.03)


def test_blur_radius_estimate(defocus_scene):
    """Within 20 % at 1.5 and 3 px; a sharp capture reads < 0.9 px (the fine contrast the camera's
    sampling of the screen costs is counted as blur: the estimate's floor in this scene)."""
    screen, view, seq, caps = defocus_scene
    for r in RADII[1:]:
        assert abs(caps[r][1].blur_radius_px - r) < 0.2 * r, (r, caps[r][1].blur_radius_px)
    assert caps[0.0][1].blur_radius_px < 0.9


def test_defocused_decode_stays_unbiased(defocus_scene):
    """At the radii docs/PATTERNS.md (*Defocus*) calls fine (<= 1.5 px at 1/8 scale, a 24 px disk at full
    resolution) the decoded coordinates stay within 0.1 sigma of the truth (median over the
    interior, per axis) and sigma stays honest (median |error| / sigma within 0.8-1.25); at 3 px
    the median stays within 0.1 sigma too, sigma within 0.8-1.35."""
    screen, view, seq, caps = defocus_scene
    inner = _interior(view)
    for r in RADII:
        dec = caps[r][1]
        ok = dec.valid & inner
        assert ok.sum() > 0.99 * inner.sum()
        for a in range(2):
            e = dec.screen_xy[ok, a] - view.screen_xy[ok, a]
            s = dec.sigma[ok, a]
            assert abs(np.median(e) / np.median(s)) < 0.1, (r, a)
            ratio = np.median(np.abs(e) / s) / 0.6745
            assert 0.8 < ratio < (1.25 if r <= 1.5 else 1.35), (r, a, ratio)


def test_defocus_warning(defocus_scene):
    from patterns.commands import _defocus_warning

    screen, view, seq, caps = defocus_scene
    assert _defocus_warning(caps[0.0][1]) is None and _defocus_warning(caps[1.5][1]) is None
    dec = caps[3.0][1]
    assert dec.modulation_ratio["y"][64] < MIN_MODULATION < dec.modulation_ratio["x"][64]
    text = _defocus_warning(dec)
    assert "likely defocus" in text and "y: 64 periods (8." in text and "x: 64" not in text, text
    assert f"radius ~{dec.blur_radius_px:.1f} camera px" in text


def test_cli_decode_warns_of_defocus_and_stores_the_statistics(defocus_scene, tmp_path, capsys, monkeypatch):
    import cv2
    import h5py

    import cli

    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    screen, view, seq, caps = defocus_scene
    seq.save(tmp_path / "sequence.json")
    (tmp_path / "cap" / "pose_00").mkdir(parents=True)
    for i, img in caps[3.0][0]:
        cv2.imwrite(str(tmp_path / "cap" / "pose_00" / f"{i:04d}.png"), img)
    assert cli.main(["decode", str(tmp_path / "cap"), "--sequence", str(tmp_path / "sequence.json"), "--saturation", "4095",
                     "-o", str(tmp_path / "r.h5")]) == 0
    captured = capsys.readouterr()
    err = captured.err
    assert "raxel: warning: " in err and "the finest fringes lost their contrast (y: 64 periods" in err, err
    ratio = caps[3.0][1].modulation_ratio
    assert (f"finest fringes keep {ratio['x'][64]:.2f} (x: 64) / {ratio['y'][64]:.2f} (y: 64) of the coarse contrast"
            in captured.out + err), captured
    assert "of the coarse contrast" in err and "likely defocus" in err and "--plan" in err
    with h5py.File(tmp_path / "r.h5") as h5:
        stats = json.loads(h5["pose_00"].attrs["decoding"])
    assert set(stats["modulation_ratio"]) == {"x", "y"} and set(stats["modulation_ratio"]["y"]) == {"1", "4", "16", "64"}
    assert stats["modulation_ratio"]["y"]["64"] == pytest.approx(caps[3.0][1].modulation_ratio["y"][64], abs=1e-6)
    assert stats["fringe_px"]["x"]["64"] > 10 and abs(stats["blur_radius_px"] - 3.0) < 0.6


def test_plan_predicts_the_decoded_modulation(defocus_scene):
    """The plan, given the radius and the scene's magnification (camera px per screen px from the
    decoded fringes), predicts the measured modulation of the finest period within 0.05 (the
    magnification varies over the tilted view) and flags the one the decode warns about."""
    screen, view, seq, caps = defocus_scene
    sharp, dec = caps[0.0][1], caps[3.0][1]
    for axis in "xy":
        m = sharp.fringe_px[axis][64] / (seq.length[axis] / 64)
        (row,) = plan(screen.resolution, (64,), 3.0, m, axes=(axis,))
        measured = dec.modulation_ratio[axis][64] / sharp.modulation_ratio[axis][64]
        assert abs(row.modulation - measured) < 0.05, (axis, row, measured)
        assert (row.status == "ok") == (dec.modulation_ratio[axis][64] >= MIN_MODULATION)


def test_fringes_past_the_first_zero_are_rejected_and_named(defocus_scene):
    """r = 6 px: y's 64-period fringes (8.1 px) lie past the MTF's first zero (1.64 r = 9.8 px) over
    most of the view, their phase off by pi: the consistency test rejects those pixels rather than
    decoding them half a fringe off (no valid pixel beyond 0.5 px), the frequencies' agreement
    collapses, and `raxel decode`'s stop names defocus and the radius besides a wrong sequence."""
    from types import SimpleNamespace

    from patterns.commands import _check_pose

    screen, view, seq, caps = defocus_scene
    dec = caps[6.0][1]
    ok = dec.valid & _interior(view)
    assert ok.sum() < 0.2 * _interior(view).sum()
    assert np.all(np.abs(dec.screen_xy[ok] - view.screen_xy[ok]) < 0.5)
    assert dec.modulation_ratio["y"][64] < 0.15 and abs(dec.blur_radius_px - 6.0) < 0.6
    args = SimpleNamespace(sequence="sequence.json", saturation=None, allow_mirrored=False, method="probabilistic")
    with pytest.raises(ValueError, match="do not match the sequence") as err:
        _check_pose(dec, "cap/pose_00", seq, args)
    assert "; or the finest fringes lost their contrast (x: 64 periods" in str(err.value)
    assert f"radius ~{dec.blur_radius_px:.1f} camera px" in str(err.value)
