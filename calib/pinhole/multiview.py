"""Stereo and multi-camera calibration from a board seen by several cameras at once: options,
seeding and the choice of joint solver (the result, :class:`RigCalibrationResult`, and the frame
helpers the solvers share are in :mod:`calib.pinhole.rig_result`).

Each camera is first calibrated on its own (:func:`calibrate_camera`, or PnP with known
intrinsics); the per-view board poses chain the cameras together (camera 0 defines the rig
frame, :func:`initial_poses`); then everything is refined jointly by one of the solvers:
``'stereo'`` and ``'multiview'`` (OpenCV, :mod:`calib.pinhole.opencv_solvers`) or ``'bundle'``
(scipy, :mod:`calib.pinhole.bundle`; partial views need no common subset). All of them honour
the intrinsics options ``zero_tangent``, ``fix_aspect`` and ``fix_principal_point``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from rigs import PinholeCamera, invert, transform_from_rotvec

from .boards import Detection
from .bundle import bundle_adjust
from .calibrate import CalibrationOptions, CalibrationResult, ViewResult, _coverage, calibrate_camera, cv_dist
from .opencv_solvers import calibrate_multiview, stereo_calibrate
from .rig_result import RigCalibrationResult, mean_transform

__all__ = ["RigOptions", "RIG_METHODS", "calibrate_rig"]


@dataclass(frozen=True, kw_only=True)
class RigOptions:
    """Options of :func:`calibrate_rig`.

    intrinsics : per-camera calibration options (distortion model, view rejection, ...)
    refine_intrinsics : refine the intrinsics in the joint solve (else keep the single-camera ones)
    min_shared_frames : frames a camera must share with the cameras placed before it
    method : joint solver: 'auto' (stereo for two cameras, bundle for more), 'stereo'
        (``cv2.stereoCalibrate``, two cameras), 'bundle' (scipy, any views) or 'multiview'
        (OpenCV 5 ``cv2.calibrateMultiview``; it needs the same board points in every view,
        so partial ChArUco views are cut to the points all of them share)
    """

    intrinsics: CalibrationOptions = CalibrationOptions()
    refine_intrinsics: bool = True
    min_shared_frames: int = 1
    method: str = "auto"

    def __post_init__(self):
        if self.method not in RIG_METHODS:
            raise ValueError(f"unknown rig calibration method {self.method!r} (known: {', '.join(RIG_METHODS)})")


#: Joint solvers of :func:`calibrate_rig`.
RIG_METHODS = ("auto", "stereo", "bundle", "multiview")


def _pnp_views(camera: PinholeCamera, detections: dict[str, Detection], image_size, options: CalibrationOptions) -> CalibrationResult:
    """Board poses of a camera with known intrinsics (``cv2.solvePnP``), as a CalibrationResult."""
    import cv2

    if tuple(camera.image_size) != tuple(image_size):
        raise ValueError(f"known model is {camera.image_size[0]}x{camera.image_size[1]}, images are {image_size[0]}x{image_size[1]}")
    d = cv_dist(camera.dist, max(5, camera.dist.size))
    views, rejected = [], {}
    for name, det in detections.items():
        if len(det) < 6:
            rejected[name] = f"only {len(det)} corners (need 6)"
            continue
        P, uv = np.ascontiguousarray(det.object_points, float), np.ascontiguousarray(det.uv, float)
        ok, rvec, tvec = cv2.solvePnP(P, uv, camera.K, d)  # OpenCV PnP (docs/ARCHITECTURE.md, Optimisers)
        if not ok:
            rejected[name] = "no board pose (solvePnP failed)"
            continue
        proj, _ = cv2.projectPoints(P, rvec, tvec, camera.K, d)
        views.append(ViewResult(name, det.uv, det.uv - proj.reshape(-1, 2), transform_from_rotvec(rvec.ravel(), tvec.ravel())))
    if not views:
        raise ValueError(f"no usable views (rejected: {'; '.join(f'{k}: {v}' for k, v in rejected.items())})")
    res = np.concatenate([v.residuals for v in views])
    rms = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
    coverage = _coverage([v.uv for v in views], camera.image_size, options.coverage_cells)
    return CalibrationResult(camera, rms, views, rejected, {}, coverage, options)


def initial_poses(names, poses):
    """camera_from_rig for every camera by chaining shared frames (breadth first from camera 0)."""
    camera_from_rig = {names[0]: np.eye(4)}
    pending = list(names[1:])
    while pending:
        best = None
        for n in pending:
            for m in camera_from_rig:
                shared = sorted(set(poses[n]) & set(poses[m]))
                if shared and (best is None or len(shared) > len(best[2])):
                    best = (n, m, shared)
        if best is None:
            raise ValueError(f"cameras {', '.join(pending)} share no board view with {', '.join(camera_from_rig)}")
        n, m, shared = best
        rel = mean_transform([poses[n][f] @ invert(poses[m][f]) for f in shared])  # n_from_m
        camera_from_rig[n] = rel @ camera_from_rig[m]
        pending.remove(n)
    return camera_from_rig


def calibrate_rig(
    detections: dict[str, dict[str, Detection]],
    image_sizes: dict[str, tuple[int, int]],
    options: RigOptions = RigOptions(),
    *,
    known: dict[str, PinholeCamera] | None = None,
) -> RigCalibrationResult:
    """Calibrate intrinsics and relative poses of several cameras from simultaneous board views.

    Parameters
    ----------
    detections : {camera name: {frame key: Detection}}; equal keys are the same moment
        (the board did not move between the cameras' exposures)
    image_sizes : {camera name: (width, height)}
    options : see :class:`RigOptions`
    known : {camera name: model} for every camera whose intrinsics are already calibrated: the
        board poses come from PnP and only the extrinsics are solved (all cameras or none)

    Returns
    -------
    RigCalibrationResult (first camera = rig frame)
    """
    names = list(detections)
    if len(names) < 2:
        raise ValueError(f"a rig needs at least 2 cameras, got {len(names)}")
    if known:
        missing = [n for n in names if n not in known]
        if missing:
            raise ValueError(f"known intrinsics must cover every camera or none (missing: {', '.join(missing)})")
        options = replace(options, refine_intrinsics=False)
    single = {}
    for n in names:
        try:
            if known:
                single[n] = _pnp_views(known[n], detections[n], image_sizes[n], options.intrinsics)
            else:
                single[n] = calibrate_camera(detections[n], image_sizes[n], options.intrinsics)
        except ValueError as err:
            raise ValueError(f"camera {n!r}: {err}") from None
    poses = {n: {v.name: v.camera_from_board for v in single[n].views} for n in names}
    for n in names[1:]:
        shared = set(poses[n]) & set().union(*(set(poses[m]) for m in names if m != n))
        if len(shared) < options.min_shared_frames:
            raise ValueError(f"camera {n!r} shares {len(shared)} usable frames with the other cameras "
                             f"(need {options.min_shared_frames}); check that frame names match across cameras")
    camera_from_rig = initial_poses(names, poses)
    method = options.method if options.method != "auto" else ("stereo" if len(names) == 2 else "bundle")
    if method == "stereo":
        if len(names) != 2:
            raise ValueError(f"the stereo method needs exactly 2 cameras, got {len(names)}")
        return stereo_calibrate(names, detections, single, camera_from_rig, options)
    if method == "multiview":
        return calibrate_multiview(names, detections, single, poses, options)
    return bundle_adjust(names, detections, single, camera_from_rig, poses, options)
