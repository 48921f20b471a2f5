"""A wire seen against a bright panel: column-wise extraction of its edges and central axis
(wire-insertion paper, Algorithm 1), the label-position features and decision (Algorithm 2), and
the matching of the axes of two images of a camera moved along its image vertical (Algorithm 3).

Extraction. The wire enters from the left image edge, roughly horizontal. For column j of an
image with M rows the intensity variation is ``dI(i, j) = |I(i, j) - I(i + dn, j)|`` with
``M / 100 <= dn <= M / 30``. The adaptive threshold is ``T(j) = k max_i dI(i, j)`` (k =
:attr:`WireOptions.threshold`); the first row where ``dI`` rises above ``T(j)``, plus ``dn``, is
the top edge and the last row above it the bottom edge (both interpolated to sub-pixel at the
crossing; for a step at row boundary a the first crossing is at a - dn and the last at the
bottom boundary, so the two threshold biases cancel in the centre). From the second column on
only a window around the previous column's edges is searched (:attr:`WireOptions.window_px`).
Over the first ``N_c`` columns the diameter (bottom - top) must stay within
:attr:`WireOptions.max_diameter_spread` of its median, else no wire enters from the left and
:func:`extract_wire` raises ``ValueError``. The trace stops at the first column whose threshold
falls below :attr:`WireOptions.stop_fraction` of the running mean of the thresholds: the
previous column is the wire end. The central axis is ``w_c(j) = (top(j) + bottom(j)) / 2``.

Label (features only). Intensity profiles are sampled along the axis just inside the top and
bottom edges (a fraction :attr:`LabelOptions.inset` of the diameter inside). Printed text
makes a profile vary where the label is: the variation of a profile is the largest local RMS of
its high-pass part (profile minus its moving average over ``window`` columns, RMS over the same
window), relative to the profile's median. Decision rule (:func:`label_position`): with
``v_top`` and ``v_bottom`` above :attr:`LabelOptions.min_variation` -> ``"centred"`` (the label
faces the camera and wraps past both edges); only ``v_top`` -> ``"top"``; only ``v_bottom`` ->
``"bottom"``; neither -> ``"none"`` (the label is on the far side). A trained classifier
``f(features: ndarray (4,)) -> str`` can replace the rule.

Pixels follow docs/CONVENTIONS.md: column j is u = j, row i is v = i (pixel centres at integers).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["WireOptions", "WireAxis", "extract_wire", "LabelOptions", "LabelFeatures", "LABEL_POSITIONS",
           "label_features", "label_position", "label_normal", "match_columns"]

#: The four label decisions, and the label's outward normal in the camera frame of the image
#: (x right, y down, z forward): facing the camera, up in the image, down, away from the camera.
LABEL_POSITIONS = {"centred": (0.0, 0.0, -1.0), "top": (0.0, -1.0, 0.0), "bottom": (0.0, 1.0, 0.0),
                   "none": (0.0, 0.0, 1.0)}


@dataclass(frozen=True, kw_only=True)
class WireOptions:
    """Options of :func:`extract_wire`.

    dn : rows between the two intensities of ``dI``; None = M / 50 (must lie in [M/100, M/30])
    threshold : k of ``T(j) = k max dI(., j)``, in (0, 1)
    window_px : rows searched beyond the previous column's edges
    n_consistency : N_c, columns of the diameter-consistency check
    max_diameter_spread : allowed (max - min) / median of the diameter over the first N_c columns
    stop_fraction : stop when ``T(j)`` < this fraction of the running mean of T
    full_fraction : the last two columns, where their ``T(j)`` is below this fraction of the median
        T of the 10 columns before them, are the partly covered cut end: they leave the axis and
        give the sub-pixel end (``WireAxis.end_u``)
    min_contrast : the first column's maximum ``dI`` must exceed this (image units: the default
        suits images scaled to [0, 1], e.g. a 12-bit image divided by 4095)
    max_diameter_fraction : the median diameter over the first N_c columns must stay below
        this fraction of M (a smooth gradient has "edges" at the ends of the column)
    """

    dn: int | None = None
    threshold: float = 0.5
    window_px: int = 4
    n_consistency: int = 10
    max_diameter_spread: float = 0.25
    stop_fraction: float = 0.5
    full_fraction: float = 0.9
    min_contrast: float = 0.05
    max_diameter_fraction: float = 0.25


@dataclass(frozen=True)
class WireAxis:
    """Result of :func:`extract_wire`, one entry per traced column (0 .. end).

    columns : (n,) int, u of each column (0, 1, ..., end_column)
    top, bottom : (n,) float, rows (v, pixels) of the upper and lower edge
    threshold : (n,) float, T(j) in image units
    dn : the row offset used
    stopped : why the trace ended: "threshold" (wire end found) or "image edge"
    end_u : sub-pixel column of the cut end (the last full column + 0.5 + the covered part of
        the partly covered columns after it, from their thresholds); W - 0.5 when the wire leaves
        the image
    """

    columns: np.ndarray
    top: np.ndarray
    bottom: np.ndarray
    threshold: np.ndarray
    dn: int
    stopped: str
    end_u: float

    @property
    def centre(self) -> np.ndarray:
        """(n,) rows of the central axis w_c(j) = (top + bottom) / 2, pixels."""
        return 0.5 * (self.top + self.bottom)

    @property
    def diameter_px(self) -> np.ndarray:
        """(n,) bottom - top, pixels."""
        return self.bottom - self.top

    @property
    def end_column(self) -> int:
        """u of the last column traced in full, pixels (the wire ends at ``end_u``)."""
        return int(self.columns[-1])

    @property
    def uv(self) -> np.ndarray:
        """(n, 2) pixels of the central axis."""
        return np.column_stack([self.columns.astype(float), self.centre])

    @property
    def end_uv(self) -> np.ndarray:
        """(2,) pixels of the wire end: the axis of the last 10 columns extrapolated linearly to ``end_u``."""
        k = min(10, len(self.columns))
        a, b = np.polyfit(self.columns[-k:].astype(float), self.centre[-k:], 1)
        return np.array([self.end_u, a * self.end_u + b])


def _crossings(d: np.ndarray, T: float) -> tuple[float, float] | None:
    """Sub-pixel first rise above and last fall below ``T`` of the profile ``d`` (indices)."""
    above = np.flatnonzero(d >= T)
    if above.size == 0:
        return None
    i0, i1 = above[0], above[-1]
    first = float(i0) if i0 == 0 else i0 - 1 + (T - d[i0 - 1]) / (d[i0] - d[i0 - 1])
    last = float(i1) if i1 == len(d) - 1 else i1 + (d[i1] - T) / (d[i1] - d[i1 + 1])
    return first, last


def extract_wire(image, options: WireOptions = WireOptions()) -> WireAxis:
    """Trace a wire entering from the left edge, column by column (module docstring).

    Parameters
    ----------
    image : ndarray, shape (M, W), grey values (any dtype; a bright panel, a darker wire)
    options : :class:`WireOptions`

    Returns
    -------
    :class:`WireAxis` from column 0 to the wire end

    Raises ``ValueError`` for a bad image or options, and when the diameter is not consistent
    over the first ``N_c`` columns (no wire enters from the left edge).
    """
    img = np.asarray(image, dtype=float)
    if img.ndim != 2 or min(img.shape) < 2 or not np.isfinite(img).all():
        raise ValueError(f"image must be a finite (M, W) grey image, got shape {img.shape}")
    M, W = img.shape
    o = options
    dn = int(round(M / 50)) if o.dn is None else int(o.dn)
    if not (M / 100 <= dn <= M / 30) or dn < 1:
        raise ValueError(f"dn = {dn} rows must lie in [M/100, M/30] = [{M / 100:.1f}, {M / 30:.1f}] for M = {M}")
    if not 0 < o.threshold < 1 or not 0 < o.stop_fraction < 1:
        raise ValueError(f"threshold and stop_fraction must lie in (0, 1), got {o.threshold} and {o.stop_fraction}")
    if o.n_consistency < 2 or o.n_consistency > W:
        raise ValueError(f"n_consistency must lie in [2, {W}] columns, got {o.n_consistency}")
    dI = np.abs(img[:-dn] - img[dn:])  # (M - dn, W)
    lo, hi = 0, M - dn
    tops, bottoms, thresholds = [], [], []
    stopped = "image edge"
    for j in range(W):
        d = dI[lo:hi, j]
        T = o.threshold * float(d.max())
        if j == 0 and not d.max() > o.min_contrast:
            raise ValueError(f"wire extraction: column 0 has no intensity variation above {o.min_contrast:g}: "
                             "no wire enters from the left edge")
        if j >= o.n_consistency and T < o.stop_fraction * float(np.mean(thresholds)):
            stopped = "threshold"
            break
        cross = _crossings(d, T) if T > 0 else None
        if cross is None:
            if j < o.n_consistency:
                raise ValueError(f"wire extraction: no edge in column {j}: no wire enters from the left edge")
            stopped = "threshold"
            break
        top, bottom = lo + cross[0] + dn, lo + cross[1]  # the edges' row boundaries (pixel coordinates)
        tops.append(top)
        bottoms.append(bottom)
        thresholds.append(T)
        if j + 1 == o.n_consistency:
            diam = np.asarray(bottoms) - np.asarray(tops)
            med = float(np.median(diam))
            spread = float(diam.max() - diam.min())
            if not med > 0 or spread > o.max_diameter_spread * med or med > o.max_diameter_fraction * M:
                raise ValueError(f"wire extraction: diameter not consistent over the first {o.n_consistency} columns "
                                 f"({diam.min():.1f} to {diam.max():.1f} px, median {med:.1f} px, allowed spread "
                                 f"{100 * o.max_diameter_spread:.0f} %, at most {o.max_diameter_fraction * M:.0f} px): "
                                 "no wire enters from the left edge")
        lo = max(0, int(np.floor(top)) - dn - o.window_px)
        hi = min(M - dn, int(np.ceil(bottom)) + o.window_px + 1)
        if hi - lo < 3:
            raise ValueError(f"wire extraction: the search window closed at column {j}")
    # trailing columns the cut end covers only in part: their edges are biased; their thresholds
    # (relative to the median) measure how much of them the wire covers
    T = np.asarray(thresholds)
    n = len(T)
    ref = float(np.median(T[max(0, n - 12):max(1, n - 2)]))  # the columns just before the end
    covered = 0.0
    while stopped == "threshold" and n > max(o.n_consistency, len(T) - 2) and T[n - 1] < o.full_fraction * ref:
        n -= 1
        covered += T[n] / ref
    end_u = (W - 0.5) if stopped == "image edge" else n - 0.5 + min(covered, 1.0)
    return WireAxis(np.arange(n), np.asarray(tops[:n]), np.asarray(bottoms[:n]), T[:n], dn, stopped, end_u)


@dataclass(frozen=True, kw_only=True)
class LabelOptions:
    """Options of :func:`label_features` and :func:`label_position`.

    inset : where the profiles run, as a fraction of the diameter inside each edge
    window : columns of the moving average and of the local RMS
    skip : columns left out at both ends of the axis (the left border, the cut end)
    min_variation : decision threshold on the relative variation of a profile
    """

    inset: float = 0.15
    window: int = 15
    skip: int = 5
    min_variation: float = 0.1


@dataclass(frozen=True)
class LabelFeatures:
    """Features of Algorithm 2.

    top, bottom : (n,) intensity profiles just inside each edge (image units), along the axis
    variation_top, variation_bottom : relative variation of each profile (module docstring)
    """

    top: np.ndarray
    bottom: np.ndarray
    variation_top: float
    variation_bottom: float

    @property
    def vector(self) -> np.ndarray:
        """(4,) [variation_top, variation_bottom, median top, median bottom]: a classifier's input."""
        return np.array([self.variation_top, self.variation_bottom, np.median(self.top), np.median(self.bottom)])


def _moving_average(x: np.ndarray, k: int) -> np.ndarray:
    k = max(1, min(k, len(x)))
    pad = np.pad(x, (k // 2, k - 1 - k // 2), mode="edge")
    return np.convolve(pad, np.ones(k) / k, mode="valid")


def _variation(profile: np.ndarray, k: int) -> float:
    hp = profile - _moving_average(profile, k)
    local = np.sqrt(_moving_average(hp * hp, k))
    return float(local.max() / max(np.median(profile), 1e-12))


def label_features(image, axis: WireAxis, options: LabelOptions = LabelOptions()) -> LabelFeatures:
    """Profiles just inside the top and bottom edges of a traced wire and their variations.

    image : (M, W) the image :func:`extract_wire` traced; axis : its :class:`WireAxis`
    """
    img = np.asarray(image, dtype=float)
    keep = slice(options.skip, len(axis.columns) - options.skip)
    cols = axis.columns[keep]
    if len(cols) < 2 * options.window:
        raise ValueError(f"label features need >= {2 * options.window} columns of wire, got {len(cols)}")
    inset = options.inset * float(np.median(axis.diameter_px))
    profiles = []
    for rows in (axis.top[keep] + inset, axis.bottom[keep] - inset):
        r0 = np.clip(np.floor(rows).astype(int), 0, img.shape[0] - 2)
        f = np.clip(rows - r0, 0, 1)
        profiles.append(img[r0, cols] * (1 - f) + img[r0 + 1, cols] * f)
    top, bottom = profiles
    return LabelFeatures(top, bottom, _variation(top, options.window), _variation(bottom, options.window))


def label_position(features: LabelFeatures, options: LabelOptions = LabelOptions(),
                   classifier: Callable[[np.ndarray], str] | None = None) -> str:
    """One of :data:`LABEL_POSITIONS` by the rule of the module docstring, or by ``classifier``
    (called with ``features.vector`` (4,); it must return one of those names)."""
    if classifier is not None:
        out = classifier(features.vector)
        if out not in LABEL_POSITIONS:
            raise ValueError(f"the label classifier returned {out!r}, expected one of {sorted(LABEL_POSITIONS)}")
        return out
    top = features.variation_top > options.min_variation
    bottom = features.variation_bottom > options.min_variation
    return {(True, True): "centred", (True, False): "top", (False, True): "bottom", (False, False): "none"}[(top, bottom)]


def label_normal(position: str) -> np.ndarray:
    """(3,) unit outward normal of the label in the camera frame for a decision of :func:`label_position`
    (give it with the end tangent to :func:`~triangulate.wire_end_frame` for the frame Sigma_w)."""
    if position not in LABEL_POSITIONS:
        raise ValueError(f"label position must be one of {sorted(LABEL_POSITIONS)}, got {position!r}")
    return np.array(LABEL_POSITIONS[position])


def match_columns(*axes: WireAxis) -> list[np.ndarray]:
    """Column-by-column matches of the axes of images taken by one camera moved along its image
    vertical (a point keeps its column): ``[uv (n, 2) per axis]`` over the columns all axes share."""
    if len(axes) < 2:
        raise ValueError(f"match_columns needs >= 2 axes, got {len(axes)}")
    n = min(len(a.columns) for a in axes)
    return [a.uv[:n] for a in axes]
