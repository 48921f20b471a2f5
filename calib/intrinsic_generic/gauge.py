"""The camera frame of a generic model (its 6-dof gauge), fixed from the rays themselves.

Rays alone define a camera only up to a rigid motion. raxel fixes it as: origin at the rays'
least-squares centre (the point closest to all of them: the pinhole of a central camera, the
mean pupil of a non-central one), z along the mean viewing direction, x along the image rows
(the mean change of direction from one column to the next, made orthogonal to z), y = z x x
(down the image). The result is the same frame whatever the working frame of the solve was.
"""

from __future__ import annotations

import numpy as np

from rigs.rays import closest_point

__all__ = ["canonical_from_working", "transform_lines", "transform_covariance"]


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
