"""Does the declared target fit what the detector found? A target file with the wrong layout (5 x 7
declared for a printed 4 x 3 grid) names every marker id the print has, so the ids alone do not
show it; the markers' places do.

Per image (:func:`image_layout`): the markers of the target's dictionary whose id is not on the
declared board (``TargetDetection.foreign_marker_ids``), and a robust homography from the declared
board (mm, target frame) to the detected marker corners - in the ideal pinhole image of the
camera's model when one is given (the board is flat, so its image through an ideal pinhole is a
homography exactly), in pixels otherwise. Markers whose corners lie farther than
``max(MIN_RESIDUAL_PX, RESIDUAL_FRACTION x the marker side)`` from where the homography of the
others puts them are misplaced: a marker put one grid pitch off is more than a side away.

Over all images (:func:`check_layout`): foreign ids refuse; markers misplaced in at least half the
images that see them refuse, naming them, their residual (pixels) and the layout of the same
target that puts every marker in its place (searched over the column count), when one does.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Mapping

import numpy as np

from .target import Target

__all__ = ["ImageLayout", "image_layout", "check_layout", "MIN_RESIDUAL_PX", "RESIDUAL_FRACTION"]

MIN_RESIDUAL_PX = 3.0
RESIDUAL_FRACTION = 0.2


@dataclass(frozen=True)
class ImageLayout:
    """One image: ``foreign`` (F,) ids not on the target; ``misplaced`` {marker id: residual px};
    ``residual_px`` the largest corner residual of the markers in place; ``markers`` the target's
    markers seen; ``threshold_px`` the residual beyond which a marker is misplaced."""

    foreign: np.ndarray
    misplaced: dict
    residual_px: float
    markers: np.ndarray
    threshold_px: float


def _ideal(model, uv):
    """(N, 2) ideal pinhole coordinates (x / z, y / z) of pixels through ``model`` (NaN where no ray)."""
    _, d = model.pixel_to_ray(np.asarray(uv, dtype=float).reshape(-1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        return d[:, :2] / d[:, 2:3]


def _homography(src, dst, threshold):
    import cv2

    H, _ = cv2.findHomography(src.astype(np.float64), dst.astype(np.float64), cv2.RANSAC, float(threshold),
                              maxIters=2000, confidence=0.999)
    return H


def _apply(H, xy):
    p = np.column_stack([xy, np.ones(len(xy))]) @ H.T
    return p[:, :2] / p[:, 2:3]


def _residuals_px(target: Target, ids, quads, model, threshold_px: float):
    """(M,) per marker the largest corner residual (px) of the robust board->image homography."""
    import cv2

    where = {int(m): k for k, m in enumerate(target.marker_ids)}
    board = target.marker_corners[[where[int(m)] for m in ids]][:, :, :2].reshape(-1, 2)
    uv = quads.reshape(-1, 2)
    if model is not None:
        img = _ideal(model, uv)
        sides_px = np.linalg.norm(quads - np.roll(quads, -1, axis=1), axis=2)
        q = img.reshape(-1, 4, 2)
        sides_n = np.linalg.norm(q - np.roll(q, -1, axis=1), axis=2)
        f = float(np.nanmedian(sides_px / sides_n))
        ok = np.isfinite(img).all(axis=1)
        if not np.isfinite(f) or ok.sum() < 8:
            model, img, f = None, uv, 1.0
    else:
        img, f, ok = uv, 1.0, np.ones(len(uv), bool)
    H = _homography(board[ok], img[ok], threshold_px / f)
    if H is None:
        return np.full(len(ids), np.inf)
    for _ in range(2):  # least squares on the markers in place
        r = np.linalg.norm(_apply(H, board) - img, axis=1) * f
        good = np.repeat(np.nanmax(r.reshape(-1, 4), axis=1) <= threshold_px, 4) & ok
        if good.sum() < 8:
            break
        H = cv2.findHomography(board[good].astype(np.float64), img[good].astype(np.float64), 0)[0]
    r = np.linalg.norm(_apply(H, board) - img, axis=1) * f  # ideal image units to pixels by the markers' scale
    return np.where(np.isfinite(r), r, np.inf).reshape(-1, 4).max(axis=1)


def image_layout(target: Target, detection, model=None) -> ImageLayout:
    """The layout check of one image (module docstring); ``detection`` a
    :class:`rigs.detection.TargetDetection` (its ``marker_ids``, ``marker_corners``, ``foreign_marker_ids``)."""
    ids = np.asarray(detection.marker_ids, dtype=int).ravel()
    quads = np.asarray(detection.marker_corners, dtype=float).reshape(-1, 4, 2)
    foreign = np.asarray(getattr(detection, "foreign_marker_ids", np.zeros(0, int)), dtype=int)
    side = float(np.median(np.linalg.norm(quads - np.roll(quads, -1, axis=1), axis=2))) if len(ids) else 0.0
    threshold = max(MIN_RESIDUAL_PX, RESIDUAL_FRACTION * side)
    if len(ids) < 3:  # two markers are fitted by any layout
        return ImageLayout(foreign, {}, 0.0, ids, threshold)
    r = _residuals_px(target, ids, quads, model, threshold)
    bad = r > threshold
    return ImageLayout(foreign, {int(m): float(v) for m, v in zip(ids[bad], r[bad])},
                       float(r[~bad].max()) if (~bad).any() else float("nan"), ids, threshold)


def _layout_text(t: Target) -> str:
    key = "squares" if t.type == "charuco" else "markers"
    return f"{t.markers[0]}x{t.markers[1]} ({key} = [{t.markers[0]}, {t.markers[1]}])"


def _likely_layout(target: Target, seen: Mapping[str, tuple]) -> Target | None:
    """The same target with another column count that puts every seen marker in its place, or None."""
    top = max(int(m) for det, _ in seen.values() for m in det.marker_ids)
    n = top - target.first_id + 1
    best = None
    for cols in range(1 if target.type == "aruco-grid" else 2, 2 * n + 2):
        rows = max(1 if target.type == "aruco-grid" else 2, 1)
        while True:
            try:
                cand = replace(target, markers=(cols, rows))
            except ValueError:
                cand = None
                break
            if cand.n_markers >= n:
                break
            rows += 1
        if cand is None or cols == target.markers[0]:
            continue
        worst = 0.0
        for label, (det, model) in seen.items():
            lay = image_layout(cand, det, model)
            worst = max(worst, max(lay.misplaced.values(), default=0.0))
            if lay.misplaced:
                break
        if worst == 0.0:
            best = cand
            break
    return best


def check_layout(target: Target, images: Mapping[str, tuple], source: str = "") -> dict:
    """Refuse a declared target that does not fit the detections (module docstring).

    images : {label (e.g. "cam0/shot_00.png"): (TargetDetection, camera model or None)}
    source : the target file, for the message
    Returns ``{"images": n, "markers_checked": n, "max_residual_px": r}`` when the layout fits;
    raises ``ValueError`` (one line) when it does not.
    """
    where = f"{source}: " if source else ""
    foreign: dict[int, list[str]] = {}
    layouts = {}
    for label, (det, model) in images.items():
        lay = image_layout(target, det, model)
        layouts[label] = lay
        for m in lay.foreign:
            foreign.setdefault(int(m), []).append(label)
    if foreign:
        ids = sorted(foreign)
        labels = sorted({lab for v in foreign.values() for lab in v})
        lo, hi = target.first_id, target.first_id + target.n_markers - 1
        raise ValueError(f"{where}markers {', '.join(map(str, ids[:12]))}{' ...' if len(ids) > 12 else ''} of "
                         f"{target.dictionary} are seen ({', '.join(labels[:3])}{' ...' if len(labels) > 3 else ''}) but "
                         f"are not on the declared {target.type} {_layout_text(target)} (ids {lo}..{hi}): is the "
                         "layout or first_id of the target file right?")
    seen_in: dict[int, int] = {}
    off_in: dict[int, list[float]] = {}
    for lay in layouts.values():
        for m in lay.markers:
            seen_in[int(m)] = seen_in.get(int(m), 0) + 1
        for m, r in lay.misplaced.items():
            off_in.setdefault(m, []).append(r)
    wrong = sorted(m for m, v in off_in.items() if 2 * len(v) >= seen_in[m])
    if wrong:
        bad_images = {lab: lay for lab, lay in layouts.items() if any(m in lay.misplaced for m in wrong)}
        label, lay = max(bad_images.items(), key=lambda kv: len(kv[1].misplaced))
        res = [r for m in wrong for r in off_in[m]]
        kept = "" if not np.isfinite(lay.residual_px) else f", the other markers within {lay.residual_px:.2f} px"
        likely = _likely_layout(target, {k: images[k] for k in list(bad_images)[:3]})
        hint = (f"; every marker fits {_layout_text(likely)}: is that the print's layout?" if likely is not None else
                "; no other column count fits (a marker size, separation or camera model that is not this board's?)")
        raise ValueError(f"{where}the declared {target.type} {_layout_text(target)} does not fit the detections: markers "
                         f"{', '.join(map(str, wrong[:12]))}{' ...' if len(wrong) > 12 else ''} are {min(res):.0f}-"
                         f"{max(res):.0f} px from where it puts them ({len(bad_images)} of {len(layouts)} images, e.g. "
                         f"{label}{kept}){hint}")
    finite = [lay.residual_px for lay in layouts.values() if np.isfinite(lay.residual_px) and len(lay.markers) >= 3]
    return {"images": len(layouts), "images_checked": len(finite),
            "max_residual_px": round(float(max(finite)), 4) if finite else None}
