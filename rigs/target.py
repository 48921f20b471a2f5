"""Printed calibration/validation targets - the one target model of raxel: chessboards, ChArUco
boards and ArUco grids, from spec strings or ``raxel.target`` / ``raxel.board`` files; object
points; rendering.

A target file (TOML) describes an ArUco grid, a ChArUco board or a chessboard::

    format = "raxel.target"
    version = 1
    type = "aruco-grid"            # or "charuco", "chessboard"
    dictionary = "DICT_4X4_50"     # any cv2.aruco.DICT_* name (not for chessboards), or a custom one:
    # dictionary = {markers = 17, bits = 5, seed = 42}   cv2.aruco.extendDictionary(17, 5, randomSeed=42)
    # dictionary = {file = "markers.json"}               marker bits (raxel.aruco-dictionary, rigs/aruco_dictionaries.py)
    markers = [4, 3]               # aruco-grid: marker columns, rows
    marker_mm = 40.0               # side of the black marker square, mm (not for chessboards)
    separation_mm = 10.0           # aruco-grid: gap between markers, mm
    first_id = 0                   # id of the first marker (row-major from the top left)
    # charuco and chessboard:
    # squares = [5, 4]             # chessboard squares: columns, rows
    # square_mm = 50.0             # chessboard square side, mm
    # legacy_pattern = false       # charuco: boards of OpenCV < 4.6 (or calib.io) with an even row count

Spec strings (:func:`parse_target`; lengths take ``mm`` (default), ``cm``, ``m`` or ``in``)::

    chessboard:COLSxROWS:SQUARE                     inner corners, e.g. chessboard:9x6:30mm
    charuco:SQUARESXxSQUARESY:SQUARE:MARKER:DICT    e.g. charuco:5x7:40mm:20mm:DICT_6X6_250
    aruco:MARKERSXxMARKERSY:MARKER:SEPARATION:DICT  ArUco grid, e.g. aruco:5x7:40mm:10mm:DICT_6X6_250

and the path of a ``raxel.target`` or ``raxel.board`` TOML file construct the same :class:`Target`.
DICT is a ``cv2.aruco.DICT_*`` name, ``generated-17-5x5-seed42`` (17 markers of 5 x 5 bits,
``cv2.aruco.extendDictionary(17, 5, randomSeed=42)``) or the path of a ``.json`` file of marker
bits, e.g. ``charuco:7x5:25.62mm:20.56mm:generated-17-5x5-seed42``.

Target frame: exactly OpenCV's board frame (``cv2.aruco.GridBoard`` / ``cv2.aruco.CharucoBoard``
object points): origin at the top-left corner of the board, x right, y down, z into the board
(away from a viewer), mm. Marker corners are ordered as OpenCV detects them: top-left, top-right,
bottom-right, bottom-left. A chessboard's origin is its first inner corner (OpenCV's chessboard
convention); its top-left square is black.

:func:`render_target` draws the board at a print resolution with exact area coverage (the edge of
every cell is anti-aliased by the fraction of the texture pixel it covers) and returns the texture
with a :class:`~rigs.screens.Plane` (gamma 1, ink black 0.05) so the simulator can show it to cameras.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .aruco_dictionaries import dictionary_name, dictionary_toml, make_dictionary
from .fileio import atomic_path, check_format, read_toml
from .screens import Plane
from .transforms import make_transform

__all__ = ["Target", "RenderedTarget", "TARGET_TYPES", "parse_target", "load_target", "save_target", "render_target",
           "write_print_png", "print_pixels_per_metre", "black_rectangles"]

TARGET_TYPES = ("aruco-grid", "charuco", "chessboard")
INK_BLACK = 0.05
_UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}


@dataclass(frozen=True, kw_only=True)
class Target:
    """A printed ArUco grid, ChArUco board or chessboard (see the module docstring for the files).

    type : "aruco-grid", "charuco" or "chessboard"
    dictionary : ArUco dictionary, e.g. "DICT_4X4_50", "generated-17-5x5-seed42" or
        "file:/path/markers.json" (``rigs.aruco_dictionaries``; "" for a chessboard)
    markers : (columns, rows) of markers (aruco-grid); for charuco and chessboard the (columns,
        rows) of squares (a chessboard of 10 x 7 squares has 9 x 6 inner corners)
    marker_mm : marker side, mm (0 for a chessboard)
    separation_mm : gap between markers, mm (aruco-grid only)
    square_mm : chessboard square side, mm (charuco and chessboard)
    first_id : id of the first marker
    legacy_pattern : ChArUco boards made by OpenCV < 4.6 (or calib.io) with an even row count
    name : label for messages and the simulator plane
    """

    type: str
    dictionary: str = ""
    markers: tuple[int, int]
    marker_mm: float = 0.0
    separation_mm: float = 0.0
    square_mm: float = 0.0
    first_id: int = 0
    legacy_pattern: bool = False
    name: str = "target"

    def __post_init__(self):
        if self.type not in TARGET_TYPES:
            raise ValueError(f"target type must be one of {TARGET_TYPES}, got {self.type!r}")
        cols, rows = (int(v) for v in self.markers)
        object.__setattr__(self, "markers", (cols, rows))
        if self.type == "chessboard":
            if cols < 3 or rows < 3:
                raise ValueError(f"a chessboard needs at least 2x2 inner corners (3x3 squares), got {cols}x{rows} squares")
            if not self.square_mm > 0:
                raise ValueError(f"square_mm must be > 0, got {self.square_mm}")
            return
        object.__setattr__(self, "dictionary", dictionary_name(self.dictionary))
        self.cv_dictionary()  # an unknown name or a bad bits file fails here
        if cols < 1 or rows < 1 or (self.type == "charuco" and (cols < 2 or rows < 2)):
            raise ValueError(f"markers/squares must be [columns, rows] >= 1 (charuco >= 2), got {list(self.markers)}")
        if not self.marker_mm > 0:
            raise ValueError(f"marker_mm must be > 0, got {self.marker_mm}")
        if self.type == "aruco-grid" and not self.separation_mm >= 0:
            raise ValueError(f"separation_mm must be >= 0, got {self.separation_mm}")
        if self.type == "charuco" and not self.square_mm > self.marker_mm:
            raise ValueError(f"charuco square_mm must be > marker_mm: the marker ({self.marker_mm:g} mm) must be "
                             f"smaller than the square ({self.square_mm:g} mm)")
        if self.first_id < 0 or self.first_id + self.n_markers > self.cv_dictionary().bytesList.shape[0]:
            raise ValueError(
                f"ids {self.first_id}..{self.first_id + self.n_markers - 1} do not fit in {self.dictionary} "
                f"({self.cv_dictionary().bytesList.shape[0]} markers)"
            )

    @property
    def n_markers(self) -> int:
        cols, rows = self.markers
        if self.type == "chessboard":
            return 0
        return cols * rows if self.type == "aruco-grid" else (cols * rows) // 2

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the board's printed area, mm."""
        cols, rows = self.markers
        if self.type != "aruco-grid":
            return cols * self.square_mm, rows * self.square_mm
        return cols * self.marker_mm + (cols - 1) * self.separation_mm, rows * self.marker_mm + (rows - 1) * self.separation_mm

    @property
    def extent_mm(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) of the printed area in the target frame, mm (a chessboard's origin is
        its first inner corner, one square into the board)."""
        w, h = self.size_mm
        x0 = -self.square_mm if self.type == "chessboard" else 0.0
        return x0, x0, x0 + w, x0 + h

    @property
    def inner_corners(self) -> tuple[int, int]:
        """(columns, rows) of inner chessboard corners (chessboard, charuco; (0, 0) for a grid)."""
        if self.type == "aruco-grid":
            return 0, 0
        return self.markers[0] - 1, self.markers[1] - 1

    @property
    def spec(self) -> str:
        """The target as a spec string (``first_id``, ``legacy_pattern`` and ``name`` are not part of it)."""
        cols, rows = self.markers
        if self.type == "chessboard":
            return f"chessboard:{cols - 1}x{rows - 1}:{self.square_mm:g}mm"
        d = self.dictionary.removeprefix("file:")  # a bits file is named by its path in a spec
        if self.type == "charuco":
            return f"charuco:{cols}x{rows}:{self.square_mm:g}mm:{self.marker_mm:g}mm:{d}"
        return f"aruco:{cols}x{rows}:{self.marker_mm:g}mm:{self.separation_mm:g}mm:{d}"

    def cv_dictionary(self):
        """The ``cv2.aruco.Dictionary`` of the target's markers."""
        if self.type == "chessboard":
            raise ValueError(f"target {self.name!r}: a chessboard has no ArUco dictionary")
        return make_dictionary(self.dictionary)

    def cv_board(self):
        """The OpenCV board (``cv2.aruco.GridBoard`` or ``cv2.aruco.CharucoBoard``), ids from ``first_id``."""
        import cv2

        if self.type == "chessboard":
            raise ValueError(f"target {self.name!r}: a chessboard has no ArUco board object")
        ids = np.arange(self.first_id, self.first_id + self.n_markers, dtype=np.int32)
        if self.type == "charuco":
            board = cv2.aruco.CharucoBoard(self.markers, self.square_mm, self.marker_mm, self.cv_dictionary(), ids)
            board.setLegacyPattern(bool(self.legacy_pattern))
            return board
        return cv2.aruco.GridBoard(self.markers, self.marker_mm, self.separation_mm, self.cv_dictionary(), ids)

    @property
    def marker_ids(self) -> np.ndarray:
        """(M,) int ids of the markers, in the board's order (empty for a chessboard)."""
        if self.type == "chessboard":
            return np.zeros(0, dtype=int)
        return np.asarray(self.cv_board().getIds(), dtype=int).ravel()

    @property
    def marker_corners(self) -> np.ndarray:
        """(M, 4, 3) float, mm, target frame: the board's object points (TL, TR, BR, BL per marker)."""
        if self.type == "chessboard":
            return np.zeros((0, 4, 3))
        return np.asarray(self.cv_board().getObjPoints(), dtype=float).reshape(-1, 4, 3)

    @property
    def chessboard_corners(self) -> np.ndarray:
        """(K, 3) float, mm: inner chessboard corners, row-major (empty for an aruco grid)."""
        if self.type == "chessboard":
            cols, rows = self.inner_corners
            c, r = np.meshgrid(np.arange(cols), np.arange(rows))
            return np.column_stack([c.ravel(), r.ravel(), np.zeros(c.size)]) * np.array([self.square_mm, self.square_mm, 1.0])
        if self.type != "charuco":
            return np.zeros((0, 3))
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=float).reshape(-1, 3)

    def features(self) -> tuple[np.ndarray, np.ndarray]:
        """Measurable points of the target: ``(ids (K,) int, points (K, 3) mm, target frame)``.

        aruco-grid: the 4 corners of every marker, id = 4 * marker_id + corner (0 TL, 1 TR, 2 BR,
        3 BL); charuco: the inner chessboard corners, id = OpenCV's ChArUco corner id; chessboard:
        the inner corners, id = col + row * (inner columns), as ``findChessboardCorners`` orders them.
        """
        if self.type != "aruco-grid":
            pts = self.chessboard_corners
            return np.arange(len(pts)), pts
        ids = (4 * self.marker_ids[:, None] + np.arange(4)).ravel()
        return ids, self.marker_corners.reshape(-1, 3)

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Pairs of feature ids with a nominal distance: ``(pairs (E, 2) int, length_mm (E,))``.

        aruco-grid: the 4 sides of every marker (TL-TR, TR-BR, BR-BL, BL-TL), ``marker_mm`` each;
        charuco and chessboard: horizontally and vertically adjacent inner corners, ``square_mm`` each.
        """
        if self.type != "aruco-grid":
            cols, rows = self.inner_corners
            grid = np.arange(cols * rows).reshape(rows, cols)
            pairs = np.concatenate([np.column_stack([grid[:, :-1].ravel(), grid[:, 1:].ravel()]),
                                    np.column_stack([grid[:-1].ravel(), grid[1:].ravel()])])
            return pairs, np.full(len(pairs), self.square_mm)
        base = 4 * self.marker_ids[:, None]
        pairs = np.stack([base + np.arange(4), base + (np.arange(4) + 1) % 4], axis=-1).reshape(-1, 2)
        return pairs, np.full(len(pairs), self.marker_mm)

    def to_toml(self) -> str:
        lines = ['format = "raxel.target"', "version = 1", f'type = "{self.type}"']
        if self.type == "chessboard":
            lines += [f"squares = [{self.markers[0]}, {self.markers[1]}]", f"square_mm = {self.square_mm!r}"]
            return "\n".join(lines) + "\n"
        lines.append(f"dictionary = {dictionary_toml(self.dictionary)}")
        key = "squares" if self.type == "charuco" else "markers"
        lines.append(f"{key} = [{self.markers[0]}, {self.markers[1]}]")
        lines.append(f"marker_mm = {self.marker_mm!r}")
        if self.type == "charuco":
            lines.append(f"square_mm = {self.square_mm!r}")
            if self.legacy_pattern:
                lines.append("legacy_pattern = true")
        else:
            lines.append(f"separation_mm = {self.separation_mm!r}")
        lines.append(f"first_id = {self.first_id}")
        return "\n".join(lines) + "\n"


def _length(text: str, spec: str) -> float:
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?\d+)?)\s*(mm|cm|m|in)?\s*", text)
    if not m:
        raise ValueError(f"board {spec!r}: {text!r} is not a length (e.g. 30mm, 4cm, 0.04m)")
    value = float(m.group(1)) * _UNITS[m.group(2) or "mm"]
    if value <= 0:
        raise ValueError(f"board {spec!r}: length {text!r} must be > 0")
    return value


def _grid(text: str, spec: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise ValueError(f"board {spec!r}: {text!r} is not COLSxROWS")
    return int(m.group(1)), int(m.group(2))


def parse_target(spec) -> Target:
    """A target from a spec string (see the module docstring) or the path of a ``raxel.target`` /
    ``raxel.board`` TOML file. Errors name the spec and the field."""
    spec = str(spec).strip()
    if spec.endswith(".toml"):
        return load_target(spec)
    parts = spec.split(":")
    kind = parts[0].lower()
    expected = {"chessboard": 3, "charuco": 5, "aruco": 5}
    if kind not in expected:
        raise ValueError(
            f"unknown board spec {spec!r}: expected chessboard:COLSxROWS:SQUARE, "
            "charuco:SXxSY:SQUARE:MARKER:DICT, aruco:MXxMY:MARKER:GAP:DICT or a board .toml file"
        )
    if len(parts) != expected[kind]:
        raise ValueError(f"board {spec!r}: a {kind} spec has {expected[kind]} ':'-separated fields, got {len(parts)}")
    cols, rows = _grid(parts[1], spec)
    size = _length(parts[2], spec)
    low = 1 if kind == "aruco" else 2
    if cols < low or rows < low:
        raise ValueError(f"board {spec!r}: a {kind} board needs at least {low}x{low}, got {cols}x{rows}")
    try:
        if kind == "chessboard":
            return Target(type="chessboard", markers=(cols + 1, rows + 1), square_mm=size, name=spec)
        second, dictionary = _length(parts[3], spec), dictionary_name(parts[4].strip())
        if kind == "charuco":
            if not second < size:
                raise ValueError(f"ChArUco marker ({second:g} mm) must be smaller than the square ({size:g} mm)")
            return Target(type="charuco", dictionary=dictionary, markers=(cols, rows), square_mm=size, marker_mm=second,
                          name=spec)
        return Target(type="aruco-grid", dictionary=dictionary, markers=(cols, rows), marker_mm=size, separation_mm=second,
                      name=spec)
    except ValueError as err:
        raise ValueError(f"board {spec!r}: {err}") from None


def _from_board_file(path: Path, data: dict) -> Target:
    """A ``raxel.board`` v1 file (``kind``, ``cols``, ``rows``, ``square_mm``, ``marker_mm``,
    ``dictionary``, ``legacy_pattern``; ArUco grid: ``square_mm`` = marker, ``marker_mm`` = gap)."""
    check_format(data, path, "raxel.board", (1,))
    try:
        kind, cols, rows = str(data["kind"]), int(data["cols"]), int(data["rows"])
        square, second = float(data["square_mm"]), float(data.get("marker_mm", 0.0))
        dictionary = _dictionary(data, path, "DICT_6X6_250")
        if kind == "chessboard":
            if cols < 2 or rows < 2:
                raise ValueError(f"a chessboard needs at least 2x2, got {cols}x{rows}")
            return Target(type="chessboard", markers=(cols + 1, rows + 1), square_mm=square, name=path.stem)
        if kind == "charuco":
            return Target(type="charuco", dictionary=dictionary, markers=(cols, rows), square_mm=square, marker_mm=second,
                          legacy_pattern=bool(data.get("legacy_pattern", False)), name=path.stem)
        if kind == "aruco":
            return Target(type="aruco-grid", dictionary=dictionary, markers=(cols, rows), marker_mm=square,
                          separation_mm=second, name=path.stem)
        raise ValueError(f"unknown board kind {kind!r} (known: chessboard, charuco, aruco)")
    except KeyError as err:
        raise ValueError(f"{path}: missing key {err.args[0]!r}") from None
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: {err}") from None


def _dictionary(data: dict, path: Path, default: str = "") -> str:
    """The canonical dictionary string of a target file's ``dictionary`` (relative bits files are
    relative to the target file)."""
    try:
        return dictionary_name(data.get("dictionary", default), path.parent)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def load_target(path) -> Target:
    """Read a target TOML: format ``raxel.target`` version 1, or the pinhole calibration's
    ``raxel.board`` version 1; errors name the file and the field."""
    path = Path(path)
    data = read_toml(path, "target file")
    if data.get("format") == "raxel.board":
        return _from_board_file(path, data)
    check_format(data, path, "raxel.target", (1,))
    kind = data.get("type")
    if kind not in TARGET_TYPES:
        raise ValueError(f"{path}: type must be one of {list(TARGET_TYPES)}, got {kind!r}")
    grid_key = "markers" if kind == "aruco-grid" else "squares"
    required = {"aruco-grid": ["dictionary", grid_key, "marker_mm", "separation_mm"],
                "charuco": ["dictionary", grid_key, "marker_mm", "square_mm"],
                "chessboard": [grid_key, "square_mm"]}[kind]
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{path}: {kind} target needs {', '.join(missing)}")
    optional = {"first_id"} if kind == "aruco-grid" else {"first_id", "legacy_pattern"} if kind == "charuco" else set()
    known = {"format", "version", "type", "description", *optional, *required}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{path}: unknown field(s) {', '.join(unknown)} for a {kind} target")
    grid = data[grid_key]
    if not (isinstance(grid, list) and len(grid) == 2 and all(isinstance(v, int) for v in grid)):
        raise ValueError(f"{path}: {grid_key} must be [columns, rows] integers, got {grid!r}")
    try:
        return Target(
            type=kind,
            dictionary=_dictionary(data, path),
            markers=(grid[0], grid[1]),
            marker_mm=float(data.get("marker_mm", 0.0)),
            separation_mm=float(data.get("separation_mm", 0.0)),
            square_mm=float(data.get("square_mm", 0.0)),
            first_id=int(data.get("first_id", 0)),
            legacy_pattern=bool(data.get("legacy_pattern", False)),
            name=path.stem,
        )
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: {err}") from None


def save_target(target: Target, path) -> None:
    """Write ``target`` as a ``raxel.target`` TOML file (atomically)."""
    with atomic_path(path) as tmp:
        tmp.write_text(target.to_toml())


@dataclass(frozen=True)
class RenderedTarget:
    """A target drawn at a print resolution.

    texture : (h, w) float32 in [0, 1] (1 = paper, 0 = ink), texture pixel (x, y) at
        (x * pitch, y * pitch) mm in the plane frame
    plane : the printed sheet for the simulator (gamma 1, black = ink reflectance)
    plane_from_target : (4, 4) mm, the board frame inside the plane frame (a translation)
    dpi : dots per inch of the texture
    """

    texture: np.ndarray
    plane: Plane
    plane_from_target: np.ndarray
    dpi: float

    def to_uint8(self) -> np.ndarray:
        """(h, w) uint8 print image (255 = paper)."""
        return np.clip(np.rint(self.texture * 255), 0, 255).astype(np.uint8)


def _coverage(n_pixels: int, edges_px: np.ndarray) -> np.ndarray:
    """(n_pixels, n_cells) fraction of texture pixel i ([i - 0.5, i + 0.5]) inside each cell [e_k, e_k+1]."""
    lo = np.arange(n_pixels)[:, None] - 0.5
    return np.clip(np.minimum(lo + 1, edges_px[None, 1:]) - np.maximum(lo, edges_px[None, :-1]), 0, None)


def black_rectangles(target: Target) -> list[tuple[float, float, float, float, np.ndarray]]:
    """Black areas as ``(x0, y0, x1, y1, cells)`` in target mm; ``cells`` (n, n) 1 = ink."""
    import cv2

    if target.type == "chessboard":
        s = target.square_mm
        cols, rows = target.markers
        return [((i - 1) * s, (j - 1) * s, i * s, j * s, np.ones((1, 1)))
                for j in range(rows) for i in range(cols) if (i + j) % 2 == 0]
    d = target.cv_dictionary()
    n = d.markerSize + 2
    rects = []
    for mid, corners in zip(target.marker_ids, target.marker_corners):
        bits = cv2.aruco.generateImageMarker(d, int(mid), n, borderBits=1)
        x0, y0 = corners[0, :2]
        x1, y1 = corners[2, :2]
        rects.append((x0, y0, x1, y1, (bits == 0).astype(np.float64)))
    if target.type == "charuco":
        s = target.square_mm
        centres = target.marker_corners[:, :, :2].mean(axis=1)
        occupied = {(int(cx // s), int(cy // s)) for cx, cy in centres}
        cols, rows = target.markers
        for j in range(rows):
            for i in range(cols):
                if (i, j) not in occupied:
                    rects.append((i * s, j * s, (i + 1) * s, (j + 1) * s, np.ones((1, 1))))
    return rects


def render_target(target: Target, dpi: float = 600.0, margin_mm: float = 10.0) -> RenderedTarget:
    """Draw ``target`` at ``dpi`` with a white margin, by exact area coverage of every texture pixel.

    Markers and squares keep their exact size at any dpi: module edges that fall inside a print
    pixel are anti-aliased by the area they cover (the ink of a row across a 40 mm marker sums to
    40 mm), not rounded to whole pixels. The pitch is that of the PNG's resolution chunk, which
    holds whole pixels per metre: pitch = 1000 / round(dpi / 0.0254) mm (the returned ``dpi`` is
    that exact value, within 0.01 % of the one asked for). The board's top-left corner sits on a
    texture-pixel edge ``round(margin_mm / pitch)`` pixels from the sheet's top-left edge.
    """
    if not (np.isfinite(dpi) and dpi > 0):
        raise ValueError(f"dpi must be > 0, got {dpi}")
    if not (np.isfinite(margin_mm) and margin_mm >= 0):
        raise ValueError(f"margin_mm must be >= 0, got {margin_mm}")
    ppm = print_pixels_per_metre(dpi)
    pitch = 1000.0 / ppm  # exactly the scale the PNG declares (pHYs holds whole pixels per metre)
    dpi = ppm * 0.0254
    bw, bh = target.size_mm
    sheet = ((bw + 2 * margin_mm) / pitch) * ((bh + 2 * margin_mm) / pitch)
    if not sheet <= 2e9:
        raise ValueError(f"the sheet would be {(bw + 2 * margin_mm) / pitch:.3g} x {(bh + 2 * margin_mm) / pitch:.3g} "
                         f"pixels at {dpi:g} dpi with a {margin_mm:g} mm margin: lower the dpi or the margin")
    margin_px = int(round(margin_mm / pitch))
    w = int(np.ceil(bw / pitch - 1e-9)) + 2 * margin_px
    h = int(np.ceil(bh / pitch - 1e-9)) + 2 * margin_px
    if w * h > 400e6:
        raise ValueError(f"target at {dpi} dpi would be {w}x{h} pixels; use a lower dpi")
    ink = np.zeros((h, w), dtype=np.float64)
    origin = margin_px - 0.5 - target.extent_mm[0] / pitch  # board origin in texture-pixel coordinates
    for x0, y0, x1, y1, cells in black_rectangles(target):
        ny, nx = cells.shape
        ex = origin + np.linspace(x0, x1, nx + 1) / pitch
        ey = origin + np.linspace(y0, y1, ny + 1) / pitch
        i0, i1 = max(0, int(np.floor(ex[0] + 0.5))), min(w, int(np.ceil(ex[-1] + 0.5)) + 1)
        j0, j1 = max(0, int(np.floor(ey[0] + 0.5))), min(h, int(np.ceil(ey[-1] + 0.5)) + 1)
        cx = _coverage(i1, ex)[i0:]
        cy = _coverage(j1, ey)[j0:]
        ink[j0:j1, i0:i1] += cy @ cells @ cx.T
    texture = (1.0 - np.clip(ink, 0, 1)).astype(np.float32)
    plane = Plane(f"target:{target.name}", (w, h), pitch, gamma=1.0, black=INK_BLACK,
                  description=f"{target.type} {target.markers} {target.dictionary} printed at {dpi:g} dpi")
    plane_from_target = make_transform(np.eye(3), [origin * pitch, origin * pitch, 0.0])
    return RenderedTarget(texture, plane, plane_from_target, float(dpi))


def print_pixels_per_metre(dpi: float) -> int:
    """Whole pixels per metre of a print at ``dpi`` (what a PNG ``pHYs`` chunk can hold)."""
    ppm = int(round(dpi / 0.0254))
    if ppm < 1:
        raise ValueError(f"dpi must be >= 0.0254 (one pixel per metre), got {dpi}")
    return ppm


def write_print_png(path, rendered: RenderedTarget) -> None:
    """Write the 8-bit print image with its resolution (PNG ``pHYs``) so it prints at true scale."""
    import struct
    import zlib

    import cv2

    ok, buf = cv2.imencode(".png", rendered.to_uint8())
    if not ok:
        raise ValueError(f"{path}: could not encode the target image")
    data = buf.tobytes()
    ppm = print_pixels_per_metre(rendered.dpi)
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    ihdr_end = 8 + 8 + 13 + 4  # signature, IHDR length+type, IHDR data, CRC
    with atomic_path(path) as tmp:
        tmp.write_bytes(data[:ihdr_end] + chunk + data[ihdr_end:])
