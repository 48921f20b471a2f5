"""Rig bundle adjustment: camera poses, board poses and (optionally) intrinsics from board corners.

A sparse least-squares problem (scipy ``least_squares``, trust region, analytic Jacobian from
OpenCV's ``projectPoints`` derivatives chained through ``composeRT``). A board point enters a
frame's residuals in every camera that detected it, so partial (ChArUco) views need no common
subset. The unknowns sit in one vector whose layout is :class:`BundleParameters`; the residuals
and the Jacobian are the top-level :func:`residuals` and :func:`jacobian`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import DISTORTION_MODELS, PinholeCamera, invert, rotvec_to_matrix, transform_from_rotvec, transform_to_rotvec
from rigs.pinhole import distort_normalized

from .calibrate import cv_dist
from .rig_result import RigCalibrationResult, mean_transform, sorted_frames

__all__ = ["BundleParameters", "BoardObservations", "residuals", "jacobian", "sparsity", "bundle_adjust"]


@dataclass(frozen=True)
class BundleParameters:
    """Layout of the parameter vector ``x`` of the rig bundle adjustment::

        x = [ camera_from_rig of cameras 1 .. C-1   6 each: rotation vector, translation (mm)
              rig_from_board of frames 0 .. F-1     6 each: rotation vector, translation (mm)
              intrinsics of cameras 0 .. C-1        n_intrinsics each (only with refine_intrinsics) ]

    Camera 0 is the rig frame (no unknowns). A camera's intrinsics are, in this order: ``fy`` and,
    unless ``fix_aspect``, ``fx`` before it; ``cx, cy`` unless ``fix_principal_point``; the
    distortion coefficients of the model except ``p1, p2`` with ``zero_tangent``. What is not in
    ``x`` comes from ``seeds`` (the single-camera models): ``fx = fy * seed fx / seed fy`` with
    ``fix_aspect``, the seed's ``cx, cy`` with ``fix_principal_point``, ``p1 = p2 = 0``.
    """

    seeds: tuple[PinholeCamera, ...]
    n_frames: int
    model: str = "opencv5"
    refine_intrinsics: bool = True
    zero_tangent: bool = False
    fix_aspect: bool = False
    fix_principal_point: bool = False

    @property
    def n_cameras(self) -> int:
        return len(self.seeds)

    @property
    def n_model(self) -> int:
        """Distortion coefficients of the model."""
        return DISTORTION_MODELS[self.model]

    @property
    def dist_free(self) -> list[int]:
        """Indices of the distortion coefficients that are unknowns."""
        return [i for i in range(self.n_model) if not (self.zero_tangent and i in (2, 3))]

    @property
    def n_intrinsics(self) -> int:
        """Unknowns per camera's intrinsics (0 without ``refine_intrinsics``)."""
        if not self.refine_intrinsics:
            return 0
        return (1 if self.fix_aspect else 2) + (0 if self.fix_principal_point else 2) + len(self.dist_free)

    @property
    def frames_offset(self) -> int:
        return 6 * (self.n_cameras - 1)

    @property
    def intrinsics_offset(self) -> int:
        return self.frames_offset + 6 * self.n_frames

    @property
    def size(self) -> int:
        return self.intrinsics_offset + self.n_intrinsics * self.n_cameras

    def camera_pose(self, x, ci: int) -> np.ndarray:
        """(6,) rotation vector and translation of camera_from_rig (zeros for camera 0)."""
        return np.zeros(6) if ci == 0 else x[6 * (ci - 1): 6 * ci]

    def board_pose(self, x, fi: int) -> np.ndarray:
        """(6,) rotation vector and translation of rig_from_board of frame ``fi``."""
        return x[self.frames_offset + 6 * fi: self.frames_offset + 6 * fi + 6]

    def intrinsics(self, x, ci: int) -> tuple[np.ndarray, np.ndarray]:
        """K (3, 3) and dist (n_model,) of camera ``ci``."""
        seed = self.seeds[ci]
        if not self.n_intrinsics:
            return seed.K, seed.dist
        p = list(x[self.intrinsics_offset + self.n_intrinsics * ci: self.intrinsics_offset + self.n_intrinsics * (ci + 1)])
        fx = p.pop(0) if not self.fix_aspect else None
        fy = p.pop(0)
        if fx is None:
            fx = fy * seed.K[0, 0] / seed.K[1, 1]
        cx, cy = (seed.K[0, 2], seed.K[1, 2]) if self.fix_principal_point else (p.pop(0), p.pop(0))
        dist = np.zeros(self.n_model)
        dist[self.dist_free] = p
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), dist

    def pack(self, camera_from_rig, rig_from_board) -> np.ndarray:
        """``x`` from camera_from_rig (C transforms, the first ignored), rig_from_board (F) and the seeds."""
        x = []
        for T in list(camera_from_rig)[1:]:
            x += [*np.concatenate(transform_to_rotvec(T))]
        for T in rig_from_board:
            x += [*np.concatenate(transform_to_rotvec(T))]
        if self.n_intrinsics:
            for c in self.seeds:
                x += ([] if self.fix_aspect else [c.K[0, 0]]) + [c.K[1, 1]]
                x += [] if self.fix_principal_point else [c.K[0, 2], c.K[1, 2]]
                x += list(cv_dist(c.dist, self.n_model)[self.dist_free])
        return np.asarray(x, float)

    def intrinsics_jacobian(self, J: np.ndarray, ci: int) -> np.ndarray:
        """Columns of the free intrinsics from OpenCV's ``projectPoints`` Jacobian ``J``
        (columns r(3) t(3) fx fy cx cy dist(>= n_model))."""
        seed = self.seeds[ci]
        cols = []
        if self.fix_aspect:
            cols.append(J[:, 6:7] * (seed.K[0, 0] / seed.K[1, 1]) + J[:, 7:8])  # d/dfy with fx = a fy
        else:
            cols.append(J[:, 6:8])
        if not self.fix_principal_point:
            cols.append(J[:, 8:10])
        cols.append(J[:, 10:10 + self.n_model][:, self.dist_free])
        return np.hstack(cols)


@dataclass(frozen=True)
class BoardObservations:
    """Detected board corners of every (camera, frame): ``blocks`` [(camera index, frame index,
    object points (n, 3) mm, uv (n, 2) px)] and the same concatenated per corner."""

    blocks: list
    camera: np.ndarray
    frame: np.ndarray
    points: np.ndarray
    uv: np.ndarray

    @classmethod
    def from_blocks(cls, blocks) -> "BoardObservations":
        blocks = list(blocks)
        return cls(blocks, np.concatenate([np.full(len(b[3]), b[0]) for b in blocks]),
                   np.concatenate([np.full(len(b[3]), b[1]) for b in blocks]),
                   np.concatenate([b[2] for b in blocks]), np.concatenate([b[3] for b in blocks]))


def residuals(x, layout: BundleParameters, obs: BoardObservations) -> np.ndarray:
    """(2N,) projected - detected pixels of every corner, (x, y) interleaved."""
    cam_rt = np.vstack([layout.camera_pose(x, ci) for ci in range(layout.n_cameras)])
    board_rt = x[layout.frames_offset: layout.intrinsics_offset].reshape(-1, 6)
    Rc, Rb = rotvec_to_matrix(cam_rt[:, :3]), rotvec_to_matrix(board_rt[:, :3])
    p = np.einsum("nij,nj->ni", Rb[obs.frame], obs.points) + board_rt[obs.frame, 3:]
    p = np.einsum("nij,nj->ni", Rc[obs.camera], p) + cam_rt[obs.camera, 3:]
    xy = p[:, :2] / p[:, 2:3]
    out = np.empty_like(obs.uv)
    for ci in range(layout.n_cameras):
        sel = obs.camera == ci
        K, dist = layout.intrinsics(x, ci)
        xd = distort_normalized(xy[sel], dist) if dist.size else xy[sel]
        out[sel] = np.column_stack([K[0, 0] * xd[:, 0] + K[0, 2], K[1, 1] * xd[:, 1] + K[1, 2]])
    return (out - obs.uv).ravel()


def sparsity(layout: BundleParameters, obs: BoardObservations) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Rows, columns (sorted by row, then column) and shape of the Jacobian's non-zeros: a
    corner's two residuals depend on its frame's board pose, its camera's pose (not for
    camera 0) and its camera's intrinsics."""
    from scipy.sparse import coo_matrix

    n = len(obs.uv)
    cols = [layout.frames_offset + 6 * obs.frame[:, None] + np.arange(6)]
    if layout.n_cameras > 1:
        cols.append(np.where(obs.camera[:, None] > 0, 6 * (obs.camera[:, None] - 1) + np.arange(6), -1))
    if layout.n_intrinsics:
        cols.append(layout.intrinsics_offset + layout.n_intrinsics * obs.camera[:, None] + np.arange(layout.n_intrinsics))
    cols = np.concatenate(cols, axis=1)
    r_idx = np.repeat(np.arange(n), cols.shape[1])
    c_idx = cols.ravel()
    keep = c_idx >= 0
    r_idx, c_idx = r_idx[keep], c_idx[keep]
    shape = (2 * n, layout.size)
    S = coo_matrix((np.ones(2 * len(r_idx), int), (np.r_[2 * r_idx, 2 * r_idx + 1], np.r_[c_idx, c_idx])), shape=shape).tocsr().tocoo()
    order = np.lexsort((S.col, S.row))  # rows, then columns: the order the blocks are filled in
    return S.row[order], S.col[order], shape


def jacobian(x, layout: BundleParameters, obs: BoardObservations, pattern=None):
    """Analytic sparse Jacobian of :func:`residuals` (``pattern`` from :func:`sparsity`, computed
    when not given): OpenCV's projectPoints derivatives chained through composeRT."""
    import cv2
    from scipy.sparse import csr_matrix

    rows, cols, shape = pattern if pattern is not None else sparsity(layout, obs)
    n_cv = max(layout.n_model, 5)
    values = []
    for ci, fi, Pk, _ in obs.blocks:
        b, c = layout.board_pose(x, fi), layout.camera_pose(x, ci)
        r3, t3, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = cv2.composeRT(b[:3], b[3:], c[:3], c[3:])
        K, dist = layout.intrinsics(x, ci)
        _, J = cv2.projectPoints(Pk, r3, t3, K, cv_dist(dist, n_cv))  # columns: r(3) t(3) f(2) c(2) dist(n_cv)
        Jr, Jt = J[:, 0:3], J[:, 3:6]
        blocks = [Jr @ np.hstack([dr3dr1, dr3dt1]) + Jt @ np.hstack([dt3dr1, dt3dt1])]  # board pose
        if ci > 0:
            blocks.insert(0, Jr @ np.hstack([dr3dr2, dr3dt2]) + Jt @ np.hstack([dt3dr2, dt3dt2]))  # camera pose
        if layout.n_intrinsics:
            blocks.append(layout.intrinsics_jacobian(J, ci))
        values.append(np.hstack(blocks))
    return csr_matrix((np.concatenate([v.ravel() for v in values]), (rows, cols)), shape=shape)


def bundle_adjust(names, detections, single, camera_from_rig, poses, options):
    """Joint refinement of a rig (the ``'bundle'`` method of :func:`~calib.pinhole.calibrate_rig`).

    names : camera names (the first is the rig frame); detections : {camera: {frame: Detection}};
    single : {camera: CalibrationResult} (seeds and fixed values); camera_from_rig : {camera:
    (4, 4)} seeds; poses : {camera: {frame: camera_from_board}} of the single-camera fits;
    options : :class:`~calib.pinhole.RigOptions`. Returns a ``RigCalibrationResult``.
    """
    from scipy.optimize import least_squares

    intr = options.intrinsics
    frames = sorted_frames(set().union(*(set(poses[n]) for n in names)))
    layout = BundleParameters(tuple(single[n].camera for n in names), len(frames), intr.model, options.refine_intrinsics,
                              intr.zero_tangent, intr.fix_aspect, intr.fix_principal_point)
    # board pose per frame: mean over the cameras that saw it
    rig_from_board = [mean_transform([invert(camera_from_rig[n]) @ poses[n][f] for n in names if f in poses[n]]) for f in frames]
    obs = BoardObservations.from_blocks((ci, fi, detections[n][f].object_points, detections[n][f].uv)
                                        for ci, n in enumerate(names) for fi, f in enumerate(frames) if f in poses[n])
    x0 = layout.pack([camera_from_rig[n] for n in names], rig_from_board)
    pattern = sparsity(layout, obs)
    # scipy TRF (docs/ARCHITECTURE.md, Optimisers): the bundle is large and sparse; TRF + LSMR uses the
    # sparse analytic Jacobian that a dense LM (optimistix) would factor as a dense matrix
    sol = least_squares(residuals, x0, jac=lambda x, *args: jacobian(x, *args, pattern), args=(layout, obs), method="trf",
                        x_scale="jac", xtol=1e-10, ftol=1e-10, max_nfev=100, tr_options={"atol": 1e-12, "btol": 1e-12})
    sq = np.sum(residuals(sol.x, layout, obs).reshape(-1, 2) ** 2, axis=1)
    cams, rig_from_camera, cam_rms, frame_rms = {}, {}, {}, {}
    for ci, fi, _, _ in obs.blocks:
        sel = (obs.camera == ci) & (obs.frame == fi)
        frame_rms[(names[ci], frames[fi])] = float(np.sqrt(sq[sel].mean()))
    for ci, n in enumerate(names):
        K, dist = layout.intrinsics(sol.x, ci)
        cams[n] = PinholeCamera(single[n].camera.image_size, K, dist)
        pose = layout.camera_pose(sol.x, ci)
        rig_from_camera[n] = np.eye(4) if ci == 0 else invert(transform_from_rotvec(pose[:3], pose[3:]))
        cam_rms[n] = float(np.sqrt(sq[obs.camera == ci].mean()))
    return RigCalibrationResult(cams, rig_from_camera, float(np.sqrt(sq.mean())), cam_rms, frame_rms, single,
                                "bundle adjustment (scipy least_squares)")
