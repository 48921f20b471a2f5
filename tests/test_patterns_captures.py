"""Capture folders, frame readers, registration.h5 and `raxel decode`, including full resolution."""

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
        assert h5.attrs["format"] == "raxel.registration" and h5.attrs["version"] == 1
        ds = h5["pose_00/screen_xy"]
        assert ds.chunks is not None and ds.compression == "gzip"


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
    with pytest.raises(ValueError, match="unsupported frame type .jpg"):
        read_frame(tmp_path / "0004.jpg")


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
    assert "coverage" in capsys.readouterr().out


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
    """The statistics behind the check: honest ~0.99 / 1, other periods ~0.01, swapped axes 0."""
    from patterns import decode_pose_folder

    root, seq = captures
    pose = root / "cap" / "cam0" / "pose_00"
    honest = decode_pose_folder(pose, seq)
    assert honest.agreement > 0.97 and honest.orientation > 0.99
    other = decode_pose_folder(pose, make_sequence(seq.screen_size, periods=(1, 2, 8), shifts=6, gamma=2.2))
    assert other.agreement < 0.05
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
