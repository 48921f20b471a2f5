"""Board specs, detection accuracy on simulated prints against the truth, and OpenCV's gold corners."""

import json

import numpy as np
import pytest

from calib.pinhole import Board, load_board, parse_board
from calib.pinhole.detect import detect_files
from calib.pinhole.synthetic import board_poses, render_boards
from rigs import PinholeCamera, make_transform, rotvec_to_matrix, transform_points
from rigs.capture import write_image
from conftest import shared_data

CAMERA = PinholeCamera((640, 480), [[600, 0, 322], [0, 601, 238], [0, 0, 1]], [-0.2, 0.08, 0.001, -0.0005, -0.01])



@pytest.mark.parametrize(
    "spec, expected",
    [
        ("chessboard:9x6:30mm", dict(kind="chessboard", cols=9, rows=6, square_mm=30.0)),
        ("chessboard:9x6:3cm", dict(kind="chessboard", cols=9, rows=6, square_mm=30.0)),
        ("charuco:5x7:0.04m:0.02m:DICT_6X6_250", dict(kind="charuco", cols=5, rows=7, square_mm=40.0, marker_mm=20.0)),
        ("aruco:5x7:40mm:10:DICT_4X4_50", dict(kind="aruco", cols=5, rows=7, square_mm=40.0, marker_mm=10.0, dictionary="DICT_4X4_50")),
    ],
)
def test_parse_spec_and_round_trip(spec, expected):
    board = parse_board(spec)
    for key, value in expected.items():
        assert getattr(board, key) == pytest.approx(value) if isinstance(value, float) else getattr(board, key) == value
    assert parse_board(board.spec) == board


@pytest.mark.parametrize(
    "spec, match",
    [
        ("checkerboard:9x6:30mm", "unknown board spec"),
        ("chessboard:9x6", "has 3 ':'-separated fields"),
        ("chessboard:9by6:30mm", "is not COLSxROWS"),
        ("chessboard:9x6:30furlong", "is not a length"),
        ("chessboard:1x6:30mm", "at least 2x2"),
        ("charuco:5x7:40mm:50mm:DICT_6X6_250", "must be smaller than the square"),
        ("charuco:5x7:40mm:20mm:DICT_NOPE", "unknown ArUco dictionary"),
    ],
)
def test_bad_specs(spec, match):
    with pytest.raises(ValueError, match=match):
        parse_board(spec)


def test_board_toml(tmp_path):
    path = tmp_path / "board.toml"
    path.write_text('format = "raxel.board"\nversion = 1\nkind = "charuco"\ncols = 5\nrows = 7\n'
                    'square_mm = 40.0\nmarker_mm = 20.0\ndictionary = "DICT_6X6_250"\n')
    assert parse_board(str(path)) == parse_board("charuco:5x7:40mm:20mm:DICT_6X6_250")
    path.write_text('format = "raxel.board"\nversion = 2\n')
    with pytest.raises(ValueError, match="version 2 is not supported"):
        load_board(path)
    path.write_text('format = "raxel.board"\nversion = 1\nkind = "chessboard"\n')
    with pytest.raises(ValueError, match="missing key 'cols'"):
        load_board(path)


def test_object_points_geometry():
    chess = parse_board("chessboard:4x3:10mm").object_points
    assert chess.shape == (12, 3) and np.allclose(chess[5], [10, 10, 0])
    charuco = parse_board("charuco:5x7:40mm:20mm:DICT_6X6_250").object_points
    assert charuco.shape == (4 * 6, 3) and np.allclose(charuco[0], [40, 40, 0])
    grid = parse_board("aruco:3x2:30mm:10mm:DICT_4X4_50").object_points
    assert grid.shape == (24, 3) and np.allclose(grid[4], [40, 0, 0])  # marker 1 starts after 30 + 10 mm


@pytest.mark.parametrize(
    "spec, rms_tol, max_tol",
    [
        ("chessboard:9x6:25mm", 0.08, 0.3),
        ("charuco:9x7:25mm:18mm:DICT_5X5_100", 0.2, 0.6),
        ("aruco:5x4:36mm:9mm:DICT_4X4_50", 0.5, 1.2),
    ],
)
def test_detection_matches_simulated_truth(spec, rms_tol, max_tol):
    """Corners of a print rendered through a distorted lens (shot + read noise, 0.7 px blur) are
    found where the true model projects the board points; the tolerances are a few times the
    detectors' noise-limited precision at ~25 px squares."""
    board = parse_board(spec)
    rng = np.random.default_rng(3)
    poses = board_poses(CAMERA, board, 4, distance_mm=450, rng=rng)
    errors = []
    for T, img in zip(poses, render_boards(CAMERA, board, poses, rng=rng, pixels_per_square=36)):
        det = board.detect(img)
        assert det is not None and len(det) >= board.min_points
        truth = CAMERA.project(transform_points(T, det.object_points))
        errors.append(np.linalg.norm(det.uv - truth, axis=1))
    e = np.concatenate(errors)
    assert np.sqrt(np.mean(e**2)) < rms_tol and e.max() < max_tol


@pytest.mark.parametrize("roll_deg", [0, 90, 180, 270])
def test_chessboard_numbering_follows_the_board_not_the_image(roll_deg):
    """A 9x6 chessboard is not 180-degree symmetric: the numbering must stay on the physical
    corners however the board is rolled, or stereo views of it would disagree."""
    board = parse_board("chessboard:9x6:20mm")
    centre = board.object_points.mean(0)
    R = rotvec_to_matrix([0.15, -0.1, np.deg2rad(roll_deg)])
    T = make_transform(R, np.array([0, 0, 400.0]) - R @ centre)
    det = board.detect(render_boards(CAMERA, board, [T], pixels_per_square=30)[0])
    truth = CAMERA.project(transform_points(T, det.object_points))
    assert np.abs(det.uv - truth).max() < 0.5


def test_nothing_found_on_a_blank_image():
    blank = np.full((240, 320), 128, np.uint8)
    for spec in ("chessboard:9x6:25mm", "charuco:5x7:40mm:20mm:DICT_6X6_250", "aruco:5x7:40mm:10mm:DICT_6X6_250"):
        assert parse_board(spec).detect(blank) is None
    with pytest.raises(ValueError, match="grey"):
        parse_board("chessboard:9x6:25mm").detect(np.zeros((4, 4, 4, 4)))


def test_detect_files_lists_failures_and_rejects_mixed_sizes(tmp_path):
    board = parse_board("chessboard:9x6:25mm")
    rng = np.random.default_rng(0)
    poses = board_poses(CAMERA, board, 2, distance_mm=450, rng=rng)
    for k, img in enumerate(render_boards(CAMERA, board, poses, rng=rng)):
        write_image(tmp_path / f"view{k}.png", img << 4)
    write_image(tmp_path / "blank.png", np.full((480, 640), 1000, np.uint16))
    found = detect_files(board, sorted(tmp_path.glob("*.png")))
    assert sorted(found.detections) == ["view0", "view1"] and list(found.failed) == ["blank"]
    assert "no chessboard 9x6 found" in found.failed["blank"] and found.image_size == (640, 480)
    write_image(tmp_path / "small.png", np.zeros((100, 200), np.uint16))
    with pytest.raises(ValueError, match=r"different sizes \(640x480: .*200x100: small.png"):
        detect_files(board, sorted(tmp_path.glob("*.png")))
    with pytest.raises(FileNotFoundError, match="no such image file"):
        detect_files(board, [tmp_path / "missing.png"])
    (tmp_path / "junk.png").write_text("not an image")
    with pytest.raises(OSError, match="cannot read image"):
        detect_files(board, [tmp_path / "junk.png"])
    with pytest.raises(ValueError, match="no images given"):
        detect_files(board, [])


@pytest.mark.parametrize("name", ["choriginal.jpg", "chocclusion_original.jpg"])
def test_charuco_markers_match_opencv_gold_corners(name):
    folder = shared_data("opencv-aruco-tutorial")
    gold = json.loads((folder / "gold_corners.json").read_text())[name]
    from calib.pinhole import read_grey

    board = Board(kind="charuco", cols=5, rows=7, square_mm=40.0, marker_mm=20.0, dictionary=gold["dictionary"])
    det = board.detect(read_grey(folder / name))
    assert det is not None
    found = dict(zip(det.marker_ids.tolist(), det.marker_corners))
    assert set(gold["ids"]) <= set(found)
    for marker_id, corners in zip(gold["ids"], gold["corners_px"]):
        assert np.abs(found[marker_id] - np.asarray(corners)).max() <= gold["tolerance_px"]
    # the interpolated ChArUco corners lie on the board (24 inner corners at most)
    assert 6 <= len(det) <= 24 and det.ids.max() < 24
