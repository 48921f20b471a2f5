"""Pinhole seed: OpenCV ``calibrateCamera`` on a subsample of the dense correspondences.

It gives the screen poses that the generic solve starts from (free poses), the best OpenCV
12-coefficient model of the same data for comparison, and the test that refuses parallel poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import PinholeCamera, rotvec_to_matrix

from .observations import Observations

__all__ = ["PinholeSeed", "pinhole_seed", "max_relative_tilt_deg", "stage_offsets", "StageAxis", "fit_stage_axis",
           "axis_from_angles"]


@dataclass(frozen=True)
class PinholeSeed:
    """camera : fitted OpenCV model; R (K, 3, 3), t (K, 3) mm: camera_from_screen of every pose
    (for a stage: of the first pose, the others follow from the positions); rms_px : reprojection RMS;
    planar_t (K, 3) mm, planar_R (K, 3, 3): with a stage, the poses of the independent planar-view
    fit (a check of the stage positions and of the poses being parallel)."""

    camera: PinholeCamera
    R: np.ndarray
    t: np.ndarray
    rms_px: float
    planar_t: np.ndarray | None = None
    planar_R: np.ndarray | None = None
    planar_rms_px: float | None = None


def _sample(obs: Observations, k: int, n: int, rng) -> np.ndarray:
    idx = np.flatnonzero(obs.valid[k].ravel())
    return idx if len(idx) <= n else np.sort(rng.choice(idx, n, replace=False))


def stage_offsets(positions_mm, axis) -> np.ndarray:
    """(K, 3) mm: each pose's translation in the first screen's frame, ``(s_k - s_0) * axis``."""
    s = np.asarray(positions_mm, dtype=float)
    a = np.asarray(axis, dtype=float)
    return (s - s[0])[:, None] * (a / np.linalg.norm(a))[None, :]


def pinhole_seed(obs: Observations, *, stage_offsets_mm=None, points_per_pose: int = 1500, seed: int = 0) -> PinholeSeed:
    """Fit OpenCV's rational + thin-prism model (12 coefficients) to subsampled correspondences.

    Free poses: one planar view per pose. With ``stage_offsets_mm`` (K, 3) (a linear stage) all
    poses form one 3D target in the first screen's frame (the known stage geometry), fitted from
    the planar-view intrinsics; the returned poses are then those of that target.
    """
    import cv2

    rng = np.random.default_rng(seed)
    w, h = obs.image_size
    obj, img = [], []
    for k in range(obs.n_poses):
        idx = _sample(obs, k, points_per_pose, rng)
        v, u = np.divmod(idx, w)
        S = obs.screen_mm[k].reshape(-1, 2)[idx]
        obj.append(np.column_stack([S, np.zeros(len(S))]).astype(np.float32))
        img.append(np.column_stack([u, v]).astype(np.float32))
    flags = cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    usable = [i for i, o in enumerate(obj) if len(o) >= 50]
    if len(usable) < 3:
        raise ValueError(f"{obs.source}: fewer than 3 poses with 50 valid pixels; cannot seed the calibration")
    # OpenCV (docs/ARCHITECTURE.md, Optimisers): Zhang's closed-form start and the 12-coefficient model
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera([obj[i] for i in usable], [img[i] for i in usable], (w, h),
                                                     None, None, flags=flags, criteria=crit)
    planar_rms = float(rms)
    if stage_offsets_mm is not None:
        off = np.asarray(stage_offsets_mm, dtype=float)
        obj3 = np.concatenate([o + off[k].astype(np.float32) for k, o in enumerate(obj)])
        img3 = np.concatenate(img)
        planar_t = np.full((obs.n_poses, 3), np.nan)
        planar_R = np.full((obs.n_poses, 3, 3), np.nan)
        for i, rv, tv in zip(usable, rvecs, tvecs):
            planar_t[i] = np.asarray(tv, float).ravel()
            planar_R[i] = rotvec_to_matrix(np.asarray(rv, float).ravel())
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera([obj3], [img3], (w, h), K, dist,
                                                         flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS, criteria=crit)
        R0 = rotvec_to_matrix(np.asarray(rvecs[0], float).ravel())
        t0 = np.asarray(tvecs[0], float).ravel()
        R = np.repeat(R0[None], obs.n_poses, axis=0)
        t = t0[None] + off @ R0.T
    else:
        R = np.full((obs.n_poses, 3, 3), np.nan)
        t = np.full((obs.n_poses, 3), np.nan)
        for i, rv, tv in zip(usable, rvecs, tvecs):
            R[i] = rotvec_to_matrix(np.asarray(rv, float).ravel())
            t[i] = np.asarray(tv, float).ravel()
        planar_t = planar_R = None
    camera = PinholeCamera((w, h), np.asarray(K, float), np.asarray(dist, float).ravel()[:12])
    return PinholeSeed(camera, R, t, float(rms), planar_t, planar_R, planar_rms)


def axis_from_angles(angles_rad) -> np.ndarray:
    """Unit stage direction (3,) in the screen frame, tilted from the normal by ``angles_rad``
    (toward +x, toward +y): ``normalize(tan ax, tan ay, 1)``."""
    a = np.array([np.tan(angles_rad[0]), np.tan(angles_rad[1]), 1.0])
    return a / np.linalg.norm(a)


@dataclass(frozen=True)
class StageAxis:
    """The stage direction estimated from a radially symmetric lens prior.

    axis : (3,) unit vector, screen frame; angles_deg (2,) its tilt from the normal toward +x, +y
    sigma_deg : (2,) standard deviations: the fit's, or half the difference between the central
        and the sliding-pupil lens's estimates where larger (a lens prior is a model)
    rms_px : the lens fit's reprojection RMS with this axis, and ``rms_normal_px`` with the normal
    """

    axis: np.ndarray
    angles_deg: np.ndarray
    sigma_deg: np.ndarray
    rms_px: float
    rms_normal_px: float


#: parameters of the stage-axis lens: fx fy cx cy k1 k2 p1 p2 k3 (OpenCV 5) e1 e2 (pupil) rvec tvec tx ty
_N_LENS = 17


def _project(p, X):
    """Pixels (n, 2) of points X (n, 3) (first screen's frame) through the lens ``p``: OpenCV's
    5-coefficient distortion about the principal point, the ray leaving the optical axis at
    ``e1 tan^2 + e2 tan^4`` of the field angle (a sliding entrance pupil)."""
    fx, fy, cx, cy, k1, k2, p1, p2, k3, e1, e2 = p[:11]
    Xc = X @ rotvec_to_matrix(p[11:14]).T + p[14:17]
    rho2 = Xc[:, 0] ** 2 + Xc[:, 1] ** 2
    s = np.zeros(len(Xc))
    for _ in range(4 if (e1 or e2) else 0):  # the pupil position depends on the field angle it sees
        t2 = rho2 / (Xc[:, 2] - s) ** 2
        s = e1 * t2 + e2 * t2 * t2
    x, y = Xc[:, 0] / (Xc[:, 2] - s), Xc[:, 1] / (Xc[:, 2] - s)
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.column_stack([fx * xd + cx, fy * yd + cy])


def _axis_fit(obj, img, ds, p0, pupil: bool, axis_free: bool = True):
    """Least squares of the lens (and axis tangents) on the stage target; returns the parameters,
    the axis tangents' standard deviations and the RMS (px)."""
    from scipy.optimize import least_squares

    free = np.ones(_N_LENS + 2, bool)
    free[9:11] = pupil
    free[_N_LENS:] = axis_free

    def full(q):
        p = p0.copy()
        p[free] = q
        return p

    def resid(q):
        p = full(q)
        X = obj + ds[:, None] * axis_from_angles(np.arctan(p[_N_LENS:]))[None]
        return (_project(p, X) - img).ravel()

    # scipy TRF (docs/ARCHITECTURE.md, Optimisers): a small dense fit of the numpy projection above;
    # x_scale="jac" evens out pixels, distortion coefficients and the axis tangents
    sol = least_squares(resid, p0[free], method="trf", x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    r = sol.fun
    s2 = float(r @ r) / max(len(r) - int(free.sum()), 1)
    cov = s2 * np.linalg.pinv(sol.jac.T @ sol.jac)
    sd = np.sqrt(np.maximum(np.diag(cov)[-2:], 0)) if axis_free else np.zeros(2)
    return full(sol.x), sd, float(np.sqrt(np.mean(r * r) * 2))


def fit_stage_axis(obs: Observations, positions_mm, seed: PinholeSeed, *, points_per_pose: int = 800,
                   rng_seed: int = 0) -> StageAxis:
    """Estimate the direction a linear stage moves the screen in (two angles) from the lens's
    radial symmetry.

    With parallel poses every pixel's points are affine in the stage position, so any axis
    satisfies collinearity: a wrong axis shears the ray field. A shear moves a pinhole's principal
    point (by ``f tan(angle)``) but neither the centre of its distortion nor the axis its pupil
    slides along, so the field stops being radially symmetric about its principal point. The axis
    is the one with which a radially symmetric lens - OpenCV's 5 coefficients about the principal
    point, and a pupil sliding along the optical axis (``e1 tan^2 + e2 tan^4``) - fits the stage
    target best (``seed`` gives the start: its intrinsics and the target's pose).
    """
    rng = np.random.default_rng(rng_seed)
    w, h = obs.image_size
    s = np.asarray(positions_mm, dtype=float)
    obj, img, ds = [], [], []
    for k in range(obs.n_poses):
        idx = _sample(obs, k, points_per_pose, rng)
        v, u = np.divmod(idx, w)
        S = obs.screen_mm[k].reshape(-1, 2)[idx].astype(float)
        obj.append(np.column_stack([S, np.zeros(len(S))]))
        img.append(np.column_stack([u, v]).astype(float))
        ds.append(np.full(len(S), s[k] - s[0]))
    obj, img, ds = np.concatenate(obj), np.concatenate(img), np.concatenate(ds)
    K, dist = np.asarray(seed.camera.K, float), np.asarray(seed.camera.dist, float).ravel()
    from rigs import matrix_to_rotvec

    p0 = np.zeros(_N_LENS + 2)
    p0[:4] = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    p0[4:9] = dist[:5] if len(dist) >= 5 else 0.0
    p0[11:14], p0[14:17] = matrix_to_rotvec(seed.R[0]), seed.t[0]
    _, _, rms_normal = _axis_fit(obj, img, ds, p0, pupil=False, axis_free=False)
    central, sd_c, _ = _axis_fit(obj, img, ds, p0, pupil=False)
    sliding, sd, rms = _axis_fit(obj, img, ds, central, pupil=True)
    th = np.arctan(sliding[_N_LENS:])
    spread = 0.5 * np.abs(th - np.arctan(central[_N_LENS:]))
    sigma = np.degrees(np.maximum(sd, spread))
    return StageAxis(axis_from_angles(th), np.degrees(th), sigma, rms, rms_normal)


def max_relative_tilt_deg(R: np.ndarray) -> float:
    """Largest rotation angle (degrees) between any two poses ``R`` (K, 3, 3) (NaN poses skipped)."""
    R = R[np.isfinite(R).all(axis=(1, 2))]
    rel = np.einsum("aji,bjk->abik", R, R)
    cos = np.clip((np.trace(rel, axis1=2, axis2=3) - 1) / 2, -1, 1)
    return float(np.degrees(np.arccos(cos)).max()) if len(R) else 0.0
