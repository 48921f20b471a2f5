"""Robot data that cannot be silently wrong: the residuals against what the corner noise and the
robot's accuracy predict, and the misreadings of the robot data that would explain them.

**Prediction.** A corner's point-to-ray distance has two sources: its pixel noise (the detector's
sigma in mm at its distance, ``scale_mm`` per axis, 2 axes across the ray) and the robot's pose
error (translation ``sigma_mm`` per axis in the base frame; rotation ``sigma_rad`` per axis about
the flange, which moves a point at ``rho`` from the flange by ``w x rho``). Across the ray (unit
``d``, projector ``P = I - d d^T``) the expected squared distance is::

    var = 2 scale^2 + 2 sigma_mm^2 + sigma_rad^2 (2 |rho|^2 - |P rho|^2)

**Test.** ``q = sum |r|^2 / sum var`` (the squared ratio of the RMSE to the predicted one) over a
camera's corners is about ``chi2_nu / nu`` with ``nu = min(2 M, 6 V) - 6`` degrees of freedom (M
corners, 2 noise components each; V views, a robot error moving all corners of a view together, 6
per view; the camera pose absorbs 6) - the smaller, conservative count. ``chi2 = nu q`` is held to
the chi-square quantile at ``p`` times ``allowance^2`` (the corner sigma and the stated accuracy
may each be off by that factor). Beyond it the calibration is refused.

**Diagnosis.** Every :class:`Reading` is another interpretation of the same files (translations
x 1000 or / 1000, poses one index early or late, inverted poses, transposed rotations, quaternion
components in the other order, the target at another size, a wrong mount); a caller-supplied
``fit(reading) -> {camera: RMSE mm}`` (the eye-to-hand ICP here; the eye-in-hand mode passes its
own) is re-run for each, and the reading whose residuals pass the test is named.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Mapping

import numpy as np

from rigs.robot_poses import RobotPoses, matrix_to_quaternion, quaternion_to_matrix
from rigs.transforms import invert, make_transform

__all__ = ["Consistency", "Reading", "Diagnosis", "expected_variance_mm2", "consistency", "alternative_readings",
           "diagnose"]


@dataclass(frozen=True)
class Consistency:
    """One camera's residuals against the prediction.

    rmse_mm, expected_rmse_mm : measured and predicted RMS point-to-ray distance (mm)
    chi2, dof, limit : the statistic, its conservative degrees of freedom and the refusal bound
    p : the tail probability of the bound (before the allowance)
    """

    rmse_mm: float
    expected_rmse_mm: float
    chi2: float
    dof: int
    limit: float
    p: float

    @property
    def consistent(self) -> bool:
        return bool(self.chi2 <= self.limit)

    @property
    def rmse_limit_mm(self) -> float:
        """The RMSE at which the camera would reach the bound."""
        return float(self.rmse_mm * np.sqrt(self.limit / self.chi2)) if self.chi2 > 0 else float("inf")

    def summary(self) -> dict:
        return {"rmse_mm": self.rmse_mm, "expected_rmse_mm": self.expected_rmse_mm, "chi2": self.chi2, "dof": self.dof,
                "limit": self.limit, "p": self.p, "consistent": self.consistent}


def expected_variance_mm2(scale_mm, rho_mm, directions, sigma_mm: float, sigma_rad: float) -> np.ndarray:
    """(M,) mm^2: expected squared point-to-ray distance of every corner (module docstring).

    scale_mm : (M,) pixel noise per axis in mm at the corner
    rho_mm : (M, 3) the corner relative to the flange, base frame
    directions : (M, 3) unit ray directions, base frame
    sigma_mm, sigma_rad : the robot's translation (mm per axis) and rotation (rad per axis) accuracy
    """
    rho = np.asarray(rho_mm, dtype=float)
    d = np.asarray(directions, dtype=float)
    across = rho - np.sum(rho * d, axis=1, keepdims=True) * d
    rot = 2.0 * np.sum(rho * rho, axis=1) - np.sum(across * across, axis=1)
    return 2.0 * np.asarray(scale_mm, dtype=float) ** 2 + 2.0 * sigma_mm ** 2 + sigma_rad ** 2 * rot


def consistency(residual_mm, variance_mm2, n_views: int, *, p: float = 1e-6, allowance: float = 2.0) -> Consistency:
    """Chi-square test of one camera's (M,) point-to-ray distances against their (M,) expected
    squared distances (:func:`expected_variance_mm2`), ``n_views`` views (module docstring)."""
    from scipy.stats import chi2 as chi2_dist

    r = np.asarray(residual_mm, dtype=float)
    v = np.asarray(variance_mm2, dtype=float)
    dof = int(max(1, min(2 * len(r), 6 * n_views) - 6))
    stat = float(dof * np.sum(r * r) / np.sum(v))
    limit = float(chi2_dist.isf(p, dof)) * allowance ** 2
    return Consistency(float(np.sqrt(np.mean(r * r))), float(np.sqrt(np.mean(v))), stat, dof, limit, p)


@dataclass(frozen=True, eq=False)
class Reading:
    """One interpretation of the robot data.

    name : short label ("as given", "metres", "index +1", "inverse", "mount", "target size", ...)
    advice : what to change when this reading explains the data
    poses : the robot poses under this reading (``base_from_ee``, mount)
    target_scale : factor on the target's size; marker_only : the factor applies to the marker side
        alone (an ArUco grid's separation kept)
    estimate_mount : estimate the mount (robot-world hand-eye seed) instead of using the given one
    """

    name: str
    advice: str
    poses: RobotPoses
    target_scale: float = 1.0
    marker_only: bool = False
    estimate_mount: bool = False


def _with(poses: RobotPoses, indices, base_from_ee) -> RobotPoses:
    return replace(poses, indices=np.asarray(indices, dtype=int), base_from_ee=np.asarray(base_from_ee, dtype=float),
                   joints_rad=None)


def _reorder_quaternions(T: np.ndarray, order) -> np.ndarray:
    out = T.copy()
    for k, Tk in enumerate(T):
        q = matrix_to_quaternion(Tk[:3, :3])      # the (w, x, y, z) the file was read as
        out[k, :3, :3] = quaternion_to_matrix(q[list(order)])
    return out


def alternative_readings(poses: RobotPoses, *, estimate_mount: bool = False) -> list[Reading]:
    """The misreadings tried by :func:`diagnose` (the target-size ones are searched there)."""
    T = poses.base_from_ee
    idx = poses.indices
    scaled = lambda f: np.array([make_transform(t[:3, :3], t[:3, 3] * f) for t in T])  # noqa: E731
    out = [Reading("metres", "the translations are in metres: name the CSV columns x_m,y_m,z_m (or convert to mm)",
                   _with(poses, idx, scaled(1000.0)), estimate_mount=estimate_mount),
           Reading("translations / 1000", "the translations are 1000x too large (mm under columns that say x_m?)",
                   _with(poses, idx, scaled(0.001)), estimate_mount=estimate_mount)]
    pose_of = {int(i): t for i, t in zip(idx, T)}
    for k in (1, -1):
        keep = [int(i) for i in idx if int(i) + k in pose_of]
        if len(keep) >= 3:
            out.append(Reading(f"index {k:+d}", f"the pose indices are off by one: image NNNN matches the file's robot "
                               f"pose NNNN{k:+d} (renumber the images or the poses)",
                               _with(poses, keep, [pose_of[i + k] for i in keep]), estimate_mount=estimate_mount))
    out.append(Reading("inverse", "the file holds ee_from_base, the inverse of base_from_ee: invert every pose",
                       _with(poses, idx, np.array([invert(t) for t in T])), estimate_mount=estimate_mount))
    out.append(Reading("transposed rotations", "the rotations are transposed (a passive convention, or the conjugate "
                       "quaternion): transpose them", _with(poses, idx, np.array([make_transform(t[:3, :3].T, t[:3, 3])
                                                                                  for t in T])),
                       estimate_mount=estimate_mount))
    if poses.rotation == "quaternion":
        out.append(Reading("quaternion x,y,z,w", "the quaternion columns hold x,y,z,w (scalar last): name them "
                           "qx,qy,qz,qw", _with(poses, idx, _reorder_quaternions(T, (3, 0, 1, 2))), estimate_mount=estimate_mount))
        out.append(Reading("quaternion w last read first", "the quaternion is scalar first but was read scalar last: "
                           "name the columns qw,qx,qy,qz", _with(poses, idx, _reorder_quaternions(T, (1, 2, 3, 0))),
                           estimate_mount=estimate_mount))
    if not estimate_mount:
        out.append(Reading("mount", "the mount ee_from_target is wrong: estimate it (--estimate-mount) or measure it again",
                           poses, estimate_mount=True))
    return out


@dataclass(frozen=True)
class Diagnosis:
    """The readings tried and their per-camera RMSE (mm).

    given : RMSE of the data as given (the same fit, for comparison)
    tried : [(reading, {camera: RMSE mm})] in the order tried
    explains : the reading whose residuals pass every camera's bound, or None
    """

    given: dict[str, float]
    tried: list[tuple[Reading, dict[str, float]]]
    explains: Reading | None

    def text(self) -> str:
        """One phrase: the likely cause (or that none of the readings explains it) and what was tried."""
        worst = lambda r: max(r.values()) if r else float("inf")  # noqa: E731
        tried = ", ".join(f"{rd.name}{_scale_text(rd)} {worst(r):.3g} mm" for rd, r in self.tried)
        if self.explains is not None:
            r = dict(self.tried)[self.explains]
            return (f"the data fit when read as '{self.explains.name}{_scale_text(self.explains)}' (RMSE {worst(r):.3g} "
                    f"mm, consistent): {self.explains.advice}; tried: {tried}")
        best = min(self.tried, key=lambda t: worst(t[1]), default=None)
        hint = (f"; the closest is {best[0].name}{_scale_text(best[0])} ({worst(best[1]):.3g} mm): {best[0].advice}"
                if best is not None and worst(best[1]) < 0.2 * worst(self.given) else "")
        return (f"no single misreading explains it (RMSE as given {worst(self.given):.3g} mm; tried: {tried}){hint}; "
                "check the camera models and the corner detections")

    def summary(self) -> dict:
        return {"given_rmse_mm": self.given, "explains": None if self.explains is None else self.explains.name,
                "tried": [{"reading": rd.name, "target_scale": rd.target_scale, "marker_only": rd.marker_only,
                           "rmse_mm": r} for rd, r in self.tried]}


def _scale_text(reading: Reading) -> str:
    if reading.target_scale == 1.0:
        return ""
    return f" x {reading.target_scale:.4f}" + (" (marker side only)" if reading.marker_only else "")


def diagnose(fit: Callable[[Reading], Mapping[str, float]], poses: RobotPoses, limits_mm: Mapping[str, float], *,
             estimate_mount: bool = False, marker_side: bool = True, target_mm: float | None = None,
             scale_range=(0.5, 2.0)) -> Diagnosis:
    """Try every :func:`alternative_readings` and the target size that fits, with ``fit``.

    Parameters
    ----------
    fit : ``fit(reading) -> {camera: RMSE mm}`` of the calibration under that reading (e.g. PnP +
        ICP per camera; ``inf`` where it cannot run)
    poses : the robot poses as read
    limits_mm : {camera: RMSE bound} (``Consistency.rmse_limit_mm``): a reading explains the data
        when every camera's RMSE is within its bound
    estimate_mount : the calibration estimates the mount (so does every reading)
    marker_side : also search the marker side alone (an ArUco grid, whose separation is a second size)
    target_mm : the target file's marker (or square) side, for the message
    scale_range : the target-size factors searched
    """
    from scipy.optimize import minimize_scalar

    given = dict(fit(Reading("as given", "", poses, estimate_mount=estimate_mount)))
    ok = lambda r: bool(r) and all(r.get(n, np.inf) <= lim for n, lim in limits_mm.items())  # noqa: E731
    tried = []
    for reading in alternative_readings(poses, estimate_mount=estimate_mount):
        tried.append((reading, dict(fit(reading))))
        if ok(tried[-1][1]):
            return Diagnosis(given, tried, reading)
    sizes = []
    for marker_only in (False, True) if marker_side else (False,):
        def cost(log_s, marker_only=marker_only):
            r = fit(Reading("size", "", poses, float(np.exp(log_s)), marker_only, estimate_mount))
            return float(np.sqrt(np.mean(np.square(list(r.values()))))) if r else np.inf

        best = minimize_scalar(cost, bounds=tuple(np.log(scale_range)), method="bounded", options={"xatol": 1e-5})
        s = float(np.exp(best.x))
        what = "the marker side" if marker_only else "the target"
        mm = f" ({s * target_mm:.2f} mm where the file says {target_mm:g} mm)" if target_mm else ""
        reading = Reading("target size", f"{what} is {s:.4f} x the size its file says{mm}: measure the print and correct "
                          "the target file", poses, s, marker_only, estimate_mount)
        sizes.append((reading, dict(fit(reading))))
    if sizes:
        best = min(sizes, key=lambda t: max(t[1].values()))
        tried.append(best)
        if ok(best[1]):
            return Diagnosis(given, tried, best[0])
    return Diagnosis(given, tried, None)
