"""raxel.target spec files: loading, OpenCV-identical object points, rendering at true scale."""

import struct

import cv2
import numpy as np
import pytest

from rigs.target import Target, black_rectangles, load_target, parse_target, render_target, save_target, write_print_png

GRID = """format = "raxel.target"
version = 1
type = "aruco-grid"
dictionary = "DICT_4X4_50"
markers = [4, 3]
marker_mm = 40.0
separation_mm = 10.0
first_id = 5
"""

CHARUCO = """format = "raxel.target"
version = 1
type = "charuco"
dictionary = "DICT_5X5_100"
squares = [5, 4]
marker_mm = 30.0
square_mm = 40.0
"""


def write(tmp_path, text, name="t.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_grid_object_points_are_opencv_gridboard(tmp_path):
    t = load_target(write(tmp_path, GRID))
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    board = cv2.aruco.GridBoard((4, 3), 40.0, 10.0, d, np.arange(5, 17))
    np.testing.assert_array_equal(t.marker_corners, np.asarray(board.getObjPoints()).reshape(-1, 4, 3))
    assert t.marker_ids.tolist() == list(range(5, 17))
    ids, pts = t.features()
    assert ids[:4].tolist() == [20, 21, 22, 23] and pts.shape == (48, 3)
    pairs, nominal = t.edges()
    lengths = np.linalg.norm(pts[np.searchsorted(ids, pairs[:, 0])] - pts[np.searchsorted(ids, pairs[:, 1])], axis=1)
    np.testing.assert_allclose(lengths, 40.0)
    assert len(pairs) == 48 and (nominal == 40.0).all()


def test_charuco_corners_and_round_trip(tmp_path):
    t = load_target(write(tmp_path, CHARUCO))
    board = cv2.aruco.CharucoBoard((5, 4), 40.0, 30.0, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100))
    np.testing.assert_array_equal(t.chessboard_corners, np.asarray(board.getChessboardCorners()))
    pairs, nominal = t.edges()
    pts = t.features()[1]
    np.testing.assert_allclose(np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1), 40.0)
    save_target(t, tmp_path / "again.toml")
    assert load_target(tmp_path / "again.toml") == Target(**{**t.__dict__, "name": "again"})


@pytest.mark.parametrize("text, message", [
    (GRID.replace('"raxel.target"', '"raxel.rig"'), "format is 'raxel.rig'"),
    (GRID.replace("version = 1", "version = 7"), "version 7 is not supported"),
    (GRID.replace('"aruco-grid"', '"checkerboard"'), "type must be one of"),
    (GRID.replace("DICT_4X4_50", "DICT_9X9_5"), "unknown ArUco dictionary"),
    (GRID.replace("separation_mm = 10.0\n", ""), "needs separation_mm"),
    (GRID.replace("[4, 3]", "[4]"), r"markers must be \[columns, rows\]"),
    (GRID.replace("marker_mm = 40.0", "marker_mm = -4.0"), "marker_mm must be > 0"),
    (GRID.replace("first_id = 5", "first_id = 45"), "do not fit in DICT_4X4_50"),
    (GRID + "colour = 1\n", "unknown field"),
    (CHARUCO.replace("square_mm = 40.0", "square_mm = 20.0"), "square_mm must be > marker_mm"),
    ("format = ", "not a valid TOML file"),
])
def test_bad_files_name_the_file_and_the_problem(tmp_path, text, message):
    p = write(tmp_path, text)
    with pytest.raises(ValueError, match=message) as err:
        load_target(p)
    assert str(p) in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such target file"):
        load_target(tmp_path / "nope.toml")


@pytest.mark.parametrize("text, dpi", [(GRID, 300.0), (CHARUCO, 150.0)])
def test_render_is_true_scale(tmp_path, text, dpi):
    t = load_target(write(tmp_path, text))
    r = render_target(t, dpi, margin_mm=10.0)
    assert r.plane.pitch_mm == pytest.approx(25.4 / dpi, rel=1e-4)  # the PNG's whole pixels per metre
    assert r.plane.pitch_mm == pytest.approx(25.4 / r.dpi, rel=1e-12)
    assert r.plane.gamma == 1.0 and r.plane.black == pytest.approx(0.05)
    w_mm, h_mm = r.plane.size_mm
    assert w_mm == pytest.approx(t.size_mm[0] + 20, abs=2 * r.plane.pitch_mm)
    # total ink equals the black area of the board (area coverage is exact)
    ink_mm2 = (1 - r.texture.astype(float)).sum() * r.plane.pitch_mm**2
    expected = sum((x1 - x0) * (y1 - y0) * cells.mean() for x0, y0, x1, y1, cells in black_rectangles(t))
    assert ink_mm2 == pytest.approx(expected, rel=1e-6)
    # detected features land on the object points (texture pixel i at i * pitch in the plane frame)
    grey = r.to_uint8()
    ids, pts = t.features()
    if t.type == "charuco":
        corners, cids, _, _ = cv2.aruco.CharucoDetector(t.cv_board()).detectBoard(grey)
        found = {int(i): c for i, c in zip(cids.ravel(), corners.reshape(-1, 2))}
    else:
        from triangulate.validation import detect_features
        found = detect_features(grey, t)
    assert len(found) == len(ids)
    uv = np.array([found[int(i)] for i in ids])
    plane_xy = (np.column_stack([pts[:, :2], np.ones(len(pts))]) @ r.plane_from_target[:3, [0, 1, 3]].T)[:, :2]
    np.testing.assert_allclose(uv * r.plane.pitch_mm, plane_xy, atol=0.1 * r.plane.pitch_mm + 0.01)


def test_print_png_carries_its_dpi(tmp_path):
    t = load_target(write(tmp_path, GRID))
    r = render_target(t, 254.0)
    write_print_png(tmp_path / "t.png", r)
    data = (tmp_path / "t.png").read_bytes()
    i = data.index(b"pHYs")
    ppm_x, ppm_y, unit = struct.unpack(">IIB", data[i + 4:i + 13])
    assert (ppm_x, ppm_y, unit) == (10000, 10000, 1)
    img = cv2.imread(str(tmp_path / "t.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(img, r.to_uint8())
    with pytest.raises(ValueError, match="dpi must be > 0"):
        render_target(t, 0)


@pytest.mark.parametrize("spec, expected", [
    ("chessboard:9x6:30mm", dict(type="chessboard", markers=(10, 7), square_mm=30.0)),
    ("charuco:5x7:40mm:20mm:DICT_6X6_250", dict(type="charuco", markers=(5, 7), square_mm=40.0, marker_mm=20.0)),
    ("aruco:5x7:40mm:10mm:DICT_6X6_250", dict(type="aruco-grid", markers=(5, 7), marker_mm=40.0, separation_mm=10.0)),
])
def test_spec_strings_construct_the_target(spec, expected, tmp_path):
    t = parse_target(spec)
    for key, value in expected.items():
        assert getattr(t, key) == value
    assert t.spec == spec and parse_target(t.spec) == t
    save_target(t, tmp_path / "t.toml")
    assert load_target(tmp_path / "t.toml") == Target(**{**t.__dict__, "name": "t"})


def test_chessboard_target_features_edges_and_print(tmp_path):
    t = parse_target("chessboard:4x3:10mm")
    ids, pts = t.features()
    assert ids.tolist() == list(range(12)) and np.allclose(pts[5], [10, 10, 0])
    pairs, nominal = t.edges()
    assert len(pairs) == 3 * 3 + 2 * 4 and (nominal == 10).all()
    assert t.extent_mm == (-10.0, -10.0, 40.0, 30.0)
    r = render_target(t, 25.4 * 10, margin_mm=10.0)  # 10 texels per square
    img = r.to_uint8()
    # the top-left square is black, the board origin sits one square in
    origin = r.plane_from_target[:2, 3] / r.plane.pitch_mm
    assert img[int(origin[1] - 5), int(origin[0] - 5)] < 20 and img[int(origin[1] - 5), int(origin[0] + 5)] > 235
    ok, corners = cv2.findChessboardCornersSB(img, (4, 3))
    assert ok


def test_board_file_is_a_target(tmp_path):
    p = write(tmp_path, 'format = "raxel.board"\nversion = 1\nkind = "aruco"\ncols = 4\nrows = 3\n'
                        'square_mm = 40.0\nmarker_mm = 10.0\ndictionary = "DICT_4X4_50"\n', "b.toml")
    t = load_target(p)
    assert (t.type, t.markers, t.marker_mm, t.separation_mm) == ("aruco-grid", (4, 3), 40.0, 10.0)
    assert parse_target(str(p)) == t


@pytest.mark.parametrize("spec, match", [
    ("checkerboard:9x6:30mm", "unknown board spec"),
    ("chessboard:1x6:30mm", "at least 2x2"),
    ("charuco:5x7:40mm:50mm:DICT_6X6_250", "must be smaller than the square"),
    ("aruco:5x7:40mm:10mm:DICT_NOPE", "unknown ArUco dictionary"),
])
def test_bad_spec_strings(spec, match):
    with pytest.raises(ValueError, match=match):
        parse_target(spec)


@pytest.mark.parametrize("dpi", [97.0, 150.0, 173.0])
def test_rendered_markers_measure_40_mm_in_the_png_at_any_dpi(tmp_path, capsys, dpi):
    import cli

    spec = write(tmp_path, 'format = "raxel.target"\nversion = 1\ntype = "aruco-grid"\ndictionary = "DICT_4X4_50"\n'
                           'markers = [4, 3]\nmarker_mm = 40.0\nseparation_mm = 10.0\n')
    png = tmp_path / "t.png"
    assert cli.main(["target", "render", str(spec), "--dpi", f"{dpi:g}", "--margin", "10", "-o", str(png)]) == 0
    out = capsys.readouterr().out
    assert "marker 40.000 mm = " in out and "anti-aliased" in out
    # the scale a printer uses is the PNG's own: pHYs pixels per metre
    data = png.read_bytes()
    i = data.index(b"pHYs")
    ppm, _, unit = struct.unpack(">IIB", data[i + 4:i + 13])
    assert unit == 1
    pitch = 1000.0 / ppm
    assert f"(PNG {ppm} px/m = {pitch * 1000:.4f} um/px)" in out
    ink = 1 - cv2.imread(str(png), cv2.IMREAD_GRAYSCALE).astype(float) / 255
    module = 40.0 / 6  # DICT_4X4 with its one-module black border: 6 modules per marker
    for mx, my in [(0, 0), (3, 2)]:  # first and last marker
        x0, y0 = 10 + mx * 50, 10 + my * 50  # marker's top-left, mm on the sheet (10 mm margin)
        lo = lambda mm: int(round((mm - 5) / pitch))  # noqa: E731 - half a gap before the marker
        hi = lambda mm: int(round((mm + 45) / pitch))  # noqa: E731 - half a gap after it
        row = int((y0 + module / 2) / pitch)  # through the middle of the top border
        col = int((x0 + module / 2) / pitch)  # through the middle of the left border
        width = ink[row, lo(x0):hi(x0)].sum() * pitch
        height = ink[lo(y0):hi(y0), col].sum() * pitch
        assert abs(width - 40.0) < 0.001 and abs(height - 40.0) < 0.001, (width, height)
        # and where: the ink's centre lies at the marker's centre (texture pixel i covers [i, i + 1] * pitch)
        x_ink = ink[row, lo(x0):hi(x0)]
        centre = ((np.arange(lo(x0), hi(x0)) * x_ink).sum() / x_ink.sum() + 0.5) * pitch
        assert abs(centre - (int(round(10 / pitch)) * pitch + mx * 50 + 20)) < 0.001
