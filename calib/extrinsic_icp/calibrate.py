"""``calibrate_extrinsics``: every camera of a rig in the robot base frame from a robot-held target.

Steps (per camera, then jointly):

1. **Known points**: corner ``X`` (target frame) of the view at robot pose ``i`` is at
   ``base_from_ee[i] @ ee_from_target @ X`` in the base frame; its ray ``(o, d)`` comes from the
   camera's model (camera frame; central or not - the origins are used as they are).
2. **Seed**: PnP over all views' corners together (``rigs.pnp.pose_from_rays``: the corners of all
   robot poses form one non-planar point set in the base frame) gives ``camera_from_base``.
3. **Point-to-line ICP** (``rigs.ray_alignment.point_to_line_icp``, the paper's method) from the
   seed, weighted by ``1 / scale^2``, until a step moves no corner by ``icp_tolerance_mm`` or
   ``icp_iterations``.
4. **Joint robust refinement** (``refine.refine_rig_extrinsics``) of all cameras (and with
   ``estimate_mount`` the mount ``ee_from_target``) on all point-to-ray distances. A corner's
   scale is its detector sigma converted to mm at its distance (angle per pixel of the model x
   distance along the ray), inflated per camera by the ICP residuals' robust spread when those
   are larger (robot pose errors add to the pixel noise).
5. **Outliers**: corners beyond ``reject_sigma`` scales are rejected and views whose RMS is more
   than ``outlier_view_factor`` x the camera's median view RMS (and above 3 scales) are flagged
   and left out; the refinement then runs once more without them.

Table 1 of the paper is ``rmse_mm`` / ``max_mm`` per camera: point-to-ray distances of the
corners kept, at the final poses.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from rigs import Rig, RigCamera, Target, invert
from rigs.pnp import pose_from_rays
from rigs.robot_poses import RobotPoses
from rigs.transforms import transform_points

from rigs.ray_alignment import point_to_line_icp, point_to_ray_distances
from rigs.transforms import rotvec_to_matrix

from .crossval import HeldOut, leave_one_out, summarise
from .observations import check_observations
from .refine import EXACT, RayRows, RobotModel, leave_out_refits, refine_rig_extrinsics
from .robot_checks import Consistency, consistency, expected_variance_mm2
from .robot_world import mount_seed

__all__ = ["ExtrinsicOptions", "ViewResidual", "CameraExtrinsics", "ExtrinsicResult", "KinematicCorrection",
           "calibrate_extrinsics", "corrected_poses", "icp_fit"]

RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))  # median of |r| for a 2D standard normal r


@dataclass(frozen=True)
class ExtrinsicOptions:
    """Options of :func:`calibrate_extrinsics`.

    estimate_mount : also estimate ``ee_from_target`` (robot-world hand-eye), jointly with all cameras
    loss : robust loss of the refinement: "huber", "cauchy" or "linear"
    loss_scale : k of the loss in corner scales
    icp_iterations, icp_tolerance_mm : ICP stops after this many iterations or when a step moves no
        corner by this much (mm)
    refine : run the joint refinement (False: the ICP result is final)
    reject_sigma : corners farther than this many scales from their ray are rejected
    outlier_view_factor : views with RMS above this many times the camera's median view RMS are outliers
    min_views, min_corners : a camera needs this many views and corners (in total)
    default_sigma_px : corner sigma where the detector gives none
    robot_sigma_mm, robot_sigma_deg : the robot's accuracy (per axis: flange position in the base
        frame, orientation about the flange): in the consistency test and the correction's prior
    correct_robot_poses : estimate a 6-DoF correction of every robot pose jointly (``refine``)
    correct_joint_offsets : instead, estimate a zero offset of every joint, the poses computed from
        ``kinematics`` and the poses' joint angles (``RobotPoses.joints_rad``), prior ``joint_sigma_deg``
    kinematics : the robot's kinematic model (``rigs.kinematics.Kinematics``) for ``correct_joint_offsets``
    joint_sigma_deg : the joint offsets' prior, deg (one value, or one per joint)
    poses_inverted : the robot poses are ``ee_from_base`` (the eye-in-hand dual problem, ``hand_eye.py``)
    bad_pose_sigma : corrections beyond this many sigma of the prior flag a bad pose
    consistency_p, consistency_allowance : the chi-square test of :mod:`.robot_checks`
    cross_validate : leave-one-pose-out prediction of every pose's corners (``cross_validation``)
    """

    estimate_mount: bool = False
    loss: str = "huber"
    loss_scale: float = 3.0
    icp_iterations: int = 30
    icp_tolerance_mm: float = 1e-9
    refine: bool = True
    reject_sigma: float = 6.0
    outlier_view_factor: float = 5.0
    min_views: int = 3
    min_corners: int = 12
    default_sigma_px: float = 0.1
    robot_sigma_mm: float = 0.5
    robot_sigma_deg: float = 0.1
    correct_robot_poses: bool = False
    correct_joint_offsets: bool = False
    kinematics: object = None
    joint_sigma_deg: float | tuple = 0.1
    poses_inverted: bool = False
    bad_pose_sigma: float = 3.0
    consistency_p: float = 1e-6
    consistency_allowance: float = 2.0
    cross_validate: bool = True


@dataclass(frozen=True)
class ViewResidual:
    """One view (robot pose) of one camera: corners kept, RMS and max point-to-ray distance, mm
    (over the view's corners at the final poses, outliers included)."""

    index: int
    n_corners: int
    rms_mm: float
    max_mm: float


@dataclass(frozen=True)
class CameraExtrinsics:
    """The result for one camera.

    base_from_camera : (4, 4) mm, the camera in the robot base frame
    seed_base_from_camera : (4, 4) mm, the PnP seed
    icp_base_from_camera : (4, 4) mm, after ICP
    icp_iterations, icp_converged : ICP from the seed
    icp_rmse_mm : point-to-ray RMSE after ICP
    rmse_mm, max_mm : point-to-ray RMSE and maximum over the corners kept, final (Table 1)
    n_views, n_corners : views and corners used in the final fit
    per_view : {pose index: ViewResidual}
    outliers : {pose index: reason} views left out
    corners_downweighted : corners beyond the robust loss's quadratic zone at the end
    corners_rejected : {reason: count} corners not used ("detector: ...", "no ray", "residual", "outlier view")
    noise_scale : factor applied to the corners' pixel-derived scales (>= 1)
    consistency : the chi-square test of the fit without kinematic correction against the corner
        noise and the robot's accuracy (:class:`.robot_checks.Consistency`)
    rmse_px : reprojection RMSE of the corners kept, pixels
    cross_validation : leave-one-pose-out figures (``crossval.summarise`` plus the in-sample and
        noise-predicted RMSE, mm and px), or None
    """

    name: str
    base_from_camera: np.ndarray
    seed_base_from_camera: np.ndarray
    icp_base_from_camera: np.ndarray
    icp_iterations: int
    icp_converged: bool
    icp_rmse_mm: float
    rmse_mm: float
    max_mm: float
    n_views: int
    n_corners: int
    per_view: dict[int, ViewResidual]
    outliers: dict[int, str]
    corners_downweighted: int
    corners_rejected: dict[str, int]
    noise_scale: float
    consistency: Consistency | None = None
    rmse_px: float = float("nan")
    cross_validation: dict | None = None

    def summary(self) -> dict:
        """JSON-ready numbers of this camera."""
        return {"base_from_camera": self.base_from_camera.tolist(), "rmse_mm": self.rmse_mm, "max_mm": self.max_mm,
                "icp_iterations": self.icp_iterations, "icp_converged": self.icp_converged, "icp_rmse_mm": self.icp_rmse_mm,
                "views": self.n_views, "corners": self.n_corners, "noise_scale": self.noise_scale,
                "outlier_views": {str(k): v for k, v in self.outliers.items()},
                "corners_downweighted": self.corners_downweighted, "corners_rejected": dict(self.corners_rejected),
                "rmse_px": self.rmse_px,
                "consistency": self.consistency.summary() if self.consistency else None,
                "per_view": {str(k): {"corners": v.n_corners, "rms_mm": v.rms_mm, "max_mm": v.max_mm}
                             for k, v in self.per_view.items()}}


@dataclass(frozen=True)
class ExtrinsicResult:
    """All cameras in the robot base frame.

    cameras : {name: CameraExtrinsics}, in the rig's order
    ee_from_target : (4, 4) mm, the mount used (estimated when ``mount_estimated``)
    mount_estimated : whether ``ee_from_target`` was estimated
    refine_steps, refine_converged : of the last joint refinement
    kinematic : the per-pose robot correction, or None
    cv_folds : leave-one-pose-out folds run (0: no cross-validation)
    """

    cameras: dict[str, CameraExtrinsics]
    ee_from_target: np.ndarray
    mount_estimated: bool
    refine_steps: int = 0
    refine_converged: bool = True
    options: ExtrinsicOptions = field(default_factory=ExtrinsicOptions)
    kinematic: KinematicCorrection | None = None
    cv_folds: int = 0

    @property
    def consistent(self) -> bool:
        """Every camera passes the consistency test."""
        return all(c.consistency is None or c.consistency.consistent for c in self.cameras.values())

    def rig(self, rig: Rig) -> Rig:
        """``rig`` with every calibrated camera's ``rig_from_camera`` set to its pose in the base frame."""
        return rig.with_cameras(**{n: RigCamera(n, rig[n].model, c.base_from_camera, rig[n].model_path, rig[n].description)
                                   for n, c in self.cameras.items()})

    def summary(self) -> dict:
        cv = {n: c.cross_validation for n, c in self.cameras.items() if c.cross_validation}
        return {"ee_from_target": self.ee_from_target.tolist(), "mount_estimated": self.mount_estimated,
                "refine_steps": self.refine_steps, "refine_converged": self.refine_converged,
                "cameras": {n: c.summary() for n, c in self.cameras.items()},
                "cross_validation": {"method": "leave-one-pose-out", "folds": self.cv_folds, "cameras": cv} if cv else None,
                "kinematic_correction": self.kinematic.summary() if self.kinematic else None}


def _rad_per_px(model, uv, d) -> np.ndarray:
    """(N,) angle between the rays of pixels half a pixel either side of ``uv`` (mean of u and v)."""
    out = np.zeros(len(uv))
    for axis in (0, 1):
        du = np.zeros(2)
        du[axis] = 0.5
        _, a = model.pixel_to_ray(uv - du)
        _, b = model.pixel_to_ray(uv + du)
        cos = np.clip(np.sum(a * b, axis=1), -1.0, 1.0)
        out += 0.5 * np.arccos(cos)
    bad = ~np.isfinite(out) | (out <= 0)
    if bad.any():
        out[bad] = np.nanmedian(out[~bad]) if (~bad).any() else 1e-3
    return out


@dataclass
class _Camera:
    name: str
    index: np.ndarray      # (M,) robot pose index of every corner
    pose_row: np.ndarray   # (M,) row in robot_poses
    X: np.ndarray          # (M, 3) target frame
    o: np.ndarray
    d: np.ndarray
    uv: np.ndarray
    sigma_px: np.ndarray
    rejected: dict


def _gather(name, views, rig, target, poses: RobotPoses, options: ExtrinsicOptions) -> _Camera:
    ids_t, pts_t = target.features()
    where = {int(i): k for k, i in enumerate(ids_t)}
    row_of = {int(i): k for k, i in enumerate(poses.indices)}
    model = rig[name].model
    index, rows, X, uv, sig = [], [], [], [], []
    rejected: dict[str, int] = {}
    for i in sorted(views):
        det = views[i]
        ids = np.asarray(det.ids, dtype=int).ravel()
        u = np.asarray(det.uv, dtype=float).reshape(-1, 2)
        s = getattr(det, "sigma_px", None)
        s = np.full(len(ids), options.default_sigma_px) if s is None else np.asarray(s, dtype=float).ravel()
        for reason in (getattr(det, "rejected", None) or {}).values():
            key = f"detector: {reason}"
            rejected[key] = rejected.get(key, 0) + 1
        index += [i] * len(ids)
        rows += [row_of[i]] * len(ids)
        X.append(pts_t[[where[int(f)] for f in ids]])
        uv.append(u)
        sig.append(np.where(np.isfinite(s) & (s > 0), s, options.default_sigma_px))
    index, rows = np.array(index, dtype=int), np.array(rows, dtype=int)
    X = np.concatenate(X) if X else np.zeros((0, 3))
    uv = np.concatenate(uv) if uv else np.zeros((0, 2))
    sig = np.concatenate(sig) if sig else np.zeros(0)
    o, d = model.pixel_to_ray(uv) if len(uv) else (np.zeros((0, 3)), np.zeros((0, 3)))
    ok = np.isfinite(o).all(1) & np.isfinite(d).all(1)
    if (~ok).any():
        rejected["no ray"] = int((~ok).sum())
    d = d / np.linalg.norm(np.where(ok[:, None], d, 1.0), axis=1, keepdims=True)
    cam = _Camera(name, index[ok], rows[ok], X[ok], o[ok], d[ok], uv[ok], sig[ok], rejected)
    n_views = len(set(cam.index.tolist()))
    if n_views < options.min_views or len(cam.index) < options.min_corners:
        raise ValueError(f"camera {name!r}: too few detections: {len(cam.index)} corners in {n_views} views "
                         f"(poses {', '.join(str(i) for i in sorted(views)) or 'none'}); need >= {options.min_corners} "
                         f"corners in >= {options.min_views} views")
    return cam


def _points_base(cam: _Camera, poses: RobotPoses, mount) -> np.ndarray:
    B = poses.base_from_ee[cam.pose_row]
    p_ee = transform_points(mount, cam.X)
    return np.einsum("mij,mj->mi", B[:, :3, :3], p_ee) + B[:, :3, 3]


def _distances(cam: _Camera, camera_from_base, p_base) -> np.ndarray:
    return point_to_ray_distances(cam.o, cam.d, transform_points(camera_from_base, p_base))


def _seed_mount(cams: list[_Camera], poses: RobotPoses) -> np.ndarray:
    """ee_from_target from the camera with the most views (robot-world hand-eye)."""
    best = max(cams, key=lambda c: len(set(c.index.tolist())))
    views = {int(i): (best.d[best.index == i], best.X[best.index == i]) for i in np.unique(best.index)}
    try:
        mount, _ = mount_seed(views, {int(i): T for i, T in zip(poses.indices, poses.base_from_ee)})
    except ValueError as err:
        raise ValueError(f"camera {best.name!r}: {err}") from None
    return mount


def _icp(cam: _Camera, model, p: np.ndarray, options: ExtrinsicOptions):
    """PnP seed, ICP, pixel-derived scales (mm) and the robust spread factor of one camera."""
    try:
        seed, _ = pose_from_rays(cam.d, p)
    except ValueError as err:
        raise ValueError(f"camera {cam.name!r}: {err}") from None
    dist = np.linalg.norm(transform_points(seed, p) - cam.o, axis=1)
    scale = cam.sigma_px * _rad_per_px(model, cam.uv, cam.d) * dist
    # the paper's point-to-line ICP (docs/ARCHITECTURE.md, Optimisers), then the joint refinement
    icp = point_to_line_icp(cam.o, cam.d, p, seed, 1.0 / scale ** 2, max_iterations=options.icp_iterations,
                            tolerance_mm=options.icp_tolerance_mm)
    r = _distances(cam, icp.camera_from_points, p) / scale
    return seed, icp, scale, max(1.0, float(np.median(r)) / RAYLEIGH_MEDIAN)


def _rows(cams: list[_Camera], poses: RobotPoses, scales, keep, held_out: int | None = None) -> RayRows:
    """Every corner of every camera (a fixed shape: the solve compiles once); the rows not kept,
    and those of robot pose row ``held_out``, get an infinite scale (no weight)."""
    s = np.concatenate([np.where(k & (c.pose_row != (-1 if held_out is None else held_out)), sc, np.inf)
                        for c, k, sc in zip(cams, keep, scales)])
    return RayRows(np.concatenate([np.full(len(c.index), j) for j, c in enumerate(cams)]),
                   np.concatenate([c.o for c in cams]), np.concatenate([c.d for c in cams]),
                   np.concatenate([c.X for c in cams]), np.concatenate([poses.base_from_ee[c.pose_row] for c in cams]), s,
                   np.concatenate([c.pose_row for c in cams]))


def robot_model(options: ExtrinsicOptions) -> RobotModel:
    """The refinement's robot model for ``options``: per-pose corrections, joint offsets or exact."""
    if options.correct_joint_offsets:
        return RobotModel("joints", options.poses_inverted, kinematics=options.kinematics,
                          joint_sigma_rad=tuple(np.radians(np.atleast_1d(options.joint_sigma_deg)).tolist()))
    if options.correct_robot_poses:
        return RobotModel("poses", options.poses_inverted, options.robot_sigma_mm, np.radians(options.robot_sigma_deg))
    return RobotModel("exact", options.poses_inverted)


def corrected_poses(poses: RobotPoses, corrections, model: RobotModel | None = None) -> RobotPoses:
    """``poses`` as the refinement's robot ``model`` sees them with ``corrections``: "poses": (P, 6)
    per pose, translation (mm) and rotation vector (rad) applied as ``refine`` does (eye-to-hand:
    the translation added in the base frame, the rotation about the flange; inverted: ``[exp(w) | t]``
    on the left); "joints": (J,) rad offsets, the poses ``forward(kinematics, joints + offsets)``
    (inverted for the dual problem); "exact": ``poses``. ``model`` None: eye-to-hand "poses"."""
    from rigs.kinematics import forward

    kind, inverted = ("poses", False) if model is None else (model.kind, model.inverted)
    if corrections is None or kind == "exact":
        return poses
    c = np.array(corrections, dtype=float)
    if kind == "joints":
        T = forward(model.kinematics, poses.joints_rad + c)
        return poses.replace(base_from_ee=np.array([invert(t) for t in T]) if inverted else T)
    T = poses.base_from_ee.copy()
    for k, ck in enumerate(c):
        dR = rotvec_to_matrix(ck[3:])
        if inverted:
            T[k, :3, :3], T[k, :3, 3] = dR @ T[k, :3, :3], dR @ T[k, :3, 3] + ck[:3]
        else:
            T[k, :3, :3] = T[k, :3, :3] @ dR
            T[k, :3, 3] += ck[:3]
    return poses.replace(base_from_ee=T)


@dataclass(frozen=True)
class KinematicCorrection:
    """The robot correction (``ExtrinsicOptions.correct_robot_poses`` or ``correct_joint_offsets``),
    in both modes as the change of the robot's ``base_from_ee`` (true = the reported pose moved by
    the translation, base frame, and turned about the flange by the rotation).

    indices : (P,) robot pose indices
    translation_mm : (P, 3) correction of each flange position (base frame)
    rotation_deg : (P, 3) rotation vector of each flange orientation correction (degrees, flange frame)
    sigma_units : (P,) the 6-vector's Mahalanobis length under the pose prior (NaN for joint offsets)
    bad_poses : {index: reason}: corrections beyond ``bad_pose_sigma`` of the prior (the 6-dof
        chi-square quantile of that two-sided sigma level)
    before : {camera: {"rmse_mm", "max_mm", "base_from_camera"}} without the correction (Table 1 before)
    sigma_mm, sigma_deg : the prior
    joint_offsets_deg, joint_offsets_sigma_deg : (J,) the estimated joint offsets and their standard
        deviations (deg), or None (per-pose corrections); joint_prior_deg (J,); kinematics: its name
    """

    indices: np.ndarray
    translation_mm: np.ndarray
    rotation_deg: np.ndarray
    sigma_units: np.ndarray
    bad_poses: dict[int, str]
    before: dict[str, dict]
    sigma_mm: float
    sigma_deg: float
    joint_offsets_deg: np.ndarray | None = None
    joint_offsets_sigma_deg: np.ndarray | None = None
    joint_prior_deg: np.ndarray | None = None
    kinematics: str | None = None

    def summary(self) -> dict:
        joints = None
        if self.joint_offsets_deg is not None:
            joints = {"kinematics": self.kinematics, "offsets_deg": self.joint_offsets_deg.tolist(),
                      "sigma_deg": self.joint_offsets_sigma_deg.tolist(), "prior_deg": self.joint_prior_deg.tolist()}
        return {"model": "joint offsets" if joints else "pose corrections", "joint_offsets": joints,
                "sigma_mm": self.sigma_mm, "sigma_deg": self.sigma_deg,
                "bad_poses": {str(k): v for k, v in self.bad_poses.items()},
                "poses": {str(int(i)): {"translation_mm": t.tolist(), "rotation_deg": r.tolist(),
                                        "sigma_units": float(m) if np.isfinite(m) else None}
                          for i, t, r, m in zip(self.indices, self.translation_mm, self.rotation_deg, self.sigma_units)},
                "before": {n: {"rmse_mm": v["rmse_mm"], "max_mm": v["max_mm"],
                               "base_from_camera": np.asarray(v["base_from_camera"]).tolist()}
                           for n, v in self.before.items()}}


@dataclass
class _State:
    """Where the refinement stands: camera_from_base per camera, mount, kept corners, outlier
    views, scale factors, LM steps, convergence and the pose corrections (or None)."""

    T: np.ndarray
    mount: np.ndarray
    keep: list
    outliers: list
    factors: list
    steps: int = 0
    converged: bool = True
    corrections: np.ndarray | None = None
    corrections_sigma: np.ndarray | None = None


def _refine(cams, poses: RobotPoses, scales, state: _State, options: ExtrinsicOptions, robot: RobotModel = EXACT,
            held_out: int | None = None) -> _State:
    """One joint refinement from ``state`` (the same kept corners and factors)."""
    rows = _rows(cams, poses, [s * f for s, f in zip(scales, state.factors)], state.keep, held_out)
    ref = refine_rig_extrinsics(rows, state.T, state.mount, estimate_mount=options.estimate_mount, loss=options.loss,
                                loss_scale=options.loss_scale, n_poses=len(poses), robot=robot,
                                joints_rad=poses.joints_rad if robot.kind == "joints" else None)
    corr = ref.joint_offsets if robot.kind == "joints" else ref.pose_corrections
    return _State(ref.camera_from_base, ref.ee_from_target if options.estimate_mount else state.mount, state.keep,
                  state.outliers, state.factors, ref.steps, ref.converged, corr, ref.joint_offsets_sigma)


def _reject(cams, poses: RobotPoses, scales, state: _State, options: ExtrinsicOptions) -> bool:
    """Flag residual outliers and outlier views in ``state`` (in place); whether anything changed."""
    changed = False
    for j, cam in enumerate(cams):
        r = _distances(cam, state.T[j], _points_base(cam, poses, state.mount))
        s = scales[j] * state.factors[j]
        new = r <= options.reject_sigma * s
        view_rms = {i: float(np.sqrt(np.mean(r[cam.index == i] ** 2))) for i in np.unique(cam.index)}
        med = float(np.median(list(view_rms.values())))
        floor = 3.0 * float(np.median(s))
        for i, v in view_rms.items():
            if v > options.outlier_view_factor * med and v > floor:
                state.outliers[j][int(i)] = f"view RMS {v:.3f} mm > {options.outlier_view_factor:g} x the median {med:.3f} mm"
                new &= cam.index != i
        if len(set(cam.index[new].tolist())) < options.min_views or new.sum() < options.min_corners:
            raise ValueError(f"camera {cam.name!r}: after rejecting outliers only {int(new.sum())} corners in "
                             f"{len(set(cam.index[new].tolist()))} views remain")
        changed |= bool((new != state.keep[j]).any())
        state.keep[j] = new
    return changed


def _spread(cams, poses: RobotPoses, scales, state: _State) -> list[float]:
    """Per camera the robust spread of the kept residuals in pixel-derived scales (>= 1)."""
    out = []
    for j, cam in enumerate(cams):
        r = _distances(cam, state.T[j], _points_base(cam, poses, state.mount))[state.keep[j]] / scales[j][state.keep[j]]
        out.append(max(1.0, float(np.median(r)) / RAYLEIGH_MEDIAN))
    return out


def _correct(cams, poses: RobotPoses, scales, before: _State, options: ExtrinsicOptions) -> _State:
    """The joint refinement with the robot's correction (``robot_model(options)``: per pose, prior
    ``robot_sigma_*``, or per joint, prior ``joint_sigma_deg``): every
    corner back in (a view left out for a bad robot pose is what the correction may explain), the
    corner scales the pixel ones (the robot error is modelled now), inflated by the corrected
    residuals' robust spread when the pixel sigma is too small; then the outliers are rejected
    against the corrected poses and the refinement runs once more."""
    robot = robot_model(options)
    state = _State(before.T, before.mount, [np.ones(len(c.index), bool) for c in cams], [{} for _ in cams],
                   [1.0] * len(cams))
    state = _refine(cams, poses, scales, state, options, robot)
    corrected = corrected_poses(poses, state.corrections, robot)
    spread = _spread(cams, corrected, scales, state)
    inflate = max(spread) > 1.05
    if inflate:
        state.factors = spread
    if _reject(cams, corrected, scales, state, options) or inflate:
        state = _refine(cams, poses, scales, state, options, robot)
    return state


def _kinematic(poses: RobotPoses, state: _State, before: dict, options: ExtrinsicOptions) -> KinematicCorrection:
    """The correction as the change of every robot pose's ``base_from_ee`` (both modes), its size
    under the pose prior and the bad poses (per-pose corrections), or the joint offsets."""
    from scipy.stats import chi2, norm

    from rigs.transforms import matrix_to_rotvec

    robot = robot_model(options)
    corrected = corrected_poses(poses, state.corrections, robot)
    rep, true = poses.base_from_ee, corrected.base_from_ee
    if options.poses_inverted:
        rep, true = np.array([invert(T) for T in rep]), np.array([invert(T) for T in true])
    dt = true[:, :3, 3] - rep[:, :3, 3]
    rot = np.degrees([matrix_to_rotvec(a[:3, :3].T @ b[:3, :3]) for a, b in zip(rep, true)]).reshape(-1, 3)
    if robot.kind == "joints":
        q = np.degrees(np.asarray(state.corrections, dtype=float))
        return KinematicCorrection(poses.indices.copy(), dt, rot, np.full(len(dt), np.nan), {}, before,
                                   options.robot_sigma_mm, options.robot_sigma_deg, q,
                                   np.degrees(np.asarray(state.corrections_sigma, dtype=float)),
                                   np.degrees(robot.joint_sigma_rad), robot.kinematics.name)
    m = np.sqrt(np.sum((dt / options.robot_sigma_mm) ** 2, 1) + np.sum((rot / options.robot_sigma_deg) ** 2, 1))
    bound = float(np.sqrt(chi2.isf(2.0 * norm.sf(options.bad_pose_sigma), 6)))
    bad = {int(i): (f"correction {np.linalg.norm(t):.3f} mm, {np.linalg.norm(r):.4f} deg = {mi:.1f} sigma units > "
                    f"{bound:.2f} ({options.bad_pose_sigma:g} sigma of the prior {options.robot_sigma_mm:g} mm, "
                    f"{options.robot_sigma_deg:g} deg)")
           for i, t, r, mi in zip(poses.indices, dt, rot, m) if mi > bound}
    return KinematicCorrection(poses.indices.copy(), dt, rot, m, bad, before, options.robot_sigma_mm,
                               options.robot_sigma_deg)


def _reprojection_px(model, camera_from_base, p_base, uv) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.linalg.norm(model.project(transform_points(camera_from_base, p_base)) - uv, axis=1)


def _cross_validate(cams, rig, poses: RobotPoses, scales, final: _State, options: ExtrinsicOptions):
    """Leave-one-pose-out: the joint refinement without each robot pose (``refine.leave_out_refits``:
    one Gauss-Newton step of the reduced problem from the full solution) predicts that pose's
    corners through the robot pose as given (a held-out pose's correction is 0: no data), or with
    joint offsets through the fold's offsets applied to its joint angles."""
    robot = robot_model(options)
    rows = _rows(cams, poses, [s * f for s, f in zip(scales, final.factors)], final.keep)
    groups = np.where(np.isfinite(rows.scale_mm), rows.pose, -1)
    refits = leave_out_refits(rows, final.T, final.mount, groups, estimate_mount=options.estimate_mount, loss=options.loss,
                              loss_scale=options.loss_scale, n_poses=len(poses), robot=robot,
                              joints_rad=poses.joints_rad if robot.kind == "joints" else None,
                              joint_offsets0=final.corrections if robot.kind == "joints" else None)

    def predict(ref, row):
        out = {}
        seen = corrected_poses(poses, ref.joint_offsets, robot) if robot.kind == "joints" else poses
        for j, cam in enumerate(cams):
            sel = final.keep[j] & (cam.pose_row == row)
            if not sel.any():
                continue
            p = _points_base(cam, seen, ref.ee_from_target)[sel]
            T = ref.camera_from_base[j]
            mm = point_to_ray_distances(cam.o[sel], cam.d[sel], transform_points(T, p))
            out[cam.name] = HeldOut(mm, _reprojection_px(rig[cam.name].model, T, p, cam.uv[sel]))
        return out

    folds = leave_one_out(sorted(refits), refits.__getitem__, predict)
    return {int(poses.indices[row]): f for row, f in folds.items()}


def calibrate_extrinsics(rig: Rig, target: Target, robot_poses: RobotPoses,
                         observations: Mapping[str, Mapping[int, object]],
                         options: ExtrinsicOptions = ExtrinsicOptions()) -> ExtrinsicResult:
    """Poses of the rig's cameras in the robot base frame from corners of a robot-held target.

    Parameters
    ----------
    rig : the cameras' models (their ``rig_from_camera`` are not used)
    target : the printed target (``Target.features``: ids and points, mm, target frame)
    robot_poses : ``base_from_ee`` per pose index and the mount ``ee_from_target`` (start value
        when ``options.estimate_mount``; seeded by robot-world hand-eye when the file has none)
    observations : ``{camera: {pose index: detection}}``, a detection having ``ids`` (N,) feature
        ids, ``uv`` (N, 2) pixels, ``sigma_px`` (N,) pixels and ``rejected`` {id: reason}
        (``rigs.detection.TargetDetection`` or :class:`~calib.extrinsic_icp.observations.CornerObservation`)
    options : ExtrinsicOptions

    Returns
    -------
    ExtrinsicResult (``result.rig(rig)`` is the calibrated rig, base frame = rig frame), with every
    camera's consistency test (:mod:`.robot_checks`), the leave-one-pose-out cross-validation and,
    with ``options.correct_robot_poses``, the kinematic correction.

    Raises
    ------
    ValueError naming the camera and poses: unknown camera, pose index without a robot pose,
    unknown or duplicate feature ids, too few detections, no mount and none to estimate.
    """
    check_observations(observations, rig, target, robot_poses)
    if options.correct_joint_offsets:
        _check_joints(robot_poses, options)
    names = [n for n in rig.names if n in observations]
    cams = [_gather(n, observations[n], rig, target, robot_poses, options) for n in names]
    mount = robot_poses.ee_from_target
    if not robot_poses.mount_given:
        if not options.estimate_mount:
            raise ValueError(f"{robot_poses.path or 'the robot poses'}: no mount ee_from_target: give it or estimate it")
        mount = _seed_mount(cams, robot_poses)
    seeds, icps, scales, factors = [], [], [], []
    for cam in cams:
        seed, icp, scale, factor = _icp(cam, rig[cam.name].model, _points_base(cam, robot_poses, mount), options)
        seeds.append(seed)
        icps.append(icp)
        scales.append(scale)
        factors.append(factor)
    state = _State(np.array([i.camera_from_points for i in icps]), mount, [np.ones(len(c.index), bool) for c in cams],
                   [{} for _ in cams], factors)
    if options.refine:
        state = _refine(cams, robot_poses, scales, state, options)
        if _reject(cams, robot_poses, scales, state, options):
            state = _refine(cams, robot_poses, scales, state, options)
    before = state
    kinematic = None
    final_poses = robot_poses
    if options.correct_robot_poses or options.correct_joint_offsets:
        table = {}
        for j, cam in enumerate(cams):
            r = _distances(cam, before.T[j], _points_base(cam, robot_poses, before.mount))[before.keep[j]]
            table[cam.name] = {"rmse_mm": float(np.sqrt(np.mean(r ** 2))), "max_mm": float(r.max()),
                               "base_from_camera": invert(before.T[j])}
        state = _correct(cams, robot_poses, scales, before, options)
        kinematic = _kinematic(robot_poses, state, table, options)
        final_poses = corrected_poses(robot_poses, state.corrections, robot_model(options))
    folds = _cross_validate(cams, rig, robot_poses, scales, state, options) if options.cross_validate and options.refine \
        else {}
    loo = summarise(folds)
    sigma_rad = np.radians(options.robot_sigma_deg)
    results = {}
    for j, cam in enumerate(cams):
        k = state.keep[j]
        p = _points_base(cam, final_poses, state.mount)
        r = _distances(cam, state.T[j], p)
        s = scales[j] * state.factors[j]
        per_view = {int(i): ViewResidual(int(i), int((cam.index == i).sum()),
                                         float(np.sqrt(np.mean(r[cam.index == i] ** 2))), float(r[cam.index == i].max()))
                    for i in np.unique(cam.index)}
        rejected = dict(cam.rejected)
        in_outlier_view = np.isin(cam.index, list(state.outliers[j]))
        if (~k & ~in_outlier_view).any():
            rejected["residual"] = int((~k & ~in_outlier_view).sum())
        if in_outlier_view.any():
            rejected["outlier view"] = int(in_outlier_view.sum())
        # the consistency test: the fit without the correction against the noise and the robot's accuracy
        kb = before.keep[j]
        pb = _points_base(cam, robot_poses, before.mount)
        rho = pb - robot_poses.base_from_ee[cam.pose_row][:, :3, 3]
        var = expected_variance_mm2(scales[j], rho, cam.d @ before.T[j][:3, :3], options.robot_sigma_mm, sigma_rad)
        test = consistency(_distances(cam, before.T[j], pb)[kb], var[kb], len(set(cam.index[kb].tolist())),
                           p=options.consistency_p, allowance=options.consistency_allowance)
        px = _reprojection_px(rig[cam.name].model, state.T[j], p[k], cam.uv[k])
        cv = None
        if cam.name in loo:
            cv = dict(loo[cam.name], in_sample_rmse_mm=float(np.sqrt(np.mean(r[k] ** 2))),
                      in_sample_rmse_px=float(np.sqrt(np.nanmean(px ** 2))),
                      noise_rmse_px=float(np.sqrt(np.mean(2.0 * cam.sigma_px[k] ** 2))),
                      noise_rmse_mm=float(np.sqrt(np.mean(2.0 * scales[j][k] ** 2))),
                      expected_rmse_mm=test.expected_rmse_mm)
        results[cam.name] = CameraExtrinsics(
            cam.name, invert(state.T[j]), invert(seeds[j]), invert(icps[j].camera_from_points), icps[j].iterations,
            icps[j].converged, icps[j].rmse_mm, float(np.sqrt(np.mean(r[k] ** 2))), float(r[k].max()),
            len(set(cam.index[k].tolist())), int(k.sum()), per_view, state.outliers[j],
            int((r[k] > options.loss_scale * s[k]).sum()) if options.loss != "linear" else 0, rejected, state.factors[j],
            test, float(np.sqrt(np.nanmean(px ** 2))), cv)
    return ExtrinsicResult(results, state.mount, options.estimate_mount, state.steps, state.converged, options, kinematic,
                           len(folds))


def _check_joints(poses: RobotPoses, options: ExtrinsicOptions) -> None:
    """The joint-offset correction's inputs: a kinematic model, joint angles for every pose, and
    reported poses that are the joints' poses (``rigs.kinematics.check_joint_poses``)."""
    from rigs.kinematics import check_joint_poses

    where = str(poses.path or "the robot poses")
    if options.correct_robot_poses:
        raise ValueError("choose one robot correction: per-pose corrections or joint offsets, not both")
    if options.kinematics is None:
        raise ValueError("the joint-offset correction needs the robot's kinematics (a DH table)")
    if poses.joints_rad is None:
        raise ValueError(f"{where}: no joint angles (columns j1..jN or actual_q_0..N, or 'joints_deg' per pose in "
                         "JSON): the joint-offset correction needs them")
    B = poses.base_from_ee
    check_joint_poses(options.kinematics, poses.indices, np.array([invert(T) for T in B]) if options.poses_inverted else B,
                      poses.joints_rad, where)


def icp_fit(rig: Rig, target: Target, observations, options: ExtrinsicOptions = ExtrinsicOptions(),
            mount_rounds: int = 6):
    """``fit(reading) -> {camera: RMSE mm}`` for :func:`.robot_checks.diagnose`: per camera a PnP
    seed and point-to-line ICP under the reading (its poses, target size; with
    ``reading.estimate_mount`` a robot-world hand-eye mount seed alternated with an ICP of the
    mount against the rays in the flange frame). ``inf`` for a camera that cannot be fitted."""
    from dataclasses import replace

    def fit(reading) -> dict[str, float]:
        tgt = target
        if reading.target_scale != 1.0:
            s = reading.target_scale
            tgt = (replace(target, marker_mm=target.marker_mm * s) if reading.marker_only else
                   replace(target, marker_mm=target.marker_mm * s, separation_mm=target.separation_mm * s,
                           square_mm=target.square_mm * s))
        poses = reading.poses
        have = set(int(i) for i in poses.indices)
        out = {}
        for name in (n for n in rig.names if n in observations):
            try:
                cam = _gather(name, {i: v for i, v in observations[name].items() if int(i) in have}, rig, tgt, poses, options)
                mount = _seed_mount([cam], poses) if reading.estimate_mount else poses.ee_from_target
                _, icp, _, _ = _icp(cam, rig[name].model, _points_base(cam, poses, mount), options)
                T = icp.camera_from_points
                for _ in range(mount_rounds if reading.estimate_mount else 0):
                    # the rays in the flange frame of their views, the target points fixed: an ICP of the mount
                    ee_from_camera = np.einsum("mij,jk->mik", np.linalg.inv(poses.base_from_ee[cam.pose_row]), invert(T))
                    o = np.einsum("mij,mj->mi", ee_from_camera[:, :3, :3], cam.o) + ee_from_camera[:, :3, 3]
                    d = np.einsum("mij,mj->mi", ee_from_camera[:, :3, :3], cam.d)
                    mount = point_to_line_icp(o, d, cam.X, mount, max_iterations=options.icp_iterations).camera_from_points
                    T = point_to_line_icp(cam.o, cam.d, _points_base(cam, poses, mount), T,
                                          max_iterations=options.icp_iterations).camera_from_points
                out[name] = float(np.sqrt(np.mean(_distances(cam, T, _points_base(cam, poses, mount)) ** 2)))
            except (ValueError, np.linalg.LinAlgError):
                out[name] = float("inf")
        return out

    return fit
