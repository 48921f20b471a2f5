"""The camera's response (the curve from linear light to the image's grey levels) undone, so that
marker edges are fitted in linear light.

A print's edge is a step in *linear* light; the lens blurs it there, and only then does the camera
encode it. With a response that is not linear (a gamma), the recorded profile is no longer
antisymmetric about the edge, so a blurred-step fit of the encoded pixels (or any threshold)
moves every edge towards the dark: markers are seen smaller (-0.42 px at gamma 2.2 on the area
renderer of ``tests/render_targets.py``). The marker's edge-growth correction
(:func:`rigs.marker_edges.edge_growth`) removes the common part of that shift, but the shift
depends on each edge's blur and levels, so some of it stays (bias -0.004 px, corner RMS 2.5x the
linear camera's), and the measured growth is the response's pull, not the print's dot gain.
Linearised first with the camera's gamma, an edge is a blurred step again, at its true place, for
any symmetric PSF.
"""

from __future__ import annotations

import numpy as np

__all__ = ["linearise"]


def linearise(image: np.ndarray, gamma: float) -> np.ndarray:
    """The (H, W) grey image (0..255, any dtype) in the linear light of a camera whose response
    is ``encoded = linear^(1 / gamma)``: ``255 (max(I, 0) / 255)^gamma``, float32 (1 returns the
    image as float32). ``gamma`` must be positive and finite."""
    if not (np.isfinite(gamma) and gamma > 0):
        raise ValueError(f"the camera response's gamma must be a positive number, got {gamma!r}")
    image = np.asarray(image)
    if gamma == 1.0:
        return image.astype(np.float32)
    if image.dtype == np.uint8:
        lut = (255.0 * (np.arange(256) / 255.0) ** gamma).astype(np.float32)
        return lut[image]
    return (255.0 * (np.clip(image.astype(np.float64), 0, None) / 255.0) ** gamma).astype(np.float32)
