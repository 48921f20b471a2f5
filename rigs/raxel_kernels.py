"""numba kernels of the raxel model: bicubic line interpolation with derivatives, and projection.

The field is padded by 2 pixels (``RaxelCamera._padded``): ``flat`` (Hp * Wp, 4) line parameters,
``vflat`` (Hp * Wp,) validity. A point interpolates by Catmull-Rom when its 4 x 4 taps are valid,
bilinearly when the taps with a non-zero bilinear weight are, and is invalid otherwise.
Compiled once per machine (numba's on-disk cache).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, inline="always")
def _cr(f, k):
    f2 = f * f
    f3 = f2 * f
    if k == 0:
        return (-f3 + 2 * f2 - f) / 2, (-3 * f2 + 4 * f - 1) / 2
    if k == 1:
        return (3 * f3 - 5 * f2 + 2) / 2, (9 * f2 - 10 * f) / 2
    if k == 2:
        return (-3 * f3 + 4 * f2 + f) / 2, (-9 * f2 + 8 * f + 1) / 2
    return (f3 - f2) / 2, (3 * f2 - 2 * f) / 2


@njit(cache=True, inline="always")
def _lin(f, k):
    if k == 1:
        return 1 - f, -1.0
    if k == 2:
        return f, 1.0
    return 0.0, 0.0


@njit(cache=True)
def interp_one(flat, vflat, wp, w, h, u, v, out, du, dv):
    """Line (4,) and its derivatives at pixel (u, v) into ``out``, ``du``, ``dv``; False if invalid."""
    if not (u >= -0.5 and u <= w - 0.5 and v >= -0.5 and v <= h - 0.5):
        return False
    up = u + 2.0
    vp = v + 2.0
    i0 = min(max(int(np.floor(up)), 1), w + 1)
    j0 = min(max(int(np.floor(vp)), 1), h + 1)
    fu = up - i0
    fv = vp - j0
    cubic = True
    for a in range(4):
        for b in range(4):
            if not vflat[(j0 - 1 + a) * wp + i0 - 1 + b]:
                cubic = False
    partial = False
    if not cubic:
        # bilinear: a cell containing the point with 4 valid taps (on a grid line, either neighbour);
        # else, only the taps with a non-zero weight valid - the value is defined, its derivatives are not
        found = False
        for di in range(2 if fu == 0 else 1):
            for dj in range(2 if fv == 0 else 1):
                base = (j0 - dj) * wp + i0 - di
                if not found and vflat[base] and vflat[base + 1] and vflat[base + wp] and vflat[base + wp + 1]:
                    i0, j0, fu, fv = i0 - di, j0 - dj, fu + di, fv + dj
                    found = True
        if not found:
            base = j0 * wp + i0
            if not (vflat[base] and (vflat[base + 1] or fu == 0) and (vflat[base + wp] or fv == 0)
                    and (vflat[base + wp + 1] or fu == 0 or fv == 0)):
                return False
            partial = True
    for c in range(4):
        out[c] = 0.0
        du[c] = 0.0
        dv[c] = 0.0
    for a in range(4):
        if cubic:
            wv, dwv = _cr(fv, a)
        else:
            wv, dwv = _lin(fv, a)
        if wv == 0.0 and dwv == 0.0:
            continue
        row = (j0 - 1 + a) * wp + i0 - 1
        for b in range(4):
            if cubic:
                wu, dwu = _cr(fu, b)
            else:
                wu, dwu = _lin(fu, b)
            if wu == 0.0 and dwu == 0.0:
                continue
            k = row + b
            for c in range(4):
                x = flat[k, c]
                out[c] += wv * wu * x
                du[c] += wv * dwu * x
                dv[c] += dwv * wu * x
    if partial:
        for c in range(4):
            du[c] = np.nan
            dv[c] = np.nan
    return True


@njit(cache=True, parallel=True)
def interpolate(flat, vflat, wp, w, h, uv, derivatives):
    """(N, 4) lines (NaN rows where invalid) and, with ``derivatives``, d/du and d/dv (N, 4)."""
    n = uv.shape[0]
    out = np.full((n, 4), np.nan)
    du = np.full((n, 4) if derivatives else (0, 4), np.nan)
    dv = np.full((n, 4) if derivatives else (0, 4), np.nan)
    for i in prange(n):
        o = np.empty(4)
        a = np.empty(4)
        b = np.empty(4)
        if interp_one(flat, vflat, wp, w, h, uv[i, 0], uv[i, 1], o, a, b):
            out[i] = o
            if derivatives:
                du[i] = a
                dv[i] = b
    return out, du, dv


@njit(cache=True, inline="always")
def _residual(flat, vflat, wp, w, h, u, v, X, Y, Z, L, Lu, Lv, J):
    """Lateral offset (rx, ry) of the point from the line at (u, v) and its Jacobian J (2, 2)."""
    if not interp_one(flat, vflat, wp, w, h, u, v, L, Lu, Lv):
        return False, 0.0, 0.0
    J[0, 0] = -(Lu[0] + Lu[2] * Z)
    J[0, 1] = -(Lv[0] + Lv[2] * Z)
    J[1, 0] = -(Lu[1] + Lu[3] * Z)
    J[1, 1] = -(Lv[1] + Lv[3] * Z)
    return True, X - L[0] - L[2] * Z, Y - L[1] - L[3] * Z


@njit(cache=True, parallel=True)
def project(flat, vflat, wp, w, h, points, seeds, iterations, tol_px):
    """(N, 2) pixels of points (N, 3) from seed pixels (N, 2): Newton on the pixel with a 16 px
    trust region and backtracking that keeps the residual decreasing and the pixel valid; NaN where
    it does not end on the point's line (to 1e-6 px), i.e. outside the calibrated field."""
    n = points.shape[0]
    out = np.full((n, 2), np.nan)
    for i in prange(n):
        X, Y, Z = points[i, 0], points[i, 1], points[i, 2]
        u, v = seeds[i, 0], seeds[i, 1]
        if not (Z > 0) or not np.isfinite(X + Y + u + v):
            continue
        L = np.empty(4)
        Lu = np.empty(4)
        Lv = np.empty(4)
        J = np.empty((2, 2))
        Jn = np.empty((2, 2))
        ok, rx, ry = _residual(flat, vflat, wp, w, h, u, v, X, Y, Z, L, Lu, Lv, J)
        if not ok:
            continue
        converged = False
        for _ in range(iterations):
            det = J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0]
            if det == 0 or not np.isfinite(det):
                break
            su = -(J[1, 1] * rx - J[0, 1] * ry) / det
            sv = -(J[0, 0] * ry - J[1, 0] * rx) / det
            norm = np.sqrt(su * su + sv * sv)
            if norm > 16.0:
                su *= 16.0 / norm
                sv *= 16.0 / norm
            cur = rx * rx + ry * ry
            accepted = False
            for _half in range(8):
                ok, nx, ny = _residual(flat, vflat, wp, w, h, u + su, v + sv, X, Y, Z, L, Lu, Lv, Jn)
                if ok and nx * nx + ny * ny <= cur * (1 + 1e-12):
                    accepted = True
                    break
                su *= 0.5
                sv *= 0.5
            if not accepted:
                break
            u += su
            v += sv
            rx, ry = nx, ny
            J[:, :] = Jn
            if np.sqrt(su * su + sv * sv) < tol_px:
                converged = True
                break
        det = J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0]
        if det != 0:
            eu = (J[1, 1] * rx - J[0, 1] * ry) / det
            ev = (J[0, 0] * ry - J[1, 0] * rx) / det
            if np.sqrt(eu * eu + ev * ev) < 1e-6 or (converged and np.sqrt(eu * eu + ev * ev) < 1e-6):
                out[i, 0] = u
                out[i, 1] = v
    return out
