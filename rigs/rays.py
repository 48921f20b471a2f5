"""The point closest to n rays: closed-form weighted least squares, robust ray dropping, covariance.

The one closest-point-to-rays of raxel: triangulation (``triangulate`` re-exports these names)
and the camera frame of generic intrinsics (the rays' least-squares centre) both use it.

For point ``x`` and rays ``(o_i, d_i)`` (unit ``d_i``) the squared distance to ray i is
``|P_i (x - o_i)|^2`` with ``P_i = I - d_i d_i^T``. Minimising ``sum_i w_i |P_i (x - o_i)|^2``
gives the 3x3 normal equations ``A x = b`` with ``A = sum_i w_i P_i`` and ``b = sum_i w_i P_i o_i``,
solved here for every point at once (symmetric 3x3 adjugate), in cache-sized chunks.

The conditioning reported per point is the reciprocal condition number of ``A`` in the Frobenius
norm; ``min_angle`` is turned into a threshold on it by evaluating two rays at that angle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["closest_point", "point_covariance", "TriangulationInfo", "STATUS"]

#: Status codes in :attr:`TriangulationInfo.status` and what they mean.
STATUS = {
    0: "ok",
    1: "fewer than 2 usable rays",
    2: "rays too close to parallel",
    3: "point behind the origin of a ray",
}
OK, TOO_FEW, PARALLEL, BEHIND = 0, 1, 2, 3
_CHUNK = 16384  # points per chunk: keeps the temporaries in cache


@dataclass(frozen=True)
class TriangulationInfo:
    """Per-point diagnostics of :func:`closest_point`.

    n_rays : (N,) int, rays used (after dropping NaN rays and robust outliers)
    conditioning : (N,) float, reciprocal condition number 1 / (||A||_F ||A^-1||_F) of the
        normal matrix A (0 = degenerate, 1/3 for rays from all directions); NaN with fewer than 2 rays
    status : (N,) int8, key of :data:`STATUS` (0 = ok); the point is NaN when it is not 0
    used : (N, C) bool, which rays entered the solution
    """

    n_rays: np.ndarray
    conditioning: np.ndarray
    status: np.ndarray
    used: np.ndarray

    @property
    def reasons(self) -> list[str]:
        """(N,) human-readable status per point."""
        return [STATUS[int(s)] for s in self.status]


def _check_rays(origins, directions, weights):
    o = np.asarray(origins, dtype=float)
    d = np.asarray(directions, dtype=float)
    if o.ndim != 3 or o.shape[-1] != 3:
        raise ValueError(f"origins must be (N, C, 3) mm, got shape {np.shape(origins)}")
    if d.shape != o.shape:
        raise ValueError(f"directions must have the shape of origins {o.shape}, got {np.shape(directions)}")
    if weights is None:
        w = np.ones(o.shape[:2])
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != o.shape[:2]:
            raise ValueError(f"weights must be (N, C) = {o.shape[:2]}, got shape {w.shape}")
        if np.any(w < 0):
            raise ValueError("weights must be >= 0 (NaN marks an unusable ray)")
    return o, d, w


def _normal_equations(o, d, w):
    """Entries of A (6 unique, symmetric) and b, each (N,), for component arrays o, d (3, C, N),
    unit directions, and weights w (C, N) (0 = unused)."""
    dx, dy, dz = d
    wx, wy, wz = w * dx, w * dy, w * dz
    sw = w.sum(axis=0)
    axx = sw - (wx * dx).sum(axis=0)
    ayy = sw - (wy * dy).sum(axis=0)
    azz = sw - (wz * dz).sum(axis=0)
    axy = -(wx * dy).sum(axis=0)
    axz = -(wx * dz).sum(axis=0)
    ayz = -(wy * dz).sum(axis=0)
    ox, oy, oz = o
    wdo = wx * ox + wy * oy + wz * oz
    bx = (w * ox - wdo * dx).sum(axis=0)
    by = (w * oy - wdo * dy).sum(axis=0)
    bz = (w * oz - wdo * dz).sum(axis=0)
    return (axx, ayy, azz, axy, axz, ayz), (bx, by, bz), sw


def _solve_sym3(a, b):
    """Solve symmetric 3x3 systems by the adjugate.

    Returns x as components (3, N) and the reciprocal condition number
    ``1 / (||A||_F ||A^-1||_F)`` (N,) (0 = singular, 1/3 for a multiple of the identity).
    """
    axx, ayy, azz, axy, axz, ayz = a
    cxx = ayy * azz - ayz * ayz
    cxy = axz * ayz - axy * azz
    cxz = axy * ayz - axz * ayy
    cyy = axx * azz - axz * axz
    cyz = axy * axz - axx * ayz
    czz = axx * ayy - axy * axy
    det = axx * cxx + axy * cxy + axz * cxz
    bx, by, bz = b
    norm_a = axx * axx + ayy * ayy + azz * azz + 2 * (axy * axy + axz * axz + ayz * ayz)
    norm_c = cxx * cxx + cyy * cyy + czz * czz + 2 * (cxy * cxy + cxz * cxz + cyz * cyz)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        x = np.stack([(cxx * bx + cxy * by + cxz * bz) * inv,
                      (cxy * bx + cyy * by + cyz * bz) * inv,
                      (cxz * bx + cyz * by + czz * bz) * inv])
        rcond = np.abs(det) / np.sqrt(norm_a * norm_c)
    return x, rcond


def _two_ray_rcond(angle: float) -> float:
    """Reciprocal condition number of the normal matrix of two rays meeting at ``angle`` radians."""
    d = np.array([[1.0, 0.0, 0.0], [np.cos(angle), np.sin(angle), 0.0]])
    o = np.zeros((3, 2, 1))
    _, rcond = _solve_sym3(*_normal_equations(o, d.T[:, :, None], np.ones((2, 1)))[:2])
    return float(np.nan_to_num(rcond[0]))


def _residuals(x, o, d):
    """(C, N) squared distance of each point x (3, N) to each of its rays, and (C, N) position along the ray."""
    vx, vy, vz = x[0] - o[0], x[1] - o[1], x[2] - o[2]
    t = vx * d[0] + vy * d[1] + vz * d[2]
    rx, ry, rz = vx - t * d[0], vy - t * d[1], vz - t * d[2]
    return rx * rx + ry * ry + rz * rz, t


def _solve(o, d, w, min_cond, allow_behind):
    """Solve, with per-point rmse, ray count, conditioning and status; x is (3, N)."""
    a, b, sw = _normal_equations(o, d, w)
    x, cond = _solve_sym3(a, b)
    n = (w > 0).sum(axis=0)
    cond[n < 2] = np.nan
    status = np.zeros(len(sw), dtype=np.int8)
    status[~(cond >= min_cond)] = PARALLEL
    status[n < 2] = TOO_FEW
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        dist2, t = _residuals(x, o, d)
        rmse = np.sqrt((w * dist2).sum(axis=0) / sw)
    if not allow_behind:
        behind = ((t < 0) & (w > 0)).any(axis=0)
        status[(status == OK) & behind] = BEHIND
    return x, rmse, n, cond, status


def _components(o, d, w):
    """Rays (N, C, 3) as contiguous component arrays o, d (3, C, N) (d normalised) and w (C, N), 0 = unused."""
    o = np.ascontiguousarray(o.transpose(2, 1, 0))
    d = np.ascontiguousarray(d.transpose(2, 1, 0))
    w = np.ascontiguousarray(w.T)
    with np.errstate(invalid="ignore", divide="ignore"):
        d /= np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    usable = np.isfinite(o).all(axis=0) & np.isfinite(d).all(axis=0) & np.isfinite(w) & (w > 0)
    if not usable.all():
        w[~usable] = 0.0
        o[:, ~usable] = 0.0
        d[:, ~usable] = 0.0
    return o, d, w


def closest_point(
    origins,
    directions,
    weights=None,
    *,
    return_info: bool = False,
    max_rmse_mm: float | None = None,
    min_angle: float = 1e-3,
    allow_behind: bool = False,
):
    """The point closest (weighted least squares) to each set of rays.

    Parameters
    ----------
    origins : ndarray, shape (N, C, 3), mm, any frame: C rays per point (NaN rows = no ray)
    directions : ndarray, shape (N, C, 3), direction vectors (normalised here)
    weights : ndarray, shape (N, C), optional; >= 0 (e.g. 1 / sigma_mm**2 of each ray), NaN or 0 = unused
    return_info : also return a :class:`TriangulationInfo`
    max_rmse_mm : robust mode: while a point's RMSE exceeds this and it has more than 2 rays,
        drop the ray whose removal lowers the RMSE most (one at a time)
    min_angle : radians; points whose rays are worse conditioned than two rays meeting at
        this angle are NaN (status 2)
    allow_behind : rays are half-lines from their origins; by default a point whose least-squares
        solution lies behind the origin of a ray it uses is NaN (status 3)

    Returns
    -------
    points : ndarray, shape (N, 3), mm; NaN rows where the status is not ok
    rmse : ndarray, shape (N,), mm, root (weighted) mean square distance of the point to its rays
    info : TriangulationInfo, only with ``return_info=True``
    """
    o, d, w = _check_rays(origins, directions, weights)
    if max_rmse_mm is not None and not max_rmse_mm > 0:
        raise ValueError(f"max_rmse_mm must be > 0, got {max_rmse_mm}")
    min_cond = _two_ray_rcond(min_angle)
    n_points = o.shape[0]
    x, rmse = np.empty((n_points, 3)), np.empty(n_points)
    n, cond = np.empty(n_points, dtype=int), np.empty(n_points)
    status, used = np.empty(n_points, dtype=np.int8), np.empty(o.shape[:2], dtype=bool)
    for i in range(0, n_points, _CHUNK):
        s = slice(i, i + _CHUNK)
        x[s], rmse[s], n[s], cond[s], status[s], used[s] = _closest(
            *_components(o[s], d[s], w[s]), min_cond, allow_behind, max_rmse_mm)
    bad = status != OK
    if bad.any():
        x[bad] = np.nan
        rmse[bad] = np.nan
    if not return_info:
        return x, rmse
    return x, rmse, TriangulationInfo(n, cond, status, used)


def _closest(o, d, w, min_cond, allow_behind, max_rmse_mm):
    """closest_point on component arrays (one chunk): x (N, 3), rmse, n, cond, status, used (N, C)."""
    x, rmse, n, cond, status = _solve(o, d, w, min_cond, allow_behind)
    if max_rmse_mm is not None:
        for _ in range(w.shape[0] - 2):
            todo = np.flatnonzero(~(rmse <= max_rmse_mm) & (n > 2))
            if todo.size == 0:
                break
            best = np.full(todo.size, np.inf)
            drop = np.full(todo.size, -1)
            ot, dt = o[:, :, todo], d[:, :, todo]
            for c in range(w.shape[0]):
                wc = w[:, todo]
                has = wc[c] > 0
                wc[c] = 0
                _, r_c, _, _, st_c = _solve(ot, dt, wc, min_cond, allow_behind)
                better = has & (st_c == OK) & (r_c < best)
                best[better] = r_c[better]
                drop[better] = c
            rows, cols = todo[drop >= 0], drop[drop >= 0]
            if rows.size == 0:
                break
            w[cols, rows] = 0
            xs, rs, ns, cs, ss = _solve(o[:, :, rows], d[:, :, rows], w[:, rows], min_cond, allow_behind)
            x[:, rows], rmse[rows], n[rows], cond[rows], status[rows] = xs, rs, ns, cs, ss
    return x.T, rmse, n, cond, status, (w > 0).T


def point_covariance(origins, directions, points, weights=None, *, sigma_mm=0.0, sigma_rad=0.0,
                     ray_covariance=None) -> np.ndarray:
    """Covariance of triangulated points from the uncertainty of their rays (first order).

    Each ray's position is uncertain perpendicular to itself, isotropically, with standard
    deviation ``sigma_i = sqrt(sigma_mm**2 + (sigma_rad * t_i)**2)`` at the point (``t_i``: distance
    from the ray's origin). For the weighted solution ``x = A^-1 sum_i w_i P_i o_i`` this gives
    ``cov = A^-1 (sum_i w_i^2 sigma_i^2 P_i) A^-1`` (``= A^-1`` when ``w_i = 1 / sigma_i^2``).
    ``ray_covariance`` adds any (anisotropic, e.g. from a per-pixel line covariance) covariance
    ``S_i`` of the ray's displacement at the point: ``sum_i w_i^2 P_i S_i P_i`` in the middle
    (only the part perpendicular to the ray moves the point).

    Parameters
    ----------
    origins, directions : ndarray, shape (N, C, 3), the rays given to :func:`closest_point`
    points : ndarray, shape (N, 3), mm, the triangulated points
    weights : ndarray, shape (N, C), optional, the weights used (None = 1; NaN/0 = unused)
    sigma_mm : float or (N, C) array, mm, positional sigma of each ray
    sigma_rad : float or (N, C) array, radians, angular sigma of each ray
    ray_covariance : ndarray, shape (N, C, 3, 3), mm^2, optional: covariance of each ray's
        displacement at the point, same frame as the rays (NaN allowed where a ray is unused)

    Returns
    -------
    cov : ndarray, shape (N, 3, 3), mm^2; NaN where the point is NaN
    """
    o, d, w = _components(*_check_rays(origins, directions, weights))
    x = np.asarray(points, dtype=float)
    if x.shape != (w.shape[1], 3):
        raise ValueError(f"points must be (N, 3) = {(w.shape[1], 3)}, got shape {x.shape}")
    _, t = _residuals(np.nan_to_num(x).T, o, d)
    s2 = np.broadcast_to(np.asarray(sigma_mm, dtype=float), w.T.shape).T ** 2
    s2 = s2 + (np.broadcast_to(np.asarray(sigma_rad, dtype=float), w.T.shape).T * t) ** 2
    P = np.eye(3)[:, :, None, None] - d[:, None] * d[None, :]  # (3, 3, C, N)
    A = np.einsum("cn,ijcn->nij", w, P)
    B = np.einsum("cn,ijcn->nij", w * w * s2, P)
    if ray_covariance is not None:
        S = np.asarray(ray_covariance, dtype=float)
        if S.shape != w.T.shape + (3, 3):
            raise ValueError(f"ray_covariance must be (N, C, 3, 3) = {w.T.shape + (3, 3)} mm^2, got shape {S.shape}")
        S = np.where((w.T > 0)[:, :, None, None], S, 0.0)  # unused rays: no contribution (NaN there is fine)
        B = B + np.einsum("cn,ikcn,nckl,ljcn->nij", w * w, P, S, P, optimize=True)
    cov = np.full((len(x), 3, 3), np.nan)
    ok = np.isfinite(x).all(axis=1) & ((w > 0).sum(axis=0) >= 2)
    if ok.any():
        Ainv = np.linalg.inv(A[ok])
        cov[ok] = Ainv @ B[ok] @ Ainv
    return cov
