"""Best OpenCV pinhole approximation of any camera model (e.g. a per-pixel raxel model).

The model's rays over a grid of pixels give target points - their directions (points at
infinity) or their points at chosen working distances, which is what matters for a non-central
lens - and a pinhole model of the chosen OpenCV variant is fitted to them by Levenberg-Marquardt
on the pixel reprojection error. The error map says where downstream OpenCV code will be off.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import DISTORTION_MODELS, CameraModel, PinholeCamera
from rigs.pinhole import distort_normalized

__all__ = ["ApproximationOptions", "ApproximationResult", "fit_pinhole", "ray_errors_px"]


@dataclass(frozen=True, kw_only=True)
class ApproximationOptions:
    """Options of :func:`fit_pinhole`.

    model : OpenCV variant to fit ('pinhole', 'opencv4', ..., 'opencv14')
    grid : (nx, ny) pixel samples across the image (corners and edges included)
    depths_mm : working distances (along z, mm) at which the rays are sampled; None uses the ray
        directions only (points at infinity), which is exact for central models
    zero_tangent : fit without p1, p2
    fit_centre : also fit the pinhole's centre (with two or more different ``depths_mm``; one depth
        leaves the centre's distance undetermined): a non-central lens is best
        approximated by a pinhole placed off the model's origin; the result's
        ``model_from_pinhole`` says where (compose it into ``rig_from_camera`` when using it)
    """

    model: str = "opencv8"
    grid: tuple[int, int] = (96, 72)
    depths_mm: tuple[float, ...] | None = None
    zero_tangent: bool = False
    fit_centre: bool = False

    def __post_init__(self):
        if self.model not in DISTORTION_MODELS:
            raise ValueError(f"unknown distortion model {self.model!r} (known: {', '.join(DISTORTION_MODELS)})")
        if min(self.grid) < 3:
            raise ValueError(f"grid must be at least 3x3 samples, got {self.grid}")
        if self.depths_mm is not None and (len(self.depths_mm) == 0 or min(self.depths_mm) <= 0):
            raise ValueError(f"depths_mm must be positive distances, got {self.depths_mm}")
        if self.fit_centre and self.depths_mm is None:
            raise ValueError("fit_centre needs depths_mm (at infinity every centre sees the same directions)")
        if self.fit_centre and len(set(self.depths_mm)) < 2:
            raise ValueError(f"fit_centre needs two or more different depths_mm, got {self.depths_mm} (at one depth the "
                             "centre's distance trades against the focal length: any centre on the axis fits)")


#: the fraction of the valid field a pinhole fit must project to count as a fit (one sample in a
#: thousand may fall past a fold at the extreme corners of a grid of 96 x 72)
MIN_COVERAGE = 0.999


@dataclass(frozen=True)
class ApproximationResult:
    """Result of :func:`fit_pinhole`.

    camera : the fitted pinhole model
    uv : (ny, nx, 2) sampled pixels
    error_px : (ny, nx) |pinhole projection - pixel| (worst over the depths), pixels; NaN where
        the model has no ray or the pinhole cannot project it
    centre_mm : (3,) the pinhole's centre in the model's frame (zero unless ``fit_centre``)
    has_ray : (ny, nx) bool, where the model has a ray at every depth (the valid field the fit
        must cover; None: everywhere error_px is finite)
    """

    camera: PinholeCamera
    uv: np.ndarray
    error_px: np.ndarray
    centre_mm: np.ndarray
    has_ray: np.ndarray | None = None

    @property
    def coverage(self) -> float:
        """Fraction of the model's valid field (sampled pixels with a ray) that the pinhole projects
        back to: below 1 its distortion folds over somewhere, and there it is no model at all."""
        field = np.isfinite(self.error_px) if self.has_ray is None else self.has_ray
        n = int(field.sum())
        return float((np.isfinite(self.error_px) & field).sum() / n) if n else 0.0

    @property
    def failed(self) -> bool:
        """The fit does not cover the valid field (:data:`MIN_COVERAGE`): its RMS over the part it
        covers says nothing about the rest."""
        return self.coverage < MIN_COVERAGE

    @property
    def model_from_pinhole(self) -> np.ndarray:
        """(4, 4) mm: the pinhole's frame (axes parallel to the model's) in the model's frame."""
        T = np.eye(4)
        T[:3, 3] = self.centre_mm
        return T

    @property
    def rms_px(self) -> float:
        e = self.error_px[np.isfinite(self.error_px)]
        return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")

    @property
    def max_px(self) -> float:
        return float(np.nanmax(self.error_px)) if np.isfinite(self.error_px).any() else float("nan")

    def summary(self) -> dict:
        return {"model": self.camera.distortion_model, "K": self.camera.K.tolist(), "dist": self.camera.dist.tolist(),
                "centre_mm": self.centre_mm.tolist(),
                "rms_px": self.rms_px, "max_px": self.max_px,
                "p95_px": float(np.nanpercentile(self.error_px, 95)) if np.isfinite(self.error_px).any() else None,
                "unfit_fraction": float(np.mean(~np.isfinite(self.error_px))),
                "coverage": self.coverage, "status": "failed" if self.failed else "ok"}


def _targets(model: CameraModel, uv: np.ndarray, depths) -> list[np.ndarray]:
    """Points (N, 3), model frame, the pinhole must map to ``uv``: the unit directions (depths
    None: points at infinity, seen from any centre alike) or the ray points at each depth."""
    o, d = model.pixel_to_ray(uv)
    if depths is None:
        d = d.copy()
        d[~(d[:, 2] > 0)] = np.nan
        return [d]
    out = []
    for z in depths:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (z - o[:, 2]) / d[:, 2]
            p = o + t[:, None] * d
        p[~(t > 0)] = np.nan
        out.append(p)
    return out


class _Parameters:
    """Layout of the fitted vector: [centre (3) if fitted], fx, fy, cx, cy, free coefficients."""

    def __init__(self, n: int, zero_tangent: bool, centre: bool):
        self.n, self.centre = n, centre
        self.free = [i for i in range(n) if not (zero_tangent and i in (2, 3))]
        self.k0 = 3 if centre else 0

    def unpack(self, p):
        fx, fy, cx, cy = p[self.k0: self.k0 + 4]
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        dist = np.zeros(self.n)
        dist[self.free] = p[self.k0 + 4:]
        return K, dist, (p[:3] if self.centre else np.zeros(3))

    def pack(self, K, dist, centre) -> np.ndarray:
        head = list(centre) if self.centre else []
        d = np.zeros(self.n)
        d[: min(self.n, len(dist))] = dist[: self.n]
        return np.array(head + [K[0, 0], K[1, 1], K[0, 2], K[1, 2]] + list(d[self.free]))


def _project(points, K, dist, centre, directions: bool):
    q = points if directions else points - centre
    xy = q[:, :2] / q[:, 2:3]
    xd = distort_normalized(xy, dist) if dist.size else xy
    return np.column_stack([K[0, 0] * xd[:, 0] + K[0, 2], K[1, 1] * xd[:, 1] + K[1, 2]])


def _fit(points, uv, layout: _Parameters, p0, directions: bool) -> np.ndarray:
    from scipy.optimize import least_squares

    def residuals(p):
        K, dist, centre = layout.unpack(p)
        return (_project(points, K, dist, centre, directions) - uv).ravel()

    # scipy (MINPACK LM; docs/ARCHITECTURE.md, Optimisers): a small dense fit of the numpy pinhole projection
    sol = least_squares(residuals, p0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200 * (len(p0) + 1))
    return sol.x


def fit_pinhole(model: CameraModel, options: ApproximationOptions = ApproximationOptions()) -> ApproximationResult:
    """Fit an OpenCV pinhole model to the rays of ``model``.

    Parameters
    ----------
    model : any camera model (central or not); its ``pixel_to_ray`` is sampled on a grid
    options : variant, grid, depths and centre, see :class:`ApproximationOptions`

    Returns
    -------
    ApproximationResult with the model, its centre in the model's frame and the map of its
    reprojection error (pixels). A distorted PinholeCamera of the same (or a smaller) variant is
    recovered exactly.
    """
    w, h = model.image_size
    nx, ny = options.grid
    gu, gv = np.meshgrid(np.linspace(0, w - 1, nx), np.linspace(0, h - 1, ny))
    uv = np.column_stack([gu.ravel(), gv.ravel()])
    directions = options.depths_mm is None
    targets = _targets(model, uv, options.depths_mm)
    pts = np.concatenate(targets)
    uv_all = np.tile(uv, (len(targets), 1))
    ok = np.all(np.isfinite(pts), axis=1)
    if ok.sum() < 20:
        raise ValueError(f"model has rays for only {ok.sum()} of {len(ok)} sampled pixels; cannot fit a pinhole")
    pts_ok, uv_ok = pts[ok], uv_all[ok]
    # linear start: u = fx x + cx, v = fy y + cy on the central half of the field
    xy = pts_ok[:, :2] / pts_ok[:, 2:3]
    central = np.hypot(*xy.T) <= np.percentile(np.hypot(*xy.T), 50)
    fx, cx = np.linalg.lstsq(np.column_stack([xy[central, 0], np.ones(central.sum())]), uv_ok[central, 0], rcond=None)[0]
    fy, cy = np.linalg.lstsq(np.column_stack([xy[central, 1], np.ones(central.sum())]), uv_ok[central, 1], rcond=None)[0]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    dist, centre = np.zeros(0), np.zeros(3)
    n = DISTORTION_MODELS[options.model]
    # coarse to fine: radial k1, k2 (and the centre) first, then the 5- and 8-coefficient variants'
    # coefficients, then every coefficient of the variant (a 12-coefficient fit started from the
    # 4-coefficient one can fold over the field where the 8-coefficient start does not)
    for stage in sorted({min(n, 4), min(n, 5), min(n, 8), n}):
        layout = _Parameters(stage, options.zero_tangent, options.fit_centre)
        K, dist, centre = layout.unpack(_fit(pts_ok, uv_ok, layout, layout.pack(K, dist, centre), directions))
    try:
        camera = PinholeCamera((w, h), K, dist)
    except ValueError as err:
        raise ValueError(f"pinhole fit failed ({err}); try a simpler distortion model") from None
    # through the model's own projection: NaN where the fitted distortion stops being monotonic
    errors = [np.linalg.norm(camera.project(t if directions else t - centre) - uv, axis=1) for t in targets]
    err = np.max(np.stack(errors), axis=0)
    has_ray = ok.reshape(len(targets), -1).all(axis=0)
    return ApproximationResult(camera, uv.reshape(ny, nx, 2), err.reshape(ny, nx), centre, has_ray.reshape(ny, nx))


def best_covering_fit(model: CameraModel, options: ApproximationOptions,
                      fallbacks: tuple[str, ...] = ("opencv8", "opencv5")) -> tuple[ApproximationResult, ApproximationResult | None]:
    """``(fit, fallback)``: the fit of ``options.model`` and, when it fails to cover the valid field
    (:attr:`ApproximationResult.failed`), the fit of the first simpler variant in ``fallbacks`` that
    covers it (None if it did not fail or none covers)."""
    from dataclasses import replace

    fit = fit_pinhole(model, options)
    if not fit.failed:
        return fit, None
    for name in fallbacks:
        if DISTORTION_MODELS[name] >= DISTORTION_MODELS[options.model]:
            continue
        try:
            other = fit_pinhole(model, replace(options, model=name))
        except ValueError:
            continue
        if not other.failed:
            return fit, other
    return fit, None


def ray_errors_px(model: CameraModel, truth: CameraModel, uv, depth_mm: float) -> np.ndarray:
    """(N,) |model.project(p) - uv| where p are the points of ``truth``'s rays of pixels ``uv``
    (N, 2) at ``depth_mm`` along z: how far ``model`` is from ``truth`` at that working distance
    (NaN where either has no ray or projection)."""
    o, ray = truth.pixel_to_ray(uv)
    with np.errstate(divide="ignore", invalid="ignore"):
        points = o + ray * ((depth_mm - o[:, 2]) / ray[:, 2])[:, None]
    return np.linalg.norm(model.project(points) - uv, axis=1)
