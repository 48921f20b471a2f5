"""rigs/commands.py: raxel info and raxel simulate, in-process."""

import json

import numpy as np

import cli
from rigs.capture import read_truth


def test_info_on_rig_and_model(capsys):
    assert cli.main(["info", "rigs/rpi_hq_3cam.toml"]) == 0
    out = capsys.readouterr().out
    assert "3 cameras" in out and "cam0: PupilShiftCamera 4056x3040 (calibrated)" in out
    assert cli.main(["info", "rigs/models/rpi_hq_cam1.json"]) == 0
    assert json.loads(capsys.readouterr().out)["format"] == "raxel.camera.pupil-shift"


def test_simulate_writes_capture_folders(tmp_path, capsys):
    import cv2

    frames = tmp_path / "frames"
    frames.mkdir()
    x = np.arange(1920)
    for i, phase in enumerate((0.0, 2.0)):
        img = np.tile((127.5 + 127.5 * np.cos(2 * np.pi * x / 120 + phase)).astype(np.uint8), (1080, 1))
        cv2.imwrite(str(frames / f"{i:04d}.png"), img)
    out = tmp_path / "cap"
    args = ["simulate", "--frames", str(frames), "--screen", "monitor-27in-fhd", "--camera", "cam1",
            "--poses", "2", "--scale", "0.05", "-o", str(out)]
    assert cli.main(args) == 0
    pose_dirs = sorted(p.name for p in (out / "cam1").iterdir() if p.is_dir())
    assert pose_dirs == ["pose_00", "pose_01"]
    img = cv2.imread(str(out / "cam1" / "pose_01" / "0001.png"), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16 and img.shape == (152, 203)
    truth = read_truth(out / "cam1" / "truth.h5")
    assert truth["pose_00"]["screen_xy"].shape == (152, 203, 2)
    assert np.isfinite(truth["pose_00"]["screen_xy"]).mean() > 0.9
    assert not list(tmp_path.glob("**/*.part"))


def test_simulate_rejects_wrong_frame_size(tmp_path, capsys):
    import cv2

    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "0000.png"), np.zeros((10, 10), np.uint8))
    assert cli.main(["simulate", "--frames", str(frames), "-o", str(tmp_path / "cap")]) == 2
    err = capsys.readouterr().err
    assert "0000.png: frame is 10x10" in err
    assert not (tmp_path / "cap").exists()
