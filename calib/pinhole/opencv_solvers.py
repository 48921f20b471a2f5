"""The OpenCV-backed joint solvers of :func:`~calib.pinhole.calibrate_rig`: ``cv2.stereoCalibrate``
(two cameras) and OpenCV 5's ``cv2.calibrateMultiview``. Both take the intrinsics options through
``cv_flags`` (zero tangent, fixed aspect, fixed principal point). In OpenCV 5.1 calibrateMultiview
needs the same board points in every view (its partial-view mode returned nonsense in our tests)
and keeps the intrinsics it is given, so the bundle adjustment is the more accurate choice.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from rigs import DISTORTION_MODELS, PinholeCamera, invert, make_transform

from .calibrate import cv_dist, cv_flags
from .rig_result import RigCalibrationResult, sorted_frames

__all__ = ["stereo_calibrate", "calibrate_multiview"]


def calibrate_multiview(names, detections, single, poses, options):
    """The ``'multiview'`` method of :func:`~calib.pinhole.calibrate_rig`: OpenCV 5
    ``cv2.calibrateMultiview`` on the board points every view shares (arguments as
    :func:`~calib.pinhole.bundle.bundle_adjust`)."""
    import cv2

    frames = sorted_frames(set().union(*(set(poses[n]) for n in names)))
    used = [(n, f) for n in names for f in frames if f in poses[n]]
    common = None
    for n, f in used:
        ids = set(detections[n][f].ids.tolist())
        common = ids if common is None else common & ids
    common = np.array(sorted(common or ()), int)
    if len(common) < 6:
        raise ValueError(f"calibrateMultiview needs the same board points in every view; the views share only "
                         f"{len(common)} (use the bundle method for partial views)")
    P = None
    image_points = [[] for _ in names]
    mask = np.zeros((len(names), len(frames)), np.uint8)
    for fi, f in enumerate(frames):
        for ci, n in enumerate(names):
            if f in poses[n]:
                d = detections[n][f]
                index = {i: k for k, i in enumerate(d.ids.tolist())}
                rows = [index[i] for i in common]
                P = d.object_points[rows] if P is None else P
                image_points[ci].append(np.ascontiguousarray(d.uv[rows], np.float32))
                mask[ci, fi] = 1
            else:
                image_points[ci].append(np.full((len(common), 2), -1, np.float32))
    # OpenCV normalises the board by its squared size: metres keep its collinearity check sane
    obj = [np.ascontiguousarray(P / 1000.0, np.float32) for _ in frames]
    n_dist = max(DISTORTION_MODELS[options.intrinsics.model], 5)
    K0 = [single[n].camera.K.copy() for n in names]
    D0 = [cv_dist(single[n].camera.dist, n_dist).reshape(1, -1) for n in names]
    intr_flags = cv_flags(replace(options.intrinsics, initial=None))
    if not options.refine_intrinsics:
        intr_flags |= cv2.CALIB_FIX_INTRINSIC
    try:
        # OpenCV (docs/ARCHITECTURE.md, Optimisers): OpenCV 5's reference multi-camera solver
        out = cv2.calibrateMultiviewExtended(
            obj, image_points, [tuple(single[n].camera.image_size) for n in names], mask,
            np.full(len(names), cv2.CALIB_MODEL_PINHOLE, np.uint8), K0, D0, None, None,
            flagsForIntrinsics=np.full(len(names), intr_flags, np.int32), flags=cv2.CALIB_USE_INTRINSIC_GUESS)
    except cv2.error as err:
        raise ValueError(f"OpenCV multiview calibration failed: {err.err}") from None
    rms, Ks, dists, Rs, Ts = out[:5]
    errors = np.asarray(out[8], float)
    n = DISTORTION_MODELS[options.intrinsics.model]
    cams, rig_from_camera, cam_rms, frame_rms = {}, {}, {}, {}
    for ci, name in enumerate(names):
        cams[name] = PinholeCamera(single[name].camera.image_size, Ks[ci], np.ravel(dists[ci])[:n])
        R = np.asarray(Rs[ci], float)
        R = cv2.Rodrigues(R.reshape(3, 1))[0] if R.size == 3 else R.reshape(3, 3)
        rig_from_camera[name] = invert(make_transform(R, np.ravel(Ts[ci]) * 1000.0))
        seen = mask[ci] > 0
        cam_rms[name] = float(np.sqrt(np.mean(errors[ci, seen] ** 2)))
        frame_rms.update({(name, frames[fi]): float(errors[ci, fi]) for fi in np.flatnonzero(seen)})
    kept = all(np.array_equal(np.asarray(Ks[ci], float), K0[ci]) for ci in range(len(names)))
    note = "; intrinsics kept from the single-camera fits" if kept else ""
    return RigCalibrationResult(cams, rig_from_camera, float(rms), cam_rms, frame_rms, single,
                                f"cv2.calibrateMultiview ({len(common)} common board points{note})")


def stereo_calibrate(names, detections, single, camera_from_rig, options):
    """The ``'stereo'`` method of :func:`~calib.pinhole.calibrate_rig` (two cameras):
    ``cv2.stereoCalibrate`` on the corners both cameras saw in a frame."""
    import cv2

    a, b = names
    frames = sorted_frames(set(v.name for v in single[a].views) & set(v.name for v in single[b].views))
    obj, img1, img2 = [], [], []
    for f in frames:
        da, db = detections[a][f], detections[b][f]
        common, ia, ib = np.intersect1d(da.ids, db.ids, return_indices=True)
        if len(common) < 6:
            continue
        obj.append(da.object_points[ia].astype(np.float32))
        img1.append(da.uv[ia].astype(np.float32).reshape(-1, 1, 2))
        img2.append(db.uv[ib].astype(np.float32).reshape(-1, 1, 2))
    if not obj:
        raise ValueError(f"cameras {a!r} and {b!r} share no frame with 6 common board points")
    ca, cb = single[a].camera, single[b].camera
    n_dist = max(DISTORTION_MODELS[options.intrinsics.model], 5)
    flags = (cv_flags(replace(options.intrinsics, initial=None)) | cv2.CALIB_USE_INTRINSIC_GUESS
             if options.refine_intrinsics else cv2.CALIB_FIX_INTRINSIC)
    T0 = camera_from_rig[b] @ invert(camera_from_rig[a])
    try:  # OpenCV (docs/ARCHITECTURE.md, Optimisers): the reference two-camera solver users compare with
        out = cv2.stereoCalibrateExtended(
            obj, img1, img2, ca.K.copy(), cv_dist(ca.dist, n_dist), cb.K.copy(), cv_dist(cb.dist, n_dist), tuple(ca.image_size),
            T0[:3, :3].copy(), T0[:3, 3].reshape(3, 1).copy(), flags=flags | cv2.CALIB_USE_EXTRINSIC_GUESS,
            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12))
    except cv2.error as err:
        raise ValueError(f"OpenCV stereo calibration failed: {err.err}") from None
    rms, K1, d1, K2, d2, R, t = out[:7]
    per_view = np.asarray(out[-1], float).reshape(len(obj), 2)
    n = DISTORTION_MODELS[options.intrinsics.model]
    cams = {a: PinholeCamera(ca.image_size, K1, np.ravel(d1)[:n]), b: PinholeCamera(cb.image_size, K2, np.ravel(d2)[:n])}
    b_from_a = make_transform(R, np.ravel(t))
    used = [f for f in frames if len(np.intersect1d(detections[a][f].ids, detections[b][f].ids)) >= 6]
    frame_rms = {(a, f): float(e) for f, e in zip(used, per_view[:, 0])}
    frame_rms.update({(b, f): float(e) for f, e in zip(used, per_view[:, 1])})
    cam_rms = {a: float(np.sqrt(np.mean(per_view[:, 0] ** 2))), b: float(np.sqrt(np.mean(per_view[:, 1] ** 2)))}
    return RigCalibrationResult(cams, {a: np.eye(4), b: invert(b_from_a)}, float(rms), cam_rms, frame_rms, single,
                                "cv2.stereoCalibrate")
