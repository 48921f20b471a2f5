"""raxel calib pinhole / calib rig / convert and the demo's pinhole stage, in-process."""

import json

import numpy as np
import pytest

import cli
from calib.pinhole import load_pinhole, parse_board
from calib.pinhole.synthetic import board_poses, render_boards
from rigs import PinholeCamera, load_rig
from rigs.capture import write_image
from conftest import shared_data

TRUTH = PinholeCamera((640, 480), [[600, 0, 322], [0, 601, 238], [0, 0, 1]], [-0.2, 0.08, 0.001, -0.0005, -0.01])
SPEC = "charuco:9x7:25mm:18mm:DICT_5X5_100"



@pytest.fixture(scope="module")
def charuco_images(tmp_path_factory):
    folder = tmp_path_factory.mktemp("charuco")
    board = parse_board(SPEC)
    rng = np.random.default_rng(11)
    poses = board_poses(TRUTH, board, 8, distance_mm=450, rng=rng)
    for k, img in enumerate(render_boards(TRUTH, board, poses, rng=rng)):
        write_image(folder / f"view{k:02d}.png", img << 4)
    write_image(folder / "blank.png", np.full((480, 640), 20000, np.uint16))
    return folder


def test_calib_pinhole_on_simulated_charuco(charuco_images, tmp_path, capsys):
    out = tmp_path / "camera.json"
    code = cli.main(["calib", "pinhole", "--board", SPEC, str(charuco_images / "*.png"), "-o", str(out)])
    text = capsys.readouterr().out
    assert code == 0
    assert "found in 8 of 9 images" in text and "skipped" in text and "blank.png" in text
    assert "opencv5: RMS" in text and "view07" in text
    cam = load_pinhole(out)
    assert isinstance(cam, PinholeCamera) and cam.image_size == (640, 480)
    report = json.loads((tmp_path / "camera-report.json").read_text())
    assert len(report["views"]) == 8 and "blank" in report["skipped"]
    for name, (i, j) in {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}.items():
        assert abs(cam.K[i, j] - TRUTH.K[i, j]) < 4 * report["std"][name] + 0.05, name
    for png in ("residuals.png", "coverage.png"):
        assert (tmp_path / "camera-plots" / png).read_bytes()[:4] == b"\x89PNG"


def test_calib_pinhole_reproduces_opencv_left_camera(tmp_path, capsys):
    """OpenCV's own test (modules/python/test/test_calibration.py): RMS 0.196334638 +- 0.01,
    K within L1 10 and distortion within L1 0.05 of its values."""
    folder = shared_data("opencv-stereo-left-right")
    out = tmp_path / "left.yml"
    assert cli.main(["calib", "pinhole", "--board", "chessboard:9x6:30mm", "--no-plots", str(folder / "left*.jpg"), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    rms = float(text.split("RMS ")[1].split(" px")[0])
    # OpenCV's corners (cornerSubPix, win 5, stop at 0.1 px) give 0.196; raxel's saddle fits
    # (rigs/saddle.py, to 0.001 px) give 0.165 (issue 19): at least as good, and K and the
    # distortion still within OpenCV's test tolerances of its values
    assert 0.12 < rms <= 0.196334638 + 0.01 and "found in 13 of 13 images" in text
    cam = load_pinhole(out)
    K_ref = np.array([[532.80992189, 0, 342.4952186], [0, 532.93346422, 233.8879292], [0, 0, 1]])
    d_ref = np.array([-0.281325576, 0.0291130406, 0.0012123433, -0.000140825372, 0.154865844])
    assert np.abs(cam.K - K_ref).sum() < 10 and np.abs(cam.dist - d_ref).sum() < 0.05
    assert not (tmp_path / "left-plots").exists()


def test_calib_rig_opencv_stereo(tmp_path, capsys):
    folder = shared_data("opencv-stereo-left-right")
    out = tmp_path / "stereo.toml"
    # six of the thirteen pairs keep the test quick; the library test uses all of them
    code = cli.main(["calib", "rig", "--board", "chessboard:9x6:30mm", "--camera", f"left={folder / 'left0[1-6].jpg'}",
                     "--camera", f"right={folder / 'right0[1-6].jpg'}", "-o", str(out)])
    text = capsys.readouterr().out
    assert code == 0 and "baseline left-right" in text
    rig = load_rig(out)
    assert rig.names == ["left", "right"]
    assert np.linalg.norm(rig.rig_from_camera("right")[:3, 3]) == pytest.approx(100.0, abs=1.0)
    assert json.loads((tmp_path / "stereo-report.json").read_text())["method"] == "cv2.stereoCalibrate"
    # again with those intrinsics given: only the extrinsics are solved, to the same answer
    again = tmp_path / "again.toml"
    assert cli.main(["calib", "rig", "--board", "chessboard:9x6:30mm", "--camera", f"left={folder / 'left0[1-6].jpg'}",
                     "--camera", f"right={folder / 'right0[1-6].jpg'}", "--intrinsics", f"left={tmp_path / 'stereo.left.json'}",
                     "--intrinsics", f"right={tmp_path / 'stereo.right.json'}", "--no-plots", "-o", str(again)]) == 0
    t = load_rig(again).rig_from_camera("right")[:3, 3]
    np.testing.assert_allclose(t, rig.rig_from_camera("right")[:3, 3], atol=0.05)
    assert cli.main(["calib", "rig", "--board", "chessboard:9x6:30mm", "--camera", f"left={folder / 'left0[1-6].jpg'}",
                     "--camera", f"right={folder / 'right0[1-6].jpg'}", "--intrinsics", "middle=x.json", "-o", str(again)]) == 2


def test_calib_datasheet(tmp_path, capsys):
    assert cli.main(["calib", "datasheet", "--focal-mm", "6", "--binning", "2", "-o", str(tmp_path / "seed.yml")]) == 0
    assert "f = 1935.484 px" in capsys.readouterr().out
    cam = load_pinhole(tmp_path / "seed.yml")
    assert cam.image_size == (2028, 1520) and cam.K[0, 2] == 1013.5
    assert cli.main(["calib", "datasheet", "--sensor", "mine", "--resolution", "1000x800", "--pitch-um", "5",
                     "--focal-mm", "25", "--crop", "100,100,640,480", "-o", str(tmp_path / "m.json")]) == 0
    assert load_pinhole(tmp_path / "m.json").K[0, 0] == pytest.approx(5000.0)
    assert cli.main(["calib", "datasheet", "--sensor", "nokia", "-o", str(tmp_path / "x.json")]) == 2
    assert "unknown sensor 'nokia'" in capsys.readouterr().err
    assert cli.main(["calib", "datasheet", "--crop", "1,2,3", "-o", str(tmp_path / "x.json")]) == 2
    assert "expected X0,Y0,WIDTH,HEIGHT" in capsys.readouterr().err


def test_convert_round_trip_and_approximation(tmp_path, capsys):
    TRUTH.save(tmp_path / "a.json")
    for src, dst in (("a.json", "b.yml"), ("b.yml", "c.cameramodel"), ("c.cameramodel", "d.xml"), ("d.xml", "e.json")):
        assert cli.main(["convert", str(tmp_path / src), str(tmp_path / dst)]) == 0
    back = load_pinhole(tmp_path / "e.json")
    np.testing.assert_array_equal(back.K, TRUTH.K)
    np.testing.assert_array_equal(back.dist, TRUTH.dist)
    capsys.readouterr()
    # a non-central model is approximated, with the error printed and mapped
    code = cli.main(["convert", "rigs/models/rpi_hq_cam0.json", str(tmp_path / "cam0.yml"), "--model", "opencv5",
                     "--depth-mm", "300", "--error-map", str(tmp_path / "err.png")])
    text = capsys.readouterr().out
    assert code == 0 and "PupilShiftCamera -> opencv5" in text and "at 300 mm" in text
    assert load_pinhole(tmp_path / "cam0.yml").dist.size == 5 and (tmp_path / "err.png").exists()
    assert cli.main(["convert", "rigs/models/rpi_hq_cam0.json", str(tmp_path / "c.json"), "--model", "opencv5",
                     "--depth-mm", "300", "--depth-mm", "800", "--fit-centre"]) == 0
    assert "pinhole centre in the model's frame" in capsys.readouterr().out


def test_convert_fit_centre_needs_two_depths_and_stores_the_centre(tmp_path, capsys):
    import cv2

    src = "rigs/models/rpi_hq_cam0.json"
    code = cli.main(["convert", src, str(tmp_path / "one.json"), "--model", "opencv5", "--depth-mm", "300", "--fit-centre"])
    assert code == 2 and "--fit-centre needs two or more different --depth-mm" in capsys.readouterr().err
    assert not (tmp_path / "one.json").exists()
    assert cli.main(["convert", src, str(tmp_path / "one.json"), "--model", "opencv5", "--depth-mm", "300",
                     "--depth-mm", "300", "--fit-centre"]) == 2
    centres = {}
    for name in ("c.json", "c.yml", "c.cameramodel"):
        assert cli.main(["convert", src, str(tmp_path / name), "--model", "opencv5", "--depth-mm", "300",
                         "--depth-mm", "800", "--fit-centre"]) == 0
        text = capsys.readouterr().out
        printed = [float(v) for v in text.split("frame: (")[1].split(")")[0].split(",")]
        assert f"stored in {tmp_path / name} as model_from_pinhole" in text
        centres[name] = printed
    data = json.loads((tmp_path / "c.json").read_text())
    np.testing.assert_allclose(data["centre_mm"], centres["c.json"], atol=1e-4)
    np.testing.assert_allclose(np.array(data["model_from_pinhole"])[:3, 3], centres["c.json"], atol=1e-4)
    assert isinstance(load_pinhole(tmp_path / "c.json"), PinholeCamera)
    fs = cv2.FileStorage(str(tmp_path / "c.yml"), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("model_from_pinhole").mat()[:3, 3], centres["c.yml"], atol=1e-4)
    fs.release()
    assert load_pinhole(tmp_path / "c.yml").image_size == load_pinhole(tmp_path / "c.json").image_size
    from calib.pinhole.interchange import load_mrcal_pose
    np.testing.assert_allclose(np.linalg.inv(load_mrcal_pose(tmp_path / "c.cameramodel"))[:3, 3], centres["c.cameramodel"], atol=1e-4)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["calib", "pinhole", "--board", "chessboard:9x6", "x.png", "-o", "c.json"], "has 3 ':'-separated fields"),
        (["calib", "pinhole", "--board", "hexboard:9x6:3mm", "x.png", "-o", "c.json"], "unknown board spec"),
        (["calib", "pinhole", "--board", "chessboard:9x6:30mm", "nothing-here-*.png", "-o", "c.json"], "no images match"),
        (["calib", "rig", "--board", "chessboard:9x6:30mm", "--camera", "left", "-o", "r.toml"], "expected NAME=GLOB"),
        (["convert", "missing.json", "out.yml"], "no such camera model file"),
    ],
)
def test_user_errors_exit_2(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_no_board_anywhere_lists_the_images(charuco_images, tmp_path, capsys):
    code = cli.main(["calib", "pinhole", "--board", "chessboard:12x11:20mm", str(charuco_images / "view0[0-1].png"),
                     "-o", str(tmp_path / "c.json")])
    err = capsys.readouterr().err
    assert code == 2
    assert "found in 0 of 2 images, need 3 (not found in: view00.png, view01.png)" in err
    assert not (tmp_path / "c.json").exists()


def test_models_of_another_size_are_refused_naming_image_and_model(charuco_images, tmp_path, capsys):
    seed = tmp_path / "seed.json"
    PinholeCamera((1280, 960), TRUTH.K * [[2], [2], [1]], TRUTH.dist).save(seed)
    code = cli.main(["calib", "pinhole", "--board", SPEC, "--initial", str(seed), str(charuco_images / "view0*.png"),
                     "-o", str(tmp_path / "c.json")])
    err = capsys.readouterr().err
    assert code == 2 and "view00.png: image is 640x480 pixels" in err and f"{seed} (--initial) is 1280x960" in err
    assert not (tmp_path / "c.json").exists()
    code = cli.main(["calib", "rig", "--board", SPEC, "--camera", f"a={charuco_images / 'view0*.png'}",
                     "--camera", f"b={charuco_images / 'view0*.png'}", "--intrinsics", f"b={seed}", "-o", str(tmp_path / "r.toml")])
    err = capsys.readouterr().err
    assert code == 2 and "view00.png: image is 640x480 pixels" in err and f"{seed} (--intrinsics b=) is 1280x960" in err
    assert not (tmp_path / "r.toml").exists()


def test_min_views_above_the_images_names_the_option(charuco_images, tmp_path, capsys):
    code = cli.main(["calib", "pinhole", "--board", SPEC, "--min-views", "100", str(charuco_images / "view0*.png"),
                     "-o", str(tmp_path / "c.json")])
    err = capsys.readouterr().err
    assert code == 2 and "found in 8 of 8 images, need 100 (--min-views 100: give more images or lower it)" in err
    assert "not found in" not in err


def test_unwritable_outputs_are_refused_before_the_work(charuco_images, tmp_path, capsys):
    (tmp_path / "afile").write_text("not a folder")
    out = tmp_path / "c.json"
    code = cli.main(["calib", "pinhole", "--board", SPEC, str(charuco_images / "view0*.png"), "-o", str(out),
                     "--plots", str(tmp_path / "afile" / "plots")])
    err = capsys.readouterr().err
    assert code == 2 and f"--plots {tmp_path / 'afile' / 'plots'}: {tmp_path / 'afile'} is a file, not a folder" in err
    assert not out.exists() and not (tmp_path / "c-report.json").exists()
    assert "detect" not in capsys.readouterr().out
    code = cli.main(["calib", "rig", "--board", SPEC, "--camera", f"a={charuco_images / 'view0*.png'}",
                     "--camera", f"b={charuco_images / 'view0*.png'}", "-o", str(tmp_path / "afile" / "r.toml")])
    assert code == 2 and "-o " in capsys.readouterr().err
    (tmp_path / "adir.json").mkdir()
    assert cli.main(["calib", "datasheet", "-o", str(tmp_path / "adir.json")]) == 2
    assert "is a folder, cannot write a file there" in capsys.readouterr().err
    assert cli.main(["convert", "rigs/models/rpi_hq_cam0.json", str(tmp_path / "x.yml"), "--depth-mm", "300",
                     "--error-map", str(tmp_path / "afile" / "e.png")]) == 2
    assert "--error-map" in capsys.readouterr().err and not (tmp_path / "x.yml").exists()


def test_error_map_of_a_pinhole_copy_is_refused(tmp_path, capsys):
    TRUTH.save(tmp_path / "a.json")
    code = cli.main(["convert", str(tmp_path / "a.json"), str(tmp_path / "b.yml"), "--error-map", str(tmp_path / "e.png")])
    assert code == 2 and "--error-map" in capsys.readouterr().err and not (tmp_path / "b.yml").exists()
    assert cli.main(["convert", str(tmp_path / "a.json"), str(tmp_path / "b.yml"), "--model", "opencv4",
                     "--error-map", str(tmp_path / "e.png")]) == 0
    assert (tmp_path / "e.png").read_bytes()[:4] == b"\x89PNG"


def test_demo_pinhole_stage(tmp_path, capsys):
    assert cli.main(["demo", "-o", str(tmp_path), "--only", "scene", "--only", "pinhole"]) == 0
    text = capsys.readouterr().out
    assert "datasheet seed: Raspberry Pi HQ" in text and "f = 483.87 px" in text
    stage = json.loads((tmp_path / "report.json").read_text())["stages"]["pinhole"]
    assert set(stage["cameras"]) == {"cam0", "cam1", "cam2"}
    for cam in stage["cameras"].values():
        # the truth lenses are within ~1 % of the datasheet focal length: a few pixels at 1/8 scale
        assert abs(cam["dfx_px"]) < 5 and 0 < cam["rms_px"] < 10


def test_info_describes_opencv_and_mrcal_models(tmp_path, capsys):
    import cli
    from rigs import PinholeCamera
    from calib.pinhole.interchange import save_opencv

    cam = PinholeCamera((64, 48), np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]]), np.array([-0.1, 0.01, 0, 0]))
    save_opencv(cam, tmp_path / "cam.yml")
    assert cli.main(["info", str(tmp_path / "cam.yml")]) == 0
    out = capsys.readouterr().out
    assert "PinholeCamera 64x48 px" in out and "principal point (31.50, 23.50)" in out and "k1 -0.1" in out


def test_datasheet_refuses_options_it_would_ignore(tmp_path, capsys):
    import cli

    out = tmp_path / "x.json"
    assert cli.main(["calib", "datasheet", "--sensor", "rpi-hq", "--resolution", "100x100", "-o", str(out)]) == 2
    assert "shipped sensor" in capsys.readouterr().err and not out.exists()
    assert cli.main(["calib", "datasheet", "--sensor", "mine", "--resolution", "100x100", "--pitch-um=nan", "-o", str(out)]) == 2
    assert "--pitch-um" in capsys.readouterr().err and not out.exists()
    # --resolution and --pitch-um alone describe a new sensor
    assert cli.main(["calib", "datasheet", "--resolution", "100x80", "--pitch-um", "5", "--focal-mm", "3", "-o", str(out)]) == 0
    assert json.loads(out.read_text())["image_size"] == [100, 80]


def test_wrong_dictionary_names_the_one_that_finds_markers(charuco_images, tmp_path, capsys):
    """The board's images searched for another dictionary: the probe (rigs.dictionary_probe) names the one that finds them."""
    wrong = SPEC.rsplit(":", 1)[0] + ":DICT_7X7_50"
    code = cli.main(["calib", "pinhole", "--board", wrong, str(charuco_images / "view0[0-3].png"), "-o", str(tmp_path / "c.json")])
    err = capsys.readouterr().err
    assert code == 2 and "no DICT_7X7_50 marker found in any of the 4 images; " in err, err
    # the board's 31 markers are in DICT_5X5_50 (DICT_5X5_100's first 50): the smallest that holds the ids is named
    assert "DICT_5X5_50 finds" in err and "is the --board spec's dictionary right?" in err, err
    assert "DICT_4X4" not in err, err  # no stray detections inside the 5x5 markers
