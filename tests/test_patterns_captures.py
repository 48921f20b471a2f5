"""Capture folders, frame readers, registration.h5 and `raxel decode`, including full resolution."""

import json
import math
import os
import subprocess
import sys
import textwrap

import cv2
import h5py
import numpy as np
import pytest

import cli
from patterns import make_sequence, read_frame, read_registration
from rigs import load_rig, load_screen
from rigs.capture import read_truth, simulate_stage_captures
from rigs.simulate import Sensor

from conftest import ROOT


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    """`raxel simulate`-style captures of cam0 at 1/16 resolution, 2 poses, 2 x 3 x 6 frames."""
    root = tmp_path_factory.mktemp("patterns")
    screen = load_screen("monitor-27in-4k").scaled(0.125)
    seq = make_sequence(screen.resolution, periods=(1, 4, 16), shifts=6, gamma=2.2)
    seq.save(root / "frames" / "sequence.json")
    from patterns import render_frame

    frames = [(f.index, render_frame(seq, f)) for f in seq.frames]
    cam = load_rig()["cam0"].model.scaled(1 / 16)
    simulate_stage_captures(cam, screen, frames, [250.0, 330.0], Sensor(), root / "cap" / "cam0", np.random.default_rng(3))
    return root, seq


def test_cli_decode_writes_registration(captures, tmp_path):
    root, seq = captures
    out = tmp_path / "registration.h5"
    assert cli.main(["decode", str(root / "cap" / "cam0"), "--sequence", str(root / "frames" / "sequence.json"), "-o", str(out)]) == 0
    attrs, poses = read_registration(out)
    assert attrs["sequence"] == seq and attrs["screen_size"] == seq.screen_size
    truth = read_truth(root / "cap" / "cam0" / "truth.h5")
    assert sorted(poses) == ["pose_00", "pose_01"] == sorted(truth)
    for name, pose in poses.items():
        assert pose["screen_xy"].dtype == np.float32 and pose["screen_xy"].shape == (190, 254, 2)
        assert pose["valid"].dtype == bool and pose["modulation"].shape == (190, 254)
        valid = pose["valid"]
        assert np.isnan(pose["screen_xy"][~valid]).all() and np.isfinite(pose["screen_xy"][valid]).all()
        t = truth[name]["screen_xy"]
        hit = np.isfinite(t[..., 0])
        assert (valid & hit).sum() > 0.98 * hit.sum()
        err = np.abs(pose["screen_xy"][valid] - t[valid])
        assert np.median(err) < 3 * np.median(pose["sigma"][valid]) and err.max() < 0.5 * 480 / 16
    with h5py.File(out) as h5:
        assert h5.attrs["format"] == "raxel.registration" and h5.attrs["version"] == 2
        ds = h5["pose_00/screen_xy"]
        assert ds.chunks is not None and ds.compression == "gzip"
        stats = json.loads(h5["pose_00"].attrs["decoding"])
    assert stats["agreement"] > 0.9 and stats["orientation"] > 0.99 and stats["fusion"] == {"x": "all", "y": "all"}
    assert set(stats["bias"]["x"]) == {f"{p:g}" for p in sorted({k[1] for k in seq.groups()})[:-1]}


def _copy_captures(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("damage, message", [
    (lambda p: (p / "pose_01" / "0007.png").unlink(), r"pose_01: missing frame\(s\) 0007"),
    (lambda p: (p / "pose_00" / "0036.png").write_bytes((p / "pose_00" / "0001.png").read_bytes()), r"0036.png: frame 36 is not in the sequence"),
    (lambda p: (p / "pose_00" / "0003.png").write_bytes(b"not a png"), r"0003.png: cannot read image"),
    (lambda p: cv2.imwrite(str(p / "pose_01" / "0005.png"), np.zeros((10, 12), np.uint16)), r"0005.png: image is 12x10"),
    (lambda p: (p / "pose_00" / "notes.txt").write_text("x"), r"notes.txt: unexpected file"),
    (lambda p: (p / "pose_00" / "0002.tif").write_bytes(b""), r"0002.tif: frame 2 is also 0002.png"),
])
def test_cli_decode_errors(captures, tmp_path, capsys, monkeypatch, damage, message):
    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    root, _ = captures
    cap = _copy_captures(root / "cap" / "cam0", tmp_path / "cam0")
    damage(cap)
    out = tmp_path / "registration.h5"
    assert cli.main(["decode", str(cap), "--sequence", str(root / "frames" / "sequence.json"), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("raxel: error:") and len(err.strip().splitlines()) == 1
    import re

    assert re.search(message, err), err
    assert not out.exists() and not list(tmp_path.glob(".registration.h5*"))   # no half-written output


def test_decode_needs_pose_folders(captures, tmp_path, capsys):
    root, _ = captures
    assert cli.main(["decode", str(tmp_path), "--sequence", str(root / "frames" / "sequence.json"), "-o", str(tmp_path / "r.h5")]) == 2
    assert "no pose_* folders" in capsys.readouterr().err
    with pytest.raises(ValueError, match="not a readable HDF5 file"):
        (tmp_path / "bad.h5").write_text("no")
        read_registration(tmp_path / "bad.h5")


def test_read_frame_formats(tmp_path, rng):
    grey = rng.integers(0, 65535, (20, 30), dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "0000.tif"), grey)
    np.testing.assert_array_equal(read_frame(tmp_path / "0000.tif"), grey)
    np.save(tmp_path / "0001.npy", grey.astype(np.float32))
    np.testing.assert_array_equal(read_frame(tmp_path / "0001.npy"), grey.astype(np.float32))
    bgr = rng.integers(0, 255, (20, 30, 3), dtype=np.uint8)
    bgr[0, 0] = (10, 255, 10)   # one clipped channel
    cv2.imwrite(str(tmp_path / "0002.png"), bgr)
    lum = read_frame(tmp_path / "0002.png")
    expect = 0.0722 * bgr[..., 0] + 0.7152 * bgr[..., 1] + 0.2126 * bgr[..., 2]
    assert np.isinf(lum[0, 0])
    np.testing.assert_allclose(lum.ravel()[1:], expect.ravel()[1:], rtol=1e-5)
    np.save(tmp_path / "0003.npy", np.zeros((2, 3, 4)))
    with pytest.raises(ValueError, match="0003.npy: NPY frame must be a 2-D"):
        read_frame(tmp_path / "0003.npy")
    with pytest.raises(ValueError, match="unsupported frame type .gif"):
        read_frame(tmp_path / "0004.gif")


def test_read_dng():
    """DNG frames go through rawpy as the black-subtracted raw mosaic (needs a real DNG file)."""
    path = os.environ.get("RAXEL_TEST_DNG")
    if not path:
        pytest.skip("no camera DNG: set RAXEL_TEST_DNG=/path/to/frame.dng (synthetic DNGs: test_patterns_dng.py)")
    import rawpy

    img = read_frame(path)
    with rawpy.imread(path) as raw:
        assert img.shape == raw.raw_image_visible.shape
        black = np.asarray(raw.black_level_per_channel)[raw.raw_colors_visible]
        ok = np.isfinite(img)
        np.testing.assert_allclose(img[ok], (raw.raw_image_visible.astype(np.float32) - black)[ok])


@pytest.mark.slow
def test_full_resolution_memory(tmp_path):
    """4056 x 3040 x 96 frames (NPY, uint16): `raxel decode` in a subprocess stays under 4 GB peak RSS."""
    seq = make_sequence((3840, 2160))
    seq.save(tmp_path / "sequence.json")
    pose = tmp_path / "cap" / "pose_00"
    pose.mkdir(parents=True)
    h, w = 3040, 4056
    rng = np.random.default_rng(0)
    v, u = np.mgrid[:h, :w].astype(np.float32)
    truth = {"x": 200 + 0.85 * u + 0.02 * v, "y": 150 + 0.6 * v - 0.01 * u}
    for f in seq.frames:
        c = truth[f.axis]
        img = 2000 + 1500 * np.cos(np.float32(2 * np.pi * f.periods / seq.length[f.axis]) * c + np.float32(f.shift))
        img += rng.standard_normal((h, w), dtype=np.float32) * 20
        np.save(pose / f"{f.index:04d}.npy", img.astype(np.uint16))
        del img
    out = tmp_path / "registration.h5"
    code = textwrap.dedent(f"""
        import resource, sys
        import cli
        rc = cli.main(["decode", {str(tmp_path / 'cap')!r}, "--sequence", {str(tmp_path / 'sequence.json')!r}, "-o", {str(out)!r}])
        print("PEAK_KB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
        sys.exit(rc)
    """)
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, env={**os.environ, "RAXEL_PROGRESS": "0"})
    assert run.returncode == 0, run.stderr
    peak_gb = int(run.stdout.split("PEAK_KB")[1].split()[0]) / 2**20
    print(f"full-resolution decode: peak RSS {peak_gb:.2f} GB")
    assert peak_gb < 4.0, f"peak RSS {peak_gb:.2f} GB"
    _, poses = read_registration(out)
    xy, valid = poses["pose_00"]["screen_xy"], poses["pose_00"]["valid"]
    assert valid.mean() > 0.999
    for a, axis in enumerate("xy"):
        assert np.median(np.abs(xy[..., a][valid] - truth[axis][valid])) < 0.05
        assert np.abs(xy[..., a][valid] - truth[axis][valid]).max() < 0.5 * seq.length[axis] / 64


def test_clipping_detected_from_the_data(rng):
    """Clipped pixels pile up at one value: found for right-aligned 12-bit data, none when unclipped."""
    from patterns import PhaseDecoder

    seq = make_sequence((64, 32), periods=(1, 4), shifts=4, axes=("x",))
    for clip in (True, False):
        dec = PhaseDecoder(seq, (40, 50))
        for f in seq.frames:
            img = rng.normal(2000, 300, (40, 50))
            if clip:
                img[:10, :10] = 5000
            dec.add(f.index, np.clip(img, 0, 4095).astype(np.uint16))
        sat = dec.saturated()
        assert sat[:10, :10].all() == clip and sat.sum() == (100 if clip else 0)


def test_demo_patterns_stage(tmp_path, capsys):
    import json

    assert cli.main(["demo", "--only", "patterns", "--scale", "0.0625", "-o", str(tmp_path / "demo")]) == 0
    report = json.loads((tmp_path / "demo" / "report.json").read_text())["stages"]["patterns"]
    assert set(report["cameras"]) == {"cam0", "cam1", "cam2"}
    for name, row in report["cameras"].items():
        assert row["coverage_pct"] > 98 and row["gross_errors"] == 0 and row["valid_off_screen"] == 0
        attrs, poses = read_registration(tmp_path / "demo" / row["registration"])
        assert len(poses) == row["poses"] and attrs["screen_size"] == (960, 540)
        # as decoded before the captures went through the player (0.016 px median, sigma 0.019 px, honest in x)
        assert row["error_median_px"] < 0.025 and 0.8 < row["z_ratio_xy"][0] < 1.3 and row["z_ratio_xy"][1] < 1.5
    out = capsys.readouterr().out
    assert "coverage" in out
    # the captures went through the player and the sim cameras, into the folders raxel decode reads
    assert "captured through the pattern player" in out and "headless page (no browser" in out
    from capture.pattern_capture import read_pose_metadata

    capdir = tmp_path / "demo" / report["captures"]
    meta = read_pose_metadata(capdir / "cam1" / "pose_03.capture.json")
    assert meta["complete"] and len(meta["frames"]) == 96
    assert all(m["shown"] == f"frame {int(key)}" and (capdir / "cam1" / "pose_03" / m["file"]).is_file()
               for key, m in meta["frames"].items())


def test_cli_decode_refuses_to_replace_a_registration(captures, tmp_path, capsys):
    """A second decode of one pose into an existing registration would silently replace the
    session's poses with that one: refused unless --overwrite (then replaced whole)."""
    root, _ = captures
    out = tmp_path / "registration.h5"
    seq = str(root / "frames" / "sequence.json")
    assert cli.main(["decode", str(root / "cap" / "cam0"), "--sequence", seq, "-o", str(out)]) == 0
    before = out.read_bytes()
    capsys.readouterr()
    one = str(root / "cap" / "cam0" / "pose_00")
    assert cli.main(["decode", one, "--sequence", seq, "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "--overwrite" in err and err.count("\n") == 1
    assert out.read_bytes() == before
    assert cli.main(["decode", one, "--sequence", seq, "-o", str(out), "--overwrite"]) == 0
    assert sorted(read_registration(out)[1]) == ["pose_00"]


def _decode_cli(cap, sequence, out, *extra):
    return cli.main(["decode", str(cap), "--sequence", str(sequence), "-o", str(out), *extra])


@pytest.mark.parametrize("options", [dict(periods=(1, 2, 8)), dict(axes=("y", "x"))])
def test_cli_decode_refuses_captures_of_another_sequence(captures, tmp_path, capsys, monkeypatch, options):
    """Captured with periods 1,4,16 on x then y; decoded with periods 1,2,8 or the axes swapped:
    the frequencies disagree (periods) or the coordinates come out mirrored (axes)."""
    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    root, seq = captures
    kwargs = dict(periods=(1, 4, 16), shifts=6, gamma=2.2) | options
    wrong = make_sequence(seq.screen_size, **kwargs)
    wrong.save(tmp_path / "wrong" / "sequence.json")
    out = tmp_path / "registration.h5"
    assert _decode_cli(root / "cap" / "cam0", tmp_path / "wrong" / "sequence.json", out) == 2
    err = capsys.readouterr().err
    assert err.startswith("raxel: error:") and len(err.strip().splitlines()) == 1, err
    assert "pose_00: the captures do not match the sequence" in err and str(tmp_path / "wrong" / "sequence.json") in err
    assert f"axes {','.join(kwargs.get('axes', 'xy'))}, periods {','.join(map(str, kwargs['periods']))}," in err, err
    assert not out.exists() and not list(tmp_path.glob(".registration.h5*"))
    if "axes" in options:   # a camera that really sees the screen mirrored can say so
        assert _decode_cli(root / "cap" / "cam0", tmp_path / "wrong" / "sequence.json", out, "--allow-mirrored") == 0


def test_decoding_reports_agreement_and_orientation(captures):
    """The statistics behind the check: honest ~0.99 / 1, other periods ~0.08, swapped axes 0."""
    from patterns import decode_pose_folder

    root, seq = captures
    pose = root / "cap" / "cam0" / "pose_00"
    honest = decode_pose_folder(pose, seq)
    assert honest.agreement > 0.97 and honest.orientation > 0.99
    other = decode_pose_folder(pose, make_sequence(seq.screen_size, periods=(1, 2, 8), shifts=6, gamma=2.2))
    # 0.08: the exact search finds each pixel's best (still inconsistent) orders, some within the 99 % quantile by chance
    assert other.agreement < 0.15
    swapped = decode_pose_folder(pose, make_sequence(seq.screen_size, periods=(1, 4, 16), shifts=6, gamma=2.2, axes=("y", "x")))
    assert swapped.agreement > 0.97 and swapped.orientation < 0.01


@pytest.mark.parametrize("case", ["saturation", "dark"])
def test_cli_decode_refuses_a_pose_without_valid_pixels(captures, tmp_path, capsys, monkeypatch, case):
    """--saturation 0 (every pixel clipped) or a pose whose frames show nothing: exit 2 naming the
    pose, nothing written (it used to write '0.0 % valid, median sigma nan / nan' and exit 0)."""
    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    root, _ = captures
    cap = _copy_captures(root / "cap" / "cam0", tmp_path / "cam0")
    extra = []
    if case == "saturation":
        extra = ["--saturation", "0"]
    else:
        for p in (cap / "pose_01").glob("*.png"):
            cv2.imwrite(str(p), np.full((190, 254), 7, np.uint16))
    out = tmp_path / "registration.h5"
    assert _decode_cli(cap, root / "frames" / "sequence.json", out, *extra) == 2
    captured = capsys.readouterr()
    assert "nan" not in captured.out + captured.err
    err = captured.err
    assert err.startswith("raxel: error:") and len(err.strip().splitlines()) == 1, err
    assert f"{'pose_00' if case == 'saturation' else 'pose_01'}: only 0.00 % of the pixels decoded valid" in err
    assert ("--saturation 0" in err) == (case == "saturation")
    assert not out.exists() and not list(tmp_path.glob(".registration.h5*"))


def test_cli_decode_summary_of_one_axis(captures, tmp_path, capsys, monkeypatch):
    """An x-only sequence: the summary names the decoded axis and prints no NaN for the other."""
    import shutil

    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    root, seq = captures
    x_only = make_sequence(seq.screen_size, periods=(1, 4, 16), shifts=6, gamma=2.2, axes=("x",))
    x_only.save(tmp_path / "x" / "sequence.json")
    for pose in ("pose_00", "pose_01"):
        (tmp_path / "cap" / pose).mkdir(parents=True)
        for f in x_only.frames:
            shutil.copy(root / "cap" / "cam0" / pose / f"{f.index:04d}.png", tmp_path / "cap" / pose)
    assert _decode_cli(tmp_path / "cap", tmp_path / "x" / "sequence.json", tmp_path / "r.h5") == 0
    text = capsys.readouterr().out
    assert "nan" not in text and "median sigma 0.0" in text and "screen px (x)" in text, text


def test_cli_decode_warns_of_harmonics_it_cannot_fit(tmp_path, capsys, monkeypatch):
    """Frames without gamma pre-compensation (--gamma 1) on a gamma-2.2 monitor, 4 shifts: the 3rd
    harmonic aliases into the phase (the frequencies agree 1.6x worse than the noise predicts; the
    residual harmonics no longer inflate the noise estimate, which made them agree ~20x better);
    the decode warns and says what to do. The honest captures of the fixture give no warning."""
    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    from patterns import render_frame

    screen = load_screen("monitor-27in-4k").scaled(0.125)
    seq = make_sequence(screen.resolution, periods=(1, 4, 16), shifts=4, gamma=1.0)
    seq.save(tmp_path / "frames" / "sequence.json")
    cam = load_rig()["cam0"].model.scaled(1 / 16)
    simulate_stage_captures(cam, screen, [(f.index, render_frame(seq, f)) for f in seq.frames], [250.0], Sensor(),
                            tmp_path / "cap", np.random.default_rng(3))
    assert cli.main(["decode", str(tmp_path / "cap"), "--sequence", str(tmp_path / "frames" / "sequence.json"),
                     "-o", str(tmp_path / "r.h5")]) == 0
    err = capsys.readouterr().err
    assert "raxel: warning:" in err and "pose_00: the frequencies agree" in err and "worse than the noise" in err, err
    assert "--gamma 2.2" in err, err


def test_cli_decode_no_warning_on_honest_captures(captures, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    root, _ = captures
    assert _decode_cli(root / "cap" / "cam0", root / "frames" / "sequence.json", tmp_path / "r.h5") == 0
    assert "warning" not in capsys.readouterr().err


@pytest.mark.parametrize("option, value", [("--min-posterior", "1.5"), ("--max-phase-sigma", "nan"), ("--max-phase-sigma", "0"),
                                           ("--saturation", "nan"), ("--saturation", "-1"), ("--noise", "inf"),
                                           ("--threads", "0")])
def test_cli_decode_range_checks(captures, tmp_path, capsys, option, value):
    root, _ = captures
    out = tmp_path / "r.h5"
    assert _decode_cli(root / "cap" / "cam0", root / "frames" / "sequence.json", out, f"{option}={value}") == 2
    err = capsys.readouterr().err
    assert err.startswith(f"raxel: error: {option}: expected") and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


# -- third-party captures: file-name mappings, flat folders, colour channels, other formats ---------

CASE_A_CAMERA, CASE_A_SCREEN = (512, 384), (1280, 800)   # (the real camera is 1024x768)
#: per channel: background and fringe amplitude (DN) and a chromatic offset (x, y) in screen pixels
CASE_A_COLOUR = {"r": (110, 40, (0.30, -0.20)), "g": (120, 90, (0.0, 0.0)), "b": (90, 30, (-0.50, 0.25))}
CASE_A_NOISE = 1.0   # DN per channel
CASE_A_CLIP = (slice(0, 48), slice(0, 48))   # R background 250 there: clipped in R only
CASE_A_FILES = "{axis}_p{periods:g}_s{step}.png"


def _case_a_truth():
    w, h = CASE_A_CAMERA
    v, u = np.mgrid[:h, :w].astype(np.float64)
    return np.stack([100 + 1.0 * u + 0.05 * v, 50 + 0.9 * v - 0.03 * u], axis=-1)


@pytest.fixture(scope="module")
def case_a(tmp_path_factory):
    """Case A of issue #11: 8-bit colour camera (1024x768; here 512x384), 8 shifts, periods 1/4/16, both axes, files
    named x_p16_s3.png, one pose in a flat folder beside other files; each colour channel with its own
    contrast and chromatic offset; R clipped in one corner."""
    root = tmp_path_factory.mktemp("case_a")
    seq = make_sequence(CASE_A_SCREEN, periods=(1, 4, 16), shifts=8)
    seq.save(root / "sequence.json")
    cap = root / "scan"
    cap.mkdir()
    (cap / "notes.txt").write_text("exposure 20 ms")
    (cap / "0000.png").write_bytes(b"a preview, not a frame of the sequence")
    truth = _case_a_truth()
    rng = np.random.default_rng(7)
    names = seq.file_names(CASE_A_FILES)
    for f in seq.frames:
        a = "xy".index(f.axis)
        planes = []
        for c in "bgr":   # OpenCV's order
            background, amplitude, offset = CASE_A_COLOUR[c]
            bg = np.full(truth.shape[:2], float(background))
            if c == "r":
                bg[CASE_A_CLIP] = 250
            phase = 2 * np.pi * f.periods * (truth[..., a] + offset[a]) / seq.length[f.axis] + f.shift
            planes.append(bg + amplitude * np.cos(phase) + rng.normal(0, CASE_A_NOISE, bg.shape))
        cv2.imwrite(str(cap / names[f.index]), np.clip(np.rint(np.stack(planes, -1)), 0, 255).astype(np.uint8))
    return root, seq, truth


def _predicted_offset(weights):
    """Screen-pixel offset (x, y) of a weighted colour sum: the phasors add, so for small offsets the
    phase is the mean of the channels' offsets weighted by weight x amplitude."""
    w = np.array(weights, float)
    amp = np.array([CASE_A_COLOUR[c][1] for c in "rgb"], float)
    off = np.array([CASE_A_COLOUR[c][2] for c in "rgb"], float)
    return (w * amp) @ off / (w * amp).sum()


CHANNEL_WEIGHTS = {"grey": (0.2126, 0.7152, 0.0722), "r": (1, 0, 0), "g": (0, 1, 0), "b": (0, 0, 1)}


@pytest.mark.parametrize("channel", ["grey", "r", "g", "b", "0.299,0.587,0.114"])
def test_case_a_colour_capture_through_a_file_mapping(case_a, tmp_path, capsys, monkeypatch, channel):
    """`raxel decode FOLDER --files '{axis}_p{periods:g}_s{step}.png' --channel C` on the flat folder:
    the decoded coordinates sit at the truth plus the chosen channels' chromatic offset (closed form);
    the R-clipped corner is invalid exactly when R is used; no gross error."""
    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    root, seq, truth = case_a
    option = ["--channel", channel] if channel in CHANNEL_WEIGHTS else ["--weights", channel]
    weights = CHANNEL_WEIGHTS.get(channel) or tuple(float(v) for v in channel.split(","))
    out = tmp_path / "r.h5"
    assert _decode_cli(root / "scan", root / "sequence.json", out, "--files", CASE_A_FILES, *option) == 0, capsys.readouterr().err
    _, poses = read_registration(out)
    assert list(poses) == ["scan"]
    with h5py.File(out) as h5:   # the reading is kept with the result
        assert json.loads(h5["scan"].attrs["reader"]) == {"channel": channel if channel in CHANNEL_WEIGHTS else "grey",
                                                          "weights": list(weights), "files": CASE_A_FILES}
    pose = poses["scan"]
    valid = pose["valid"]
    corner = np.zeros(valid.shape, bool)
    corner[CASE_A_CLIP] = True
    assert valid[~corner].mean() > 0.99
    assert valid[corner].any() == (weights[0] == 0)   # clipped in R only: valid unless R is used
    error = pose["screen_xy"][valid] - truth[valid]
    expected = _predicted_offset(weights)
    sigma = np.median(pose["sigma"][valid], axis=0)
    np.testing.assert_allclose(np.median(error, axis=0), expected, atol=0.02)
    assert np.all(np.abs(error - expected).max(axis=0) < 8 * sigma)   # no fringe-order error (period 50-80 px)
    spread = np.std(error - expected, axis=0)
    assert np.all((0.7 < spread / sigma) & (spread / sigma < 1.4)), (spread, sigma)
    print(f"case A, {channel}: median offset {np.median(error, axis=0).round(3)} px (predicted {expected.round(3)}), "
          f"median sigma {sigma.round(4)} px, valid {100 * valid.mean():.1f} %")


def test_case_a_through_the_api_with_the_pattern_in_the_sequence(case_a):
    """The same names given by the sequence file's "files" field, decoded with ReaderOptions."""
    import dataclasses

    from patterns import ReaderOptions, decode_pose_folder, load_sequence

    root, seq, truth = case_a
    named = dataclasses.replace(seq, files=CASE_A_FILES)
    named.save(root / "named.json")
    back = load_sequence(root / "named.json")
    assert back == named and back.files == CASE_A_FILES
    dec = decode_pose_folder(root / "scan", back, reader=ReaderOptions(channel="g", threads=3, ahead=2))
    error = dec.screen_xy[dec.valid] - truth[dec.valid]
    assert dec.valid.mean() > 0.98 and np.abs(np.median(error, axis=0)).max() < 0.02


CASE_B_PERIODS, CASE_B_SHIFTS, CASE_B_CAMERA = (64, 58, 53), 4, (1280, 256)   # (the real frames are 1280x1024)


def _case_b_sequence_json(frame_order):
    """A sequence file written by hand for the third-party heterodyne set (no raxel generator)."""
    frames = [{"index": i + 1, "axis": "x", "periods": p, "shift": 2 * math.pi * k / CASE_B_SHIFTS}
              for i, (p, k) in enumerate(frame_order)]
    return {"format": "raxel.phase-sequence", "version": 1, "screen_size": [1920, 1080],
            "convention": {"phase_offset": -math.pi}, "mean": 128, "amplitude": 100,   # the generator's DN
            "files": "I{index}.bmp", "frames": frames}


def test_case_b_heterodyne_bmp_set_decoded_without_renaming(tmp_path, capsys, monkeypatch):
    """Case B of issue #11: I1.bmp .. I12.bmp (1280x1024 8-bit; here 256 rows of it), x fringes only, 64 / 58 / 53 periods
    over 1920 projector columns, 4 shifts, phase offset -pi; one flat folder that also holds the
    sequence file and other files; `raxel decode` through the sequence's file pattern. Every valid
    pixel is right (no fringe-order error); coverage is the unwrapping's business."""
    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    order = [(p, k) for p in CASE_B_PERIODS for k in range(CASE_B_SHIFTS)]
    folder = tmp_path / "heterodyne"
    folder.mkdir()
    (folder / "sequence.json").write_text(json.dumps(_case_b_sequence_json(order)))
    (folder / "readme.txt").write_text("captured by another project")
    w, h = CASE_B_CAMERA
    v, u = np.mgrid[:h, :w].astype(np.float64)
    x = 300 + 1.1 * u + 0.02 * v
    rng = np.random.default_rng(11)
    for i, (p, k) in enumerate(order):
        img = 128 + 100 * np.cos(2 * np.pi * p * x / 1920 - np.pi + 2 * np.pi * k / CASE_B_SHIFTS) + rng.normal(0, 1, x.shape)
        cv2.imwrite(str(folder / f"I{i + 1}.bmp"), np.clip(np.rint(img), 0, 255).astype(np.uint8))
    out = tmp_path / "r.h5"
    assert _decode_cli(folder, folder / "sequence.json", out) == 0, capsys.readouterr().err
    attrs, poses = read_registration(out)
    assert attrs["sequence"].files == "I{index}.bmp" and attrs["sequence"].mean == 128
    pose = poses["heterodyne"]
    valid = pose["valid"]
    assert valid.sum() > 0 and np.isnan(pose["screen_xy"][~valid]).all()
    error = pose["screen_xy"][..., 0][valid] - x[valid]
    assert np.abs(error).max() < 0.5 * 1920 / 64   # no fringe-order error
    sigma = np.median(pose["sigma"][..., 0][valid])
    assert np.abs(np.median(error)) < 0.01 and np.percentile(np.abs(error), 99) < 4 * sigma
    assert np.isnan(pose["screen_xy"][..., 1]).all()
    print(f"case B: {100 * valid.mean():.1f} % valid, median |error| {np.median(np.abs(error)):.4f} px, sigma {sigma:.4f} px")


def test_poses_glob_and_flat_folders(captures, tmp_path, monkeypatch, capsys):
    """--poses selects folders named otherwise; a capture folder without pose_* folders is one pose."""
    import shutil

    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    root, seq = captures
    for i, pose in enumerate(("pose_00", "pose_01")):
        shutil.copytree(root / "cap" / "cam0" / pose, tmp_path / "cap" / f"station{i}" / "frames")
    (tmp_path / "cap" / "station0" / "log.txt").write_text("x")
    seq_file = root / "frames" / "sequence.json"
    assert _decode_cli(tmp_path / "cap", seq_file, tmp_path / "a.h5", "--poses", "station*/frames") == 2
    assert "another pose folder is also named 'frames'" in capsys.readouterr().err
    assert _decode_cli(tmp_path / "cap", seq_file, tmp_path / "a.h5", "--poses", "station*") == 2
    assert "station0: missing frame(s) 0000, 0001" in capsys.readouterr().err
    assert _decode_cli(tmp_path / "cap", seq_file, tmp_path / "a.h5", "--poses", "station*", "--files", "frames/{index:04d}.png") == 0
    assert list(read_registration(tmp_path / "a.h5")[1]) == ["station0", "station1"]
    assert _decode_cli(tmp_path / "cap" / "station1" / "frames", seq_file, tmp_path / "b.h5") == 0
    assert list(read_registration(tmp_path / "b.h5")[1]) == ["frames"]
    assert _decode_cli(tmp_path / "cap", seq_file, tmp_path / "c.h5", "--poses", "scan_*") == 2
    assert "no folder matches --poses 'scan_*'" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--channel", "g"], r"0000.png: --channel g needs colour frames"),
    (["--weights", "0.3,0.6,0.1"], r"0000.png: --weights needs colour frames"),
    (["--weights", "0.3,0.6"], r"--weights: weights must be three finite numbers"),
    (["--weights", "1,a,0"], r"--weights: expected three numbers R,G,B"),
    (["--weights=-1,1,1"], r"--weights: weights must be three finite numbers >= 0"),
    (["--weights", "0,0,0"], r"not all 0"),
    (["--weights", "1,0,0", "--channel", "r"], r"--weights: give --channel r or --weights, not both"),
    (["--files", "{axis}_{step}.png"], r"--files: frames 0 and 6 both have the file name 'x_0.png'"),
    (["--files", "{frame}.png"], r"--files: file-name pattern '\{frame\}.png': unknown field \{frame\}"),
    (["--files", "{axis}.png"], r"--files: frames 0 and 1 both have the file name 'x.png'"),
    (["--files", "../{index:04d}.png"], r"--files: file-name pattern must be a relative name"),
    (["--files", "{periods+1}_{index}.png"], r"missing frame\(s\) 2_0.png"),
    (["--files", "{axis:d}{index}"], r"--files: file-name pattern '\{axis:d\}\{index\}': Unknown format code"),
    (["--readers", "0"], r"--readers: expected at least 1"),
])
def test_cli_decode_reader_and_mapping_errors(captures, tmp_path, capsys, monkeypatch, argv, message):
    import re

    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    root, _ = captures
    out = tmp_path / "r.h5"
    assert _decode_cli(root / "cap" / "cam0", root / "frames" / "sequence.json", out, *argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("raxel: error:") and len(err.strip().splitlines()) == 1, err
    assert re.search(message, err), err
    assert not out.exists()


def test_pattern_field_a_white_frame_lacks(tmp_path):
    from patterns import frame_files

    seq = make_sequence((64, 32), periods=(1, 4), shifts=4, white_black=True)
    with pytest.raises(ValueError, match=r"--files: file-name pattern '\{axis\}\{periods\}\{step\}.png': frame 16 \(white\) "
                                         r"has no axis; give it its own \"file\""):
        frame_files(tmp_path, seq, "{axis}{periods}{step}.png")
    data = seq.to_dict()
    data["files"] = "{axis}_{periods}_{step+1}.tif"
    data["frames"][16]["file"] = "white.tif"
    data["frames"][17]["file"] = "dark/black.tif"
    (tmp_path / "sequence.json").write_text(json.dumps(data))
    from patterns import load_sequence

    back = load_sequence(tmp_path / "sequence.json")
    names = back.file_names()
    assert names[0] == "x_1_1.tif" and names[15] == "y_4_4.tif" and names[16] == "white.tif" and names[17] == "dark/black.tif"
    for index, name in names.items():
        (tmp_path / name).parent.mkdir(exist_ok=True)
        cv2.imwrite(str(tmp_path / name), np.full((4, 6), index, np.uint8))
    files = frame_files(tmp_path, back)
    assert [i for i, _ in files] == list(back.indices) and files[17][1] == tmp_path / "dark" / "black.tif"
    (tmp_path / "y_4_4.tif").unlink()
    with pytest.raises(ValueError, match=r"missing frame\(s\) y_4_4.tif \(1 of 18; named by the sequence's files"):
        frame_files(tmp_path, back)
    data["frames"][3]["file"] = "white.tif"
    (tmp_path / "sequence.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"sequence.json: invalid phase sequence \(frames 3 and 16 both have the file name 'white.tif'"):
        load_sequence(tmp_path / "sequence.json")


def test_read_frame_other_formats_and_channels(tmp_path, rng):
    from patterns import ReaderOptions

    grey = rng.integers(0, 255, (20, 30), dtype=np.uint8)
    for ext in ("bmp", "pgm", "jpg", "webp"):   # (WebP stores grey as colour: read back as luminance)
        cv2.imwrite(str(tmp_path / f"a.{ext}"), grey, [cv2.IMWRITE_WEBP_QUALITY, 101] if ext == "webp" else [])
        img = read_frame(tmp_path / f"a.{ext}")
        assert img.shape == (20, 30) and img.dtype == (np.float32 if ext == "webp" else np.uint8)
        if ext != "jpg":
            np.testing.assert_allclose(img, grey, atol=1e-4)
    bgr = rng.integers(0, 250, (20, 30, 3), dtype=np.uint8)
    bgr[1, 1] = (10, 20, 255)   # R clipped
    bgr[2, 2] = (255, 20, 30)   # B clipped
    cv2.imwrite(str(tmp_path / "c.bmp"), bgr)
    cv2.imwrite(str(tmp_path / "c.ppm"), bgr)
    for name in ("c.bmp", "c.ppm"):
        g = read_frame(tmp_path / name, ReaderOptions(channel="g"))
        assert g.dtype == np.float32 and np.isfinite(g).all()
        np.testing.assert_array_equal(g, bgr[..., 1])
        r = read_frame(tmp_path / name, ReaderOptions(channel="r"))
        assert np.isinf(r[1, 1]) and np.isfinite(r).sum() == r.size - 1
        ntsc = read_frame(tmp_path / name, ReaderOptions(weights=(0.299, 0.587, 0.114)))
        assert np.isinf(ntsc[[1, 2], [1, 2]]).all() and np.isfinite(ntsc).sum() == r.size - 2
        ok = np.isfinite(ntsc)
        np.testing.assert_allclose(ntsc[ok], (bgr @ np.array([0.114, 0.587, 0.299]))[ok], rtol=1e-5)
    bgra = np.dstack([bgr, np.full((20, 30), 7, np.uint8)])
    cv2.imwrite(str(tmp_path / "alpha.png"), bgra)
    blue = bgr[..., 0].astype(np.float32)
    blue[2, 2] = np.inf
    np.testing.assert_array_equal(read_frame(tmp_path / "alpha.png", ReaderOptions(channel="b")), blue)
    (tmp_path / "broken.bmp").write_bytes(b"BM not really")
    with pytest.raises(ValueError, match=r"broken.bmp: cannot read image"):
        read_frame(tmp_path / "broken.bmp")
    np.save(tmp_path / "grey.npy", grey)
    with pytest.raises(ValueError, match=r"grey.npy: --channel r needs colour frames"):
        read_frame(tmp_path / "grey.npy", ReaderOptions(channel="r"))
    with pytest.raises(ValueError, match="channel must be one of grey, r, g, b"):
        ReaderOptions(channel="red")


hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, strategies as st  # noqa: E402


@given(weights=st.tuples(*[st.sampled_from([0.0, 0.05, 0.3, 1.0, 2.5])] * 3).filter(any),
       seed=st.integers(0, 2**16), bits=st.sampled_from([8, 16]))
def test_colour_weights_and_saturation_property(weights, seed, bits):
    """Any weights: the frame is the weighted sum of R, G, B, +inf exactly where a channel of non-zero
    weight is at full scale (a channel that is not used never marks a pixel clipped)."""
    import tempfile

    from patterns import ReaderOptions

    rng = np.random.default_rng(seed)
    top = 2**bits - 1
    dtype = np.uint8 if bits == 8 else np.uint16
    bgr = rng.integers(0, top, (9, 11, 3), endpoint=True, dtype=dtype)
    bgr[rng.random((9, 11, 3)) < 0.1] = top
    with tempfile.TemporaryDirectory() as tmp:
        cv2.imwrite(f"{tmp}/f.png", bgr)
        img = read_frame(f"{tmp}/f.png", ReaderOptions(weights=weights))
    rgb = bgr[..., ::-1].astype(np.float64)
    used = np.array(weights) != 0
    clipped = (rgb[..., used] == top).any(axis=-1)
    np.testing.assert_array_equal(np.isinf(img), clipped)
    np.testing.assert_allclose(img[~clipped], (rgb @ np.array(weights))[~clipped], rtol=1e-5, atol=1e-3)


@given(axes=st.sampled_from([("x",), ("y",), ("x", "y"), ("y", "x")]),
       periods=st.lists(st.sampled_from([1, 2.5, 4, 16, 53, 58, 64]), min_size=1, max_size=4, unique=True),
       shifts=st.integers(3, 9), white_black=st.booleans(), first=st.integers(0, 5))
def test_file_name_pattern_round_trip(axes, periods, shifts, white_black, first):
    """A pattern naming every field gives each frame a distinct name that reads back as the frame's
    axis, periods and step (its rank among its group's shifts) and index."""
    import re

    seq = make_sequence((1920, 1080), periods=periods, shifts=shifts, axes=axes, white_black=white_black)
    names = seq.file_names("{kind}/{axis}_p{periods:g}_s{step+" + str(first) + ":02d}_i{index}.tif") if not white_black else \
        dict(seq.file_names("{index:05d}"))
    assert len(set(names.values())) == len(seq.frames) and list(names) == list(seq.indices)
    steps = {}
    for f in seq.frames:
        if white_black:
            assert names[f.index] == f"{f.index:05d}"
            continue
        m = re.fullmatch(r"phase/([xy])_p([\d.]+)_s(\d+)_i(\d+)\.tif", names[f.index])
        step = steps[(f.axis, f.periods)] = steps.get((f.axis, f.periods), -1) + 1
        assert m and (m.group(1), float(m.group(2)), int(m.group(3)) - first, int(m.group(4))) == (f.axis, f.periods, step, f.index)


def test_read_ahead_is_ordered_bounded_and_names_a_bad_file(tmp_path, monkeypatch):
    """read_frames: display order whatever the threads finish first, at most `ahead` frames beyond the
    consumer, a read error raised at its frame naming the file, the remaining reads cancelled."""
    import threading
    import time

    import patterns.captures as captures
    from patterns import ReaderOptions, read_frames

    files = []
    for i in range(24):
        np.save(tmp_path / f"{i:04d}.npy", np.full((3, 4), i, np.uint16))
        files.append((i, tmp_path / f"{i:04d}.npy"))
    started, lock = [], threading.Lock()
    real = captures.read_frame

    def slow_read(path, options):
        with lock:
            started.append(path)
        time.sleep(0.002 * (int(path.stem) % 3))   # later frames may finish first
        return real(path, options)

    monkeypatch.setattr(captures, "read_frame", slow_read)
    reader = ReaderOptions(threads=3, ahead=4)
    consumed = 0
    for index, img in read_frames(files, reader):
        assert index == consumed and img[0, 0] == index
        consumed += 1
        time.sleep(0.003)
        with lock:
            assert len(started) <= consumed + reader.ahead + 1
    assert consumed == 24
    (tmp_path / "0010.npy").write_bytes(b"damaged")
    started.clear()
    seen = []
    with pytest.raises(ValueError, match=r"0010.npy: cannot read NPY frame"):
        for index, _ in read_frames(files, reader):
            seen.append(index)
    assert seen == list(range(10))
    time.sleep(0.05)
    assert len(started) <= 10 + reader.ahead + 1 + reader.threads   # the reads queued beyond were cancelled


def test_outputs_get_the_umask_permissions(captures, tmp_path, monkeypatch):
    """mkstemp makes 0600 files: registration.h5, sequence.json and its frames, a rigs writer and a
    raxel output folder must get what a plain open() gives (here umask 027: 0640, folders 0750)."""
    import os

    from rigs.fileio import atomic_dir, write_json

    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    root, _seq = captures
    umask = os.umask(0o027)
    try:
        assert cli.main(["patterns", "generate", "--screen", "64x36", "--periods", "1,4", "--shifts", "4", "-o", str(tmp_path / "frames")]) == 0
        assert _decode_cli(root / "cap" / "cam0", root / "frames" / "sequence.json", tmp_path / "registration.h5") == 0
        write_json(tmp_path / "report.json", {"a": 1})
        with atomic_dir(tmp_path / "sim") as tmp:
            (tmp / "x.txt").write_text("x")
    finally:
        os.umask(umask)
    for path in (tmp_path / "registration.h5", tmp_path / "frames" / "sequence.json", tmp_path / "frames" / "0003.png",
                 tmp_path / "report.json", tmp_path / "sim" / "x.txt"):
        assert path.stat().st_mode & 0o777 == 0o640, (path, oct(path.stat().st_mode))
    for folder in (tmp_path / "frames", tmp_path / "sim"):
        assert folder.stat().st_mode & 0o777 == 0o750, (folder, oct(folder.stat().st_mode))


def test_cli_decode_warns_of_lossy_captures(captures, tmp_path, capsys):
    """JPEG captures (and PNGs that were JPEGs before) decode with a sigma that is too small (the
    compression error is not in the noise model): the decoder says so; lossless captures are quiet."""
    import cv2

    from rigs.images import block_artifacts

    root, _ = captures
    seq = str(root / "frames" / "sequence.json")
    pose = root / "cap" / "cam0" / "pose_00"
    assert cli.main(["decode", str(pose), "--sequence", seq, "-o", str(tmp_path / "lossless.h5")]) == 0
    assert "lossy" not in capsys.readouterr().err
    for kind in ("jpg", "png"):
        out = tmp_path / kind / "pose_00"
        out.mkdir(parents=True)
        for f in sorted(pose.glob("*.png")):
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            img8 = np.clip(img / 257.0, 0, 255).astype(np.uint8) if img.dtype == np.uint16 else img
            jpeg = cv2.imdecode(cv2.imencode(".jpg", img8, [cv2.IMWRITE_JPEG_QUALITY, 85])[1], cv2.IMREAD_UNCHANGED)
            if kind == "jpg":
                (out / f"{f.stem}.jpg").write_bytes(cv2.imencode(".jpg", img8, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes())
            else:  # a lossless file of a JPEG
                cv2.imwrite(str(out / f.name), jpeg)
                assert block_artifacts(jpeg) > 1.1 > block_artifacts(img8)
        assert cli.main(["decode", str(out), "--sequence", seq, "-o", str(tmp_path / f"{kind}.h5")]) == 0
        err = capsys.readouterr().err
        assert "lossy compression" in err and ("JPEG file" if kind == "jpg" else "block artifacts") in err, err
