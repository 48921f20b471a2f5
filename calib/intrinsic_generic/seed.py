"""Pinhole seed: OpenCV ``calibrateCamera`` on a subsample of the dense correspondences.

It gives the screen poses that the generic solve starts from (free poses), the best OpenCV
12-coefficient model of the same data for comparison, and the test that refuses parallel poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import PinholeCamera, rotvec_to_matrix

from .observations import Observations

__all__ = ["PinholeSeed", "pinhole_seed", "max_relative_tilt_deg", "stage_offsets"]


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
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera([obj[i] for i in usable], [img[i] for i in usable], (w, h),
                                                     None, None, flags=flags, criteria=crit)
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
    return PinholeSeed(camera, R, t, float(rms), planar_t, planar_R)


def max_relative_tilt_deg(R: np.ndarray) -> float:
    """Largest rotation angle (degrees) between any two poses ``R`` (K, 3, 3) (NaN poses skipped)."""
    R = R[np.isfinite(R).all(axis=(1, 2))]
    rel = np.einsum("aji,bjk->abik", R, R)
    cos = np.clip((np.trace(rel, axis1=2, axis2=3) - 1) / 2, -1, 1)
    return float(np.degrees(np.arccos(cos)).max()) if len(R) else 0.0
