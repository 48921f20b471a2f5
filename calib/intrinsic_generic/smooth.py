"""Weighted least-squares fit of a tensor-product uniform cubic B-spline surface to a per-pixel field.

Used to smooth and fill a per-pixel field of a camera (e.g. the 4 line parameters of each pixel's
ray) of up to 4056 x 3040 pixels. The knots are uniform, ``knot_spacing_px`` apart, and their span
is centred on the image ``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` (pixel centres at integer
coordinates, u along the rows, v down the columns; docs/CONVENTIONS.md).

The normal equations are assembled per knot cell from the separable basis (4 values in u times 4
in v per pixel), one row of cells at a time, and solved as a sparse system; no per-pixel design
matrix is built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

__all__ = ["BSplineField", "fit_bspline_field", "fit_bspline_field_with_variance"]


def _cubic_basis(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Uniform cubic B-spline basis at positions ``s`` (n,) in a cell, in knot units ([0, 1]).

    Returns the values and their derivatives d/ds, each (n, 4), of the coefficients
    ``cell + 0 .. cell + 3``.
    """
    s = s[:, None]
    r = 1.0 - s
    values = np.hstack([r**3, 3 * s**3 - 6 * s**2 + 4, -3 * s**3 + 3 * s**2 + 3 * s + 1, s**3]) / 6.0
    slopes = np.hstack([-(r**2), 3 * s**2 - 4 * s, -3 * s**2 + 2 * s + 1, s**2]) / 2.0
    return values, slopes


def _axis_basis(x: np.ndarray, size: int, spacing: float, n_coef: int):
    """Cell index (n,) and basis values and derivatives per pixel (n, 4) along one image axis.

    ``x`` are finite pixel coordinates; ``size`` is the image's extent along the axis (pixels).
    """
    n_cells = n_coef - 3
    origin = -0.5 - (n_cells * spacing - size) / 2.0  # knot span centred on the image
    t = (np.asarray(x, dtype=float) - origin) / spacing
    cell = np.clip(np.floor(t), 0, n_cells - 1).astype(np.intp)
    values, slopes = _cubic_basis(t - cell)
    return cell, values, slopes / spacing


@dataclass(frozen=True)
class BSplineField:
    """Tensor-product uniform cubic B-spline over the pixel grid of an image.

    Attributes
    ----------
    image_size : (W, H) in pixels.
    knot_spacing_px : knot spacing in pixels (both axes).
    coefficients : (ny_coef, nx_coef, C) control values, in the field's units; ``nx_coef - 3``
        cells of ``knot_spacing_px`` cover the image width, centred on it (same for y).
    """

    image_size: tuple[int, int]
    knot_spacing_px: float
    coefficients: np.ndarray

    def __post_init__(self):
        c = self.coefficients
        W, H = self.image_size
        h = self.knot_spacing_px
        if c.ndim != 3 or min((c.shape[1] - 3) * h - W, (c.shape[0] - 3) * h - H) < -1e-6 * h:
            raise ValueError(f"coefficients of shape {c.shape} do not cover a {W}x{H} image at {h} px knots")

    def _basis(self, x, axis: int):
        return _axis_basis(x, self.image_size[axis], self.knot_spacing_px, self.coefficients.shape[1 - axis])

    def evaluate_grid(self, rows_per_chunk: int = 64) -> np.ndarray:
        """Values (H, W, C) at every pixel centre, computed ``rows_per_chunk`` image rows at a time."""
        W, H = self.image_size
        coef = self.coefficients
        cx, bu, _ = self._basis(np.arange(W), 0)
        out = np.empty((H, W, coef.shape[2]))
        for j0 in range(0, H, rows_per_chunk):
            cy, bv, _ = self._basis(np.arange(j0, min(H, j0 + rows_per_chunk)), 1)
            along_v = sum(bv[:, b, None, None] * coef[cy + b] for b in range(4))  # (rows, nx_coef, C)
            out[j0 : j0 + len(cy)] = sum(bu[None, :, a, None] * along_v[:, cx + a] for a in range(4))
        return out

    def _evaluate(self, uv, derivatives: bool):
        uv = np.asarray(uv, dtype=float)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"uv must be (N, 2) pixel coordinates, got shape {uv.shape}")
        W, H = self.image_size
        u, v = uv[:, 0], uv[:, 1]
        inside = (u >= -0.5) & (u <= W - 0.5) & (v >= -0.5) & (v <= H - 0.5)  # False for NaN
        cx, bu, dbu = self._basis(u[inside], 0)
        cy, bv, dbv = self._basis(v[inside], 1)
        out = np.full((3 if derivatives else 1, len(uv), self.coefficients.shape[2]), np.nan)
        acc = np.zeros((out.shape[0], len(cx), out.shape[2]))
        for b in range(4):
            for a in range(4):
                c = self.coefficients[cy + b, cx + a]  # (n, C)
                acc[0] += (bu[:, a] * bv[:, b])[:, None] * c
                if derivatives:
                    acc[1] += (dbu[:, a] * bv[:, b])[:, None] * c
                    acc[2] += (bu[:, a] * dbv[:, b])[:, None] * c
        out[:, inside] = acc
        return out

    def evaluate(self, uv) -> np.ndarray:
        """Values (N, C) at pixel coordinates ``uv`` (N, 2); NaN rows where uv is non-finite or
        outside the image ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``."""
        return self._evaluate(uv, derivatives=False)[0]

    def evaluate_with_derivatives(self, uv) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Values, d/du and d/dv (each (N, C); field units and field units per pixel) at ``uv``
        (N, 2); NaN rows as in :meth:`evaluate`."""
        values, du, dv = self._evaluate(uv, derivatives=True)
        return values, du, dv


def _penalty(ny: int, nx: int) -> sp.csc_matrix:
    """Sum of squared second differences (xx, 2 xy, yy) of a (ny, nx) coefficient grid, as a
    quadratic form (ny*nx, ny*nx); its null space is the linear functions of (u, v)."""
    def d1(n):
        return sp.diags([-1.0, 1.0], [0, 1], shape=(n - 1, n))

    def d2(n):
        return sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(n - 2, n))

    dxx = sp.kron(sp.identity(ny), d2(nx))
    dyy = sp.kron(d2(ny), sp.identity(nx))
    dxy = sp.kron(d1(ny), d1(nx))
    return (dxx.T @ dxx + 2.0 * (dxy.T @ dxy) + dyy.T @ dyy).tocsc()


def _normal_equations(values, w, u_basis, v_basis, ny: int, nx: int):
    """A^T W A (sparse, (ny*nx)^2) and A^T W f (ny*nx, C) for values (H, W, C) and weights (H, W)."""
    cx, bu = u_basis
    cy, bv = v_basis
    ncy, ncx, C = ny - 3, nx - 3, values.shape[2]
    n_px = len(cx)
    cell_sum = sp.csr_matrix((np.ones(n_px), (cx, np.arange(n_px))), shape=(ncx, n_px))  # pixels -> cells
    bu_bu = (bu[:, :, None] * bu[:, None, :]).reshape(n_px, 16)
    blocks = np.zeros((ncy, ncx, 4, 4, 4, 4))  # cell row, cell column, b, d (v), a, c (u)
    rhs = np.zeros((ny, nx, C))
    bounds = np.searchsorted(cy, np.arange(ncy + 1))
    for r in range(ncy):
        rows = slice(bounds[r], bounds[r + 1])
        wr, bvr = w[rows], bv[rows]
        if wr.shape[0] == 0:
            continue
        bv_bv = (bvr[:, :, None] * bvr[:, None, :]).reshape(-1, 16)
        per_px = wr.T @ bv_bv  # (W, 16): sum over the rows of w bv_b bv_d
        blocks[r] = (cell_sum @ (per_px[:, :, None] * bu_bu[:, None, :]).reshape(n_px, 256)).reshape(ncx, 4, 4, 4, 4)
        f = np.where(wr[..., None] > 0, values[rows], 0.0)
        if not np.isfinite(f).all():
            raise ValueError("values must be finite wherever the weight is > 0")
        wf_v = np.tensordot(bvr, wr[..., None] * f, axes=(0, 0)).transpose(1, 0, 2)  # (W, 4 b, C)
        cell_rhs = (cell_sum @ (wf_v[:, :, None, :] * bu[:, None, :, None]).reshape(n_px, -1)).reshape(ncx, 4, 4, C)
        for b in range(4):
            for a in range(4):
                rhs[r + b, a : a + ncx] += cell_rhs[:, b, a]
    o = np.arange(4)
    jy, ix = np.arange(ncy).reshape(-1, 1, 1, 1, 1, 1), np.arange(ncx).reshape(1, -1, 1, 1, 1, 1)
    row = (jy + o.reshape(1, 1, 4, 1, 1, 1)) * nx + ix + o.reshape(1, 1, 1, 1, 4, 1)
    col = (jy + o.reshape(1, 1, 1, 4, 1, 1)) * nx + ix + o.reshape(1, 1, 1, 1, 1, 4)
    row, col = np.broadcast_arrays(row, col)
    normal = sp.csc_matrix((blocks.ravel(), (row.ravel(), col.ravel())), shape=(ny * nx, ny * nx))
    return normal, rhs.reshape(ny * nx, C)


def _check_weights(w: np.ndarray, name: str):
    """ValueError unless the weights (H, W) leave no linear function of (u, v) undetermined."""
    total = w.sum()
    if total <= 0:
        raise ValueError(f"all weights are zero{name}: nothing to fit")
    u, v = np.arange(w.shape[1]) - w.shape[1] / 2, np.arange(w.shape[0]) - w.shape[0] / 2
    col, rw = w.sum(axis=0), w.sum(axis=1)
    mu, mv = col @ u / total, rw @ v / total
    suu, svv, suv = col @ u**2 / total - mu**2, rw @ v**2 / total - mv**2, v @ (w @ u) / total - mu * mv
    if suu * svv - suv**2 <= 1e-12 * (suu + svv) ** 2 + 1e-300:
        raise ValueError(f"the weighted pixels{name} lie on one line: the fit is undetermined")


def fit_bspline_field(values, weights, knot_spacing_px: float = 32.0, smoothness: float = 1e-6) -> BSplineField:
    """Weighted least-squares B-spline surface through a per-pixel field.

    Minimises ``sum w (f - s)^2 + lam * |D c|^2`` over the coefficients c of the spline s, where
    ``D c`` are the second differences (xx, xy twice, yy) of the coefficient grid and
    ``lam = smoothness * mean(diag(A^T W A))``: the penalty is relative to the data per
    coefficient, so it is comparable across knot spacings and weight scales. Cells with no data
    are filled smoothly (linear functions are not penalised; cubics are reproduced in holes).

    Parameters
    ----------
    values : (H, W, C) field at the pixel centres (any units); NaN allowed where the weight is 0.
    weights : (H, W) or (H, W, C) weights >= 0 (inverse variances, 1 / units^2; 0 = missing).
        (H, W) weights share one factorisation for all C channels; (H, W, C) are solved per channel.
    knot_spacing_px : knot spacing in pixels, > 0.
    smoothness : dimensionless penalty weight, > 0.

    Returns
    -------
    BSplineField with coefficients (ny_coef, nx_coef, C), ``n_coef = ceil(size / spacing) + 3``.
    """
    return _fit(values, weights, knot_spacing_px, smoothness)[0]


def _fit(values, weights, knot_spacing_px: float, smoothness: float):
    """(field, A^T W A, A^T W A + lam D^T D) of :func:`fit_bspline_field` (the matrices of the
    last channel solved: of every channel with (H, W) weights)."""
    values, weights = np.asarray(values), np.asarray(weights, dtype=float)
    if values.ndim != 3 or not np.issubdtype(values.dtype, np.number):
        raise ValueError(f"values must be a numeric (H, W, C) array, got {values.dtype} {values.shape}")
    H, W, C = values.shape
    if weights.shape not in ((H, W), (H, W, C)):
        raise ValueError(f"weights must have shape {(H, W)} or {(H, W, C)}, got {weights.shape}")
    if not np.isfinite(weights).all() or weights.min() < 0:
        raise ValueError("weights must be finite and >= 0")
    h = float(knot_spacing_px)
    if not (math.isfinite(h) and h > 0):
        raise ValueError(f"knot_spacing_px must be a finite number > 0, got {knot_spacing_px}")
    if not (math.isfinite(smoothness) and smoothness > 0):
        raise ValueError(f"smoothness must be a finite number > 0, got {smoothness}")
    nx, ny = (max(1, math.ceil(n / h - 1e-9)) + 3 for n in (W, H))
    cx, bu, _ = _axis_basis(np.arange(W), W, h, nx)
    cy, bv, _ = _axis_basis(np.arange(H), H, h, ny)
    penalty = _penalty(ny, nx)
    if weights.ndim == 2:
        channels = [(slice(None), weights, "")]
    else:
        channels = [(slice(c, c + 1), weights[..., c], f" in channel {c}") for c in range(C)]
    coef = np.empty((ny * nx, C))
    for sel, w, name in channels:
        _check_weights(w, name)
        normal, rhs = _normal_equations(values[..., sel], w, (cx, bu), (cy, bv), ny, nx)
        system = (normal + smoothness * normal.diagonal().mean() * penalty).tocsc()
        coef[:, sel] = splu(system).solve(rhs)
    field = BSplineField((W, H), h, coef.reshape(ny, nx, C))
    return field, normal, system


def fit_bspline_field_with_variance(values, weights, knot_spacing_px: float = 32.0, smoothness: float = 1e-6,
                                    max_coefficients: int = 6000) -> tuple[BSplineField, np.ndarray | None]:
    """:func:`fit_bspline_field` with shared (H, W) weights, and the variance of the fitted surface.

    With the weights the inverse variances of independent values, the surface at pixel j,
    ``s_j = b_j^T M^-1 A^T W f`` (``M = A^T W A + lam D^T D``), has the variance
    ``b_j^T M^-1 (A^T W A) M^-1 b_j`` (values' units^2; the penalty's bias is not in it). Returns
    the field and that variance (H, W); the variance is None when the spline has more than
    ``max_coefficients`` coefficients (the dense M^-1 it needs would not fit: a caller then keeps
    the unsmoothed variance, which is larger).
    """
    weights = np.asarray(weights, dtype=float)
    if weights.ndim != 2:
        raise ValueError(f"weights must have shape (H, W) for the variance, got {weights.shape}")
    field, normal, system = _fit(values, weights, knot_spacing_px, smoothness)
    ny, nx = field.coefficients.shape[:2]
    if ny * nx > max_coefficients:
        return field, None
    Minv = np.linalg.inv(system.toarray())
    S = Minv @ (normal @ Minv)  # (n, n): the coefficients' covariance
    return field, _surface_variance(field, S)


def _surface_variance(field: BSplineField, S: np.ndarray, rows_per_chunk: int = 64) -> np.ndarray:
    """(H, W) ``b_j^T S b_j`` at every pixel centre for the coefficients' covariance S (n, n)."""
    W, H = field.image_size
    ny, nx = field.coefficients.shape[:2]
    cx, bu, _ = field._basis(np.arange(W), 0)
    o = np.arange(4)
    out = np.empty((H, W))
    for j0 in range(0, H, rows_per_chunk):
        cy, bv, _ = field._basis(np.arange(j0, min(H, j0 + rows_per_chunk)), 1)
        for r in np.unique(cy):
            sel = np.flatnonzero(cy == r)
            # the 16 coefficients (r + b, c + a) of every cell c of this row, and their covariance blocks
            idx = ((r + o)[None, :, None] * nx + np.arange(nx - 3)[:, None, None] + o[None, None, :]).reshape(-1, 16)
            block = S[idx[:, :, None], idx[:, None, :]].reshape(nx - 3, 4, 4, 4, 4)  # c, b, a, d, e
            Q = np.einsum("yb,yd,cbade->ycae", bv[sel], bv[sel], block, optimize=True)
            out[j0 + sel] = np.einsum("xa,xe,yxae->yx", bu, bu, Q[:, cx], optimize=True)
    return out
