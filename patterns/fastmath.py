"""Scalar float32 kernels for the decoder's numba loops (callable from Python too)."""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["atan2_f32"]


@numba.njit(cache=True, error_model="numpy", nogil=True)
def atan2_f32(y, x):
    """atan2 in float32 without branches that stop vectorisation (|error| < 5e-7 rad; (0, 0) -> 0).

    Octant reduction to |t| <= tan(pi / 8) and the Cephes atanf polynomial."""
    ax, ay = abs(x), abs(y)
    lo, hi = min(ax, ay), max(ax, ay)
    a = lo / hi if hi > 0 else np.float32(0)
    big = a > np.float32(0.41421356)
    t = (a - np.float32(1)) / (a + np.float32(1)) if big else a
    z = t * t
    r = (((np.float32(8.05374449538e-2) * z - np.float32(1.38776856032e-1)) * z + np.float32(1.99777106478e-1)) * z
         - np.float32(3.33329491539e-1)) * z * t + t
    if big:
        r += np.float32(math.pi / 4)
    if ay > ax:
        r = np.float32(math.pi / 2) - r
    if x < 0:
        r = np.float32(math.pi) - r
    return -r if y < 0 else r
