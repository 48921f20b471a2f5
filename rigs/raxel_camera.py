"""The raxel model: one 3D line per pixel (non-central), stored as HDF5 ("raxel.camera.raxel" v1).

Each pixel's ray is kept in the 4-parameter form of a line that crosses the camera frame's plane
z = 0: ``lines[j, i] = (ox, oy, a, b)`` means the ray starts at ``(ox, oy, 0)`` mm (the canonical
origin) and runs along ``(a, b, 1)`` (normalised when returned). Neighbouring pixels then have
smoothly varying parameters, which are interpolated at sub-pixel positions by a Catmull-Rom
bicubic (bilinear on the one-pixel rim of the valid region). ``project`` inverts the field by a
safeguarded Newton iteration on the pixel, with the interpolant's analytic Jacobian, from a
nearest-neighbour look-up seed.

File layout (HDF5)::

    attrs: format = "raxel.camera.raxel", version = 1, image_size [W, H], metadata (JSON text)
    /origins    (H, W, 3) float64 mm, canonical origins (z = 0), NaN where invalid
    /directions (H, W, 3) float64 unit vectors, NaN where invalid
    /valid      (H, W) bool
    /rms_mm     (H, W) float32, per-ray fit RMS, mm
    /covariance (H, W, 10) float32, optional: upper triangle (row-major) of the 4 x 4 covariance
                of (ox, oy, a, b), mm^2 / mm / 1
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import CameraModel, as_pixels, as_points, register_format
from .fileio import atomic_path, json_default

__all__ = ["RaxelCamera", "lines_from_rays", "packed_lateral_variances", "FORMAT", "VERSION"]

FORMAT = "raxel.camera.raxel"
VERSION = 1
_TRIU = np.triu_indices(4)


def packed_lateral_variances(packed: np.ndarray, z) -> tuple[np.ndarray, np.ndarray]:
    """Lateral variances (x, y) mm^2 at depth ``z`` mm of lines with packed covariances (..., 10)
    (the upper triangle of the 4 x 4 covariance of ``(ox, oy, a, b)``): ``J C J^T`` with
    ``J = [[1, 0, z, 0], [0, 1, 0, z]]``, its diagonal; in the array's dtype."""
    return (packed[..., 0] + 2 * z * packed[..., 2] + z * z * packed[..., 7],
            packed[..., 4] + 2 * z * packed[..., 6] + z * z * packed[..., 9])


def lines_from_rays(origins, directions) -> np.ndarray:
    """(..., 4) line parameters ``(ox, oy, a, b)`` of rays (..., 3) mm / (..., 3) (direction z > 0)."""
    o = np.asarray(origins, dtype=float)
    d = np.asarray(directions, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = d[..., 0] / d[..., 2], d[..., 1] / d[..., 2]
        ox, oy = o[..., 0] - a * o[..., 2], o[..., 1] - b * o[..., 2]
    out = np.stack([ox, oy, a, b], axis=-1)
    out[~(d[..., 2] > 0)] = np.nan
    return out


@dataclass(frozen=True, eq=False)
class RaxelCamera(CameraModel):
    """Per-pixel ray field.

    Parameters
    ----------
    lines : (H, W, 4) float64, per pixel ``(ox, oy, a, b)``: origin ``(ox, oy, 0)`` mm, direction
        along ``(a, b, 1)``; camera frame (z forward, x right, y down)
    valid : (H, W) bool, pixels with a calibrated ray
    rms_mm : (H, W) float32, RMS distance of the pixel's calibration points from its line, mm
        (NaN where unknown)
    covariance : (H, W, 10) float32 or None, packed upper triangle of the 4 x 4 covariance of
        ``(ox, oy, a, b)`` (see :meth:`line_covariance`)
    metadata : JSON-serialisable dict of what produced the model (registration digest, pitch,
        stage positions, options, per-pose RMS, ...)
    """

    format_name = FORMAT
    lines: np.ndarray
    valid: np.ndarray
    rms_mm: np.ndarray | None = None
    covariance: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        lines = np.asarray(self.lines, dtype=np.float64)
        if lines.ndim != 3 or lines.shape[2] != 4 or min(lines.shape[:2]) < 2:
            raise ValueError(f"lines must be (H, W, 4) with H, W >= 2, got shape {lines.shape}")
        h, w = lines.shape[:2]
        valid = np.asarray(self.valid, dtype=bool)
        if valid.shape != (h, w):
            raise ValueError(f"valid must be {(h, w)}, got shape {valid.shape}")
        valid = valid & np.isfinite(lines).all(axis=2)
        if not np.isnan(lines[~valid]).all():  # NaN where invalid (a copy only when they are not yet)
            lines = np.where(valid[..., None], lines, np.nan)
        rms = np.full((h, w), np.nan, np.float32) if self.rms_mm is None else np.asarray(self.rms_mm, np.float32)
        if rms.shape != (h, w):
            raise ValueError(f"rms_mm must be {(h, w)}, got shape {rms.shape}")
        cov = self.covariance
        if cov is not None:
            cov = np.asarray(cov, dtype=np.float32)
            if cov.shape == (h, w, 4, 4):
                cov = cov[:, :, _TRIU[0], _TRIU[1]]
            if cov.shape != (h, w, 10):
                raise ValueError(f"covariance must be {(h, w, 10)} (packed) or {(h, w, 4, 4)}, got shape {cov.shape}")
        for name, value in (("lines", lines), ("valid", valid), ("rms_mm", rms), ("covariance", cov)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "_cache", {})

    # --- geometry -------------------------------------------------------------------------------

    @property
    def image_size(self) -> tuple[int, int]:
        h, w = self.lines.shape[:2]
        return w, h

    @property
    def is_central(self) -> bool:
        o = self.lines[..., :2][self.valid]
        return bool(o.size) and float(np.ptp(o, axis=0).max()) == 0.0

    @property
    def origins(self) -> np.ndarray:
        """(H, W, 3) canonical ray origins (z = 0), mm; NaN where invalid."""
        o = np.zeros(self.lines.shape[:2] + (3,))
        o[..., :2] = self.lines[..., :2]
        o[~self.valid] = np.nan
        return o

    @property
    def directions(self) -> np.ndarray:
        """(H, W, 3) unit ray directions; NaN where invalid."""
        return _unit(self.lines[..., 2], self.lines[..., 3])

    def _padded(self):
        """Lines and validity padded by 2 pixels of linear extrapolation (so +-0.5 px edges interpolate)."""
        if "padded" not in self._cache:
            L = np.pad(self.lines, ((2, 2), (2, 2), (0, 0)), mode="reflect", reflect_type="odd")
            V = np.pad(self.valid, 2, mode="edge")
            V[:2] &= V[2:3] & V[3:4]
            V[-2:] &= V[-3:-2] & V[-4:-3]
            V[:, :2] &= V[:, 2:3] & V[:, 3:4]
            V[:, -2:] &= V[:, -3:-2] & V[:, -4:-3]
            self._cache["padded"] = (np.ascontiguousarray(np.nan_to_num(L).reshape(-1, 4)), V.ravel(), V.shape[1])
        return self._cache["padded"]

    def interpolate(self, uv, derivatives: bool = False):
        """Line parameters at sub-pixel positions.

        Parameters
        ----------
        uv : (N, 2) float pixels

        Returns
        -------
        lines : (N, 4) ``(ox, oy, a, b)``, NaN rows outside the valid region
        d_du, d_dv : (N, 4) derivatives per pixel (only with ``derivatives=True``)
        """
        from . import raxel_kernels

        uv = np.ascontiguousarray(as_pixels(uv))
        flat, vflat, wp = self._padded()
        w, h = self.image_size
        out, du, dv = raxel_kernels.interpolate(flat, vflat, wp, w, h, uv, derivatives)
        return (out, du, dv) if derivatives else out

    def pixel_to_ray(self, uv):
        L = self.interpolate(uv)
        origins = np.column_stack([L[:, 0], L[:, 1], np.where(np.isnan(L[:, 0]), np.nan, 0.0)])
        return origins, _unit(L[:, 2], L[:, 3])

    def _seed_index(self):
        """KD-tree over the slopes, seen from the mean origin, of a subsample of valid pixels."""
        if "seed" not in self._cache:
            from scipy.spatial import cKDTree

            w, h = self.image_size
            step = max(1, int(np.sqrt(w * h / 2.0e5)))
            vv, uu = np.mgrid[0:h:step, 0:w:step]
            keep = self.valid[vv, uu]
            uv = np.column_stack([uu[keep], vv[keep]]).astype(float)
            L = self.lines[vv[keep], uu[keep]]
            if len(uv) < 4:
                raise ValueError("the raxel model has too few valid pixels to project points")
            centre = L[:, :2].mean(axis=0)
            self._cache["seed"] = (cKDTree(L[:, 2:4]), uv, centre)
        return self._cache["seed"]

    def project(self, points, iterations: int = 30, tol_px: float = 1e-9) -> np.ndarray:
        """Pixels (N, 2) of camera-frame points (N, 3) mm: the pixel whose line passes through the
        point, by Newton's method from the nearest sampled ray; NaN where no pixel's line does
        (outside the calibrated field, behind the camera)."""
        from . import raxel_kernels

        p = np.ascontiguousarray(as_points(points))
        tree, seeds, centre = self._seed_index()
        with np.errstate(invalid="ignore", divide="ignore"):
            slopes = (p[:, :2] - centre) / p[:, 2:3]
        finite = np.isfinite(slopes).all(axis=1) & (p[:, 2] > 0)
        start = np.full((len(p), 2), np.nan)
        if finite.any():
            start[finite] = seeds[tree.query(slopes[finite])[1]]
        flat, vflat, wp = self._padded()
        w, h = self.image_size
        return raxel_kernels.project(flat, vflat, wp, w, h, p, start, iterations, tol_px)

    # --- uncertainty ----------------------------------------------------------------------------

    def line_covariance(self, uv) -> np.ndarray:
        """(N, 4, 4) covariance of ``(ox, oy, a, b)`` at the nearest pixel of ``uv`` (N, 2); NaN where unknown."""
        uv = as_pixels(uv)
        out = np.full((len(uv), 4, 4), np.nan)
        if self.covariance is None:
            return out
        w, h = self.image_size
        with np.errstate(invalid="ignore"):
            i = np.rint(uv[:, 0])
            j = np.rint(uv[:, 1])
            ok = (i >= 0) & (i < w) & (j >= 0) & (j < h)
        i, j = i[ok].astype(int), j[ok].astype(int)
        packed = self.covariance[j, i].astype(float)
        full = np.zeros((len(i), 4, 4))
        full[:, _TRIU[0], _TRIU[1]] = packed
        full[:, _TRIU[1], _TRIU[0]] = packed
        full[~self.valid[j, i]] = np.nan
        out[ok] = full
        return out

    def ray_sigma_at(self, uv, points) -> np.ndarray:
        """(N,) mm: calibration sigma of the rays of ``uv`` (N, 2) at camera-frame ``points`` (N, 3).

        The lateral covariance of the line at the point's depth z, ``J C J^T`` with
        ``J = [[1, 0, z, 0], [0, 1, 0, z]]``, as the RMS over its two axes (an isotropic sigma
        perpendicular to the ray, as :func:`triangulate.point_covariance` takes it).
        """
        C = self.line_covariance(uv)
        z = as_points(points)[:, 2]
        var_x = C[:, 0, 0] + 2 * z * C[:, 0, 2] + z * z * C[:, 2, 2]
        var_y = C[:, 1, 1] + 2 * z * C[:, 1, 3] + z * z * C[:, 3, 3]
        return np.sqrt(np.maximum((var_x + var_y) / 2, 0))

    # --- resampling and files -------------------------------------------------------------------

    def scaled(self, factor: float) -> "RaxelCamera":
        """The same lens on an image resampled by ``factor`` (pixel edges kept aligned).

        Each new pixel centre maps to a source position ``uv``; its line is the bicubic interpolant
        there (:meth:`interpolate`), and its 4 x 4 line covariance the bilinear interpolation of the
        source pixels' covariances (:meth:`_covariance_at`). The line parameters are per-ray
        quantities in the camera frame, so neither the lines nor their covariance are rescaled:
        the new pixel's ray is the source ray at ``uv``, with the uncertainty of that ray. In
        particular the covariance is not divided by the number of source pixels a new pixel
        covers, since much of it (pose, screen) is correlated between neighbouring pixels and does
        not average out.
        """
        if not factor > 0:
            raise ValueError(f"scale factor must be > 0, got {factor}")
        w, h = self.image_size
        W, H = max(2, int(round(w * factor))), max(2, int(round(h * factor)))
        vv, uu = np.mgrid[0:H, 0:W].astype(float)
        uv = np.column_stack([(uu.ravel() + 0.5) * w / W - 0.5, (vv.ravel() + 0.5) * h / H - 0.5])
        L = self.interpolate(uv).reshape(H, W, 4)
        src = np.clip(np.rint(uv), 0, [w - 1, h - 1]).astype(int)
        rms = self.rms_mm[src[:, 1], src[:, 0]].reshape(H, W)
        cov = None if self.covariance is None else self._covariance_at(uv).reshape(H, W, 10)
        meta = dict(self.metadata, scaled_from=[w, h])
        return RaxelCamera(L, np.isfinite(L).all(axis=2), rms, cov, meta)

    def _covariance_at(self, uv) -> np.ndarray:
        """(N, 10) float32 packed line covariance at sub-pixel positions ``uv`` (N, 2), bilinear.

        Bilinear rather than nearest: it is exact at pixel centres, symmetric at half-pixel
        positions (downsampling by 2 would otherwise pick one of four pixels by rounding), and a
        convex combination of covariances, so it stays positive semi-definite (a bicubic, with its
        negative weights, would not). Neighbours that are invalid or lack a covariance are left
        out and the weights of the others renormalised; NaN where none of the four has one.
        Positions within 1e-9 px of a pixel centre are snapped to it (exact at coincident centres).
        """
        w, h = self.image_size
        uv = as_pixels(uv)
        uv = np.where(np.abs(uv - np.rint(uv)) < 1e-9, np.rint(uv), uv)
        C = self.covariance.astype(float)
        known = self.valid & np.isfinite(C).all(axis=2)
        with np.errstate(invalid="ignore"):
            base = np.floor(uv)
        frac = uv - base
        base = np.nan_to_num(base, nan=-2).astype(int)
        acc = np.zeros((len(uv), 10))
        total = np.zeros(len(uv))
        for di, dj in ((0, 0), (1, 0), (0, 1), (1, 1)):
            i, j = base[:, 0] + di, base[:, 1] + dj
            weight = (frac[:, 0] if di else 1 - frac[:, 0]) * (frac[:, 1] if dj else 1 - frac[:, 1])
            ic, jc = np.clip(i, 0, w - 1), np.clip(j, 0, h - 1)
            take = (i >= 0) & (i < w) & (j >= 0) & (j < h) & known[jc, ic] & (weight > 0)
            acc[take] += weight[take, None] * C[jc[take], ic[take]]
            total[take] += weight[take]
        out = np.full((len(uv), 10), np.nan)
        some = total > 0
        out[some] = acc[some] / total[some, None]
        return out.astype(np.float32)

    def to_dict(self) -> dict:
        """Summary (the per-pixel arrays live in the HDF5 file written by :meth:`save`)."""
        w, h = self.image_size
        return {"format": FORMAT, "version": VERSION, "image_size": [w, h],
                "valid_fraction": float(self.valid.mean()), "has_covariance": self.covariance is not None,
                "median_rms_mm": _nanmedian(self.rms_mm[self.valid]), "metadata": self.metadata}

    def save(self, path) -> None:
        """Write the HDF5 file (atomically)."""
        import h5py

        path = Path(path)
        w, h = self.image_size
        chunks = (min(h, 256), min(w, 256))
        with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
            f.attrs.update(format=FORMAT, version=VERSION, image_size=[w, h],
                           metadata=json.dumps(self.metadata, default=json_default))
            opts = dict(compression="gzip", compression_opts=1, shuffle=True)
            f.create_dataset("origins", data=self.origins, chunks=chunks + (3,), **opts)
            f.create_dataset("directions", data=self.directions, chunks=chunks + (3,), **opts)
            f.create_dataset("valid", data=self.valid, chunks=chunks, **opts)
            f.create_dataset("rms_mm", data=self.rms_mm, chunks=chunks, **opts)
            if self.covariance is not None:
                ds = f.create_dataset("covariance", data=self.covariance, chunks=chunks + (10,), **opts)
                ds.attrs["layout"] = "upper triangle, row-major, of the 4x4 covariance of (ox, oy, a, b)"

    @classmethod
    def load(cls, path) -> "RaxelCamera":
        """Read a file written by :meth:`save`; ``ValueError`` naming the file if it is not one."""
        import h5py

        path = Path(path)
        try:
            f = h5py.File(path, "r")
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: no such camera model file") from None
        except OSError as err:
            raise ValueError(f"{path}: not a readable HDF5 file ({err})") from None
        with f:
            fmt, version = f.attrs.get("format"), f.attrs.get("version")
            version = version.item() if isinstance(version, np.generic) else version
            if fmt != FORMAT:
                raise ValueError(f"{path}: format is {fmt!r}, expected {FORMAT!r}")
            if version != VERSION:
                raise ValueError(f"{path}: {FORMAT} version {version!r} is not supported (this raxel reads [{VERSION}])")
            missing = [k for k in ("origins", "directions", "valid") if k not in f]
            if missing:
                raise ValueError(f"{path}: lacks datasets {missing}")
            o, d, valid = f["origins"][()], f["directions"][()], f["valid"][()]
            if o.shape != d.shape or o.ndim != 3 or o.shape[2] != 3 or valid.shape != o.shape[:2]:
                raise ValueError(f"{path}: origins {o.shape}, directions {d.shape} and valid {valid.shape} disagree")
            size = [int(s) for s in f.attrs.get("image_size", [])]
            if size != [o.shape[1], o.shape[0]]:
                raise ValueError(f"{path}: image_size {size} does not match the ray field {o.shape[1]}x{o.shape[0]}")
            rms = f["rms_mm"][()] if "rms_mm" in f else None
            cov = f["covariance"][()] if "covariance" in f else None
            try:
                meta = json.loads(f.attrs.get("metadata", "{}"))
            except json.JSONDecodeError as err:
                raise ValueError(f"{path}: metadata is not JSON ({err})") from None
        lines = lines_from_rays(o, d)
        try:
            return cls(lines, valid, rms, cov, meta)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None


def _unit(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.stack([a, b, np.ones_like(a)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _nanmedian(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else None


register_format("hdf5", lambda data, path: RaxelCamera.load(path))
