"""Corner observations: per camera, per robot pose index, the target features one image shows.

``observations = {camera name: {pose index: detection}}``; a detection is anything with the
fields of ``rigs.detection.TargetDetection``: ``ids`` (N,) feature ids (``Target.features``),
``uv`` (N, 2) pixels, ``sigma_px`` (N,) pixels, ``rejected`` {feature id: reason}.
:class:`CornerObservation` is that record for data made without the detector (tests, simulations).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

__all__ = ["CornerObservation", "check_observations"]


@dataclass(frozen=True)
class CornerObservation:
    """Features found in one image.

    ids : (N,) int feature ids of the target
    uv : (N, 2) pixels
    sigma_px : (N,) pixels, 1-sigma corner uncertainty (per axis)
    rejected : {feature id: reason} features the detector saw but did not trust
    """

    ids: np.ndarray
    uv: np.ndarray
    sigma_px: np.ndarray
    rejected: dict = field(default_factory=dict)


def check_observations(observations: Mapping[str, Mapping[int, object]], rig, target, robot_poses) -> None:
    """Raise ``ValueError`` naming the camera and pose for observations that cannot be used:
    a camera not in the rig, a pose index the robot poses lack, feature ids that are not on the
    target or appear twice in one view, mismatched array lengths."""
    if not observations:
        raise ValueError("no observations (no camera saw the target)")
    known = set(int(i) for i in target.features()[0])
    poses = set(int(i) for i in robot_poses.indices)
    for name, views in observations.items():
        if name not in rig.cameras:
            raise ValueError(f"camera {name!r} is not in the rig (cameras: {', '.join(rig.names)})")
        missing = sorted(int(i) for i in views if int(i) not in poses)
        if missing:
            raise ValueError(f"camera {name!r}: pose index {', '.join(map(str, missing))} has no robot pose"
                             f" in {robot_poses.path or 'the robot poses'}")
        for i, det in views.items():
            ids = np.asarray(det.ids).ravel()
            uv = np.asarray(det.uv, dtype=float)
            if uv.shape != (len(ids), 2):
                raise ValueError(f"camera {name!r}, pose {i}: uv must be ({len(ids)}, 2), got {uv.shape}")
            sigma = getattr(det, "sigma_px", None)
            if sigma is not None and np.asarray(sigma).size != len(ids):
                raise ValueError(f"camera {name!r}, pose {i}: {len(ids)} ids but {np.asarray(sigma).size} sigma_px")
            u, counts = np.unique(ids.astype(int), return_counts=True)
            if (counts > 1).any():
                raise ValueError(f"camera {name!r}, pose {i}: duplicate feature id(s) {u[counts > 1].tolist()} "
                                 "(two markers with one id in the image?)")
            unknown = sorted(set(u.tolist()) - known)
            if unknown:
                raise ValueError(f"camera {name!r}, pose {i}: feature id(s) {unknown[:5]} are not on the target "
                                 f"{target.name!r} (wrong target file?)")
