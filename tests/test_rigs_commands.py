"""rigs/commands.py: raxel info and raxel simulate, in-process."""

import json

import numpy as np
import pytest

import cli
from rigs.capture import read_truth


def test_info_on_rig_and_model(capsys):
    assert cli.main(["info", "rigs/rpi_hq_3cam.toml"]) == 0
    out = capsys.readouterr().out
    assert "3 cameras" in out and "cam0: PupilShiftCamera 4056x3040 (calibrated)" in out
    assert cli.main(["info", "rigs/models/rpi_hq_cam1.json"]) == 0
    out = capsys.readouterr().out   # a summary a person reads, not 200 lines of JSON
    assert "PupilShiftCamera 4056x3040 px" in out and "focal length fx 3861.40, fy 3860.10 px" in out
    assert "principal point (2019.60, 1530.20)" in out and "k1 -0.0389" in out and "covariance: none" in out
    assert len(out.splitlines()) <= 8
    assert cli.main(["info", "--json", "rigs/models/rpi_hq_cam1.json"]) == 0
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


def _frames(folder, n=2, size=(1920, 1080)):
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:04d}.png"), np.full(size[::-1], 60 * i, np.uint8))
    return folder


SIM = ["--screen", "monitor-27in-fhd", "--camera", "cam1", "--poses", "2", "--scale", "0.05", "--no-noise"]


def test_simulate_never_deletes_what_raxel_did_not_write(tmp_path, capsys):
    frames = _frames(tmp_path / "frames")
    out = tmp_path / "sim_ow"
    notes = out / "cam1" / "my_notes" / "IMPORTANT.txt"
    notes.parent.mkdir(parents=True)
    notes.write_text("keep me")
    args = ["simulate", "--frames", str(frames), *SIM, "-o", str(out)]
    # a non-empty folder raxel did not create is refused before any work, naming it and --overwrite
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert "cam1" in err and "not written by raxel" in err and "--overwrite" in err and err.count("\n") == 1
    assert sorted(p.name for p in (out / "cam1").iterdir()) == ["my_notes"]
    # --overwrite writes raxel's files and keeps the user's
    assert cli.main(args + ["--overwrite"]) == 0
    assert notes.read_text() == "keep me"
    assert (out / "cam1" / "truth.h5").is_file() and (out / "cam1" / "pose_01" / "0001.png").is_file()
    # the folder is raxel's now: a second run (1 pose) replaces raxel's files only, without --overwrite
    assert cli.main(args[:-2] + ["--poses", "1", "-o", str(out)]) == 0
    assert notes.read_text() == "keep me"
    assert not (out / "cam1" / "pose_01").exists() and (out / "cam1" / "pose_00" / "0001.png").is_file()
    assert read_truth(out / "cam1" / "truth.h5").keys() == {"pose_00"}
    assert not list(tmp_path.glob("**/*.part"))


def test_simulate_renders_the_frames_the_sequence_lists(tmp_path, capsys):
    frames = _frames(tmp_path / "frames", n=5)  # 5 frames on disk, 2 of them stale
    (frames / "sequence.json").write_text(json.dumps({
        "format": "raxel.phase-sequence", "version": 1, "screen_size": [1920, 1080],
        "frames": [{"index": i, "kind": "phase"} for i in range(3)]}))
    out = tmp_path / "cap"
    assert cli.main(["simulate", "--frames", str(frames), *SIM, "-o", str(out)]) == 0
    assert "2 poses x 3 frames" in capsys.readouterr().out
    assert sorted(p.name for p in (out / "cam1" / "pose_00").iterdir()) == ["0000.png", "0001.png", "0002.png"]
    (frames / "0002.png").unlink()
    assert cli.main(["simulate", "--frames", str(frames), *SIM, "-o", str(tmp_path / "cap2")]) == 2
    assert "sequence.json lists 3 frames but 1 are missing (first: 0002.png)" in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    (["--bit-depth", "40"], "--bit-depth must be between 1 and 16"),
    (["--bit-depth", "0"], "--bit-depth must be between 1 and 16"),
    (["--scale", "nan"], "--scale must be a resolution factor in (0, 1], got nan"),
    (["--scale", "0"], "--scale must be a resolution factor in (0, 1], got 0"),
    (["--poses", "-2"], "--poses must be between 1 and 1000, got -2"),
    (["--poses", "0"], "--poses must be between 1 and 1000, got 0"),
    (["--far", "nan"], "--far must be a distance in mm >= --near"),
    (["--near", "-100", "--far", "100"], "--near must be a distance in mm > 0"),
    (["--blur", "-1"], "--blur must be a sigma in camera pixels >= 0"),
    (["--screen", "1920x1080"], "--screen: screen '1920x1080': give the pixel pitch too, WIDTHxHEIGHT@PITCH_MM"),
    (["--screen", "nope"], "--screen: unknown screen 'nope' (shipped: monitor-27in-4k, monitor-27in-fhd"),
])
def test_simulate_options_are_checked_by_name(tmp_path, capsys, extra, message):
    frames = _frames(tmp_path / "frames", n=1)
    out = tmp_path / "cap"
    assert cli.main(["simulate", "--frames", str(frames), *SIM, *extra, "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("raxel: error: ") and message in err and err.count("\n") == 1
    assert not out.exists()


def test_simulate_screen_by_size_and_pitch_and_help_lists_the_screens(tmp_path, capsys):
    frames = _frames(tmp_path / "frames", n=1, size=(640, 360))
    out = tmp_path / "cap"
    assert cli.main(["simulate", "--frames", str(frames), *SIM, "--screen", "640x360@0.5", "-o", str(out)]) == 0
    assert read_truth(out / "cam1" / "truth.h5")["pose_00"]["screen_xy"].shape == (152, 203, 2)
    with pytest.raises(SystemExit):
        cli.main(["simulate", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "monitor-27in-4k" in help_text and "monitor-27in-fhd" in help_text and "WIDTHxHEIGHT@PITCH_MM" in help_text


def test_outputs_that_cannot_be_written_are_named(tmp_path, capsys):
    frames = _frames(tmp_path / "frames", n=1)
    (tmp_path / "afile").write_text("x")
    assert cli.main(["simulate", "--frames", str(frames), *SIM, "-o", str(tmp_path / "afile" / "out")]) == 2
    err = capsys.readouterr().err
    assert "afile/out/cam1: cannot create the output folder" in err and "afile is a file" in err
    assert "Errno" not in err
    # an output whose folder cannot be written names the output, not the temporary .part file
    t = tmp_path / "t.toml"
    t.write_text('format = "raxel.target"\nversion = 1\ntype = "aruco-grid"\ndictionary = "DICT_4X4_50"\n'
                 'markers = [1, 1]\nmarker_mm = 40.0\nseparation_mm = 10.0\n')
    assert cli.main(["target", "render", str(t), "--dpi", "50", "-o", "/proc/raxel-target.png"]) == 2
    err = capsys.readouterr().err
    assert "/proc/raxel-target.png: cannot write in /proc" in err and ".part" not in err
    assert cli.main(["target", "render", str(t), "--dpi", "50", "-o", str(tmp_path / "afile" / "t.png")]) == 2
    err = capsys.readouterr().err
    assert "t.png: cannot create its folder" in err and "afile is a file" in err and "Errno" not in err


def test_rig_pose_row_with_three_values_is_named(tmp_path, capsys):
    (tmp_path / "cam.json").write_text(json.dumps({
        "format": "raxel.camera.pinhole", "version": 1, "image_size": [640, 480],
        "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]], "dist": []}))
    rig = tmp_path / "rig.toml"
    rig.write_text('format = "raxel.rig"\nversion = 1\n[cameras.a]\nmodel = "cam.json"\n'
                   "rig_from_camera = [[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n")
    assert cli.main(["info", str(rig)]) == 2
    err = capsys.readouterr().err
    assert str(rig) in err and "rig_from_camera must be a 4x4 matrix" in err and "row 2 has 3 values" in err
    assert "sequence" not in err


def _registration(path, valid_fraction=0.75):
    """A small file in the layout of ``raxel decode`` (format raxel.registration v1)."""
    import h5py

    seq = {"format": "raxel.phase-sequence", "version": 1, "screen_size": [640, 360],
           "frames": [{"index": i, "kind": "phase"} for i in range(8)]}
    with h5py.File(path, "w") as h5:
        h5.attrs.update(format="raxel.registration", version=1, screen_size=[640, 360], sequence=json.dumps(seq))
        for p in range(2):
            g = h5.create_group(f"pose_{p:02d}")
            g.attrs["image_size"] = [40, 30]
            valid = np.zeros((30, 40), bool)
            valid.ravel()[: int(valid_fraction * valid.size)] = True
            g.create_dataset("valid", data=valid)
            g.create_dataset("sigma", data=np.full((30, 40, 2), 0.05 * (p + 1), np.float32))
            g.create_dataset("screen_xy", data=np.zeros((30, 40, 2), np.float32))


def test_info_describes_every_file_raxel_writes(tmp_path, capsys):
    _registration(tmp_path / "registration.h5")
    assert cli.main(["info", str(tmp_path / "registration.h5")]) == 0
    out = capsys.readouterr().out
    assert "registration" in out and "2 poses" in out and "screen 640x360 px" in out and "8 frames" in out
    assert "pose_00: 40x30 px, 75.0 % valid, median sigma 0.050 / 0.050" in out and "pose_01: 40x30 px, 75.0 % valid" in out
    # a simulated capture folder, its truth and an image
    frames = _frames(tmp_path / "frames", n=1)
    assert cli.main(["simulate", "--frames", str(frames), *SIM, "-o", str(tmp_path / "cap")]) == 0
    capsys.readouterr()
    assert cli.main(["info", str(tmp_path / "cap" / "cam1" / "truth.h5")]) == 0
    out = capsys.readouterr().out
    assert "simulator truth" in out and "2 poses" in out and "1920x1080 px" in out and "pose_01: 203x152 px" in out
    assert cli.main(["info", str(tmp_path / "cap" / "cam1")]) == 0
    out = capsys.readouterr().out
    assert "(written by raxel)" in out and "camera" in out and "PupilShiftCamera 203x152" in out
    assert cli.main(["info", str(tmp_path / "cap")]) == 0   # every file below a camera's folder counts
    n = sum(1 for f in (tmp_path / "cap" / "cam1").rglob("*") if f.is_file())
    assert f"cam1 ({n} files in 2 folders)" in capsys.readouterr().out and n > 4
    assert cli.main(["info", str(tmp_path / "cap" / "cam1" / "pose_00" / "0000.png")]) == 0
    assert "203x152 px, uint16" in capsys.readouterr().out
    # target, its print (with its resolution), screens, robot poses
    t = tmp_path / "t.toml"
    t.write_text('format = "raxel.target"\nversion = 1\ntype = "aruco-grid"\ndictionary = "DICT_4X4_50"\n'
                 'markers = [2, 1]\nmarker_mm = 40.0\nseparation_mm = 10.0\n')
    assert cli.main(["info", str(t)]) == 0
    assert "aruco-grid aruco:2x1:40mm:10mm:DICT_4X4_50, 2 markers, 90 x 40 mm" in capsys.readouterr().out
    assert cli.main(["target", "render", str(t), "--dpi", "254", "-o", str(tmp_path / "t.png")]) == 0
    capsys.readouterr()
    assert cli.main(["info", str(tmp_path / "t.png")]) == 0
    assert "print resolution 254.0000 dpi (100.0000 um/px)" in capsys.readouterr().out
    assert cli.main(["info", "rigs/screens.toml"]) == 0
    assert "monitor-27in-4k: 3840x2160 px" in capsys.readouterr().out
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({"format": "raxel.robot-poses", "version": 1, "ee_from_target": np.eye(4).tolist(),
                                 "poses": [{"index": i, "base_from_ee": np.eye(4).tolist()} for i in (3, 4)]}))
    assert cli.main(["info", str(poses)]) == 0
    assert "2 poses, indices 3..4" in capsys.readouterr().out


def test_info_on_files_it_cannot_read_names_them(tmp_path, capsys):
    from rigs.info import _DESCRIBERS, describe_file, register_describer

    yml = tmp_path / "cam.yml"
    yml.write_text("%YAML:1.0\n---\nimage_width: 640\n")
    saved = dict(_DESCRIBERS)
    try:
        _DESCRIBERS.clear()  # without calib.pinhole's describer: a message that says who reads the file
        with pytest.raises(ValueError, match="cam.yml: OpenCV YAML camera models are read by calib.pinhole"):
            describe_file(yml)
        # another package (calib.pinhole) registers the formats only it reads
        register_describer((".yml", ".yaml"), lambda p, as_json: f"opencv model {p.name}")
        assert describe_file(yml) == "opencv model cam.yml"
    finally:
        _DESCRIBERS.clear()
        _DESCRIBERS.update(saved)
    # through the CLI, calib.pinhole's own describer reads it: this file lacks the camera matrix
    assert cli.main(["info", str(yml)]) == 2
    assert "cam.yml" in capsys.readouterr().err
    bad = tmp_path / "x.json"
    bad.write_text('{"a": 1}')
    bad.write_text('{"recommended": "smooth", "rms": {"um": 1.25, "px": 0.01}, "poses": [1, 2, 3, 4, 5, 6, 7]}')
    assert cli.main(["info", str(bad)]) == 0  # reports (summary.json, report.json) have no format field: values
    out = capsys.readouterr().out
    assert "report" in out and "recommended: smooth" in out and "rms.um: 1.25" in out and "poses: 7 entries" in out
    bad.write_text("[1, 2")
    assert cli.main(["info", str(bad)]) == 2
    assert "x.json: not a valid JSON file" in capsys.readouterr().err
    other = tmp_path / "x.dat"
    other.write_text("?")
    assert cli.main(["info", str(other)]) == 2
    assert "x.dat: not a file raxel reads" in capsys.readouterr().err


def test_info_into_a_closed_pipe_is_quiet():
    """`raxel info rig.toml | head`: the reader closes the pipe early; raxel stops quietly (exit 0,
    nothing on stderr) instead of 'raxel: error: [Errno 32] Broken pipe'."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    read_end, write_end = os.pipe()
    os.close(read_end)   # every write raises EPIPE, whatever the pipe's buffer size
    try:
        run = subprocess.run([sys.executable, str(root / "cli.py"), "info", str(root / "rigs" / "rpi_hq_3cam.toml")],
                             stdout=write_end, stderr=subprocess.PIPE, text=True, cwd=root, timeout=120)
    finally:
        os.close(write_end)
    assert run.returncode == 0 and run.stderr == ""


def test_info_names_the_plots_and_point_clouds_raxel_writes(tmp_path, capsys):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 1), dpi=50)
    ax.plot([0, 1])
    fig.savefig(tmp_path / "rms.png")
    plt.close(fig)
    assert cli.main(["info", str(tmp_path / "rms.png")]) == 0
    assert "plot" in capsys.readouterr().out
    (tmp_path / "scene.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 12\nproperty float x\n"
                                         b"element face 3\nend_header\n" + bytes(60))
    assert cli.main(["info", str(tmp_path / "scene.ply")]) == 0
    out = capsys.readouterr().out
    assert "point cloud" in out and "12 vertices, 3 faces" in out


def test_info_shows_an_embedded_file_as_its_first_line(tmp_path, capsys):
    """A truth file that embeds a target's TOML prints one line for it, not the file spilled over
    the report's lines (issue 20, raxel info one voice)."""
    path = tmp_path / "truth.json"
    path.write_text(json.dumps({"format": "raxel.robot-cell-truth", "version": 1,
                                "target_toml": "format = \"raxel.target\"\nversion = 1\ntype = \"aruco-grid\"\n"}))
    assert cli.main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "target_toml: format = \"raxel.target\" ... (3 lines)" in out and "type = " not in out


def test_info_json_is_an_argument_not_module_state(tmp_path):
    """``raxel info --json`` reaches every camera-model describer (built-in JSON and HDF5, and the
    OpenCV YAML one calib.pinhole registers) as an argument: the module keeps no switch between calls."""
    from pathlib import Path

    import rigs.info
    from calib.pinhole.interchange import save_pinhole
    from rigs.camera import load_camera
    from rigs.info import describe_file

    model = Path("rigs/models/rpi_hq_cam1.json")
    assert json.loads(describe_file(model, as_json=True))["format"] == "raxel.camera.pupil-shift"
    assert "focal length fx 3861.40" in describe_file(model)   # the next call, text again: nothing left set
    yml = tmp_path / "cam.yml"
    cli.main(["info", str(model)])   # registers calib.pinhole's describers
    save_pinhole(load_camera(model).pinhole, yml)
    assert json.loads(describe_file(yml, as_json=True))["image_size"] == [4056, 3040]
    assert "focal length" in describe_file(yml) and not hasattr(rigs.info, "AS_JSON")
