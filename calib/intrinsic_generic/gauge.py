"""The camera frame of a generic model (its 6-dof gauge), fixed from the rays themselves.

Rays alone define a camera only up to a rigid motion. raxel fixes it as: origin at the rays'
least-squares centre (the point closest to all of them: the pinhole of a central camera, the
mean pupil of a non-central one), z along the mean viewing direction, x along the image rows
(the mean change of direction from one column to the next, made orthogonal to z), y = z x x
(down the image). The result is the same frame whatever the working frame of the solve was.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from rigs.rays import closest_point

__all__ = ["canonical_from_working", "transform_lines", "transform_covariance", "transform_field"]


def _unit_dirs(lines: np.ndarray) -> np.ndarray:
    d = np.concatenate([lines[..., 2:4], np.ones(lines.shape[:-1] + (1,))], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def canonical_from_working(grid_lines: np.ndarray) -> np.ndarray:
    """(4, 4) transform from the working frame into the canonical camera frame.

    Parameters
    ----------
    grid_lines : (h, w, 4) lines ``(ox, oy, a, b)`` of a regular grid of pixels (rows of the
        grid along image rows), working frame; NaN where invalid
    """
    ok = np.isfinite(grid_lines).all(axis=2)
    if ok.sum() < 3 or not (ok[:, 1:] & ok[:, :-1]).any():
        raise ValueError("too few valid rays to fix the camera frame")
    d = _unit_dirs(grid_lines)
    z = d[ok].mean(axis=0)
    z /= np.linalg.norm(z)
    pair = ok[:, 1:] & ok[:, :-1]
    x = (d[:, 1:] - d[:, :-1])[pair].mean(axis=0)
    x -= z * (x @ z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    lines = grid_lines[ok]  # the rays' least-squares centre
    c = closest_point(np.column_stack([lines[:, :2], np.zeros(len(lines))])[None], d[ok][None], allow_behind=True,
                      min_angle=0.0)[0][0]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ c
    return T


def transform_lines(lines: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Lines (n, 4) moved by the rigid ``T`` (4, 4): ``new_from_old``, re-based on the new z = 0 plane."""
    from rigs.raxel_camera import lines_from_rays

    o = np.column_stack([lines[:, :2], np.zeros(len(lines))])
    d = np.column_stack([lines[:, 2:], np.ones(len(lines))])
    return lines_from_rays(o @ T[:3, :3].T + T[:3, 3], d @ T[:3, :3].T)


def transform_covariance(lines: np.ndarray, cov: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Covariances (n, 4, 4) of lines (n, 4) carried through :func:`transform_lines` (first order,
    Jacobian by central differences)."""
    J = np.empty(cov.shape)
    for i, h in enumerate((1e-4, 1e-4, 1e-7, 1e-7)):
        step = np.zeros(4)
        step[i] = h
        J[:, :, i] = (transform_lines(lines + step, T) - transform_lines(lines - step, T)) / (2 * h)
    return J @ cov @ np.swapaxes(J, 1, 2)


#: central-difference steps of :func:`transform_covariance` (origins mm, slopes)
_STEPS = (1e-4, 1e-4, 1e-7, 1e-7)


@njit(cache=True, nogil=True, error_model="numpy")
def _transform_line(line, T, out):
    """:func:`transform_lines` of one line (4,) into out (4,)."""
    o0, o1 = line[0], line[1]
    d0, d1 = line[2], line[3]
    p = np.empty(3)
    q = np.empty(3)
    for r in range(3):
        p[r] = T[r, 0] * o0 + T[r, 1] * o1 + T[r, 3]
        q[r] = T[r, 0] * d0 + T[r, 1] * d1 + T[r, 2]
    a, b = q[0] / q[2], q[1] / q[2]
    out[0], out[1], out[2], out[3] = p[0] - a * p[2], p[1] - b * p[2], a, b
    if not q[2] > 0:
        for i in range(4):
            out[i] = np.nan


@njit(cache=True, nogil=True, error_model="numpy")
def _transform_field(lines, cov, T):
    """Lines (n, 4) and their packed covariances (n, 10) float32 moved by T in place, as
    :func:`transform_lines` and :func:`transform_covariance` (rows with a NaN line are left)."""
    n = lines.shape[0]
    J = np.empty((4, 4))
    C = np.empty((4, 4))
    JC = np.empty((4, 4))
    plus, minus, shifted = np.empty(4), np.empty(4), np.empty(4)
    for i in range(n):
        finite = True
        for j in range(4):
            finite = finite and np.isfinite(lines[i, j])
        if not finite:
            continue
        p = 0
        for r in range(4):
            for c in range(r, 4):
                C[r, c] = C[c, r] = np.float64(cov[i, p])
                p += 1
        for c in range(4):
            for j in range(4):
                shifted[j] = lines[i, j]
            shifted[c] = lines[i, c] + _STEPS[c]
            _transform_line(shifted, T, plus)
            shifted[c] = lines[i, c] - _STEPS[c]
            _transform_line(shifted, T, minus)
            for r in range(4):
                J[r, c] = (plus[r] - minus[r]) / (2 * _STEPS[c])
        for r in range(4):
            for c in range(4):
                s = 0.0
                for k in range(4):
                    s += J[r, k] * C[k, c]
                JC[r, c] = s
        p = 0
        for r in range(4):
            for c in range(r, 4):
                s = 0.0
                for k in range(4):
                    s += JC[r, k] * J[c, k]
                cov[i, p] = np.float32(s)
                p += 1
        _transform_line(lines[i], T, plus)
        for j in range(4):
            lines[i, j] = plus[j]


def transform_field(lines: np.ndarray, cov: np.ndarray, T: np.ndarray) -> None:
    """Move a whole field in place by the rigid ``T`` (4, 4) (``new_from_old``): lines (n, 4)
    float64 (:func:`transform_lines`) and their packed upper-triangle covariances (n, 10) float32
    (:func:`transform_covariance`); rows with a NaN line are left as they are."""
    if lines.dtype != np.float64 or cov.dtype != np.float32 or len(lines) != len(cov):
        raise ValueError("transform_field needs float64 lines (n, 4) and float32 packed covariances (n, 10)")
    _transform_field(lines, cov, np.ascontiguousarray(T, dtype=float))
