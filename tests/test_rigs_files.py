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
