"""Sub-pixel saddle points of chessboard and ChArUco corners.

A chessboard corner is the saddle of the (smoothed) image: where two black and two white squares
meet, the intensity is a hyperbolic paraboloid to second order. :func:`refine_saddles` fits
``f = a x^2 + b x y + c y^2 + d x + e y + g`` by Gaussian-weighted least squares to the image
smoothed by ``smooth_px``, over a window of half-size ``half_px`` around the current estimate,
moves to the fit's stationary point and repeats until the step is below ``tol_px``. The window is
scaled to the squares in the image (:func:`saddle_window`): large enough to average the noise,
small enough to stay clear of the next corner and of a ChArUco marker. The saddle does not move
when the black grows (printer dot gain or the camera's response: the four squares grow alike,
symmetric about the corner), so these corners need no dot-gain correction.
"""

from __future__ import annotations

import numpy as np

__all__ = ["refine_saddles", "saddle_window"]


def saddle_window(square_px: float, clear_fraction: float = 1.0) -> tuple[int, float]:
    """(half window px, smoothing sigma px) for squares of ``square_px`` pixels; the window's half
    size stays within 0.3 ``clear_fraction`` of a square (ChArUco: 1 - marker / square, so that
    the weighted window stays clear of the markers in the white squares)."""
    half = int(np.clip(round(min(0.12 * square_px, 0.3 * clear_fraction * square_px)), 2, 20))
    return half, float(max(0.7, half / 5.0))


def refine_saddles(grey: np.ndarray, uv: np.ndarray, half_px: int, smooth_px: float, *, tol_px: float = 1e-3,
                   iterations: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """(uv (N, 2) pixels, converged (N,) bool): the saddle points nearest to ``uv`` (N, 2).

    A corner whose fit is not a saddle or that would leave its window keeps its start and is
    reported not converged.
    """
    import cv2

    img = cv2.GaussianBlur(np.asarray(grey, np.float32), (0, 0), float(smooth_px))
    r = np.arange(-half_px, half_px + 1, dtype=np.float64)
    X, Y = np.meshgrid(r, r)
    x, y = X.ravel(), Y.ravel()
    w = np.exp(-0.5 * (x * x + y * y) / (half_px / 1.5) ** 2)
    A = np.column_stack([x * x, x * y, y * y, x, y, np.ones_like(x)])
    P = np.linalg.solve(A.T @ (A * w[:, None]), (A * w[:, None]).T)[:5]  # (5, n): a, b, c, d, e
    size = (2 * half_px + 1, 2 * half_px + 1)
    start = np.asarray(uv, float).reshape(-1, 2)
    out = start.copy()
    ok = np.zeros(len(out), bool)
    for k in range(len(out)):
        p = out[k].copy()
        for _ in range(iterations):
            patch = cv2.getRectSubPix(img, size, (float(p[0]), float(p[1]))).ravel().astype(np.float64)
            a, b, c, d, e = P @ patch
            H = np.array([[2 * a, b], [b, 2 * c]])
            if np.linalg.det(H) >= 0:
                break
            step = np.linalg.solve(H, -np.array([d, e]))
            p = p + step
            if np.hypot(*(p - start[k])) > half_px:
                break
            if np.hypot(*step) < tol_px:
                ok[k] = True
                break
        if ok[k]:
            out[k] = p
    return out, ok
