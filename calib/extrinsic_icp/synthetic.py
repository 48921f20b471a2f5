"""A simulated robot cell with known truth: cameras around a bin, a robot-held ArUco target.

Used by the tests, ``bench/bench_extrinsic.py`` and the demo. The base frame is the rig frame of
the given rig (the shipped one: bin floor centre, z up). The robot holds the target face up over
the bin; ``ee_from_target`` is a fixed, slightly rotated offset under the flange.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rigs import Rig, Target, invert, load_rig, make_transform, rotvec_to_matrix

from .observations import CornerObservation
from rigs.robot_poses import RobotPoses

__all__ = ["RobotCell", "robot_cell", "default_target", "project_corners", "perturb_poses", "render_captures",
           "render_capture_images", "pose_errors"]


def default_target() -> Target:
    """A 4 x 3 grid of 40 mm DICT_4X4_50 markers, 10 mm apart (190 x 140 mm)."""
    return Target(type="aruco-grid", dictionary="DICT_4X4_50", markers=(4, 3), marker_mm=40.0, separation_mm=10.0,
                  name="robot-target")


@dataclass(frozen=True)
class RobotCell:
    """Ground truth of a simulated cell.

    rig : the true rig (``rig_from_camera`` = base_from_camera)
    target : the robot-held target
    poses : true robot poses (``base_from_ee`` per index, true ``ee_from_target``)
    """

    rig: Rig
    target: Target
    poses: RobotPoses

    def base_from_target(self, index: int) -> np.ndarray:
        return self.poses.base_from_target(index)


def robot_cell(scale: float = 0.25, n_poses: int = 14, seed: int = 0, *, rig: Rig | None = None,
               target: Target | None = None, tilt_deg: float = 25.0, margin_px: float = 8.0,
               max_draws: int | None = None) -> RobotCell:
    """Truth for a cell: ``rig`` (default the shipped 3-camera rig scaled by ``scale``), ``target``
    (default :func:`default_target`) at ``n_poses`` random robot poses over the bin.

    Each pose turns the board about the vertical by up to 180 degrees and tilts it by up to
    ``tilt_deg``; poses are redrawn until every corner is inside every image by ``margin_px``
    (``ValueError`` after ``max_draws`` draws, default 100 + 50 per pose - the shipped rig keeps
    most draws: the cameras do not all see the bin, or the target is too large for them).
    """
    rng = np.random.default_rng(seed)
    rig = (load_rig() if rig is None else rig)
    rig = rig.scaled(scale) if scale != 1 else rig
    target = default_target() if target is None else target
    _, X = target.features()
    w, h = target.size_mm
    centre_t = np.array([w / 2, h / 2, 0.0])
    face_up = np.diag([1.0, -1.0, -1.0])
    ee_from_target = make_transform(rotvec_to_matrix([0.05, -0.03, 0.4]), [-w / 2 + 7.0, -h / 2 - 4.0, 85.0])
    poses = []
    max_draws = 100 + 50 * n_poses if max_draws is None else max_draws
    for _ in range(max_draws):
        if len(poses) == n_poses:
            break
        yaw = rotvec_to_matrix([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
        axis = rng.normal(size=2)
        axis = np.array([*axis / np.linalg.norm(axis), 0.0])
        R = rotvec_to_matrix(axis * np.deg2rad(rng.uniform(5.0, tilt_deg))) @ yaw @ face_up
        c = np.array([0.0, 0.0, 90.0]) + rng.uniform(-1, 1, 3) * np.array([70.0, 50.0, 40.0])
        base_from_target = make_transform(R, c - R @ centre_t)
        ok = True
        for name in rig.names:
            uv = rig.project(name, X @ base_from_target[:3, :3].T + base_from_target[:3, 3])
            ok &= bool(np.isfinite(uv).all() and rig[name].model.in_image(uv, -margin_px).all())
        if ok:
            poses.append(base_from_target @ invert(ee_from_target))
    if len(poses) < n_poses:
        raise ValueError(f"only {len(poses)} of {n_poses} robot poses over the bin show the whole {w:g} x {h:g} mm target "
                         f"to every camera ({', '.join(rig.names)}) after {max_draws} draws: the cameras do not all see "
                         "the bin around (0, 0, 90) mm of the rig frame, or the target is too large for them")
    return RobotCell(rig, target, RobotPoses(np.arange(n_poses), np.array(poses), ee_from_target))


def project_corners(cell: RobotCell, pixel_sigma: float = 0.0, rng=None) -> dict[str, dict[int, CornerObservation]]:
    """Observations of the true corners projected into every camera, with Gaussian pixel noise
    ``pixel_sigma`` (px per axis; also the reported ``sigma_px``, 0.05 px when 0)."""
    rng = np.random.default_rng(rng)
    ids, X = cell.target.features()
    out: dict[str, dict[int, CornerObservation]] = {}
    for name in cell.rig.names:
        views = {}
        for i in cell.poses.indices:
            T = cell.base_from_target(int(i))
            uv = cell.rig.project(name, X @ T[:3, :3].T + T[:3, 3])
            if pixel_sigma > 0:
                uv = uv + rng.normal(scale=pixel_sigma, size=uv.shape)
            views[int(i)] = CornerObservation(ids.copy(), uv, np.full(len(ids), pixel_sigma if pixel_sigma > 0 else 0.05))
        out[name] = views
    return out


def perturb_poses(poses: RobotPoses, rng, *, translation_mm: float = 0.0, rotation_rad: float = 0.0,
                  ee_from_target=None) -> RobotPoses:
    """Robot poses as a robot would report them: every ``base_from_ee`` moved by Gaussian
    translation noise (mm per axis, in the base frame) and rotation noise (rad per axis, about the
    flange); optionally another mount."""
    rng = np.random.default_rng(rng)
    out = []
    for T in poses.base_from_ee:
        dR = rotvec_to_matrix(rng.normal(scale=rotation_rad, size=3)) if rotation_rad > 0 else np.eye(3)
        dt = rng.normal(scale=translation_mm, size=3) if translation_mm > 0 else np.zeros(3)
        out.append(make_transform(T[:3, :3] @ dR, T[:3, 3] + dt))
    return RobotPoses(poses.indices.copy(), np.array(out), poses.ee_from_target if ee_from_target is None else ee_from_target)


def pose_errors(truth_base_from_camera, base_from_camera) -> tuple[float, float]:
    """(position error mm, rotation error deg) of an estimated camera pose against the truth."""
    from rigs import matrix_to_rotvec

    dR = truth_base_from_camera[:3, :3].T @ base_from_camera[:3, :3]
    return (float(np.linalg.norm(base_from_camera[:3, 3] - truth_base_from_camera[:3, 3])),
            float(np.degrees(np.linalg.norm(matrix_to_rotvec(dR)))))


def render_captures(cell: RobotCell, out_dir, rng=None, *, sensor=None, supersample: int = 2, dpi: float = 300.0,
                    poses_file: str | None = "poses.json") -> Path:
    """Render ``CAPDIR/<camera>/NNNN.png`` (16-bit) for every camera and robot pose of ``cell``,
    and (unless ``poses_file`` is None) the robot poses beside them; returns ``out_dir``.
    The folder appears complete or not at all."""
    from rigs.fileio import atomic_dir
    from rigs.robot_poses import write_robot_poses

    out_dir = Path(out_dir)
    with atomic_dir(out_dir) as tmp:
        render_capture_images(cell, tmp, rng, sensor=sensor, supersample=supersample, dpi=dpi)
        if poses_file:
            write_robot_poses(tmp / poses_file, cell.poses)
    return out_dir


def render_capture_images(cell: RobotCell, folder, rng=None, *, sensor=None, supersample: int = 2, dpi: float = 300.0,
                          progress=None) -> None:
    """Write ``folder/<camera>/NNNN.png`` (16-bit, sensor values left-aligned) for every camera and
    robot pose of ``cell`` into an existing (temporary) folder; ``progress(1)`` after each image.
    Every pixel integrates ``supersample`` x ``supersample`` rays; the print is rendered at ``dpi``."""
    from rigs.capture import write_sensor_image
    from rigs.simulate import Sensor, pixel_rays, texture_luminance, view_plane
    from rigs.target import render_target

    rng = np.random.default_rng(rng)
    sensor = Sensor(blur_sigma_px=0.5) if sensor is None else sensor
    rendered = render_target(cell.target, dpi=dpi)
    target_from_plane = invert(rendered.plane_from_target)
    luminance = texture_luminance(rendered.texture, rendered.plane)
    folder = Path(folder)
    for name, cam in cell.rig.cameras.items():
        camera_from_base = invert(cell.rig.rig_from_camera(name))
        rays = pixel_rays(cam.model, supersample)
        for i in cell.poses.indices:
            view = view_plane(rays, camera_from_base @ cell.base_from_target(int(i)) @ target_from_plane, rendered.plane)
            img = sensor.capture(view.sample(luminance, background=0.15), rng)
            write_sensor_image(folder / name / f"{int(i):04d}.png", img, sensor.bit_depth)
            if progress:
                progress(1)
