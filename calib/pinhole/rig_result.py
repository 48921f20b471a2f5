"""The result of a rig calibration and the frame bookkeeping that its joint solvers share
(:mod:`calib.pinhole.multiview` seeds and dispatches, :mod:`calib.pinhole.bundle` and
:mod:`calib.pinhole.opencv_solvers` solve): :class:`RigCalibrationResult`, the frame keys that
match images across cameras (:func:`frame_key`, :func:`sorted_frames`) and the mean of several
estimates of one pose (:func:`mean_transform`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from rigs import PinholeCamera, Rig, RigCamera, invert

from .calibrate import CalibrationResult

__all__ = ["RigCalibrationResult", "frame_key", "sorted_frames", "mean_transform"]


def frame_key(name: str) -> str:
    """Key matching images of one moment across cameras: the last number in the file name
    (``left07`` and ``right07`` -> ``'7'``), or the name itself when it has no number."""
    numbers = re.findall(r"\d+", name)
    return str(int(numbers[-1])) if numbers else name


def sorted_frames(keys) -> list[str]:
    """Frame keys in order: numbers numerically, then names."""
    return sorted(keys, key=lambda k: (0, int(k), "") if k.isdigit() else (1, 0, k))


def mean_transform(Ts: list[np.ndarray]) -> np.ndarray:
    """Chordal mean rotation (SVD) and median translation of several (4, 4) transforms."""
    U, _, Vt = np.linalg.svd(sum(T[:3, :3] for T in Ts))
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = np.median(np.stack([T[:3, 3] for T in Ts]), axis=0)
    return out


@dataclass(frozen=True)
class RigCalibrationResult:
    """Result of :func:`~calib.pinhole.calibrate_rig` (whichever joint solver ran: ``method``).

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
