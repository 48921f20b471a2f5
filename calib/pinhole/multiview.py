"""Stereo and multi-camera calibration from a board seen by several cameras at once.

Each camera is first calibrated on its own (:func:`calibrate_camera`); the per-view board poses
chain the cameras together (camera 0 defines the rig frame); then everything is refined jointly:
``cv2.stereoCalibrate`` for two cameras, a sparse bundle adjustment (scipy) over camera poses,
board poses and, optionally, intrinsics for three or more. In the bundle a board point enters a
frame's residuals in every camera that detected it, so partial (ChArUco) views need no common
subset. OpenCV 5's ``cv2.calibrateMultiview`` is available as well; in OpenCV 5.1 it needs the
same board points in every view (its partial-view mode returned nonsense in our tests) and keeps
the intrinsics it is given, so the bundle is the more accurate choice.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace

import numpy as np

from rigs import (DISTORTION_MODELS, PinholeCamera, Rig, RigCamera, invert, make_transform, rotvec_to_matrix,
                  transform_from_rotvec, transform_to_rotvec)
from rigs.pinhole import distort_normalized

from .boards import Detection
from .calibrate import CalibrationOptions, CalibrationResult, ViewResult, _coverage, calibrate_camera, cv_dist, cv_flags

__all__ = ["RigOptions", "RigCalibrationResult", "RIG_METHODS", "calibrate_rig", "frame_key"]


def frame_key(name: str) -> str:
    """Key matching images of one moment across cameras: the last number in the file name
    (``left07`` and ``right07`` -> ``'7'``), or the name itself when it has no number."""
    numbers = re.findall(r"\d+", name)
    return str(int(numbers[-1])) if numbers else name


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


@dataclass(frozen=True)
class RigCalibrationResult:
    """Result of :func:`calibrate_rig`.

    cameras : {name: PinholeCamera}
    rig_from_camera : {name: (4, 4) mm}; the first camera is the rig frame
    rms_px : RMS reprojection error of the joint solve over all cameras, pixels
    camera_rms_px : {name: RMS of that camera in the joint solve}
    frame_rms_px : {(camera, frame): RMS}
    single : {name: CalibrationResult} of the single-camera calibrations
    """

    cameras: dict[str, PinholeCamera]
    rig_from_camera: dict[str, np.ndarray]
    rms_px: float
    camera_rms_px: dict[str, float]
    frame_rms_px: dict[tuple[str, str], float]
    single: dict[str, CalibrationResult] = field(repr=False)
    method: str = ""

    def camera_from_camera(self, a: str, b: str) -> np.ndarray:
        """``a_from_b`` (4, 4) mm between two cameras."""
        return invert(self.rig_from_camera[a]) @ self.rig_from_camera[b]

    def to_rig(self, description: str = "") -> Rig:
        """A :class:`rigs.Rig` (models in memory; ``rigs.save_rig`` writes them beside the TOML)."""
        return Rig({n: RigCamera(n, self.cameras[n], self.rig_from_camera[n]) for n in self.cameras}, description)

    def summary(self) -> dict:
        names = list(self.cameras)
        out = {"method": self.method, "rms_px": self.rms_px, "cameras": {}}
        for n in names:
            T = self.rig_from_camera[n]
            out["cameras"][n] = {"K": self.cameras[n].K.tolist(), "dist": self.cameras[n].dist.tolist(),
                                 "rms_px": self.camera_rms_px[n], "rig_from_camera": T.tolist(),
                                 "single_rms_px": self.single[n].rms_px, "rejected": self.single[n].rejected}
        out["baselines_mm"] = {f"{a}-{b}": float(np.linalg.norm(self.rig_from_camera[b][:3, 3] - self.rig_from_camera[a][:3, 3]))
                               for i, a in enumerate(names) for b in names[i + 1:]}
        return out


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
        ok, rvec, tvec = cv2.solvePnP(P, uv, camera.K, d)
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


def _mean_transform(Ts: list[np.ndarray]) -> np.ndarray:
    """Chordal mean rotation (SVD) and median translation of several (4, 4) transforms."""
    U, _, Vt = np.linalg.svd(sum(T[:3, :3] for T in Ts))
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = np.median(np.stack([T[:3, 3] for T in Ts]), axis=0)
    return out


def _initial_poses(names, poses):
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
        rel = _mean_transform([poses[n][f] @ invert(poses[m][f]) for f in shared])  # n_from_m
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
    camera_from_rig = _initial_poses(names, poses)
    method = options.method if options.method != "auto" else ("stereo" if len(names) == 2 else "bundle")
    if method == "stereo":
        if len(names) != 2:
            raise ValueError(f"the stereo method needs exactly 2 cameras, got {len(names)}")
        return _stereo(names, detections, single, camera_from_rig, options)
    if method == "multiview":
        return _multiview(names, detections, single, poses, options)
    return _bundle(names, detections, single, camera_from_rig, poses, options)


def _multiview(names, detections, single, poses, options):
    import cv2

    frames = sorted(set().union(*(set(poses[n]) for n in names)), key=_sort_key)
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


def _stereo(names, detections, single, camera_from_rig, options):
    import cv2

    a, b = names
    frames = sorted(set(v.name for v in single[a].views) & set(v.name for v in single[b].views), key=_sort_key)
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
    try:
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


def _sort_key(key: str):
    return (0, int(key), "") if key.isdigit() else (1, 0, key)


def _bundle(names, detections, single, camera_from_rig, poses, options):
    from scipy.optimize import least_squares
    from scipy.sparse import coo_matrix, csr_matrix

    n_model = DISTORTION_MODELS[options.intrinsics.model]
    zero_t = options.intrinsics.zero_tangent
    dist_free = [i for i in range(n_model) if not (zero_t and i in (2, 3))]
    n_intr = (4 + len(dist_free)) if options.refine_intrinsics else 0
    frames = sorted(set().union(*(set(poses[n]) for n in names)), key=_sort_key)
    # board pose per frame: mean over the cameras that saw it
    rig_from_board = {}
    for f in frames:
        ests = [invert(camera_from_rig[n]) @ poses[n][f] for n in names if f in poses[n]]
        rig_from_board[f] = _mean_transform(ests)
    obs = []  # (camera index, frame index, object points, uv)
    for ci, n in enumerate(names):
        for fi, f in enumerate(frames):
            if f in poses[n]:
                d = detections[n][f]
                obs.append((ci, fi, d.object_points, d.uv))
    cam_of = np.concatenate([np.full(len(o[3]), o[0]) for o in obs])
    frame_of = np.concatenate([np.full(len(o[3]), o[1]) for o in obs])
    P = np.concatenate([o[2] for o in obs])
    uv = np.concatenate([o[3] for o in obs])
    nc, nf = len(names), len(frames)
    off_frame = 6 * (nc - 1)
    off_intr = off_frame + 6 * nf
    x0 = []
    for n in names[1:]:
        r, t = transform_to_rotvec(camera_from_rig[n])
        x0 += [*r, *t]
    for f in frames:
        r, t = transform_to_rotvec(rig_from_board[f])
        x0 += [*r, *t]
    if n_intr:
        for n in names:
            c = single[n].camera
            x0 += [c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2], *c.dist[dist_free]]
    x0 = np.asarray(x0, float)

    def unpack_camera(x, ci):
        if n_intr:
            p = x[off_intr + n_intr * ci: off_intr + n_intr * (ci + 1)]
            K = np.array([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1.0]])
            dist = np.zeros(n_model)
            dist[dist_free] = p[4:]
            return K, dist
        c = single[names[ci]].camera
        return c.K, c.dist

    def residuals(x):
        cam_rt = np.vstack([np.zeros((1, 6)), x[:off_frame].reshape(-1, 6)])
        board_rt = x[off_frame:off_intr].reshape(-1, 6)
        Rc, Rb = rotvec_to_matrix(cam_rt[:, :3]), rotvec_to_matrix(board_rt[:, :3])
        p = np.einsum("nij,nj->ni", Rb[frame_of], P) + board_rt[frame_of, 3:]
        p = np.einsum("nij,nj->ni", Rc[cam_of], p) + cam_rt[cam_of, 3:]
        xy = p[:, :2] / p[:, 2:3]
        out = np.empty_like(uv)
        for ci in range(nc):
            sel = cam_of == ci
            K, dist = unpack_camera(x, ci)
            xd = distort_normalized(xy[sel], dist) if dist.size else xy[sel]
            out[sel] = np.column_stack([K[0, 0] * xd[:, 0] + K[0, 2], K[1, 1] * xd[:, 1] + K[1, 2]])
        return (out - uv).ravel()

    # sparsity: a corner's two residuals depend on its frame's board pose, its camera's pose
    # (not for camera 0) and its camera's intrinsics
    point = np.arange(len(uv))
    cols = [off_frame + 6 * frame_of[:, None] + np.arange(6)]
    if nc > 1:
        cols.append(np.where(cam_of[:, None] > 0, 6 * (cam_of[:, None] - 1) + np.arange(6), -1))
    if n_intr:
        cols.append(off_intr + n_intr * cam_of[:, None] + np.arange(n_intr))
    cols = np.concatenate(cols, axis=1)
    r_idx = np.repeat(point, cols.shape[1])
    c_idx = cols.ravel()
    keep = c_idx >= 0
    r_idx, c_idx = r_idx[keep], c_idx[keep]
    S = coo_matrix((np.ones(2 * len(r_idx), int), (np.r_[2 * r_idx, 2 * r_idx + 1], np.r_[c_idx, c_idx])),
                   shape=(2 * len(uv), len(x0))).tocsr()
    n_cv = max(n_model, 5)
    S = S.tocoo()
    order = np.lexsort((S.col, S.row))  # rows, then columns: the order the blocks are filled in
    rows, cols = S.row[order], S.col[order]

    def jacobian(x):
        """Analytic Jacobian: OpenCV's projectPoints derivatives chained through composeRT."""
        import cv2

        values = []
        for k, (ci, fi, Pk, _) in enumerate(obs):
            rb, tb = x[off_frame + 6 * fi: off_frame + 6 * fi + 3], x[off_frame + 6 * fi + 3: off_frame + 6 * fi + 6]
            rc, tc = (np.zeros(3), np.zeros(3)) if ci == 0 else (x[6 * (ci - 1): 6 * ci - 3], x[6 * ci - 3: 6 * ci])
            r3, t3, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = cv2.composeRT(rb, tb, rc, tc)
            K, dist = unpack_camera(x, ci)
            _, J = cv2.projectPoints(Pk, r3, t3, K, cv_dist(dist, n_cv))  # columns: r(3) t(3) f(2) c(2) dist(n_cv)
            Jr, Jt = J[:, 0:3], J[:, 3:6]
            blocks = [Jr @ np.hstack([dr3dr1, dr3dt1]) + Jt @ np.hstack([dt3dr1, dt3dt1])]  # board pose
            if ci > 0:
                blocks.insert(0, Jr @ np.hstack([dr3dr2, dr3dt2]) + Jt @ np.hstack([dt3dr2, dt3dt2]))  # camera pose
            if n_intr:
                blocks.append(np.hstack([J[:, 6:10], J[:, 10:10 + n_model][:, dist_free]]))
            values.append(np.hstack(blocks))
        return csr_matrix((np.concatenate([v.ravel() for v in values]), (rows, cols)), shape=S.shape)

    sol = least_squares(residuals, x0, jac=jacobian, method="trf", x_scale="jac", xtol=1e-10, ftol=1e-10, max_nfev=100,
                        tr_options={"atol": 1e-12, "btol": 1e-12})
    sq = np.sum(residuals(sol.x).reshape(-1, 2) ** 2, axis=1)
    cams, rig_from_camera, cam_rms, frame_rms = {}, {}, {}, {}
    for ci, fi, _, _ in obs:
        sel = (cam_of == ci) & (frame_of == fi)
        frame_rms[(names[ci], frames[fi])] = float(np.sqrt(sq[sel].mean()))
    for ci, n in enumerate(names):
        K, dist = unpack_camera(sol.x, ci)
        cams[n] = PinholeCamera(single[n].camera.image_size, K, dist)
        T_c = np.eye(4) if ci == 0 else transform_from_rotvec(sol.x[6 * (ci - 1): 6 * ci - 3], sol.x[6 * ci - 3: 6 * ci])
        rig_from_camera[n] = invert(T_c)
        cam_rms[n] = float(np.sqrt(sq[cam_of == ci].mean()))
    return RigCalibrationResult(cams, rig_from_camera, float(np.sqrt(sq.mean())), cam_rms, frame_rms, single,
                                "bundle adjustment (scipy least_squares)")
