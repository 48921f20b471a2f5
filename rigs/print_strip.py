"""A verification strip under a printed target: a scale bar of known length in mm, and the
target's description (type, dictionary, marker / square size, ids), so that a print can be
checked with a ruler (a printer that scales "to fit" changes every length of the calibration).

    strip = with_verification_strip(rendered, target)   # RenderedTarget, the strip below the sheet
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .target import RenderedTarget, Target

__all__ = ["STRIP_MM", "scale_bar_mm", "with_verification_strip", "strip_text"]

STRIP_MM = 14.0  # height of the strip, mm
_BAR_MM = 2.0  # thickness of the scale bar, mm


def scale_bar_mm(sheet_width_mm: float) -> float:
    """The longest of 200, 150, 100, 50, 20, 10 mm that fits the sheet with 10 mm either side."""
    for length in (200.0, 150.0, 100.0, 50.0, 20.0, 10.0):
        if length <= sheet_width_mm - 20.0:
            return length
    return 10.0


def strip_text(target: Target, bar_mm: float, dpi: float) -> str:
    """The strip's line of text: what the target is and what the bar measures."""
    if target.type == "aruco-grid":
        ids = target.marker_ids
        what = (f"aruco {target.markers[0]}x{target.markers[1]} {target.dictionary} marker {target.marker_mm:g} mm "
                f"gap {target.separation_mm:g} mm ids {ids.min()}-{ids.max()}")
    elif target.type == "charuco":
        ids = target.marker_ids
        what = (f"charuco {target.markers[0]}x{target.markers[1]} {target.dictionary} square {target.square_mm:g} mm "
                f"marker {target.marker_mm:g} mm ids {ids.min()}-{ids.max()}")
    else:
        what = f"chessboard {target.inner_corners[0]}x{target.inner_corners[1]} inner corners square {target.square_mm:g} mm"
    return f"{what} | bar {bar_mm:g} mm at {dpi:.0f} dpi: check with a ruler"


def with_verification_strip(rendered: RenderedTarget, target: Target) -> RenderedTarget:
    """``rendered`` with a strip of ``STRIP_MM`` added below the sheet: a scale bar (its ends
    anti-aliased to the exact length, ticks every 10 mm) and :func:`strip_text`. The board keeps
    its place (``plane_from_target`` unchanged)."""
    import cv2

    pitch = rendered.plane.pitch_mm
    w = rendered.texture.shape[1]
    sheet_w = w * pitch
    bar = scale_bar_mm(sheet_w)
    h = int(round(STRIP_MM / pitch))
    ink = np.zeros((h, w))
    x0 = 10.0 / pitch - 0.5  # bar from 10 mm off the sheet's left edge (texture pixel edges at i - 0.5)
    x1 = x0 + bar / pitch
    cols = np.arange(w)
    cover = np.clip(np.minimum(cols + 0.5, x1) - np.maximum(cols - 0.5, x0), 0, 1)
    top = int(round(1.0 / pitch))
    rows = slice(top, top + max(1, int(round(_BAR_MM / pitch))))
    ink[rows] = cover[None, :]
    tick_w = max(1, int(round(0.3 / pitch)))
    for k in range(int(bar // 10) + 1):
        c = int(round(x0 + 0.5 + k * 10.0 / pitch))
        ink[top + (rows.stop - rows.start): top + (rows.stop - rows.start) + int(round(2.0 / pitch)), c:c + tick_w] = 1.0
    text = strip_text(target, bar, rendered.dpi)
    scale = max(0.2, 3.0 / pitch / 30.0)  # Hershey letters ~3 mm high
    (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    if tw > w - 2 * 10.0 / pitch:
        scale *= (w - 2 * 10.0 / pitch) / tw
    canvas = np.zeros((h, w), np.uint8)
    thick = max(1, int(round(scale * 2)))
    cv2.putText(canvas, text, (int(round(10.0 / pitch)), int(round(12.5 / pitch))), cv2.FONT_HERSHEY_SIMPLEX, scale, 255, thick,
                cv2.LINE_AA)
    ink = np.maximum(ink, canvas / 255.0)
    texture = np.vstack([rendered.texture, (1.0 - ink).astype(np.float32)])
    plane = replace(rendered.plane, resolution=(w, texture.shape[0]),
                    description=rendered.plane.description + f"; verification strip: {bar:g} mm bar")
    return RenderedTarget(texture, plane, rendered.plane_from_target, rendered.dpi)
