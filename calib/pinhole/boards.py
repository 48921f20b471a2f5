"""Calibration boards: spec strings and TOML files, ideal corner positions, detection in images
and textures for the simulator.

Spec strings (lengths take ``mm`` (default), ``cm``, ``m`` or ``in``)::

    chessboard:COLSxROWS:SQUARE                     inner corners, e.g. chessboard:9x6:30mm
    charuco:SQUARESXxSQUARESY:SQUARE:MARKER:DICT    e.g. charuco:5x7:40mm:20mm:DICT_6X6_250
    aruco:MARKERSXxMARKERSY:MARKER:SEPARATION:DICT  ArUco grid board, e.g. aruco:5x7:40mm:10mm:DICT_6X6_250

Board frame: x along the columns, y down the rows, z into the board (OpenCV's convention), mm.
Chessboard point ``i`` is inner corner (i % cols, i // cols) at ``square * (col, row)``; ChArUco
point ``i`` is OpenCV's ChArUco corner id ``i``; ArUco grid point ``4 * k + j`` is corner ``j`` of
the k-th marker of the board.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rigs import Plane
from rigs.images import to_uint8
from rigs.fileio import check_format, read_toml

__all__ = ["Board", "Detection", "parse_board", "load_board", "BOARD_KINDS"]

BOARD_KINDS = ("chessboard", "charuco", "aruco")
_UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}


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


@dataclass(frozen=True)
class Detection:
    """A board found in one image.

    ids : (N,) int, board point ids (see the module docstring)
    uv : (N, 2) float, pixels
    object_points : (N, 3) float, board frame, mm
    marker_ids, marker_corners : (M,) int and (M, 4, 2) pixels for marker boards (empty otherwise)
    """

    ids: np.ndarray
    uv: np.ndarray
    object_points: np.ndarray
    marker_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    marker_corners: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True, kw_only=True)
class Board:
    """A calibration board.

    kind : 'chessboard' | 'charuco' | 'aruco'
    cols, rows : chessboard inner corners; ChArUco squares; ArUco grid markers
    square_mm : chessboard / ChArUco square size; ArUco grid: marker size
    marker_mm : ChArUco marker size; ArUco grid: gap between markers (mm)
    dictionary : OpenCV predefined dictionary name (marker boards)
    legacy_pattern : ChArUco boards made by OpenCV < 4.6 (or calib.io) with an even row count
    subpix_window : half-size of the ``cornerSubPix`` window for chessboard corners, pixels
    """

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float = 0.0
    dictionary: str = "DICT_6X6_250"
    legacy_pattern: bool = False
    subpix_window: int = 5

    def __post_init__(self):
        if self.kind not in BOARD_KINDS:
            raise ValueError(f"unknown board kind {self.kind!r} (known: {', '.join(BOARD_KINDS)})")
        low = 2 if self.kind != "aruco" else 1
        if self.cols < low or self.rows < low:
            raise ValueError(f"{self.kind} board needs at least {low}x{low}, got {self.cols}x{self.rows}")
        if not self.square_mm > 0:
            raise ValueError(f"board square size must be > 0 mm, got {self.square_mm}")
        if self.kind == "charuco" and not 0 < self.marker_mm < self.square_mm:
            raise ValueError(f"ChArUco marker ({self.marker_mm} mm) must be smaller than the square ({self.square_mm} mm)")
        if self.kind == "aruco" and not self.marker_mm > 0:
            raise ValueError(f"ArUco grid marker separation must be > 0 mm, got {self.marker_mm}")
        if self.kind != "chessboard" and not hasattr(_aruco(), self.dictionary):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_6X6_250, DICT_4X4_1000)")

    # -- description -------------------------------------------------------------------------

    @property
    def spec(self) -> str:
        """The board as a spec string (parse_board(board.spec) == board)."""
        size = f"{self.cols}x{self.rows}"
        if self.kind == "chessboard":
            return f"chessboard:{size}:{self.square_mm:g}mm"
        return f"{self.kind}:{size}:{self.square_mm:g}mm:{self.marker_mm:g}mm:{self.dictionary}"

    def to_dict(self) -> dict:
        """TOML/JSON description (format ``raxel.board`` version 1)."""
        return {"format": "raxel.board", "version": 1, "kind": self.kind, "cols": self.cols, "rows": self.rows,
                "square_mm": self.square_mm, "marker_mm": self.marker_mm, "dictionary": self.dictionary,
                "legacy_pattern": self.legacy_pattern}

    @property
    def object_points(self) -> np.ndarray:
        """(P, 3) float, board frame, mm: every point id's ideal position."""
        if self.kind == "chessboard":
            c, r = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
            xy = np.column_stack([c.ravel(), r.ravel()]) * self.square_mm
            return np.column_stack([xy, np.zeros(len(xy))])
        board = self._cv_board()
        if self.kind == "charuco":
            return np.asarray(board.getChessboardCorners(), float).reshape(-1, 3)
        return np.concatenate([np.asarray(p, float).reshape(4, 3) for p in board.getObjPoints()])

    @property
    def marker_bits(self) -> int:
        """Cells across a marker including its black border (0 for chessboards)."""
        return 0 if self.kind == "chessboard" else self._cv_board().getDictionary().markerSize + 2

    @property
    def min_points(self) -> int:
        """Fewest points a view must have to be used (non-collinear, enough for a pose)."""
        return 6 if self.kind != "aruco" else 8

    # -- OpenCV objects ----------------------------------------------------------------------

    def _cv_board(self):
        aruco = _aruco()
        d = aruco.getPredefinedDictionary(getattr(aruco, self.dictionary))
        if self.kind == "charuco":
            board = aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm, d)
            board.setLegacyPattern(self.legacy_pattern)
            return board
        if self.kind == "aruco":
            return aruco.GridBoard((self.cols, self.rows), self.square_mm, self.marker_mm, d)
        raise ValueError("a chessboard has no ArUco board object")

    # -- detection ---------------------------------------------------------------------------

    def detect(self, image: np.ndarray) -> Detection | None:
        """Find the board in a grey (H, W) image (uint8 or uint16); None when it is not found.

        Chessboards: ``findChessboardCornersSB`` (plain, then with image normalisation) and
        ``cornerSubPix`` (window ``subpix_window``); the 180-degree ambiguity is
        resolved by the square colours when cols + rows is odd (see ``_orient_chessboard``).
        ChArUco: ``CharucoDetector.detectBoard``; ArUco grids: ``ArucoDetector`` with sub-pixel
        corner refinement.
        """
        import cv2

        grey = to_uint8(image, percentile=99.9)
        if self.kind == "chessboard":
            for flags in (0, cv2.CALIB_CB_NORMALIZE_IMAGE):
                ok, corners = cv2.findChessboardCornersSB(grey, (self.cols, self.rows), flags=flags)
                if ok:
                    break
            else:
                return None
            w = int(self.subpix_window)
            crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1)
            uv = cv2.cornerSubPix(grey, corners.astype(np.float32).reshape(-1, 1, 2), (w, w), (-1, -1), crit)
            uv = self._orient_chessboard(grey, uv.reshape(-1, 2).astype(float))
            ids = np.arange(len(uv))
            return Detection(ids, uv, self.object_points[ids])
        aruco = _aruco()
        board = self._cv_board()
        if self.kind == "charuco":
            cc, ci, mc, mi = aruco.CharucoDetector(board).detectBoard(grey)
            markers = _markers(mc, mi)
            if ci is None or len(ci) < self.min_points:
                return None
            ids = np.asarray(ci, int).ravel()
            return Detection(ids, np.asarray(cc, float).reshape(-1, 2), self.object_points[ids], *markers)
        params = aruco.DetectorParameters()
        params.cornerRefinementMethod = aruco.CORNER_REFINE_SUBPIX
        mc, mi, _ = aruco.ArucoDetector(board.getDictionary(), params).detectMarkers(grey)
        markers = _markers(mc, mi)
        board_ids = list(np.asarray(board.getIds(), int).ravel())
        keep = [k for k, m in enumerate(markers[0]) if m in board_ids]
        if 4 * len(keep) < self.min_points:
            return None
        index = {m: k for k, m in enumerate(board_ids)}
        ids = np.concatenate([4 * index[markers[0][k]] + np.arange(4) for k in keep])
        uv = np.concatenate([markers[1][k] for k in keep])
        return Detection(ids, uv, self.object_points[ids], *markers)

    def _orient_chessboard(self, grey: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Resolve the 180-degree ambiguity of detected chessboard corners (P, 2).

        With cols + rows odd the board is not symmetric: the square diagonal to corner 0 (towards
        the board's inside) is black, its neighbour along x white, as on :meth:`texture` - so the
        same physical board gets the same numbering in every camera. Symmetric boards put corner 0
        nearest the image's top left.
        """
        import cv2

        def level(p) -> float:
            return float(cv2.getRectSubPix(grey, (3, 3), (float(p[0]), float(p[1]))).mean())

        if (self.cols + self.rows) % 2 == 1:
            dx = uv[1] - uv[0]
            dy = uv[self.cols] - uv[0]
            flipped = level(uv[0] + 0.5 * (dx + dy)) > level(uv[0] + 0.5 * (dx - dy))
        else:
            flipped = uv[0].sum() > uv[-1].sum()
        return uv[::-1].copy() if flipped else uv

    # -- rendering ---------------------------------------------------------------------------

    def texture(self, pixels_per_square: int = 40, margin_squares: float = 1.0) -> tuple[Plane, np.ndarray, np.ndarray]:
        """A printed image of the board for :func:`rigs.simulate.render`.

        Returns
        -------
        plane : Plane of the print (gamma 1, black 0.05), pitch = square_mm / pixels_per_square
        texture : (h, w) uint8 image of the print
        plane_from_board : (4, 4) mm, board frame -> plane (texture) frame

        For ArUco grids ``pixels_per_square`` is pixels per marker, and the gap between markers
        must come out as whole pixels. The chessboard's top-left square is black.
        """
        s = int(pixels_per_square)
        pitch = self.square_mm / s
        m = int(round(margin_squares * s))
        if self.kind == "chessboard":
            nx, ny = self.cols + 1, self.rows + 1
            cells = (np.add.outer(np.arange(ny * s) // s, np.arange(nx * s) // s) % 2 == 0)
            body = np.where(cells, 0, 255).astype(np.uint8)
            img = np.pad(body, m, constant_values=255)
            origin = m + s  # first inner corner sits one square into the board
        else:
            board = self._cv_board()
            if self.kind == "charuco":
                size = (self.cols * s, self.rows * s)
            else:
                # aruco grid: marker = s pixels, separation scaled alike
                sep = self.marker_mm / pitch
                if abs(sep - round(sep)) > 1e-6:
                    raise ValueError(f"choose pixels_per_square so that the {self.marker_mm} mm gap is whole pixels")
                size = (int(round(self.cols * s + (self.cols - 1) * sep)), int(round(self.rows * s + (self.rows - 1) * sep)))
            body = board.generateImage(size, marginSize=0, borderBits=1)
            img = np.pad(body, m, constant_values=255)
            origin = m
        h, w = img.shape
        plane = Plane(f"board {self.spec}", (w, h), pitch, gamma=1.0, black=0.05)
        T = np.eye(4)
        T[:2, 3] = (origin - 0.5) * pitch  # texture pixel i spans [i - 0.5, i + 0.5] * pitch
        return plane, img, T


def _markers(mc, mi):
    if mi is None or len(mi) == 0:
        return np.zeros(0, int), np.zeros((0, 4, 2))
    return np.asarray(mi, int).ravel(), np.asarray(mc, float).reshape(-1, 4, 2)


def _aruco():
    import cv2

    return cv2.aruco


def parse_board(spec: str) -> Board:
    """A board from a spec string (see the module docstring) or the path of a board TOML file."""
    spec = str(spec).strip()
    if spec.endswith(".toml"):
        return load_board(spec)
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
    square = _length(parts[2], spec)
    if kind == "chessboard":
        return Board(kind=kind, cols=cols, rows=rows, square_mm=square)
    return Board(kind=kind, cols=cols, rows=rows, square_mm=square, marker_mm=_length(parts[3], spec), dictionary=parts[4].strip())


def load_board(path) -> Board:
    """Read a board TOML file (format ``raxel.board`` version 1; keys as :meth:`Board.to_dict`)."""
    path = Path(path)
    data = read_toml(path, "board file")
    check_format(data, path, "raxel.board", (1,))
    try:
        return Board(kind=str(data["kind"]), cols=int(data["cols"]), rows=int(data["rows"]),
                     square_mm=float(data["square_mm"]), marker_mm=float(data.get("marker_mm", 0.0)),
                     dictionary=str(data.get("dictionary", "DICT_6X6_250")),
                     legacy_pattern=bool(data.get("legacy_pattern", False)))
    except KeyError as err:
        raise ValueError(f"{path}: missing key {err.args[0]!r}") from None
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: {err}") from None
