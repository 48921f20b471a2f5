"""Calibration boards in the pinhole calibration's terms: a thin view of :class:`rigs.target.Target`
(the one target model; spec strings and files are parsed by :func:`rigs.target.parse_target`,
detection is :func:`rigs.detection.detect_target`, rendering :func:`rigs.target.render_target`).

Spec strings (lengths take ``mm`` (default), ``cm``, ``m`` or ``in``)::

    chessboard:COLSxROWS:SQUARE                     inner corners, e.g. chessboard:9x6:30mm
    charuco:SQUARESXxSQUARESY:SQUARE:MARKER:DICT    e.g. charuco:5x7:40mm:20mm:DICT_6X6_250
    aruco:MARKERSXxMARKERSY:MARKER:SEPARATION:DICT  ArUco grid board, e.g. aruco:5x7:40mm:10mm:DICT_6X6_250

or the path of a ``raxel.board`` or ``raxel.target`` TOML file.

Board frame = target frame: x along the columns, y down the rows, z into the board (OpenCV's
convention), mm. Chessboard point ``i`` is inner corner (i % cols, i // cols) at
``square * (col, row)``; ChArUco point ``i`` is OpenCV's ChArUco corner id ``i``; ArUco grid point
``4 * k + j`` is corner ``j`` of marker id ``k`` (the ids of :meth:`rigs.target.Target.features`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from rigs import Plane
from rigs.detection import DetectionOptions, detect_target
from rigs.target import Target, load_target, parse_target, render_target

__all__ = ["Board", "Detection", "parse_board", "load_board", "BOARD_KINDS"]

BOARD_KINDS = ("chessboard", "charuco", "aruco")
_KIND = {"chessboard": "chessboard", "charuco": "charuco", "aruco-grid": "aruco"}


@dataclass(frozen=True)
class Detection:
    """A board found in one image.

    ids : (N,) int, board point ids (see the module docstring)
    uv : (N, 2) float, pixels
    object_points : (N, 3) float, board frame, mm
    marker_ids, marker_corners : (M,) int and (M, 4, 2) pixels for marker boards (empty otherwise)
    sigma_px : (N,) predicted corner sigma, pixels (NaN when not known)
    """

    ids: np.ndarray
    uv: np.ndarray
    object_points: np.ndarray
    marker_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    marker_corners: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))
    sigma_px: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True, kw_only=True)
class Board:
    """A calibration board: the pinhole calibration's names for a :class:`rigs.target.Target`.

    kind : 'chessboard' | 'charuco' | 'aruco'
    cols, rows : chessboard inner corners; ChArUco squares; ArUco grid markers
    square_mm : chessboard / ChArUco square size; ArUco grid: marker size
    marker_mm : ChArUco marker size; ArUco grid: gap between markers (mm)
    dictionary : OpenCV predefined dictionary name (marker boards)
    legacy_pattern : ChArUco boards made by OpenCV < 4.6 (or calib.io) with an even row count
    subpix_window : half-size of the ``cornerSubPix`` window for chessboard corners, pixels
    first_id : id of the board's first marker
    """

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float = 0.0
    dictionary: str = "DICT_6X6_250"
    legacy_pattern: bool = False
    subpix_window: int = 5
    first_id: int = 0

    def __post_init__(self):
        if self.kind not in BOARD_KINDS:
            raise ValueError(f"unknown board kind {self.kind!r} (known: {', '.join(BOARD_KINDS)})")
        low = 2 if self.kind != "aruco" else 1
        if self.cols < low or self.rows < low:
            raise ValueError(f"{self.kind} board needs at least {low}x{low}, got {self.cols}x{self.rows}")
        if self.kind == "charuco" and not self.marker_mm < self.square_mm:
            raise ValueError(f"ChArUco marker ({self.marker_mm} mm) must be smaller than the square ({self.square_mm} mm)")
        if self.kind == "chessboard":
            t = Target(type="chessboard", markers=(self.cols + 1, self.rows + 1), square_mm=self.square_mm)
        elif self.kind == "charuco":
            t = Target(type="charuco", dictionary=self.dictionary, markers=(self.cols, self.rows), square_mm=self.square_mm,
                       marker_mm=self.marker_mm, legacy_pattern=self.legacy_pattern, first_id=self.first_id)
        else:
            if not self.marker_mm > 0:
                raise ValueError(f"ArUco grid marker separation must be > 0 mm, got {self.marker_mm}")
            t = Target(type="aruco-grid", dictionary=self.dictionary, markers=(self.cols, self.rows),
                       marker_mm=self.square_mm, separation_mm=self.marker_mm, first_id=self.first_id)
        object.__setattr__(self, "_target", replace(t, name=t.spec))

    @classmethod
    def from_target(cls, target: Target) -> "Board":
        """The board view of a target."""
        kind = _KIND[target.type]
        if kind == "chessboard":
            cols, rows = target.inner_corners
            return cls(kind=kind, cols=cols, rows=rows, square_mm=target.square_mm)
        if kind == "charuco":
            return cls(kind=kind, cols=target.markers[0], rows=target.markers[1], square_mm=target.square_mm,
                       marker_mm=target.marker_mm, dictionary=target.dictionary, legacy_pattern=target.legacy_pattern,
                       first_id=target.first_id)
        return cls(kind=kind, cols=target.markers[0], rows=target.markers[1], square_mm=target.marker_mm,
                   marker_mm=target.separation_mm, dictionary=target.dictionary, first_id=target.first_id)

    # -- description -------------------------------------------------------------------------

    @property
    def target(self) -> Target:
        """The :class:`rigs.target.Target` this board is."""
        return self._target

    @property
    def spec(self) -> str:
        """The board as a spec string (parse_board(board.spec) == board)."""
        return self._target.spec

    def to_dict(self) -> dict:
        """TOML/JSON description (format ``raxel.board`` version 1)."""
        return {"format": "raxel.board", "version": 1, "kind": self.kind, "cols": self.cols, "rows": self.rows,
                "square_mm": self.square_mm, "marker_mm": self.marker_mm, "dictionary": self.dictionary,
                "legacy_pattern": self.legacy_pattern}

    @property
    def object_points(self) -> np.ndarray:
        """(P, 3) float, board frame, mm: every feature's ideal position, in feature-id order."""
        return self._target.features()[1]

    @property
    def marker_bits(self) -> int:
        """Cells across a marker including its black border (0 for chessboards)."""
        return 0 if self.kind == "chessboard" else self._target.cv_dictionary().markerSize + 2

    @property
    def min_points(self) -> int:
        """Fewest points a view must have to be used (non-collinear, enough for a pose)."""
        return 6 if self.kind != "aruco" else 8

    # -- detection ---------------------------------------------------------------------------

    def detect(self, image: np.ndarray, model=None, options: DetectionOptions | None = None) -> Detection | None:
        """Find the board in a grey (H, W) image (uint8 or uint16); None when it is not found
        (or, for marker boards, with fewer than ``min_points`` trusted points).

        :func:`rigs.detection.detect_target` (chessboards: ``findChessboardCornersSB`` and
        ``cornerSubPix`` with window ``subpix_window``; ChArUco: ``CharucoDetector``; ArUco grids:
        markers refined by straight-edge fits). Corners the detector rejects are left out.
        """
        options = options or DetectionOptions(chessboard_window=self.subpix_window)
        det = detect_target(image, self._target, model, options)
        if len(det) == 0 or (self.kind != "chessboard" and len(det) < self.min_points):
            return None
        return Detection(det.ids, det.uv, det.object_points(self._target), det.marker_ids, det.marker_corners, det.sigma_px)

    # -- rendering ---------------------------------------------------------------------------

    def texture(self, pixels_per_square: int = 40, margin_squares: float = 1.0) -> tuple[Plane, np.ndarray, np.ndarray]:
        """A printed image of the board for :func:`rigs.simulate.render` (:func:`rigs.target.render_target`).

        Returns
        -------
        plane : Plane of the print (gamma 1, black 0.05), pitch = square_mm / pixels_per_square
        texture : (h, w) float32 image of the print in [0, 1] (1 = paper)
        plane_from_board : (4, 4) mm, board frame -> plane (texture) frame

        For ArUco grids ``pixels_per_square`` is pixels per marker. The chessboard's top-left
        square is black.
        """
        pitch = self.square_mm / int(pixels_per_square)
        r = render_target(self._target, 25.4 / pitch, margin_mm=margin_squares * self.square_mm)
        return r.plane, r.texture, r.plane_from_target


def parse_board(spec) -> Board:
    """A board from a spec string (see the module docstring) or the path of a board/target TOML file."""
    return Board.from_target(parse_target(spec))


def load_board(path) -> Board:
    """Read a board TOML file (format ``raxel.board`` version 1, keys as :meth:`Board.to_dict`, or a
    ``raxel.target`` file)."""
    return Board.from_target(load_target(path))
