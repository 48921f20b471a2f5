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


def linearise(image: np.ndarray, gamma: float, black: float = 0.0) -> np.ndarray:
    """The (H, W) grey image (0..255, any dtype) in the linear light of a camera whose response
    is ``encoded = black + (255 - black) linear^(1 / gamma)``: ``255 (max(I - black, 0) / (255 -
    black))^gamma``, float32 (``gamma`` 1 and ``black`` 0 return the image as float32). ``gamma``
    must be positive and finite, ``black`` (DN, a pedestal added after the response) in [0, 255)."""
    if not (np.isfinite(gamma) and gamma > 0):
        raise ValueError(f"the camera response's gamma must be a positive number, got {gamma!r}")
    if not (np.isfinite(black) and 0 <= black < 255):
        raise ValueError(f"the camera's black level must be in [0, 255) DN, got {black!r}")
    image = np.asarray(image)
    if gamma == 1.0 and black == 0.0:
        return image.astype(np.float32)

    def curve(v):
        return 255.0 * (np.clip(v - black, 0, None) / (255.0 - black)) ** gamma

    if image.dtype == np.uint8:
        return curve(np.arange(256.0)).astype(np.float32)[image]
    return curve(image.astype(np.float64)).astype(np.float32)
