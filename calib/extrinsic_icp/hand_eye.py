"""Eye-in-hand: cameras on the robot flange, a static target; ``ee_from_camera`` of every camera
and ``base_from_target``.

A corner ``X`` (target frame) seen at robot pose ``i`` by a camera on the flange is at
``p_cam = camera_from_ee @ ee_from_base[i] @ base_from_target @ X``. This is the eye-to-hand
problem of :func:`~calib.extrinsic_icp.calibrate.calibrate_extrinsics` with the roles swapped:
its "robot pose" is ``ee_from_base[i]`` (the inverse of the robot's ``base_from_ee[i]``), its
cameras' fixed frame is the flange (its ``base_from_camera`` is ``ee_from_camera``), and its mount
``ee_from_target`` is ``base_from_target``, estimated jointly (``estimate_mount``). So the same PnP
seed, point-to-line ICP and joint robust refinement solve it; this module supplies the start of
the mount, which the eye-to-hand problem knows from the gripper and this one does not:

1. **Per-view PnP** (``rigs.pnp.solve_pnp``): ``camera_from_target[i]`` for every view.
2. **OpenCV's closed forms**: ``cv2.calibrateHandEye`` (Tsai, Park, Horaud, Andreff, Daniilidis:
   ``ee_from_camera`` from the pose pairs; ``base_from_target`` is then the mean of
   ``base_from_ee[i] @ ee_from_camera @ camera_from_target[i]`` over the views) and
   ``cv2.calibrateRobotWorldHandEye`` (Shah, Li: both at once). Every method's result is kept
   (:attr:`HandEyeResult.seeds`); the one with the smallest reprojection RMS seeds the rest.
3. **ICP and the joint refinement** of the dual problem, twice: the second pass starts from the
   first pass's ``base_from_target``, so that the corner scales (inflated by the ICP residuals
   when the robot's errors add to the pixel noise) are measured at a good mount.
4. With the robot's stated accuracy (``robot_sigma``): a correction of every robot pose with that
   prior, jointly with the cameras and the target; or, with ``options.correct_joint_offsets``, a
   zero offset of every joint with the poses from the kinematic model. Both in the second pass's
   joint refinement of the dual problem (``refine.py``: the same solver as eye-to-hand, the
   correction acting on the inverted poses).

:func:`leave_one_out` predicts each held-out robot pose's corners (pixels and mm) from the
other poses, for raxel and for every OpenCV method, on the same detections.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np

from rigs import Rig, RigCamera, Target, invert, make_transform
from rigs.pnp import solve_pnp
from rigs.ray_alignment import point_to_ray_distances
from rigs.robot_poses import RobotPoses
from rigs.transforms import transform_points

from .calibrate import ExtrinsicOptions, ExtrinsicResult, calibrate_extrinsics
from .observations import check_observations

__all__ = ["HAND_EYE_METHODS", "HandEyeSeed", "HandEyeResult", "calibrate_eye_in_hand", "opencv_hand_eye",
           "view_poses", "predict_view", "leave_one_out", "LeaveOneOut"]

#: OpenCV's hand-eye solvers compared: calibrateHandEye's five and calibrateRobotWorldHandEye's two
HAND_EYE_METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis", "robot-world-shah", "robot-world-li")


@dataclass(frozen=True)
class HandEyeSeed:
    """One OpenCV solution for one camera: ``ee_from_camera`` and ``base_from_target`` (4, 4) mm,
    and the reprojection RMS (pixels) of all its views' corners through them."""

    method: str
    ee_from_camera: np.ndarray
    base_from_target: np.ndarray
    rms_px: float


def _rotation_mean(Rs) -> np.ndarray:
    """(3, 3) chordal mean of rotations (N, 3, 3): the proper rotation nearest their sum."""
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt


def _mean_transform(Ts) -> np.ndarray:
    Ts = np.asarray(Ts)
    return make_transform(_rotation_mean(Ts[:, :3, :3]), Ts[:, :3, 3].mean(axis=0))


def view_poses(model, target: Target, views: Mapping[int, object]) -> dict[int, np.ndarray]:
    """``{pose index: camera_from_target (4, 4) mm}`` by PnP of every view's corners (>= 4)."""
    ids_t, pts_t = target.features()
    where = {int(i): k for k, i in enumerate(ids_t)}
    out = {}
    for i, det in views.items():
        ids = np.asarray(det.ids, dtype=int).ravel()
        if len(ids) < 4:
            continue
        X = pts_t[[where[int(f)] for f in ids]]
        T, _ = solve_pnp(model, X, np.asarray(det.uv, dtype=float).reshape(-1, 2))
        out[int(i)] = T
    return out


def opencv_hand_eye(base_from_ee, camera_from_target, method: str) -> tuple[np.ndarray, np.ndarray]:
    """``(ee_from_camera, base_from_target)`` (4, 4) mm by one of OpenCV's solvers.

    base_from_ee : (P, 4, 4) mm robot poses; camera_from_target : (P, 4, 4) mm, the target's PnP
    pose in the camera at the same poses (P >= 3, rotating about two axes or more)
    method : one of :data:`HAND_EYE_METHODS`
    """
    import cv2

    B = np.asarray(base_from_ee, dtype=float)
    C = np.asarray(camera_from_target, dtype=float)
    if len(B) != len(C) or len(B) < 3:
        raise ValueError(f"hand-eye needs >= 3 matching robot poses and view poses, got {len(B)} and {len(C)}")
    if method.startswith("robot-world-"):
        flag = {"robot-world-shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
                "robot-world-li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}[method]
        E = np.array([invert(T) for T in B])  # ee_from_base = OpenCV's base2gripper
        Rw, tw, Rg, tg = cv2.calibrateRobotWorldHandEye(list(C[:, :3, :3]), list(C[:, :3, 3:]), list(E[:, :3, :3]),
                                                        list(E[:, :3, 3:]), method=flag)
        return invert(make_transform(Rg, np.ravel(tg))), invert(make_transform(Rw, np.ravel(tw)))
    flags = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK, "horaud": cv2.CALIB_HAND_EYE_HORAUD,
             "andreff": cv2.CALIB_HAND_EYE_ANDREFF, "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
    if method not in flags:
        raise ValueError(f"hand-eye method must be one of {HAND_EYE_METHODS}, got {method!r}")
    R, t = cv2.calibrateHandEye(list(B[:, :3, :3]), list(B[:, :3, 3:]), list(C[:, :3, :3]), list(C[:, :3, 3:]),
                                method=flags[method])
    X = make_transform(R, np.ravel(t))
    return X, _mean_transform(B @ X @ C)


def predict_view(model, ee_from_camera, base_from_target, base_from_ee, points_target, uv) -> tuple[np.ndarray, np.ndarray]:
    """Residuals of one view predicted from a hand-eye solution: ``(pixel errors (N,) px,
    point-to-ray distances (N,) mm)`` of the corners ``points_target`` (N, 3) mm observed at
    ``uv`` (N, 2) px by camera ``model`` at robot pose ``base_from_ee`` (4, 4) mm."""
    camera_from_target = invert(ee_from_camera) @ invert(base_from_ee) @ base_from_target
    p = transform_points(camera_from_target, points_target)
    px = np.linalg.norm(model.project(p) - uv, axis=1)
    o, d = model.pixel_to_ray(uv)
    return px, point_to_ray_distances(o, d / np.linalg.norm(d, axis=1, keepdims=True), p)


@dataclass(frozen=True)
class HandEyeResult:
    """Eye-in-hand calibration.

    ee_from_camera : {camera: (4, 4) mm}, every camera in the flange frame
    base_from_target : (4, 4) mm, the static target in the robot base frame
    seeds : {camera: {method: HandEyeSeed}}, OpenCV's solutions
    seed_method : the method whose solution started the refinement
    extrinsics : the dual eye-to-hand result (``base`` = flange, mount = ``base_from_target``):
        per camera its corners, views, RMSE / max point-to-ray distance (mm), outliers
    rms_px : {camera: reprojection RMS, pixels, of the corners kept, through the reported poses}
    pose_corrections : {pose index: (mm, deg)} size of each robot pose's estimated correction
        (with ``robot_sigma`` or joint offsets; else empty)
    bad_poses : pose indices whose correction exceeds ``bad_pose_sigma`` of the prior
        (``extrinsics.kinematic.bad_poses`` has the reasons)
    """

    ee_from_camera: dict[str, np.ndarray]
    base_from_target: np.ndarray
    seeds: dict[str, dict[str, HandEyeSeed]]
    seed_method: str
    extrinsics: ExtrinsicResult
    rms_px: dict[str, float]
    pose_corrections: dict = field(default_factory=dict)
    bad_poses: tuple = ()

    def rig(self, rig: Rig) -> Rig:
        """``rig`` with every calibrated camera's ``rig_from_camera`` = ``ee_from_camera`` (rig frame = flange)."""
        return rig.with_cameras(**{n: RigCamera(n, rig[n].model, T, rig[n].model_path, rig[n].description)
                                   for n, T in self.ee_from_camera.items()})

    def summary(self) -> dict:
        """JSON-ready numbers (the dual result's per-camera fields under ``cameras``)."""
        cams = {}
        for n, c in self.extrinsics.cameras.items():
            s = c.summary()
            s["ee_from_camera"] = s.pop("base_from_camera")
            s["rms_px"] = self.rms_px[n]
            s["seeds"] = {m: {"ee_from_camera": v.ee_from_camera.tolist(), "base_from_target": v.base_from_target.tolist(),
                              "rms_px": v.rms_px} for m, v in self.seeds[n].items()}
            cams[n] = s
        return {"mode": "eye-in-hand", "rig_frame": "flange (ee)", "base_from_target": self.base_from_target.tolist(),
                "seed_method": self.seed_method, "refine_steps": self.extrinsics.refine_steps,
                "refine_converged": self.extrinsics.refine_converged, "cameras": cams,
                "pose_corrections": {str(i): {"mm": v[0], "deg": v[1]} for i, v in self.pose_corrections.items()},
                "bad_poses": list(self.bad_poses),
                "kinematic_correction": self.extrinsics.kinematic.summary() if self.extrinsics.kinematic else None}


def _view_arrays(target: Target, det):
    ids_t, pts_t = target.features()
    where = {int(i): k for k, i in enumerate(ids_t)}
    ids = np.asarray(det.ids, dtype=int).ravel()
    return pts_t[[where[int(f)] for f in ids]], np.asarray(det.uv, dtype=float).reshape(-1, 2)


def _rms_px(model, target, views, poses: RobotPoses, ee_from_camera, base_from_target) -> float:
    errs = [predict_view(model, ee_from_camera, base_from_target, poses.pose(i), *_view_arrays(target, det))[0]
            for i, det in views.items()]
    e = np.concatenate(errs) if errs else np.zeros(0)
    return float(np.sqrt(np.mean(e ** 2))) if e.size else float("nan")


def _seeds(rig, target, poses: RobotPoses, observations, methods) -> dict[str, dict[str, HandEyeSeed]]:
    out = {}
    for name, views in observations.items():
        model = rig[name].model
        vp = view_poses(model, target, views)
        idx = sorted(vp)
        if len(idx) < 3:
            raise ValueError(f"camera {name!r}: the target's pose is known in {len(idx)} views; hand-eye needs >= 3")
        B = np.array([poses.pose(i) for i in idx])
        C = np.array([vp[i] for i in idx])
        seeds = {}
        for m in methods:
            try:
                X, W = opencv_hand_eye(B, C, m)
            except Exception:  # cv2.error: a degenerate motion set for this method; the others remain
                continue
            if np.isfinite(X).all() and np.isfinite(W).all():
                seeds[m] = HandEyeSeed(m, X, W, _rms_px(model, target, views, poses, X, W))
        if not seeds:
            raise ValueError(f"camera {name!r}: no OpenCV hand-eye method found a solution (do the robot poses "
                             "rotate about at least two axes?)")
        out[name] = seeds
    return out


def calibrate_eye_in_hand(rig: Rig, target: Target, robot_poses: RobotPoses,
                          observations: Mapping[str, Mapping[int, object]],
                          options: ExtrinsicOptions = ExtrinsicOptions(),
                          methods=HAND_EYE_METHODS, robot_sigma: tuple[float, float] | None = None) -> HandEyeResult:
    """``ee_from_camera`` of every camera on the flange and ``base_from_target`` of a static target.

    Parameters
    ----------
    rig : the cameras' models (their ``rig_from_camera`` are not used)
    target : the static target (``Target.features``)
    robot_poses : ``base_from_ee`` per pose index, mm (its ``ee_from_target`` is not used)
    observations : ``{camera: {pose index: detection}}`` as for ``calibrate_extrinsics``
    options : the dual problem's options (``estimate_mount`` is forced on: it is ``base_from_target``)
    methods : OpenCV solvers to run as seeds (:data:`HAND_EYE_METHODS`)
    robot_sigma : the robot's pose accuracy (mm, deg per axis): also estimate a correction of every
        robot pose with that prior (step 4; as ``options.correct_robot_poses`` with these sigmas);
        None trusts the robot poses unless ``options`` asks for a correction (poses or joint offsets)

    Raises ``ValueError`` naming the camera for too few views or no OpenCV solution.
    """
    check_observations(observations, rig, target, robot_poses)
    observations = {n: observations[n] for n in rig.names if n in observations}
    seeds = _seeds(rig, target, robot_poses, observations, methods)
    first = max(observations, key=lambda n: len(observations[n]))
    best = min(seeds[first].values(), key=lambda s: s.rms_px)
    mount = best.base_from_target
    if robot_sigma is not None:
        options = replace(options, correct_robot_poses=True, robot_sigma_mm=float(robot_sigma[0]),
                          robot_sigma_deg=float(robot_sigma[1]))
    final = replace(options, estimate_mount=True, poses_inverted=True, cross_validate=False)
    plain = replace(final, correct_robot_poses=False, correct_joint_offsets=False)
    flipped = robot_poses.replace(base_from_ee=np.array([invert(T) for T in robot_poses.base_from_ee]), mount_given=True)
    dual = None
    for last in ((False, True) if options.refine else (True,)):
        # the second pass measures the corner scales at the first pass's mount, and corrects the robot
        dual = calibrate_extrinsics(rig, target, flipped.replace(ee_from_target=mount), observations,
                                    final if last else plain)
        mount = dual.ee_from_target
    ee_from_camera = {n: c.base_from_camera for n, c in dual.cameras.items()}
    kept = {n: {i: d for i, d in observations[n].items() if i not in dual.cameras[n].outliers} for n in ee_from_camera}
    corrections, bad = {}, ()
    if dual.kinematic is not None:
        k = dual.kinematic
        corrections = {int(i): (float(np.linalg.norm(t)), float(np.linalg.norm(r)))
                       for i, t, r in zip(k.indices, k.translation_mm, k.rotation_deg)
                       if any(int(i) in kept[n] for n in kept)}
        bad = tuple(sorted(k.bad_poses))
    rms = {n: _rms_px(rig[n].model, target, kept[n], robot_poses, T, mount) for n, T in ee_from_camera.items()}
    return HandEyeResult(ee_from_camera, mount, seeds, best.method, dual, rms, corrections, bad)


@dataclass(frozen=True)
class LeaveOneOut:
    """Leave-one-pose-out prediction: per solver (``"raxel"`` and :data:`HAND_EYE_METHODS`), per
    camera, the RMS over all held-out views' corners of the pixel error (``rms_px``) and of the
    point-to-ray distance (``rms_mm``); ``folds`` robot poses held out in turn."""

    rms_px: dict[str, dict[str, float]]
    rms_mm: dict[str, dict[str, float]]
    folds: int

    def table(self) -> list[str]:
        """Rows: solver, then per camera px and mm, with the ratio to the best OpenCV solver."""
        cams = list(next(iter(self.rms_px.values())))
        lines = [f"{'solver':18s}" + "".join(f" {c + ' px':>12s} {c + ' mm':>12s}" for c in cams)]
        for s in self.rms_px:
            lines.append(f"{s:18s}" + "".join(f" {self.rms_px[s][c]:12.4f} {self.rms_mm[s][c]:12.4f}" for c in cams))
        for c in cams:
            ratio_px, ratio_mm = self.ratio(c)
            lines.append(f"camera {c}: raxel / best OpenCV = {ratio_px:.3f} (px), {ratio_mm:.3f} (mm)")
        return lines

    def ratio(self, camera: str) -> tuple[float, float]:
        """raxel's held-out RMS over the best OpenCV solver's, (pixels, mm)."""
        others = [s for s in self.rms_px if s != "raxel"]
        return (self.rms_px["raxel"][camera] / min(self.rms_px[s][camera] for s in others),
                self.rms_mm["raxel"][camera] / min(self.rms_mm[s][camera] for s in others))

    def summary(self) -> dict:
        return {"folds": self.folds, "rms_px": self.rms_px, "rms_mm": self.rms_mm,
                "ratio_to_best_opencv": {c: dict(zip(("px", "mm"), self.ratio(c))) for c in next(iter(self.rms_px.values()))}}


def leave_one_out(rig: Rig, target: Target, robot_poses: RobotPoses, observations: Mapping[str, Mapping[int, object]],
                  options: ExtrinsicOptions = ExtrinsicOptions(), methods=HAND_EYE_METHODS,
                  progress=None, robot_sigma: tuple[float, float] | None = None) -> LeaveOneOut:
    """Hold every robot pose out in turn, calibrate on the rest (raxel, and each OpenCV method as
    it is: its ``ee_from_camera`` and ``base_from_target``), and predict the held-out views' corners.

    A method is scored only on the folds where it found a solution for every camera (the table
    lists it only when it found one in all folds). ``progress(total=..., desc=...)`` is an optional bar;
    ``robot_sigma`` as for :func:`calibrate_eye_in_hand` (the held-out pose is predicted as reported;
    with ``options.correct_joint_offsets`` raxel predicts it through its joints plus the fold's offsets).
    """
    check_observations(observations, rig, target, robot_poses)
    observations = {n: observations[n] for n in rig.names if n in observations}
    held = sorted({int(i) for v in observations.values() for i in v})
    err_px: dict[str, dict[str, list]] = {}
    err_mm: dict[str, dict[str, list]] = {}
    bar = progress(total=len(held), desc="leave one out", unit="fold") if progress else None
    failed: set[str] = set()
    try:
        for i in held:
            train = {n: {j: d for j, d in v.items() if j != i} for n, v in observations.items()}
            res = calibrate_eye_in_hand(rig, target, robot_poses, train, options, methods, robot_sigma)
            solutions = {"raxel": {n: (res.ee_from_camera[n], res.base_from_target) for n in observations}}
            for m in methods:
                if all(m in res.seeds[n] for n in observations):
                    solutions[m] = {n: (res.seeds[n][m].ee_from_camera, res.seeds[n][m].base_from_target)
                                    for n in observations}
                else:
                    failed.add(m)
            seen = {s: robot_poses.pose(i) for s in solutions}
            k = res.extrinsics.kinematic
            if k is not None and k.joint_offsets_deg is not None:  # a new pose is its joints' through the offsets
                row = int(np.flatnonzero(robot_poses.indices == i)[0])
                seen["raxel"] = options.kinematics(robot_poses.joints_rad[row] + np.radians(k.joint_offsets_deg))
            for s, sol in solutions.items():
                for n, views in observations.items():
                    if i not in views:
                        continue
                    px, mm = predict_view(rig[n].model, *sol[n], seen[s], *_view_arrays(target, views[i]))
                    err_px.setdefault(s, {}).setdefault(n, []).append(px)
                    err_mm.setdefault(s, {}).setdefault(n, []).append(mm)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    rms = lambda e: {n: float(np.sqrt(np.mean(np.concatenate(v) ** 2))) for n, v in e.items()}  # noqa: E731
    keep = [s for s in err_px if s not in failed]
    return LeaveOneOut({s: rms(err_px[s]) for s in keep}, {s: rms(err_mm[s]) for s in keep}, len(held))
