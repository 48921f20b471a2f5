"""A simulated eye-in-hand cell with known truth: a camera on the flange, a static ChArUco board.

Used by the tests and ``bench/bench_hand_eye.py``. The board lies on the table (base frame z up);
the robot looks at it from ``distance_mm`` (+-25 %) with the camera tilted up to ``tilt_deg`` off
the board normal and rolled about its axis by up to +-90 degrees; every corner is inside the
image. The camera is ``ee_from_camera`` off the flange (a 60 mm lever, a few degrees off axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import PinholeCamera, Rig, RigCamera, Target, invert, look_at, make_transform, rotvec_to_matrix
from rigs.robot_poses import RobotPoses

from .observations import CornerObservation

__all__ = ["HandEyeCell", "hand_eye_cell", "observe"]


@dataclass(frozen=True)
class HandEyeCell:
    """Truth: ``rig`` (models; ``rig_from_camera`` = ``ee_from_camera``), the board, its
    ``base_from_target`` and the true robot poses (mm)."""

    rig: Rig
    target: Target
    base_from_target: np.ndarray
    poses: RobotPoses

    def ee_from_camera(self, name: str) -> np.ndarray:
        return self.rig.rig_from_camera(name)


def hand_eye_cell(n_poses: int = 20, seed: int = 0, *, distance_mm: float = 450.0, tilt_deg: float = 35.0,
                  square_mm: float = 40.0, baseline_mm: float = 0.0, margin_px: float = 10.0) -> HandEyeCell:
    """A RealSense-like 1280 x 720 pinhole (f = 920 px, mild distortion) on the flange looking at a
    7 x 5 ChArUco board of ``square_mm`` squares (markers 0.8 of it, DICT_5X5_100) from ``n_poses``
    random robot poses. ``baseline_mm`` > 0 adds a second camera "right", that far along the
    first one's x axis and turned 2 degrees towards it (a binocular head)."""
    rng = np.random.default_rng(seed)
    model = PinholeCamera((1280, 720), [[920.0, 0, 640.5], [0, 920.0, 359.5], [0, 0, 1]], [0.08, -0.15, 0.0005, -0.0003, 0.05])
    ee_from_camera = make_transform(rotvec_to_matrix([0.03, -0.05, 1.2]), [35.0, -48.0, 62.0])
    cameras = {"cam": RigCamera("cam", model, ee_from_camera)}
    if baseline_mm > 0:
        right = ee_from_camera @ make_transform(rotvec_to_matrix([0.0, np.deg2rad(-2.0), 0.0]), [baseline_mm, 0.0, 0.0])
        cameras["right"] = RigCamera("right", model, right)
    rig = Rig(cameras, "simulated eye-in-hand")
    target = Target(type="charuco", dictionary="DICT_5X5_100", markers=(7, 5), square_mm=square_mm,
                    marker_mm=0.8 * square_mm,
                    name="hand-eye-board")
    _, X = target.features()
    centre = X.mean(axis=0)
    base_from_target = make_transform(rotvec_to_matrix([0.0, 0.0, 0.3]) @ np.diag([1.0, -1.0, -1.0]), [520.0, -80.0, 10.0])
    c_base = base_from_target[:3, :3] @ centre + base_from_target[:3, 3]
    poses = []
    while len(poses) < n_poses:
        axis = rng.normal(size=3)
        axis[2] = 0.0
        axis /= np.linalg.norm(axis)
        view = rotvec_to_matrix(axis * np.deg2rad(rng.uniform(5.0, tilt_deg))) @ np.array([0.0, 0.0, 1.0])
        eye = c_base + view * distance_mm * rng.uniform(0.75, 1.25)
        aim = c_base + rng.normal(scale=30.0, size=3) * [1, 1, 0]
        roll = rng.uniform(-np.pi / 2, np.pi / 2)
        base_from_camera = look_at(eye, aim, up=(np.cos(roll), np.sin(roll), 0.0))
        base_from_ee = base_from_camera @ invert(ee_from_camera)
        ok = True
        for cam in cameras.values():
            camera_from_target = invert(base_from_ee @ cam.rig_from_camera) @ base_from_target
            uv = model.project(X @ camera_from_target[:3, :3].T + camera_from_target[:3, 3])
            ok &= bool(np.isfinite(uv).all() and model.in_image(uv, -margin_px).all())
        if ok:
            poses.append(base_from_ee)
    return HandEyeCell(rig, target, base_from_target, RobotPoses(np.arange(n_poses), np.array(poses), np.eye(4)))


def observe(cell: HandEyeCell, pixel_sigma: float, rng=None) -> dict[str, dict[int, CornerObservation]]:
    """The true corners of every view projected into every camera, with Gaussian pixel noise
    ``pixel_sigma`` (px per axis; also the reported ``sigma_px``)."""
    rng = np.random.default_rng(rng)
    ids, X = cell.target.features()
    out = {}
    for name in cell.rig.names:
        views = {}
        for i, B in zip(cell.poses.indices, cell.poses.base_from_ee):
            T = invert(cell.ee_from_camera(name)) @ invert(B) @ cell.base_from_target
            uv = cell.rig[name].model.project(X @ T[:3, :3].T + T[:3, 3])
            uv = uv + rng.normal(scale=pixel_sigma, size=uv.shape)
            views[int(i)] = CornerObservation(ids.copy(), uv, np.full(len(ids), pixel_sigma))
        out[name] = views
    return out
