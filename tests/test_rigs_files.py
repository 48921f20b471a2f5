"""Camera and rig files: round trips, and clear errors for bad input."""

import json

import numpy as np
import pytest

from rigs import PinholeCamera, Rig, RigCamera, load_camera, load_rig, save_rig
from rigs.fileio import atomic_path

GOOD = {"format": "raxel.camera.pinhole", "version": 1, "image_size": [640, 480],
        "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]], "dist": [0.1, -0.05, 0, 0, 0]}


def write(tmp_path, name, data):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else json.dumps(data))
    return p


@pytest.mark.parametrize(
    "data, match",
    [
        ("not json {", "not a valid JSON file"),
        ([1, 2], "expected a JSON object"),
        (GOOD | {"format": "opencv"}, "unknown camera model format 'opencv'"),
        (GOOD | {"version": 7}, "version 7 is not supported"),
        ({k: v for k, v in GOOD.items() if k != "K"}, "missing field 'K'"),
        (GOOD | {"dist": [1, 2, 3]}, "dist must have one of"),
    ],
)
def test_bad_camera_files_name_the_file(tmp_path, data, match):
    p = write(tmp_path, "cam.json", data)
    with pytest.raises(ValueError, match=match) as info:
        load_camera(p)
    assert str(p) in str(info.value)


def test_missing_camera_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such camera model file"):
        load_camera(tmp_path / "nope.json")


def test_rig_round_trip(tmp_path):
    cam = PinholeCamera((640, 480), GOOD["K"], GOOD["dist"])
    T = np.eye(4)
    T[:3, 3] = [10.0, -20.0, 30.0]
    rig = Rig({"left": RigCamera("left", cam, T), "right": RigCamera("right", cam, None)}, "test rig")
    save_rig(rig, tmp_path / "rig.toml")
    back = load_rig(tmp_path / "rig.toml")
    assert back.names == ["left", "right"]
    np.testing.assert_allclose(back.rig_from_camera("left"), T)
    assert back["right"].rig_from_camera is None
    with pytest.raises(ValueError, match="has no rig_from_camera"):
        back.rig_from_camera("right")
    with pytest.raises(KeyError, match="no camera 'middle'"):
        back["middle"]
    np.testing.assert_allclose(back["left"].model.K, cam.K)


@pytest.mark.parametrize(
    "text, match",
    [
        ("format = [", "not a valid TOML file"),
        ('format = "raxel.rig"\nversion = 2\n', "version 2 is not supported"),
        ('format = "raxel.rig"\nversion = 1\n', r"no \[cameras.NAME\] tables"),
        ('format = "raxel.rig"\nversion = 1\n[cameras.a]\nfoo = 1\n', "needs model"),
        ('format = "raxel.rig"\nversion = 1\n[cameras.a]\nmodel = "missing.json"\n', "camera 'a'.*no such camera model"),
        ('format = "raxel.rig"\nversion = 1\n[cameras.a]\nmodel = "cam.json"\nrig_from_camera = [[1, 0], [0, 1]]\n', "4x4"),
    ],
)
def test_bad_rig_files(tmp_path, text, match):
    write(tmp_path, "cam.json", GOOD)
    p = write(tmp_path, "rig.toml", text)
    with pytest.raises(ValueError, match=match) as info:
        load_rig(p)
    assert str(p) in str(info.value)


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.json"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_rig_scaled_keeps_poses_and_scales_every_model():
    from rigs import load_rig

    full = load_rig()
    small = full.scaled(0.25)
    assert small.names == full.names
    for n in full.names:
        np.testing.assert_array_equal(small.rig_from_camera(n), full.rig_from_camera(n))
        assert small[n].model.image_size == full[n].model.scaled(0.25).image_size == (1014, 760)
        assert small[n].model_path is None


def test_atomic_writes_get_the_usual_permissions(tmp_path):
    import os

    from rigs.fileio import write_json

    umask = os.umask(0o022)
    try:
        write_json(tmp_path / "a.json", {"x": 1})
    finally:
        os.umask(umask)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644


def test_next_run_removes_stale_parts_it_owns(tmp_path):
    import os
    import subprocess
    import time

    from rigs.fileio import atomic_dir, remove_stale_parts, write_json

    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = tmp_path / f".out.json.{dead.pid}.abcd1234.part"  # a killed run's temporary file
    stale.write_text("half")
    alive = tmp_path / f".out.json.{os.getpid()}.efgh5678.part"  # a run still writing
    alive.write_text("busy")
    legacy = tmp_path / ".out.json.ijkl9012.part"  # an older raxel's, without a pid
    legacy.write_text("old")
    old = time.time() - 7200
    os.utime(legacy, (old, old))
    others = [tmp_path / ".other.json.abcd1234.part", tmp_path / "out.json.part", tmp_path / ".out.json.notes"]
    for p in others:
        p.write_text("not raxel's temporary of out.json")
    write_json(tmp_path / "out.json", {"x": 1})
    assert not stale.exists() and not legacy.exists() and alive.exists()
    assert all(p.exists() for p in others)
    # a killed atomic_dir leaves .NAME.part/: the next run of the same output removes it
    (tmp_path / ".cam0.part" / "pose_00").mkdir(parents=True)
    (tmp_path / ".cam0.part" / "pose_00" / "0000.png").write_bytes(b"x")
    assert remove_stale_parts(tmp_path / "cam1") == []
    with atomic_dir(tmp_path / "cam0") as tmp:
        (tmp / "a.txt").write_text("a")
    assert not (tmp_path / ".cam0.part").exists()
    assert sorted(p.name for p in (tmp_path / "cam0").iterdir()) == [".raxel-output.json", "a.txt"]


def test_atomic_dir_replaces_only_its_own_files(tmp_path):
    from rigs.fileio import atomic_dir

    out = tmp_path / "out"
    with atomic_dir(out) as tmp:
        (tmp / "sub").mkdir()
        (tmp / "sub" / "a.txt").write_text("1")
        (tmp / "b.txt").write_text("1")
    (out / "sub" / "mine.txt").write_text("user")
    with atomic_dir(out) as tmp:
        (tmp / "c.txt").write_text("2")
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == [".raxel-output.json", "c.txt", "sub",
                                                                              "sub/mine.txt"]
    with pytest.raises(RuntimeError):  # a failed run leaves the folder as it was
        with atomic_dir(out) as tmp:
            (tmp / "d.txt").write_text("3")
            raise RuntimeError("boom")
    assert (out / "c.txt").read_text() == "2" and not (out / "d.txt").exists()
    assert not list(tmp_path.glob(".*.part"))
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "x.txt").write_text("user")
    with pytest.raises(ValueError, match="not written by raxel"):
        with atomic_dir(foreign):
            raise AssertionError("not reached")
    with atomic_dir(foreign, overwrite=True) as tmp:
        (tmp / "x2.txt").write_text("raxel")
    assert (foreign / "x.txt").read_text() == "user" and (foreign / "x2.txt").read_text() == "raxel"


def test_screen_size_mm_checks_resolution_and_pitch(tmp_path):
    """size_mm is a second source of the scale: a full-HD resolution written for a 4K panel's pitch
    is refused naming the file, the three numbers and the pixel count that would fit."""
    from rigs import load_screen

    def screen(body):
        path = tmp_path / "s.toml"
        path.write_text('format = "raxel.screens"\nversion = 1\n[screens.s]\n' + body)
        return path

    ok = load_screen(str(screen("resolution = [3840, 2160]\npitch_mm = 0.1554\nsize_mm = [596.7, 335.7]\n")))
    assert ok.pitch_xy == (0.1554, 0.1554)
    derived = load_screen(str(screen("resolution = [3840, 2160]\nsize_mm = [596.7, 335.7]\n")))
    assert abs(derived.pitch_xy[0] - 596.7 / 3840) < 1e-12 and abs(derived.pitch_xy[1] - 335.7 / 2160) < 1e-12
    with pytest.raises(ValueError) as err:
        load_screen(str(screen("resolution = [1920, 1080]\npitch_mm = 0.1554\nsize_mm = [596.7, 335.7]\n")))
    text = str(err.value)
    assert "s.toml" in text and "1920x1080" in text and "596.7 x 335.7" in text and "3840 x 2160" in text
    with pytest.raises(ValueError, match="pitch_mm .* or size_mm"):
        load_screen(str(screen("resolution = [1920, 1080]\n")))


def test_every_command_reads_every_image_format(tmp_path):
    """One set of image formats: the decoder's frames (patterns, which imports no rigs) and every
    other command's images (rigs.images.read_grey: boards, robot captures, validation shots)."""
    import cv2

    from patterns.captures import EXTENSIONS
    from rigs.images import IMAGE_EXTENSIONS, read_grey

    assert tuple(EXTENSIONS) == tuple(IMAGE_EXTENSIONS)
    img = (np.arange(48 * 64).reshape(48, 64) % 251).astype(np.uint8)
    for ext in ("png", "bmp", "tif", "jpg", "pgm", "webp"):
        cv2.imwrite(str(tmp_path / f"a.{ext}"), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if ext == "bmp" else img)
        got = read_grey(tmp_path / f"a.{ext}")
        assert got.shape == (48, 64), ext
        assert np.abs(got.astype(int) - img).mean() < (3 if ext in ("jpg", "webp") else 1e-9), ext
    np.save(tmp_path / "a.npy", img.astype(np.uint16))
    assert read_grey(tmp_path / "a.npy").dtype == np.uint16
    np.save(tmp_path / "b.npy", np.zeros((2, 3, 4)))
    with pytest.raises(OSError, match="b.npy: an NPY image must be a 2-D"):
        read_grey(tmp_path / "b.npy")


def test_dng_grey_is_the_unshifted_bayer_luminance(tmp_path):
    """A DNG's raw mosaic becomes grey with R : G : B = 1 : 2 : 1 at every photosite and no shift:
    a vertical edge stays where it is (its 50 % crossing on the same column boundary)."""
    from dng_writer import write_dng

    from rigs.images import read_grey

    h, w = 32, 40
    scene = np.where(np.arange(w)[None, :] < 20, 0.2, 0.8) * np.ones((h, 1))
    gains = {"R": 0.5, "G": 1.0, "B": 0.25}   # a colour filter that sees a grey scene differently per colour
    cfa = np.array([["R", "G"], ["G", "B"]])
    colour = cfa[np.arange(h)[:, None] % 2, np.arange(w)[None, :] % 2]
    mosaic = scene * np.vectorize(gains.get)(colour)
    raw = np.round(64 + mosaic * (4095 - 64)).astype(np.uint16)
    write_dng(tmp_path / "a.dng", raw, black=64, white=4095)
    grey = read_grey(tmp_path / "a.dng")
    assert grey.dtype == np.float32 and grey.shape == (h, w)
    level = (gains["R"] + 2 * gains["G"] + gains["B"]) / 4
    np.testing.assert_allclose(grey[8:24, 2:16], 0.2 * level, rtol=2e-3)
    np.testing.assert_allclose(grey[8:24, 24:38], 0.8 * level, rtol=2e-3)
    for r in (15, 16):   # both rows of the 2 x 2 filter: the 50 % crossing between columns 19 and 20
        row = grey[r].astype(float)
        mid = 0.5 * level
        k = int(np.flatnonzero(row >= mid)[0])
        crossing = k - 1 + (mid - row[k - 1]) / (row[k] - row[k - 1])
        assert abs(crossing - 19.5) < 0.1, (r, crossing)


def test_robot_captures_of_any_image_format_are_found(tmp_path):
    """calib extrinsic once refused BMP (PNG/TIFF only): its capture listing takes every format."""
    from calib.extrinsic_icp.detect import capture_paths

    for cam, ext in (("cam0", "bmp"), ("cam1", "jpg"), ("cam2", "dng")):
        (tmp_path / cam).mkdir()
        for i in (3, 4):
            (tmp_path / cam / f"{i:04d}.{ext}").write_bytes(b"")
    (tmp_path / "cam0" / "notes.txt").write_text("ignored")
    paths = capture_paths(tmp_path, ["cam0", "cam1", "cam2"], indices=[3, 4])
    assert {c: sorted(v) for c, v in paths.items()} == {"cam0": [3, 4], "cam1": [3, 4], "cam2": [3, 4]}
    assert paths["cam0"][3].name == "0003.bmp"
    (tmp_path / "cam1" / "view.jpg").write_bytes(b"")
    with pytest.raises(ValueError, match="cam1.*not robot pose indices.*view.jpg"):
        capture_paths(tmp_path, ["cam1"])
