"""Phase-shift sequences: the file format, frame rendering and `raxel patterns generate`."""

import json
import math

import cv2
import numpy as np
import pytest

import cli
from patterns import Frame, PhaseSequence, load_sequence, make_sequence, render_frame


def test_default_sequence_layout():
    seq = make_sequence((1920, 1080))
    assert len(seq.frames) == 2 * 4 * 12
    groups = seq.groups()
    assert sorted(groups) == sorted((a, float(p)) for a in "xy" for p in (1, 4, 16, 64))
    shifts = [f.shift for f in groups[("y", 16.0)]]
    np.testing.assert_allclose(shifts, 2 * np.pi * np.arange(12) / 12)
    assert seq.indices == tuple(range(96))


def test_json_round_trip(tmp_path):
    seq = PhaseSequence(screen_size=(640, 480), sign=-1, phase_offset=0.3, origin={"x": -0.5}, length={"y": 640},
                        frames=[Frame(index=5, axis="y", periods=2.5, shift=1.0), Frame(index=2, kind="white"),
                                Frame(index=9, axis="y", periods=2.5, shift=-2.0), Frame(index=0, axis="y", periods=2.5, shift=3.0)])
    seq.save(tmp_path / "sequence.json")
    back = load_sequence(tmp_path)
    assert back == seq
    assert back.length == {"x": 640.0, "y": 640.0} and back.origin == {"x": -0.5, "y": 0.0}


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(format="raxel.other"), "format is 'raxel.other'"),
    (lambda d: d.update(version=7), "version 7 is not supported"),
    (lambda d: d.pop("frames"), "missing key 'frames'"),
    (lambda d: d["frames"][0].update(axis="z"), "axis must be 'x' or 'y'"),
    (lambda d: d["frames"][1].update(index=0), "appears twice"),
    (lambda d: d["convention"].update(sign=2), "sign must be"),
])
def test_bad_sequence_files(tmp_path, edit, message):
    data = make_sequence((64, 32), periods=(1, 4), shifts=3).to_dict()
    edit(data)
    path = tmp_path / "sequence.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=message) as info:
        load_sequence(path)
    assert str(path) in str(info.value)


def test_render_frame_closed_form():
    seq = make_sequence((300, 200), periods=(3,), shifts=4, gamma=2.2, bit_depth=16)
    frame = seq.frames[1]
    img = render_frame(seq, frame)
    assert img.shape == (200, 300) and img.dtype == np.uint16
    assert np.all(img == img[0])  # x fringes are constant down a column
    lum = (img[0] / 65535.0) ** 2.2  # what a gamma-2.2 display shows: a pure sinusoid
    x = np.arange(300)
    np.testing.assert_allclose(lum, 0.5 + 0.5 * np.cos(2 * np.pi * 3 * x / 300 + frame.shift), atol=2e-4)
    white = render_frame(make_sequence((8, 4), white_black=True), Frame(index=0, kind="white"))
    assert white.dtype == np.uint8 and np.all(white == 255)


def test_cli_generate(tmp_path):
    out = tmp_path / "frames"
    assert cli.main(["patterns", "generate", "--screen", "192x108", "--periods", "1,4", "--shifts", "5", "--white-black",
                     "-o", str(out)]) == 0
    seq = load_sequence(out / "sequence.json")
    assert len(seq.frames) == 2 * 2 * 5 + 2
    files = sorted(p.name for p in out.glob("*.png"))
    assert files == [f"{i:04d}.png" for i in range(22)]
    img = cv2.imread(str(out / "0006.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(img, render_frame(seq, seq.frames[6]))
    assert seq.frames[6].periods == 4 and seq.frames[6].axis == "x"
    assert math.isclose(seq.frames[6].shift, 2 * np.pi / 5)


def test_cli_generate_errors(tmp_path, capsys):
    assert cli.main(["patterns", "generate", "--screen", "192x108", "--periods", "1,a", "-o", str(tmp_path)]) == 2
    assert "--periods" in capsys.readouterr().err
    assert cli.main(["patterns", "generate", "--screen", "192x108", "--shifts", "2", "-o", str(tmp_path)]) == 2
    assert "shifts must be >= 3" in capsys.readouterr().err
