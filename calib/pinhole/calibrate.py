"""Single-camera calibration from board detections (OpenCV ``calibrateCameraExtended``).

Any OpenCV distortion variant by name, per-view RMS, standard deviations of the intrinsics,
rejection of outlier views (reported with the reason) and a coverage map of the corners.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rigs import DISTORTION_MODELS, PinholeCamera, transform_from_rotvec

from .boards import Detection

__all__ = ["CalibrationOptions", "ViewResult", "CalibrationResult", "calibrate_camera", "cv_flags", "PARAMETER_NAMES"]

#: Names of OpenCV's intrinsic parameters in the order of ``stdDeviationsIntrinsics``.
PARAMETER_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6",
                   "s1", "s2", "s3", "s4", "tau_x", "tau_y")


@dataclass(frozen=True, kw_only=True)
class CalibrationOptions:
    """Options of :func:`calibrate_camera`.

    model : distortion variant, one of ``rigs.DISTORTION_MODELS`` ('pinhole', 'opencv4', 'opencv5',
        'opencv8', 'opencv12', 'opencv14')
    zero_tangent : fix p1 = p2 = 0 (with 'opencv4' this is Zhang's k1, k2 model)
    fix_aspect : keep fx / fy as in ``initial`` (1 without one)
    fix_principal_point : keep (cx, cy) at the initial value (image centre without ``initial``)
    initial : seed model (e.g. from a datasheet), used as OpenCV's intrinsic guess
    outlier_factor : a view whose RMS exceeds this many times the median view RMS is rejected
        (the worst one per round, then the calibration is repeated); None disables
    max_view_rms_px : views above this RMS are rejected as well; None disables
    min_views : fewest views to calibrate with
    coverage_cells : (nx, ny) cells of the coverage map
    """

    model: str = "opencv5"
    zero_tangent: bool = False
    fix_aspect: bool = False
    fix_principal_point: bool = False
    initial: PinholeCamera | None = None
    outlier_factor: float | None = 3.0
    max_view_rms_px: float | None = None
    min_views: int = 3
    coverage_cells: tuple[int, int] = (16, 12)

    def __post_init__(self):
        if self.model not in DISTORTION_MODELS:
            raise ValueError(f"unknown distortion model {self.model!r} (known: {', '.join(DISTORTION_MODELS)})")
        if self.min_views < 1:
            raise ValueError(f"min_views must be >= 1, got {self.min_views}")


def cv_dist(dist, n: int) -> np.ndarray:
    """OpenCV distortion vector (n,): ``dist`` padded with zeros, or cut, to ``n`` coefficients."""
    out = np.zeros(n)
    dist = np.asarray(dist, dtype=float).ravel()[:n]
    out[: dist.size] = dist
    return out


def cv_flags(options: CalibrationOptions) -> int:
    """OpenCV calibration flags for ``options``."""
    import cv2

    n = DISTORTION_MODELS[options.model]
    flags = {0: cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
             4: cv2.CALIB_FIX_K3, 5: 0, 8: cv2.CALIB_RATIONAL_MODEL,
             12: cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL,
             14: cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL | cv2.CALIB_TILTED_MODEL}[n]
    if options.zero_tangent:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    if options.fix_aspect:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    if options.fix_principal_point:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    if options.initial is not None:
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    return flags


@dataclass(frozen=True)
class ViewResult:
    """One view of a calibration.

    uv, residuals : (N, 2) pixels: detected corners and detected - projected
    camera_from_board : (4, 4) mm
    """

    name: str
    uv: np.ndarray
    residuals: np.ndarray
    camera_from_board: np.ndarray

    @property
    def rms_px(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.residuals**2, axis=1))))


@dataclass(frozen=True)
class CalibrationResult:
    """Result of :func:`calibrate_camera`.

    camera : the calibrated model
    rms_px : OpenCV's RMS reprojection error over all used corners, pixels
    views : the views used
    rejected : {view name: reason} for views left out (failed detections are not listed here)
    std : {parameter: standard deviation} of the estimated intrinsics (pixels / unitless)
    coverage : (ny, nx) int, corners per cell of the image
    """

    camera: PinholeCamera
    rms_px: float
    views: list[ViewResult]
    rejected: dict[str, str]
    std: dict[str, float]
    coverage: np.ndarray
    options: CalibrationOptions = field(repr=False)

    @property
    def coverage_fraction(self) -> float:
        """Fraction of coverage cells holding at least one corner."""
        return float(np.mean(self.coverage > 0))

    def summary(self) -> dict:
        """JSON-serialisable report."""
        return {
            "model": self.options.model,
            "rms_px": self.rms_px,
            "image_size": list(self.camera.image_size),
            "K": self.camera.K.tolist(),
            "dist": self.camera.dist.tolist(),
            "std": self.std,
            "views": [{"name": v.name, "points": len(v.uv), "rms_px": v.rms_px} for v in self.views],
            "rejected": self.rejected,
            "coverage_fraction": self.coverage_fraction,
        }


def _coverage(uvs: list[np.ndarray], image_size, cells) -> np.ndarray:
    w, h = image_size
    nx, ny = cells
    uv = np.concatenate(uvs) if uvs else np.zeros((0, 2))
    hist, _, _ = np.histogram2d(uv[:, 1], uv[:, 0], bins=(ny, nx), range=((-0.5, h - 0.5), (-0.5, w - 0.5)))
    return hist.astype(int)


def calibrate_camera(
    detections: dict[str, Detection],
    image_size: tuple[int, int],
    options: CalibrationOptions = CalibrationOptions(),
) -> CalibrationResult:
    """Calibrate one pinhole camera from board detections.

    Parameters
    ----------
    detections : {view name: Detection} (corners in pixels, board points in mm)
    image_size : (width, height), pixels
    options : see :class:`CalibrationOptions`

    Returns
    -------
    CalibrationResult

    Raises
    ------
    ValueError : fewer than ``options.min_views`` usable views
    """
    import cv2

    image_size = tuple(int(v) for v in image_size)
    rejected: dict[str, str] = {}
    views = {}
    for name, det in detections.items():
        if len(det) < 6:
            rejected[name] = f"only {len(det)} corners (need 6)"
        elif np.linalg.matrix_rank(det.object_points - det.object_points.mean(0), tol=1e-9) < 2:
            rejected[name] = "corners are collinear"
        else:
            views[name] = det
    if options.initial is not None and tuple(options.initial.image_size) != image_size:
        raise ValueError(f"initial model is {options.initial.image_size}, images are {image_size}")
    flags = cv_flags(options)
    n_dist = max(DISTORTION_MODELS[options.model], 5)
    while True:
        if len(views) < options.min_views:
            raise ValueError(
                f"too few views to calibrate: {len(views)} usable, need {options.min_views}"
                + (f" (rejected: {'; '.join(f'{k}: {v}' for k, v in rejected.items())})" if rejected else "")
            )
        names = list(views)
        obj = [views[n].object_points.astype(np.float32) for n in names]
        img = [views[n].uv.astype(np.float32).reshape(-1, 1, 2) for n in names]
        K0, d0 = None, None
        if options.initial is not None:
            K0 = options.initial.K.copy()
            d0 = cv_dist(options.initial.dist, n_dist)
        try:  # OpenCV (docs/ARCHITECTURE.md, Optimisers): the reference calibration, with its closed-form start
            rms, K, dist, rvecs, tvecs, std_i, _, _ = cv2.calibrateCameraExtended(
                obj, img, image_size, K0, d0, flags=flags,
                criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12),
            )
        except cv2.error as err:
            raise ValueError(f"OpenCV calibration failed on {len(names)} views: {err.err}") from None
        results = []
        for n, o, rv, tv in zip(names, obj, rvecs, tvecs):
            proj, _ = cv2.projectPoints(o.astype(float), rv, tv, K, dist)
            res = views[n].uv - proj.reshape(-1, 2)
            results.append(ViewResult(n, views[n].uv, res, transform_from_rotvec(np.ravel(rv), np.ravel(tv))))
        view_rms = np.array([v.rms_px for v in results])
        worst = int(np.argmax(view_rms))
        reason = None
        if options.max_view_rms_px is not None and view_rms[worst] > options.max_view_rms_px:
            reason = f"view RMS {view_rms[worst]:.3f} px > limit {options.max_view_rms_px:g} px"
        elif options.outlier_factor is not None and len(results) > 2:
            med = float(np.median(view_rms))
            if view_rms[worst] > options.outlier_factor * med:
                reason = f"view RMS {view_rms[worst]:.3f} px > {options.outlier_factor:g} x median {med:.3f} px"
        if reason is None or len(views) <= options.min_views:
            break
        rejected[names[worst]] = reason
        del views[names[worst]]
    n = DISTORTION_MODELS[options.model]
    coeffs = np.asarray(dist, float).ravel()
    camera = PinholeCamera(image_size, K, coeffs[:n] if n else [])
    std_i = np.asarray(std_i, float).ravel()
    std = {p: float(std_i[k]) for k, p in enumerate(PARAMETER_NAMES[: 4 + n]) if k < std_i.size}
    coverage = _coverage([v.uv for v in results], image_size, options.coverage_cells)
    return CalibrationResult(camera, float(rms), results, rejected, std, coverage, options)
