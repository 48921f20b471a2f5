"""A per-pixel quantity computed exactly on a coarse grid and interpolated in between, where that is exact enough.

The poses' part of each ray's covariance (:mod:`.pose_uncertainty`) varies smoothly over the
image: it depends on where each pose's screen is seen and along which direction, and on the
observations' weights, all smooth functions of the pixel. What breaks the smoothness is discrete:
a pose that one pixel uses and its neighbour does not (the edge of a screen's coverage, an
outlier rejected). So the quantity is computed exactly at every ``stride``-th pixel of both image
axes (and on the last row and column); a pixel in between takes the bilinear interpolation of
its cell's four corners when all four have a value, use the same poses as the pixel, and lie
where the grid's values are nearly linear: bilinear interpolation is off by at most about
``h^2 |f''| / 8``, one eighth of the grid's second difference, and that is required below
``rtol`` times the value (lateral variances at two depths) at every corner; every other pixel is
left to be computed exactly (a jump - a weight, a mask - shows as a large second difference).
"""

from __future__ import annotations

import numpy as np

from rigs.raxel_camera import packed_lateral_variances

__all__ = ["grid_pixels", "fill_from_grid"]

_DEPTHS_MM = (450.0, 650.0)


def _axis(n: int, stride: int) -> np.ndarray:
    return np.unique(np.r_[np.arange(0, n, stride), n - 1])


def grid_pixels(h: int, w: int, stride: int) -> np.ndarray:
    """Flat indices (row-major, image h x w) of the coarse grid: every ``stride``-th row and
    column, and the last of each. ``stride`` 1: every pixel."""
    ys, xs = _axis(h, max(1, stride)), _axis(w, max(1, stride))
    return (ys[:, None] * w + xs[None, :]).ravel()


def _lateral(packed: np.ndarray) -> np.ndarray:
    """(..., 4) lateral variances in x and y at the two depths, of packed line covariances (..., 10)."""
    return np.stack([v for d in _DEPTHS_MM for v in packed_lateral_variances(packed, d)], axis=-1)


def _nearly_linear(lat: np.ndarray, have: np.ndarray, rtol: float) -> np.ndarray:
    """(ny, nx) bool: grid nodes with a value whose second differences along both grid axes (the
    end nodes: their neighbour's) are below ``8 rtol`` times their value, in all four of ``lat``
    (ny, nx, 4); a neighbour without a value fails the node."""
    ok = have.copy()
    for axis in (0, 1):
        f = np.moveaxis(lat, axis, 0)
        hv = np.moveaxis(have, axis, 0)
        d2 = np.abs(f[:-2] - 2 * f[1:-1] + f[2:])  # (n - 2, ...)
        d2 = np.concatenate([d2[:1], d2, d2[-1:]])
        good = np.concatenate([hv[:2].all(0, keepdims=True), hv[:-2] & hv[1:-1] & hv[2:], hv[-2:].all(0, keepdims=True)])
        with np.errstate(invalid="ignore"):
            good &= np.all(d2 <= 8 * rtol * np.abs(f), axis=-1)
        ok &= np.moveaxis(good, 0, axis)
    return ok


def fill_from_grid(values: np.ndarray, have: np.ndarray, masks: np.ndarray, h: int, w: int, stride: int,
                   rtol: float = 1e-3) -> np.ndarray:
    """Fill ``values`` (h*w, 10) packed line covariances in place between the grid pixels.

    values : rows of the grid pixels (:func:`grid_pixels`) already computed where ``have``
    have : (h*w,) bool, the pixels that take a value (grid pixels with one; the others wanted)
    masks : (K, h*w) bool, the poses each pixel's value was computed from
    Returns the flat indices of the wanted pixels that could not be interpolated (to compute exactly).
    """
    ys, xs = _axis(h, max(1, stride)), _axis(w, max(1, stride))
    on_grid = np.zeros((h, w), bool)
    on_grid[np.ix_(ys, xs)] = True
    on_grid = on_grid.ravel()
    if len(ys) < 3 or len(xs) < 3 or stride <= 1:
        return np.flatnonzero(have & ~on_grid)
    nodes = ys[:, None] * w + xs[None, :]
    node_ok = _nearly_linear(_lateral(values[nodes].astype(float)), have[nodes], rtol)
    cell_ok = node_ok[:-1, :-1] & node_ok[:-1, 1:] & node_ok[1:, :-1] & node_ok[1:, 1:]
    cols = np.arange(w)
    ix = np.clip(np.searchsorted(xs, cols, side="right") - 1, 0, len(xs) - 2)
    x0, x1 = xs[ix], xs[ix + 1]
    fx = (cols - x0) / (x1 - x0)
    todo = []
    for a in range(len(ys) - 1):
        y0, y1 = ys[a], ys[a + 1]
        rows = np.arange(y0, y1 + 1 if a == len(ys) - 2 else y1)
        pix = (rows[:, None] * w + cols[None, :]).ravel()
        want = have[pix] & ~on_grid[pix]
        pix = pix[want]
        if not len(pix):
            continue
        r, c = np.divmod(pix, w)
        fy = ((r - y0) / (y1 - y0))[:, None]
        fxp = fx[c][:, None]
        corners = np.stack([y0 * w + x0[c], y0 * w + x1[c], y1 * w + x0[c], y1 * w + x1[c]], axis=1)  # (n, 4)
        wts = np.concatenate([(1 - fy) * (1 - fxp), (1 - fy) * fxp, fy * (1 - fxp), fy * fxp], axis=1)
        ok = cell_ok[a, ix[c]]
        for k in range(masks.shape[0]):
            ok &= (masks[k, corners] == masks[k, pix][:, None]).all(axis=1)
        V = values[corners].astype(float)  # (n, 4, 10)
        values[pix[ok]] = np.einsum("nc,ncj->nj", wts[ok], V[ok])
        todo.append(pix[~ok])
    return np.concatenate(todo) if todo else np.zeros(0, int)
