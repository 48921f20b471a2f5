"""The one target detector of raxel: chessboards, ChArUco boards and ArUco grids (:class:`rigs.target.Target`)
in a grey image, with a predicted uncertainty for every corner and the corners it does not trust.

Used by pinhole calibration (``calib.pinhole``), validation (``triangulate.validation``) and
extrinsics (``calib.extrinsic_icp``)::

    det = detect_target(image, target)               # TargetDetection
    det.ids, det.uv, det.sigma_px, det.rejected      # (N,), (N, 2), (N,), {feature_id: reason}

Feature ids are those of :meth:`Target.features`. ArUco grid corners are refined by fitting each
marker side as a blurred step on its pixels (:func:`rigs.marker_edges.fit_edge`) and intersecting
adjacent sides (:func:`refine_quad_edges`); with a camera model the sides are straightened through
the model first (marker sides are straight in space, not in a distorted image). The growth of the
black (printer dot gain, the camera's response) is measured from the markers' bits and corrected
(:func:`rigs.marker_edges.edge_growth`, ``TargetDetection.edge_growth_mm``). Chessboard and
ChArUco corners are saddle points (:func:`rigs.saddle.refine_saddles`), which that growth cannot move.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .camera_response import linearise
from .images import to_uint8
from .marker_edges import band_half_width, edge_growth, fit_edge
from .saddle import refine_saddles, saddle_window
from .target import Target

__all__ = ["DetectionOptions", "TargetDetection", "detect_target", "refine_quad_edges", "REFINE_METHODS"]

REFINE_METHODS = ("edges", "subpix", "contour", "none")
SIGMA_FLOOR_PX = 0.01  # smallest predicted sigma of a marker corner, pixels


@dataclass(frozen=True, kw_only=True)
class DetectionOptions:
    """Detection settings.

    refine : ArUco corner refinement: "edges" (default: straight-line fit of each marker side to its
        sub-pixel edge points, corners = intersections of adjacent sides; unbiased for the convex
        corners of a marker, where corner detectors are pulled inwards), or OpenCV's "subpix",
        "contour", "none" ("apriltag" is not offered: it uses a pixel-corner origin)
    win_size : half window of OpenCV's sub-pixel refinement of markers, pixels
    chessboard_window : half window (pixels) of the ChArUco corners when no marker was seen to scale
        the saddle fit (chessboard and ChArUco corners are refined by :func:`rigs.saddle.refine_saddles`
        over a window scaled to the squares in the image)
    min_perimeter_rate : smallest marker perimeter as a fraction of the image's larger side
    max_sigma_px : corners whose predicted 1-sigma uncertainty exceeds this are rejected
    max_sigma_ratio : ... or exceeds this many times the 10th percentile of the image's corners
    min_aspect : markers narrower across a side than this fraction of their mean side are
        rejected (a square tilted by theta about a side has the aspect 2 cos(theta) / (1 + cos(theta)):
        0.65 rejects beyond ~61 degrees off axis, 0.55 beyond ~68): there the edge fit is biased
        by up to 0.2 px while its residual stays small. Tuned on the tuning set of
        bench/bench_corners.py (the strictest of 0.40-0.70 that keeps every corner of the views up
        to 55 degrees: 0.65, p99 0.047 px, max 0.084 px; 0.55: 0.074 / 0.131 px); on its held-out
        set (other seeds, more blur and noise, other grazing angles) 0.65 gives p99 0.087 px, max
        0.123 px and keeps every corner up to 55 degrees (0.55: 0.107 / 0.178 px; 0.70 loses 20)
    min_border_px : markers whose black border (one cell) is thinner than this across a side, in
        the image, are rejected: the blur mixes the inner bits into the edge (foreshortening)
    edge_growth_mm : ArUco grids: the growth of the print's black (dot gain) the corners are
        corrected for, mm; None (default) measures it in every image from the markers' own black
        and white bit cells (:func:`rigs.marker_edges.edge_growth`), 0 turns the correction off
    response_gamma : ArUco grids: the camera's response ``encoded = linear^(1 / gamma)``; the image
        is brought back to linear light with it before the marker sides are fitted
        (:func:`rigs.camera_response.linearise`). 1 (default): the image is taken as linear (a raw
        or linear camera); 2.2 for an sRGB-like JPEG. With the right value a gamma costs nothing
        (docs/EXTRINSICS.md); left at 1, the edge-growth correction takes most of the gamma's pull
    response_black : ArUco grids: a black level (DN) the camera adds *after* its response (a
        pedestal), subtracted before the image is linearised; 0 (default)
    """

    refine: str = "edges"
    win_size: int = 3
    chessboard_window: int = 5
    min_perimeter_rate: float = 0.01
    max_sigma_px: float = 0.3
    max_sigma_ratio: float = 2.5
    min_aspect: float = 0.65
    min_border_px: float = 2.0
    edge_growth_mm: float | None = None
    response_gamma: float = 1.0
    response_black: float = 0.0

    def parameters(self):
        """``cv2.aruco.DetectorParameters`` for these options."""
        import cv2

        methods = {"edges": cv2.aruco.CORNER_REFINE_NONE, "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
                   "contour": cv2.aruco.CORNER_REFINE_CONTOUR, "none": cv2.aruco.CORNER_REFINE_NONE}
        if self.refine not in methods:
            raise ValueError(f"refine must be one of {list(methods)}, got {self.refine!r}")
        p = cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = methods[self.refine]
        p.cornerRefinementWinSize = int(self.win_size)
        p.cornerRefinementMinAccuracy = 0.01
        p.minMarkerPerimeterRate = float(self.min_perimeter_rate)
        return p


@dataclass(frozen=True, eq=False)
class TargetDetection:
    """A target found in one image.

    ids : (N,) int feature ids (``Target.features()`` ids), ascending
    uv : (N, 2) float pixels
    sigma_px : (N,) predicted 1-sigma corner uncertainty (per axis), pixels
    rejected : {feature_id: reason} corners found but not trusted (not in ``ids``)
    marker_ids, marker_corners : (M,) int and (M, 4, 2) pixels: the target's markers as OpenCV
        found them (before refinement; empty for chessboards)
    edge_growth_mm, edge_growth_sigma_mm : ArUco grids: how far the black of the markers reaches
        beyond its nominal outline in this image, mm on the target, and its 1-sigma (printer dot
        gain, plus what the camera's response does to an edge; measured from the markers' bits,
        :mod:`rigs.marker_edges`, or as given in ``DetectionOptions.edge_growth_mm``); ``uv`` is
        corrected for it. NaN for chessboards and ChArUco boards: their saddle corners do not
        move when the black grows.
    foreign_marker_ids : (F,) int markers of the target's dictionary found in the image whose id
        is not on the target (ignored; a layout or ``first_id`` that does not fit the board,
        :mod:`rigs.target_layout`)

    It also reads as a mapping ``{feature_id: uv (2,)}`` (``det[i]``, ``i in det``, ``det.items()``).
    """

    ids: np.ndarray
    uv: np.ndarray
    sigma_px: np.ndarray
    rejected: dict = field(default_factory=dict)
    marker_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    marker_corners: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))
    edge_growth_mm: float = float("nan")
    edge_growth_sigma_mm: float = float("nan")
    foreign_marker_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))

    def __post_init__(self):
        ids = np.asarray(self.ids, dtype=int).reshape(-1)
        order = np.argsort(ids, kind="stable")
        object.__setattr__(self, "ids", ids[order])
        object.__setattr__(self, "uv", np.asarray(self.uv, dtype=float).reshape(-1, 2)[order])
        object.__setattr__(self, "sigma_px", np.asarray(self.sigma_px, dtype=float).reshape(-1)[order])
        object.__setattr__(self, "_index", {int(i): k for k, i in enumerate(ids[order])})

    def __len__(self) -> int:
        return len(self.ids)

    def __iter__(self):
        return iter(self._index)

    def __contains__(self, fid) -> bool:
        return int(fid) in self._index if np.ndim(fid) == 0 else False

    def __getitem__(self, fid) -> np.ndarray:
        return self.uv[self._index[int(fid)]]

    def get(self, fid, default=None):
        return self[fid] if fid in self else default

    def keys(self):
        return self._index.keys()

    def items(self):
        return [(int(i), uv) for i, uv in zip(self.ids, self.uv)]

    def values(self):
        return list(self.uv)

    def sigma(self, fid) -> float:
        """Predicted sigma (pixels) of feature ``fid``."""
        return float(self.sigma_px[self._index[int(fid)]])

    def as_dict(self) -> dict[int, np.ndarray]:
        """``{feature_id: uv (2,)}``."""
        return dict(self.items())

    def object_points(self, target: Target) -> np.ndarray:
        """(N, 3) mm, target frame: the positions of ``ids`` on ``target``."""
        fid, pts = target.features()
        index = {int(i): k for k, i in enumerate(fid)}
        return pts[[index[int(i)] for i in self.ids]].reshape(-1, 3)

    def rejected_counts(self) -> dict[str, int]:
        """``{reason: count}`` of the rejected corners."""
        out: dict[str, int] = {}
        for reason in self.rejected.values():
            out[reason] = out.get(reason, 0) + 1
        return out


def _empty(rejected=None, marker_ids=None, marker_corners=None) -> TargetDetection:
    return TargetDetection(np.zeros(0, int), np.zeros((0, 2)), np.zeros(0), dict(rejected or {}),
                           np.zeros(0, int) if marker_ids is None else marker_ids,
                           np.zeros((0, 4, 2)) if marker_corners is None else marker_corners)


def detect_target(image: np.ndarray, target: Target, model=None, options: DetectionOptions | None = None) -> TargetDetection:
    """Find ``target`` in a grey (H, W) image (uint8, uint16 or float; colour is converted).

    Parameters
    ----------
    image : the image
    target : what to look for
    model : optional :class:`rigs.CameraModel` of the camera: marker sides are then fitted as
        straight lines in space (through the model) rather than in the image
    options : :class:`DetectionOptions`

    Returns a :class:`TargetDetection` (empty when nothing was found). Markers whose id is not on
    the target are ignored; corners that cannot be trusted are listed in ``rejected``.
    """
    options = options or DetectionOptions()
    if options.refine not in REFINE_METHODS:
        raise ValueError(f"refine must be one of {list(REFINE_METHODS)}, got {options.refine!r}")
    grey = to_uint8(image)
    if target.type == "chessboard":
        return _detect_chessboard(grey, target, options)
    if target.type == "charuco":
        return _detect_charuco(grey, target, options)
    return _detect_grid(grey, target, model, options)


# -- chessboards and ChArUco --------------------------------------------------------------------


def _saddle_sigma(grey: np.ndarray, uv: np.ndarray, half: int) -> np.ndarray:
    """Predicted sigma (pixels) of saddle corners found by ``cornerSubPix``: image noise over the
    gradient energy of the window (the Cramer-Rao bound of the gradient-orthogonality estimate)."""
    import cv2

    img = grey.astype(np.float32)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3) / 8
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3) / 8
    noise = max(_noise_level(img), 0.5)
    gxx, gyy, gxy = gx * gx, gy * gy, gx * gy  # once per image, not per corner
    out = np.empty(len(uv))
    size = (2 * half + 1, 2 * half + 1)
    for k, (u, v) in enumerate(uv):
        ax = cv2.getRectSubPix(gxx, size, (float(u), float(v)))
        ay = cv2.getRectSubPix(gyy, size, (float(u), float(v)))
        axy = cv2.getRectSubPix(gxy, size, (float(u), float(v)))
        M = np.array([[ax.sum(), axy.sum()], [axy.sum(), ay.sum()]], float)
        ev = np.linalg.eigvalsh(M)
        out[k] = noise / np.sqrt(max(ev[0], 1e-9)) * np.sqrt(2)
    return out


def _noise_level(img: np.ndarray) -> float:
    """Robust image noise sigma (grey levels) from the Laplacian of flat regions."""
    import cv2

    lap = cv2.Laplacian(img.astype(np.float32), cv2.CV_32F, ksize=1)
    return float(1.4826 * np.median(np.abs(lap)) / np.sqrt(20.0))


def _detect_chessboard(grey: np.ndarray, target: Target, options: DetectionOptions) -> TargetDetection:
    import cv2

    size = target.inner_corners
    for flags in (0, cv2.CALIB_CB_NORMALIZE_IMAGE):
        ok, corners = cv2.findChessboardCornersSB(grey, size, flags=flags)
        if ok:
            break
    else:
        return _empty()
    uv = corners.reshape(-1, 2).astype(float)
    cols, rows = size
    grid = uv.reshape(rows, cols, 2)
    square_px = float(np.median(np.concatenate([np.linalg.norm(np.diff(grid, axis=0), axis=2).ravel(),
                                                np.linalg.norm(np.diff(grid, axis=1), axis=2).ravel()])))
    half, smooth = saddle_window(square_px)
    uv, _ = refine_saddles(grey, uv, half, smooth)
    uv = _orient_chessboard(grey, uv, size)
    return TargetDetection(np.arange(len(uv)), uv, _saddle_sigma(grey, uv, half))


def _orient_chessboard(grey: np.ndarray, uv: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resolve the 180-degree ambiguity of detected chessboard corners (P, 2).

    With cols + rows odd the board is not symmetric: the square diagonal to corner 0 (towards
    the board's inside) is black, its neighbour along x white, as :func:`rigs.target.render_target`
    prints it - so the same physical board gets the same numbering in every camera. Symmetric
    boards put corner 0 nearest the image's top left.
    """
    import cv2

    cols, rows = size

    def level(p) -> float:
        return float(cv2.getRectSubPix(grey, (3, 3), (float(p[0]), float(p[1]))).mean())

    if (cols + rows) % 2 == 1:
        dx = uv[1] - uv[0]
        dy = uv[cols] - uv[0]
        flipped = level(uv[0] + 0.5 * (dx + dy)) > level(uv[0] + 0.5 * (dx - dy))
    else:
        flipped = uv[0].sum() > uv[-1].sum()
    return uv[::-1].copy() if flipped else uv


def _markers(mc, mi):
    if mi is None or len(mi) == 0:
        return np.zeros(0, int), np.zeros((0, 4, 2))
    return np.asarray(mi, int).ravel(), np.asarray(mc, float).reshape(-1, 4, 2)


def _on_target(marker_ids, marker_corners, target: Target):
    """The markers whose id is on ``target`` (ids, corners) and the ids of the others."""
    on = np.isin(marker_ids, target.marker_ids)
    return marker_ids[on], marker_corners[on], np.unique(marker_ids[~on])


def _charuco_square_px(marker_corners: np.ndarray, target: Target) -> float | None:
    """Median square side in the image (pixels), from the markers' sides (None without markers)."""
    if not len(marker_corners):
        return None
    sides = np.linalg.norm(marker_corners - np.roll(marker_corners, -1, axis=1), axis=2)
    return float(np.median(sides)) * target.square_mm / target.marker_mm


def _detect_charuco(grey: np.ndarray, target: Target, options: DetectionOptions) -> TargetDetection:
    import cv2

    charuco_params = cv2.aruco.CharucoParameters()
    det = cv2.aruco.CharucoDetector(target.cv_board(), charuco_params, options.parameters())
    corners, ids, mc, mi = det.detectBoard(grey)
    marker_ids, marker_corners, foreign = _on_target(*_markers(mc, mi), target)
    if ids is None or len(ids) == 0:
        return replace(_empty(marker_ids=marker_ids, marker_corners=marker_corners), foreign_marker_ids=foreign)
    uv = np.asarray(corners, dtype=float).reshape(-1, 2)
    half = int(options.chessboard_window)
    square_px = _charuco_square_px(marker_corners, target)
    if square_px is not None:  # the saddle fit, its window clear of the markers
        half, smooth = saddle_window(square_px, clear_fraction=1.0 - target.marker_mm / target.square_mm)
        uv, _ = refine_saddles(grey, uv, half, smooth)
    sigma = _saddle_sigma(grey, uv, half)
    return TargetDetection(np.ravel(ids), uv, sigma, {}, marker_ids, marker_corners, foreign_marker_ids=foreign)


# -- ArUco grids --------------------------------------------------------------------------------


def _detect_grid(grey: np.ndarray, target: Target, model, options: DetectionOptions) -> TargetDetection:
    import cv2

    det = cv2.aruco.ArucoDetector(target.cv_dictionary(), options.parameters())
    corners, mids, _ = det.detectMarkers(grey)
    marker_ids, marker_corners, foreign = _on_target(*_markers(corners, mids), target)
    if options.refine != "edges":  # OpenCV refined the corners: all kept, saddle sigma (one pass over the image)
        if not len(marker_ids):
            return replace(_empty({}, marker_ids, marker_corners), foreign_marker_ids=foreign)
        ids = (4 * marker_ids[:, None] + np.arange(4)).ravel()
        uv = marker_corners.reshape(-1, 2)
        return TargetDetection(ids, uv, _saddle_sigma(grey, uv, int(options.win_size)), {}, marker_ids, marker_corners,
                               foreign_marker_ids=foreign)
    dictionary = target.cv_dictionary()
    bits = dictionary.markerSize + 2
    img = linearise(grey, options.response_gamma, options.response_black)
    refined = {}
    rejected = {}
    for mid, quad in zip(marker_ids, marker_corners):
        fids = 4 * int(mid) + np.arange(4)
        quad, s = _refine_quad(img, quad, model=model, bits=bits, min_border_px=options.min_border_px,
                               min_aspect=options.min_aspect)
        if quad is None:
            rejected.update({int(f): s for f in fids})
        else:
            refined[int(mid)] = (quad, s)
    growth = _growth(img, refined, dictionary, bits, target.marker_mm, model, options.edge_growth_mm)
    ids, uv, sigma = [], [], []
    for mid, (quad, s) in refined.items():
        if growth[0] != 0.0:
            quad = _shrink(quad, model, bits, growth[0] * bits / target.marker_mm)
        ids.extend(4 * mid + np.arange(4))
        uv.extend(quad)
        sigma.extend(s)
    if not ids:
        return replace(_empty(rejected, marker_ids, marker_corners), foreign_marker_ids=foreign)
    ids, uv, sigma = np.array(ids), np.array(uv), np.array(sigma)
    # a corner far less certain than the image's typical corner is biased (blur, foreshortening)
    # more than its noise says: reject it rather than weight it
    limit = min(options.max_sigma_px, options.max_sigma_ratio * float(np.percentile(sigma, 10)))
    bad = sigma > limit
    for f, sig in zip(ids[bad], sigma[bad]):
        rejected[int(f)] = f"predicted sigma too large: {sig:.3f} px > {limit:.3f} px"
    ids, uv, sigma = ids[~bad], uv[~bad], sigma[~bad]
    return TargetDetection(ids, uv, sigma, rejected, marker_ids, marker_corners, *growth, foreign_marker_ids=foreign)


def _marker_map(quad: np.ndarray, model, bits: int):
    """Marker-grid (u, v) (K, 2) cells -> image pixels (K, 2) through the corners ``quad`` (4, 2)
    (TL, TR, BR, BL): a homography, in the ideal pinhole image when a camera model is given."""
    import cv2

    grid = np.array([[0, 0], [bits, 0], [bits, bits], [0, bits]], np.float64)

    def homography(corners):
        H = cv2.getPerspectiveTransform(grid.astype(np.float32), corners.astype(np.float32))
        return cv2.findHomography(grid, corners)[0] if not np.isfinite(H).all() else H

    def apply(H, uv):
        p = np.column_stack([uv, np.ones(len(uv))]) @ H.T
        return p[:, :2] / p[:, 2:3]

    H_image = homography(np.asarray(quad, np.float64))
    corners = _ideal(model, quad) if model is not None else None
    # the round trip pixel -> ideal -> pixel of a non-central model is off by a smooth few
    # hundredths of a pixel: its error at the corners, interpolated, is removed
    slip = None if model is None else quad - _from_ideal(model, corners)
    if slip is not None and not np.isfinite(slip).all():  # a corner on an invalid pixel of the model
        model = None
    H = homography(corners) if model is not None else H_image

    def to_image(uv):
        uv = np.asarray(uv, float)
        if model is None:
            return apply(H_image, uv)
        a, b = uv[:, 0:1] / bits, uv[:, 1:2] / bits
        out = (_from_ideal(model, apply(H, uv)) + (1 - a) * (1 - b) * slip[0] + a * (1 - b) * slip[1]
               + a * b * slip[2] + (1 - a) * b * slip[3])
        if not (ok := np.isfinite(out).all(axis=1)).all():  # where the model has no ray: the image's homography
            out[~ok] = apply(H_image, uv[~ok])
        return out

    return to_image


def _growth(img, refined, dictionary, bits: int, marker_mm: float, model, given):
    """(edge growth mm, its 1-sigma mm) of the target's black in this image: ``given``, or when
    None the weighted mean of every marker's :func:`rigs.marker_edges.edge_growth`."""
    import cv2

    if given is not None:
        return float(given), 0.0
    module_mm = marker_mm / bits
    g, w = [], []
    for mid, (quad, _) in refined.items():
        cells = cv2.aruco.generateImageMarker(dictionary, int(mid), bits, borderBits=1) == 0
        module_px = float(np.mean(np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1))) / bits
        est = edge_growth(img, _marker_map(quad, model, bits), cells, module_px)
        if est is not None:
            g.append(est[0] / module_px * module_mm)
            w.append((module_px / module_mm / est[1]) ** 2)
    if not g:
        return 0.0, float("nan")
    g, w = np.array(g), np.array(w)
    for _ in range(2):  # markers more than 4 sigma off the weighted median are left out
        mean = float(np.sum(w * g) / np.sum(w))
        keep = np.abs(g - mean) * np.sqrt(w) < 4 * max(1.0, float(np.sqrt(np.sum(w * (g - mean) ** 2) / max(len(g) - 1, 1))))
        if keep.sum() < 1:
            break
        g, w = g[keep], w[keep]
    mean = float(np.sum(w * g) / np.sum(w))
    chi2 = float(np.sum(w * (g - mean) ** 2)) / max(len(g) - 1, 1)
    return mean, float(np.sqrt(max(chi2, 1.0) / np.sum(w)))


def _shrink(quad: np.ndarray, model, bits: int, cells: float) -> np.ndarray:
    """The corners (4, 2) of the marker whose black grew by ``cells`` (marker cells) on every side."""
    g = cells
    return _marker_map(quad, model, bits)(np.array([[g, g], [bits - g, g], [bits - g, bits - g], [g, bits - g]], float))


def refine_quad_edges(image: np.ndarray, quad: np.ndarray, iterations: int = 3) -> np.ndarray | None:
    """Sub-pixel corners of a dark quadrilateral on a bright surround, from its four straight sides.

    Each side is fitted as a blurred step on the pixels of a band across it
    (:func:`rigs.marker_edges.fit_edge`, pixel centres at integers); a line is fitted to points of
    the fitted edge and the corners are the intersections of adjacent lines. Returns (4, 2)
    pixels, or None when a side has too little contrast. (No growth correction here: that needs
    the marker's bits, :func:`detect_target`.)

    Parameters
    ----------
    image : (H, W) float grey image
    quad : (4, 2) initial corners (within about a pixel), pixels, in order around the quad
    """
    out, _ = _refine_quad(np.asarray(image, dtype=np.float32), quad, iterations)
    return out


def _refine_quad(image: np.ndarray, quad: np.ndarray, iterations: int = 3, model=None, bits: int = 8,
                 min_border_px: float = 1.6, min_aspect: float = 0.0):
    """(quad (4, 2), sigma_px (4,)) or ``(None, reason)``; see :func:`refine_quad_edges`.

    Each side's band reaches into the marker no further than 42 % of its black border
    (:func:`rigs.marker_edges.band_half_width`; the border's width in the image is the distance to
    the opposite side over ``bits`` cells), so the inner bits never enter the dark level; a side whose border is thinner than
    ``min_border_px`` (a marker seen near grazing) cannot be measured and the marker is refused.
    With ``model``, the edge points are straightened through it (the sides are fitted as lines
    in the ideal pinhole image) and the corners mapped back.
    """
    from scipy.ndimage import map_coordinates

    quad = np.asarray(quad, dtype=float)
    for _ in range(iterations):
        centre = quad.mean(axis=0)
        mean_side = float(np.mean(np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1)))
        lines, straight = [], []
        for k in range(4):
            a, b = quad[k], quad[(k + 1) % 4]
            length = float(np.linalg.norm(b - a))
            if length < 6.0:
                return None, "marker side shorter than 6 px"
            t = (b - a) / length
            n = np.array([t[1], -t[0]])
            if np.dot(n, (a + b) / 2 - centre) < 0:
                n = -n  # outward normal
            opposite = quad[[(k + 2) % 4, (k + 3) % 4]]
            depth = float(np.min(np.abs((opposite - a) @ n)))  # marker extent across this side
            border = depth / bits
            if depth < min_aspect * mean_side:
                return None, f"foreshortened: marker aspect {depth / mean_side:.2f} (< {min_aspect:g}, seen beyond ~{np.degrees(np.arccos(min_aspect / (2 - min_aspect))):.0f} deg)"
            if border < min_border_px:
                return None, f"foreshortened: black border {border:.1f} px (< {min_border_px:g} px)"
            fit = fit_edge(image, a, b, n, band_half_width(border), tau_range=(0.15, 0.85), curvature=True)
            if fit is None:
                return None, "low contrast"
            edge = fit.points(np.linspace(0.15, 0.85, int(np.clip(length / 1.5, 6, 40))))
            mean, u = _fit_line(edge)
            lines.append((mean, u, fit))
            if model is not None:
                straight.append(_ideal(model, edge))
        new = _intersect(lines)
        if new is None:
            return None, "parallel sides"
        if model is not None:  # sides straight in space: intersect them in the ideal pinhole image
            # (where the model has a ray for every edge point: an invalid pixel of a per-pixel model
            # leaves this side to the image fit)
            ok = all(np.isfinite(e).all() for e in straight)
            ideal = _intersect([_fit_line(e) for e in straight]) if ok else None
            # mapped back, with the round trip's own error at these corners (a non-central model) removed
            back = None if ideal is None else _from_ideal(model, ideal) + new - _from_ideal(model, _ideal(model, new))
            # the model is only used where it is consistent with the image fit (central models)
            if back is not None and np.isfinite(back).all() and np.max(np.linalg.norm(back - new, axis=1)) < 0.5:
                new = back
        if np.max(np.linalg.norm(new - quad, axis=1)) > 3.0:
            return None, "refinement moved a corner by more than 3 px"
        quad = new
    return quad, _corner_sigma(quad, lines)


def _intersect(lines):
    """(4, 2) intersections of adjacent lines (mean, direction, ...), or None for parallel sides."""
    out = np.empty((4, 2))
    for k in range(4):
        (p, u, *_), (q0, v, *_) = lines[k - 1], lines[k]
        A = np.column_stack([u, -v])
        if abs(np.linalg.det(A)) < 1e-9:
            return None
        s_, _ = np.linalg.solve(A, q0 - p)
        out[k] = p + s_ * u
    return out


def _ideal(model, uv: np.ndarray) -> np.ndarray:
    """(N, 2) ideal pinhole coordinates (x / z, y / z) of the rays of pixels ``uv``."""
    _, d = model.pixel_to_ray(uv)
    return d[:, :2] / d[:, 2:3]


def _from_ideal(model, xy: np.ndarray, depth_mm: float = 1000.0) -> np.ndarray:
    """(N, 2) pixels of ideal pinhole coordinates ``xy`` (N, 2): the model's projection of the
    points at ``depth_mm`` on those rays (the inverse of :func:`_ideal` up to a non-central
    model's pupil shift, negligible at that depth)."""
    return np.asarray(model.project(depth_mm * np.column_stack([xy, np.ones(len(xy))])), dtype=float)


def _fit_line(points: np.ndarray):
    mean = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - mean)
    return mean, vt[0]


def _corner_sigma(quad: np.ndarray, lines) -> np.ndarray:
    """(4,) 1-sigma (px) of each corner: the lateral sigmas of its two sides' fits at the corner
    (side k runs from corner k, tau 0, to corner k + 1, tau 1) over the sine of their angle."""
    out = np.empty(4)
    for k in range(4):
        la, lb = lines[k - 1], lines[k]
        sin = abs(float(la[1][0] * lb[1][1] - la[1][1] * lb[1][0]))
        out[k] = np.hypot(la[2].offset_sigma(1.0), lb[2].offset_sigma(0.0)) / max(sin, 1e-3)
    # the edge model's own floor (a print's edge is not a perfect step): a noise-free image does
    # not make a corner infinitely certain
    return np.maximum(out, SIGMA_FLOOR_PX)
