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

from .observations import check_observations
from .refine import RayRows, refine_rig_extrinsics

__all__ = ["ExtrinsicOptions", "ViewResidual", "CameraExtrinsics", "ExtrinsicResult", "calibrate_extrinsics"]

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

    def summary(self) -> dict:
        """JSON-ready numbers of this camera."""
        return {"base_from_camera": self.base_from_camera.tolist(), "rmse_mm": self.rmse_mm, "max_mm": self.max_mm,
                "icp_iterations": self.icp_iterations, "icp_converged": self.icp_converged, "icp_rmse_mm": self.icp_rmse_mm,
                "views": self.n_views, "corners": self.n_corners, "noise_scale": self.noise_scale,
                "outlier_views": {str(k): v for k, v in self.outliers.items()},
                "corners_downweighted": self.corners_downweighted, "corners_rejected": dict(self.corners_rejected),
                "per_view": {str(k): {"corners": v.n_corners, "rms_mm": v.rms_mm, "max_mm": v.max_mm}
                             for k, v in self.per_view.items()}}


@dataclass(frozen=True)
class ExtrinsicResult:
    """All cameras in the robot base frame.

    cameras : {name: CameraExtrinsics}, in the rig's order
    ee_from_target : (4, 4) mm, the mount used (estimated when ``mount_estimated``)
    mount_estimated : whether ``ee_from_target`` was estimated
    refine_steps, refine_converged : of the last joint refinement
    """

    cameras: dict[str, CameraExtrinsics]
    ee_from_target: np.ndarray
    mount_estimated: bool
    refine_steps: int = 0
    refine_converged: bool = True
    options: ExtrinsicOptions = field(default_factory=ExtrinsicOptions)

    def rig(self, rig: Rig) -> Rig:
        """``rig`` with every calibrated camera's ``rig_from_camera`` set to its pose in the base frame."""
        return rig.with_cameras(**{n: RigCamera(n, rig[n].model, c.base_from_camera, rig[n].model_path, rig[n].description)
                                   for n, c in self.cameras.items()})

    def summary(self) -> dict:
        return {"ee_from_target": self.ee_from_target.tolist(), "mount_estimated": self.mount_estimated,
                "refine_steps": self.refine_steps, "refine_converged": self.refine_converged,
                "cameras": {n: c.summary() for n, c in self.cameras.items()}}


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


def calibrate_extrinsics(rig: Rig, target: Target, robot_poses: RobotPoses,
                         observations: Mapping[str, Mapping[int, object]],
                         options: ExtrinsicOptions = ExtrinsicOptions()) -> ExtrinsicResult:
    """Poses of the rig's cameras in the robot base frame from corners of a robot-held target.

    Parameters
    ----------
    rig : the cameras' models (their ``rig_from_camera`` are not used)
    target : the printed target (``Target.features``: ids and points, mm, target frame)
    robot_poses : ``base_from_ee`` per pose index and the mount ``ee_from_target`` (start value
        when ``options.estimate_mount``)
    observations : ``{camera: {pose index: detection}}``, a detection having ``ids`` (N,) feature
        ids, ``uv`` (N, 2) pixels, ``sigma_px`` (N,) pixels and ``rejected`` {id: reason}
        (``rigs.detection.TargetDetection`` or :class:`~calib.extrinsic_icp.observations.CornerObservation`)
    options : ExtrinsicOptions

    Returns
    -------
    ExtrinsicResult (``result.rig(rig)`` is the calibrated rig, base frame = rig frame)

    Raises
    ------
    ValueError naming the camera and poses: unknown camera, pose index without a robot pose,
    unknown or duplicate feature ids, too few detections.
    """
    check_observations(observations, rig, target, robot_poses)
    names = [n for n in rig.names if n in observations]
    cams = [_gather(n, observations[n], rig, target, robot_poses, options) for n in names]
    mount = robot_poses.ee_from_target
    out_T, seeds, icps, scales, factors = [], [], [], [], []
    for cam in cams:
        p = _points_base(cam, robot_poses, mount)
        try:
            seed, _ = pose_from_rays(cam.d, p)
        except ValueError as err:
            raise ValueError(f"camera {cam.name!r}: {err}") from None
        dist = np.linalg.norm(transform_points(seed, p) - cam.o, axis=1)
        scale = cam.sigma_px * _rad_per_px(rig[cam.name].model, cam.uv, cam.d) * dist
        # the paper's point-to-line ICP (docs/ARCHITECTURE.md, Optimisers), then the joint refinement below
        icp = point_to_line_icp(cam.o, cam.d, p, seed, 1.0 / scale ** 2, max_iterations=options.icp_iterations,
                                tolerance_mm=options.icp_tolerance_mm)
        r = _distances(cam, icp.camera_from_points, p) / scale
        factor = max(1.0, float(np.median(r)) / RAYLEIGH_MEDIAN)
        seeds.append(seed)
        icps.append(icp)
        scales.append(scale)
        factors.append(factor)
        out_T.append(icp.camera_from_points)
    keep = [np.ones(len(c.index), bool) for c in cams]
    outliers: list[dict[int, str]] = [{} for _ in cams]
    steps, converged = 0, True
    T = np.array(out_T)
    if options.refine:
        for round_ in range(2):
            rows = RayRows(np.concatenate([np.full(k.sum(), j) for j, k in enumerate(keep)]),
                           np.concatenate([c.o[k] for c, k in zip(cams, keep)]),
                           np.concatenate([c.d[k] for c, k in zip(cams, keep)]),
                           np.concatenate([c.X[k] for c, k in zip(cams, keep)]),
                           np.concatenate([robot_poses.base_from_ee[c.pose_row[k]] for c, k in zip(cams, keep)]),
                           np.concatenate([s[k] * f for s, k, f in zip(scales, keep, factors)]))
            ref = refine_rig_extrinsics(rows, T, mount, estimate_mount=options.estimate_mount, loss=options.loss,
                                        loss_scale=options.loss_scale)
            T, steps, converged = ref.camera_from_base, ref.steps, ref.converged
            if options.estimate_mount:
                mount = ref.ee_from_target
            if round_ == 1:
                break
            changed = False
            for j, cam in enumerate(cams):
                r = _distances(cam, T[j], _points_base(cam, robot_poses, mount))
                s = scales[j] * factors[j]
                new = r <= options.reject_sigma * s
                view_rms = {i: float(np.sqrt(np.mean(r[cam.index == i] ** 2))) for i in np.unique(cam.index)}
                med = float(np.median(list(view_rms.values())))
                floor = 3.0 * float(np.median(s))
                for i, v in view_rms.items():
                    if v > options.outlier_view_factor * med and v > floor:
                        outliers[j][int(i)] = (f"view RMS {v:.3f} mm > {options.outlier_view_factor:g} x the median "
                                               f"{med:.3f} mm")
                        new &= cam.index != i
                if len(set(cam.index[new].tolist())) < options.min_views or new.sum() < options.min_corners:
                    raise ValueError(f"camera {cam.name!r}: after rejecting outliers only {int(new.sum())} corners in "
                                     f"{len(set(cam.index[new].tolist()))} views remain")
                changed |= bool((new != keep[j]).any())
                keep[j] = new
            if not changed:
                break
    results = {}
    for j, cam in enumerate(cams):
        p = _points_base(cam, robot_poses, mount)
        r = _distances(cam, T[j], p)
        k = keep[j]
        s = scales[j] * factors[j]
        per_view = {int(i): ViewResidual(int(i), int((cam.index == i).sum()),
                                         float(np.sqrt(np.mean(r[cam.index == i] ** 2))), float(r[cam.index == i].max()))
                    for i in np.unique(cam.index)}
        rejected = dict(cam.rejected)
        in_outlier_view = np.isin(cam.index, list(outliers[j]))
        if (~k & ~in_outlier_view).any():
            rejected["residual"] = int((~k & ~in_outlier_view).sum())
        if in_outlier_view.any():
            rejected["outlier view"] = int(in_outlier_view.sum())
        results[cam.name] = CameraExtrinsics(
            cam.name, invert(T[j]), invert(seeds[j]), invert(icps[j].camera_from_points), icps[j].iterations,
            icps[j].converged, icps[j].rmse_mm, float(np.sqrt(np.mean(r[k] ** 2))), float(r[k].max()),
            len(set(cam.index[k].tolist())), int(k.sum()), per_view, outliers[j],
            int((r[k] > options.loss_scale * s[k]).sum()) if options.loss != "linear" else 0, rejected, factors[j])
    return ExtrinsicResult(results, mount, options.estimate_mount, steps, converged, options)
