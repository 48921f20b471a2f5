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
    assert cli.main(["patterns", "generate", "--screen", "192x108", "--periods", "1,4,16", "--shifts", "2", "-o", str(tmp_path)]) == 2
    assert "shifts must be >= 3" in capsys.readouterr().err


@pytest.mark.parametrize("screen", ["640x", "640x360x3", "x360"])
def test_cli_generate_bad_screen_size(tmp_path, capsys, screen):
    """These raised argparse.ArgumentTypeError (a traceback) from the WxH parser."""
    assert cli.main(["patterns", "generate", "--screen", screen, "-o", str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("raxel: error: --screen: expected WIDTHxHEIGHT") and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "f").exists()


@pytest.mark.parametrize("gamma", ["inf", "nan", "0", "-2.2"])
def test_cli_generate_bad_gamma(tmp_path, capsys, gamma):
    assert cli.main(["patterns", "generate", "--screen", "64x36", f"--gamma={gamma}", "-o", str(tmp_path / "f")]) == 2
    assert capsys.readouterr().err.startswith("raxel: error: --gamma:")
    assert not (tmp_path / "f").exists()


def test_cli_generate_precompensates_gamma_by_default(tmp_path):
    """Frames for a standard (gamma 2.2) monitor unless told otherwise; sequence.json records it."""
    assert cli.main(["patterns", "generate", "--screen", "64x36", "--periods", "1", "--shifts", "4", "-o", str(tmp_path / "d")]) == 0
    seq = load_sequence(tmp_path / "d")
    assert seq.gamma == 2.2
    img = cv2.imread(str(tmp_path / "d" / "0000.png"), cv2.IMREAD_UNCHANGED)
    x = np.arange(64)
    np.testing.assert_array_equal(img[0], np.rint((0.5 + 0.5 * np.cos(2 * np.pi * x / 64)) ** (1 / 2.2) * 255))
    assert cli.main(["patterns", "generate", "--screen", "64x36", "--periods", "1", "--shifts", "4", "--gamma", "1",
                     "-o", str(tmp_path / "lin")]) == 0
    assert load_sequence(tmp_path / "lin").gamma == 1.0
    img = cv2.imread(str(tmp_path / "lin" / "0000.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(img[0], np.rint((0.5 + 0.5 * np.cos(2 * np.pi * x / 64)) * 255))


def _generate(out, *extra):
    return cli.main(["patterns", "generate", "--screen", "64x36", "--periods", "1,4", *extra, "-o", str(out)])


def test_cli_generate_replaces_only_its_own_frames(tmp_path):
    """8 shifts, then 4 into the same folder: the 16 frames of the first run beyond the second's
    are removed (they used to stay), the user's file beside them is kept."""
    out = tmp_path / "stale"
    assert _generate(out, "--shifts", "8") == 0
    (out / "notes.txt").write_text("mine")
    assert _generate(out, "--shifts", "4") == 0
    assert sorted(p.name for p in out.iterdir()) == [f"{i:04d}.png" for i in range(16)] + ["notes.txt", "sequence.json"]
    assert len(load_sequence(out).frames) == 16 and (out / "notes.txt").read_text() == "mine"
    assert _generate(out, "--shifts", "6", "--overwrite") == 0   # --overwrite changes nothing in raxel's own folder
    assert sorted(p.name for p in out.glob("*.png")) == [f"{i:04d}.png" for i in range(24)]


def test_cli_generate_refuses_a_folder_raxel_did_not_create(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "0020.png").write_bytes(b"my picture")
    assert _generate(out, "--shifts", "4") == 2
    err = capsys.readouterr().err
    assert err.startswith(f"raxel: error: {out}: the folder is not empty") and "--overwrite" in err, err
    assert sorted(p.name for p in out.iterdir()) == ["0020.png"]
    assert _generate(out, "--shifts", "4", "--overwrite") == 0   # writes its frames, removes nothing
    assert (out / "0020.png").read_bytes() == b"my picture" and len(list(out.glob("*.png"))) == 17
    # a frame the sequence lists but the user changed is not raxel's to delete
    cv2.imwrite(str(out / "0015.png"), np.zeros((36, 64), np.uint8))
    assert _generate(out, "--shifts", "3") == 2
    assert "0015.png: listed by" in capsys.readouterr().err
    assert len(load_sequence(out).frames) == 16 and len(list(out.glob("*.png"))) == 17


@pytest.mark.parametrize("argv, message", [
    (["--screen", "0x10"], "--screen: "),   # (cli.parse_size may refuse it first)
    (["--screen", "100000x100000"], "--screen: width and height must be 2-16384"),   # tried to render 10 GB frames
    (["--periods", "1,4,40"], "--periods: 40 periods over the 64 screen pixels of x are 1.60 px per fringe"),
    (["--periods", "1,20", "--axes", "y"], "--periods: 20 periods over the 36 screen pixels of y"),
    (["--periods", "1,-4"], "--periods: expected positive period counts"),
    (["--periods", "1,nan"], "--periods: expected positive period counts"),
])
def test_cli_generate_range_checks(tmp_path, capsys, argv, message):
    args = ["patterns", "generate", "--screen", "64x36", *argv, "-o", str(tmp_path / "f")]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"raxel: error: {message}") and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "f").exists()


def test_optional_fields_of_version_1(tmp_path):
    """mean / amplitude may be absent or any other generator's numbers (never used by the decoder);
    files / file name the captures; a file of an older raxel (no such fields) reads as before."""
    data = make_sequence((64, 32), periods=(1, 4), shifts=4).to_dict()
    assert data["mean"] == 0.5 and "files" not in data and all("file" not in f for f in data["frames"])
    for edit, mean in [(lambda d: (d.pop("mean"), d.pop("amplitude")), None), (lambda d: d.update(mean=128, amplitude=100), 128.0)]:
        edited = json.loads(json.dumps(data))
        edit(edited)
        path = tmp_path / "sequence.json"
        path.write_text(json.dumps(edited))
        seq = load_sequence(path)
        assert seq.mean == mean and seq.file_names()[5] == "0005"
        if mean is None:
            assert "mean" not in seq.to_dict() and render_frame(seq, seq.frames[0]).max() == 255   # 0.5 +- 0.5
        else:
            with pytest.raises(ValueError, match=r"cannot render a sequence whose mean \+- amplitude \(128 \+- 100\)"):
                render_frame(seq, seq.frames[0])
    data["mean"] = "bright"
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"bad.json: invalid phase sequence \(mean must be a finite number or absent"):
        load_sequence(tmp_path / "bad.json")
    data["mean"] = 0.5
    data["files"] = "/abs/{index}.png"
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"bad.json: invalid phase sequence \(files must be a relative name"):
        load_sequence(tmp_path / "bad.json")
