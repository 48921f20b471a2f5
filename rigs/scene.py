"""The geometry of a calibrated rig as line segments and points in the rig frame (``raxel show-geometry``).

Pure numpy: :func:`camera_frustum` (the rays of a model's 4 image corners and its centre, any
:class:`~rigs.camera.CameraModel`, central or not - every ray keeps its own origin),
:func:`axes_segments`, :func:`target_corners` (a robot-held target's corners for every robot
pose), the reader of triangulated points (:func:`read_points`; robot poses:
:mod:`rigs.robot_poses`) and :func:`build_scene`, which assembles a :class:`Scene` of named line
and point groups. Drawing and writing are in ``rigs/scene_plots.py``.

Frustum of a camera (``length_mm`` L): each of the 5 rays (corners TL, TR, BR, BL at the image
border ``(-0.5, -0.5) ... (w - 0.5, h - 0.5)``, then the centre pixel ``((w - 1) / 2, (h - 1) / 2)``)
runs from its origin o to ``o + L d`` (d unit, so L is the length along the ray). Segments: the 4
corner rays, the 4 edges of the far quadrilateral, the edges between the 4 corner origins that are
longer than 1 nm (none for a central model) and the centre ray. A corner without a ray (e.g.
outside a raxel model's valid field) is replaced by the first pixel with a ray on the way to the
centre.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .camera import CameraModel, as_points
from .fileio import check_format, read_json
from .robot_poses import RobotPoses
from .transforms import check_transform, rotate_vectors, transform_points

__all__ = ["Frustum", "Lines", "Points", "Label", "Scene", "AXIS_COLORS", "frustum_pixels",
           "camera_frustum", "axes_segments", "target_corners", "read_points", "build_scene"]

#: x red, y green, z blue.
AXIS_COLORS = np.array([[0.85, 0.1, 0.1], [0.1, 0.65, 0.1], [0.1, 0.2, 0.9]])
#: Frustum colours, one per camera in rig order (cycled; matplotlib's tab10 without red/green/blue).
CAMERA_COLORS = np.array([[0.58, 0.40, 0.74], [1.0, 0.50, 0.05], [0.09, 0.75, 0.81], [0.55, 0.34, 0.29],
                          [0.89, 0.47, 0.76], [0.74, 0.74, 0.13], [0.5, 0.5, 0.5]])
#: Target-corner colours, one per robot pose (cycled).
POSE_COLORS = np.array([[0.27, 0.0, 0.33], [0.28, 0.17, 0.48], [0.23, 0.32, 0.55], [0.17, 0.45, 0.56],
                        [0.13, 0.57, 0.55], [0.12, 0.69, 0.51], [0.37, 0.79, 0.38], [0.71, 0.87, 0.17]])
POINT_COLOR = np.array([0.05, 0.05, 0.05])
_MIN_EDGE_MM = 1e-6


@dataclass(frozen=True)
class Frustum:
    """The 5 rays of a camera's frustum in one frame (rig frame in a scene).

    pixels : (5, 2) corners TL, TR, BR, BL, then the centre (a corner moved inward if it had no ray)
    origins : (5, 3) mm, each ray's own origin
    directions : (5, 3) unit
    ends : (5, 3) mm, ``origins + length_mm * directions``
    """

    pixels: np.ndarray
    origins: np.ndarray
    directions: np.ndarray
    ends: np.ndarray

    def segments(self) -> np.ndarray:
        """(K, 2, 3) mm: 4 corner rays, 4 far edges, the non-degenerate near edges, the centre ray."""
        o, e = self.origins, self.ends
        ring = [(i, (i + 1) % 4) for i in range(4)]
        segs = [np.stack([o[i], e[i]]) for i in range(4)]
        segs += [np.stack([e[i], e[j]]) for i, j in ring]
        segs += [np.stack([o[i], o[j]]) for i, j in ring if np.linalg.norm(o[i] - o[j]) > _MIN_EDGE_MM]
        segs.append(np.stack([o[4], e[4]]))
        return np.array(segs)


@dataclass(frozen=True)
class Lines:
    """A named group of segments (K, 2, 3) mm with per-segment colours (K, 3) in 0..1."""

    name: str
    segments: np.ndarray
    colors: np.ndarray


@dataclass(frozen=True)
class Points:
    """A named group of points (N, 3) mm with per-point colours (N, 3) in 0..1."""

    name: str
    xyz: np.ndarray
    colors: np.ndarray


@dataclass(frozen=True)
class Label:
    text: str
    position: np.ndarray


@dataclass(frozen=True)
class Scene:
    """Everything ``raxel show-geometry`` draws, in the rig frame (mm).

    lines : frusta (``frustum CAMERA``), camera axes (``axes CAMERA``), the rig axes (``axes rig``)
    points : target corners (``target pose INDEX``, one group per robot pose) and ``points``
    labels : camera names at the camera origins, ``rig`` at the rig origin
    scale_mm : the frustum length, a natural size for line widths and markers
    """

    lines: tuple[Lines, ...]
    points: tuple[Points, ...]
    labels: tuple[Label, ...]
    scale_mm: float
    title: str = ""

    def segments(self) -> tuple[np.ndarray, np.ndarray]:
        """All segments (K, 2, 3) and their colours (K, 3)."""
        if not self.lines:
            return np.zeros((0, 2, 3)), np.zeros((0, 3))
        return (np.concatenate([g.segments for g in self.lines]), np.concatenate([g.colors for g in self.lines]))

    def all_points(self) -> tuple[np.ndarray, np.ndarray]:
        """All points (M, 3) and their colours (M, 3)."""
        if not self.points:
            return np.zeros((0, 3)), np.zeros((0, 3))
        return np.concatenate([g.xyz for g in self.points]), np.concatenate([g.colors for g in self.points])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo (3,), hi (3,)) mm over every segment end, point and label."""
        segs, _ = self.segments()
        pts, _ = self.all_points()
        xyz = np.concatenate([segs.reshape(-1, 3), pts, np.zeros((0, 3))] + [l.position[None] for l in self.labels])
        xyz = xyz[np.isfinite(xyz).all(axis=1)]
        if not len(xyz):
            return np.full(3, -1.0), np.full(3, 1.0)
        return xyz.min(axis=0), xyz.max(axis=0)


def frustum_pixels(model: CameraModel) -> np.ndarray:
    """(5, 2): the image corners TL, TR, BR, BL (pixel borders, ``-0.5`` and ``w - 0.5``) and the centre."""
    w, h = model.image_size
    return np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5], [(w - 1) / 2, (h - 1) / 2]])


def _rays_with_fallback(model: CameraModel, pixels: np.ndarray, name: str):
    o, d = model.pixel_to_ray(pixels)
    o, d, pixels = o.copy(), d.copy(), pixels.copy()
    ok = np.isfinite(o).all(axis=1) & np.isfinite(d).all(axis=1)
    if not ok[4]:
        raise ValueError(f"camera {name!r}: its model has no ray at the image centre {pixels[4].tolist()}")
    steps = np.linspace(0.0, 1.0, 101)[1:-1]
    for i in np.flatnonzero(~ok):
        path = pixels[i] + steps[:, None] * (pixels[4] - pixels[i])
        po, pd = model.pixel_to_ray(path)
        good = np.flatnonzero(np.isfinite(po).all(axis=1) & np.isfinite(pd).all(axis=1))
        if not len(good):
            raise ValueError(f"camera {name!r}: its model has no ray between corner {pixels[i].tolist()} and the centre")
        pixels[i], o[i], d[i] = path[good[0]], po[good[0]], pd[good[0]]
    return pixels, o, d / np.linalg.norm(d, axis=1, keepdims=True)


def camera_frustum(model: CameraModel, rig_from_camera=None, length_mm: float = 80.0, name: str = "camera") -> Frustum:
    """The frustum rays of ``model`` (see the module docstring) in the frame of ``rig_from_camera``
    (default: the camera frame). Uses ``pixel_to_ray`` origins and directions, so non-central models
    are drawn as they are."""
    if not length_mm > 0:
        raise ValueError(f"frustum length must be > 0 mm, got {length_mm}")
    T = np.eye(4) if rig_from_camera is None else check_transform(rig_from_camera, f"rig_from_camera of {name!r}")
    pixels, o, d = _rays_with_fallback(model, frustum_pixels(model), name)
    o, d = transform_points(T, o), rotate_vectors(T, d)
    return Frustum(pixels, o, d, o + length_mm * d)


def axes_segments(frame_from_axes, length_mm: float) -> np.ndarray:
    """(3, 2, 3): the x, y, z axes of a frame (``frame_from_axes`` 4x4) as segments of ``length_mm``."""
    T = np.asarray(frame_from_axes, dtype=float)
    ends = transform_points(T, length_mm * np.eye(3))
    return np.stack([np.repeat(T[None, :3, 3], 3, axis=0), ends], axis=1)


def target_corners(target_points, ee_from_target, base_from_ee) -> np.ndarray:
    """(P, N, 3) mm: target-frame points (N, 3) seen in the base (rig) frame for every robot pose
    ``base_from_ee`` (P, 4, 4): ``base_from_ee[p] @ ee_from_target @ point``."""
    pts = as_points(target_points, "target points")
    return np.stack([transform_points(T @ np.asarray(ee_from_target, float), pts) for T in np.asarray(base_from_ee, float)])


def read_points(path) -> tuple[list[str], np.ndarray]:
    """Read the triangulated points of ``raxel triangulate`` (points.json, format ``raxel.points`` v1:
    ``"points": {id: {"xyz": [x, y, z] | null, ...}}``, mm, rig frame) for drawing.

    Returns ``(ids, xyz (N, 3))`` of the points that have coordinates (null ``xyz`` - not
    triangulated - is skipped; other fields are ignored). Errors name the file and the id.
    """
    path = Path(path)
    data = read_json(path, "points file")
    check_format(data, path, "raxel.points", (1,))
    frame = data.get("frame", "rig")
    if frame != "rig":
        raise ValueError(f"{path}: points are in frame {frame!r}, expected 'rig'")
    table = data.get("points")
    if not isinstance(table, dict):
        raise ValueError(f"{path}: 'points' must be an object {{id: {{\"xyz\": [x, y, z]}}}}")
    ids, xyz = [], []
    for key, entry in table.items():
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: points.{key} must be an object with 'xyz'")
        value = entry.get("xyz")
        if value is None:
            continue
        try:
            p = np.array([float(v) for v in value]) if isinstance(value, list) else None
        except (TypeError, ValueError):
            p = None
        if p is None or p.shape != (3,) or not np.isfinite(p).all():
            raise ValueError(f"{path}: points.{key}.xyz must be [x, y, z] finite numbers or null, got {value!r}")
        ids.append(str(key))
        xyz.append(p)
    return ids, np.array(xyz, dtype=float).reshape(-1, 3)


def build_scene(rig, length_mm: float = 80.0, target_points=None, robot_poses: RobotPoses | None = None,
                points=None, title: str = "") -> Scene:
    """The scene of ``rig`` (every camera needs ``rig_from_camera``; a ``ValueError`` names the rig file
    otherwise): per camera its frustum (``length_mm`` along each ray) and axes (``length_mm / 2``),
    the rig axes (``length_mm``), the target-frame points ``target_points`` (N, 3) at every pose of
    ``robot_poses`` (both or neither) and the rig-frame ``points`` (N, 3)."""
    if (target_points is None) != (robot_poses is None):
        raise ValueError("target corners need both the target's points and the robot poses")
    transforms = {name: rig.rig_from_camera(name) for name in rig.names}  # fails before drawing anything
    lines, labels = [], []
    for k, (name, T) in enumerate(transforms.items()):
        frustum = camera_frustum(rig[name].model, T, length_mm, name)
        segs = frustum.segments()
        lines.append(Lines(f"frustum {name}", segs, np.repeat(CAMERA_COLORS[k % len(CAMERA_COLORS)][None], len(segs), 0)))
        lines.append(Lines(f"axes {name}", axes_segments(T, length_mm / 2), AXIS_COLORS.copy()))
        labels.append(Label(name, T[:3, 3].copy()))
    lines.append(Lines("axes rig", axes_segments(np.eye(4), length_mm), AXIS_COLORS.copy()))
    labels.append(Label("rig", np.zeros(3)))
    groups = []
    if robot_poses is not None:
        corners = target_corners(target_points, robot_poses.ee_from_target, robot_poses.base_from_ee)
        for k, (index, xyz) in enumerate(zip(robot_poses.indices, corners)):
            groups.append(Points(f"target pose {int(index)}", xyz, np.repeat(POSE_COLORS[k % len(POSE_COLORS)][None], len(xyz), 0)))
    if points is not None:
        pts = as_points(points)
        groups.append(Points("points", pts, np.repeat(POINT_COLOR[None], len(pts), 0)))
    return Scene(tuple(lines), tuple(groups), tuple(labels), float(length_mm), title)
