"""Geometry the wire and harness pipelines consume: 3D curves through triangulated keypoints,
end tangents and wire-end frames, grasp poses, vector-to-vector rotations (PnP lives in
``rigs.pnp``; ``solve_pnp`` is re-exported here).

All lengths in mm; frames are named as in docs/CONVENTIONS.md (``base`` is the robot/rig frame
the points are given in).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from rigs import Rig, make_transform
from rigs.camera import as_points
from rigs.pnp import PNP_METHODS, solve_pnp  # noqa: F401  (moved to rigs.pnp; re-exported)

from .pixels import from_pixels

__all__ = ["Curve", "curve_from_keypoints", "curve_through", "end_tangent", "tangent_angles",
           "wire_end_frame", "grasp_pose", "grasp_clearance_mm", "rotation_between", "solve_pnp", "PNP_METHODS"]


@dataclass(frozen=True)
class Curve:
    """Natural cubic spline through 3D points, parametrised by chord length.

    points : (K, 3) mm, the keypoints (in order along the curve)
    s : (K,) mm, cumulative chord length at each keypoint (s[0] = 0)
    rmse : (K,) mm, triangulation RMSE of each keypoint (NaN when built from points)
    """

    points: np.ndarray
    s: np.ndarray
    rmse: np.ndarray

    def __call__(self, s) -> np.ndarray:
        """(M, 3) mm points at chord parameters ``s`` (M,) mm."""
        return self._spline()(np.asarray(s, dtype=float))

    def derivative(self, s, order: int = 1) -> np.ndarray:
        """(M, 3) d^order point / d s^order at ``s`` (M,) (not normalised; 2 = curvature vector
        for unit speed, zero at both ends of the natural spline)."""
        return self._spline()(np.asarray(s, dtype=float), order)

    def sample(self, n: int = 100) -> np.ndarray:
        """(n, 3) mm points evenly spaced in the chord parameter."""
        return self(np.linspace(0.0, self.s[-1], n))

    @property
    def length_mm(self) -> float:
        """Arc length of the spline, mm (dense sampling)."""
        p = self.sample(1000)
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())

    def _spline(self):
        from scipy.interpolate import CubicSpline

        if not hasattr(self, "_cs"):
            object.__setattr__(self, "_cs", CubicSpline(self.s, self.points, axis=0, bc_type="natural"))
        return self._cs


def curve_through(points, rmse=None) -> Curve:
    """A :class:`Curve` through ``points`` (K, 3) mm, K >= 2, consecutive points distinct."""
    p = as_points(points)
    if len(p) < 2 or not np.isfinite(p).all():
        raise ValueError(f"a curve needs >= 2 finite points, got {len(p)} ({int((~np.isfinite(p).all(1)).sum())} not finite)")
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    if np.any(step <= 0):
        raise ValueError("consecutive curve points coincide")
    s = np.concatenate([[0.0], np.cumsum(step)])
    return Curve(p, s, np.full(len(p), np.nan) if rmse is None else np.asarray(rmse, dtype=float))


def curve_from_keypoints(rig: Rig, keypoints: Mapping[str, np.ndarray], **options) -> Curve:
    """Triangulate keypoints matched across views (e.g. the 4 spline keypoints of a harness segment
    per camera, ``{camera: uv (K, 2)}`` in order along the segment) and pass a natural cubic spline
    through them. Raises ``ValueError`` when a keypoint cannot be triangulated."""
    points, rmse, info = from_pixels(rig, keypoints, return_info=True, **options)
    bad = np.flatnonzero(info.status != 0)
    if bad.size:
        raise ValueError(f"keypoint(s) {bad.tolist()} could not be triangulated: {info.reasons[bad[0]]}")
    return curve_through(points, rmse)


def end_tangent(points, end: str = "last", n_fit: int | None = None) -> np.ndarray:
    """Unit tangent at one end of a curve, pointing out of the curve, by a second-order fit.

    The last ``n_fit`` points (default all, at least 3) are projected onto the two coordinate
    planes that contain the base axis along which the end advances most (x for a wire along x);
    each projection is fitted by a parabola in that coordinate (the second-order fit of the
    wire-insertion paper) and the tangent is the derivative at the end point.

    Parameters
    ----------
    points : (M, 3) mm, ordered along the curve
    end : "last" (tangent pointing beyond points[-1]) or "first" (beyond points[0])
    n_fit : how many points from that end enter the fit
    """
    p = as_points(points)
    if end not in ("first", "last"):
        raise ValueError(f"end must be 'first' or 'last', got {end!r}")
    if end == "first":
        p = p[::-1]
    n = len(p) if n_fit is None else int(n_fit)
    if n < 3 or len(p) < 3:
        raise ValueError(f"a second-order fit needs >= 3 points, got {min(n, len(p))}")
    q = p[-n:]
    advance = q[-1] - q[0]
    k = int(np.argmax(np.abs(advance)))
    if advance[k] == 0:
        raise ValueError("end points do not advance along the curve")
    a = q[:, k]
    t = np.zeros(3)
    t[k] = np.sign(advance[k])
    for j in {0, 1, 2} - {k}:
        t[j] = np.sign(advance[k]) * np.polyval(np.polyder(np.polyfit(a, q[:, j], 2)), a[-1])
    return t / np.linalg.norm(t)


def tangent_angles(tangent) -> tuple[float, float]:
    """The two angles of a wire-end tangent (wire-insertion paper, Eqs. 16-17), radians.

    ``alpha = atan2(t_y, t_x)``: angle of the projection onto the xy plane, from x;
    ``beta = atan2(t_z, t_x)``: angle of the projection onto the xz plane, from x.
    """
    t = np.asarray(tangent, dtype=float).reshape(3)
    return float(np.arctan2(t[1], t[0])), float(np.arctan2(t[2], t[0]))


def wire_end_frame(origin, tangent, label_normal) -> np.ndarray:
    """``base_from_wire_end`` (4, 4): x along the tangent, z the label normal projected onto the
    plane orthogonal to x, y = z cross x; origin at ``origin`` (3,) mm."""
    x = np.asarray(tangent, dtype=float).reshape(3)
    x = x / np.linalg.norm(x)
    n = np.asarray(label_normal, dtype=float).reshape(3)
    z = n - np.dot(n, x) * x
    if np.linalg.norm(z) < 1e-9 * max(np.linalg.norm(n), 1e-300):
        raise ValueError("label normal is parallel to the tangent: the wire-end frame is undefined")
    z /= np.linalg.norm(z)
    return make_transform(np.column_stack([x, np.cross(z, x), z]), origin)


def grasp_pose(connector_mm, next_mm, *, base_z=(0.0, 0.0, 1.0), fraction: float = 2 / 3) -> np.ndarray:
    """``base_from_grasp`` (4, 4) between a connector point and the next keypoint (harness paper 2.4).

    z is fixed to the base z; x points from the connector towards the next keypoint, projected
    onto the plane orthogonal to z; y = z cross x. The grasp point lies ``fraction`` (2/3) of the
    way from the connector point to the next keypoint.
    """
    p0 = np.asarray(connector_mm, dtype=float).reshape(3)
    p1 = np.asarray(next_mm, dtype=float).reshape(3)
    z = np.asarray(base_z, dtype=float).reshape(3)
    z = z / np.linalg.norm(z)
    v = p1 - p0
    x = v - np.dot(v, z) * z
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("the two points are aligned with base z: the grasp direction is undefined")
    x /= np.linalg.norm(x)
    return make_transform(np.column_stack([x, np.cross(z, x), z]), p0 + fraction * v)


def grasp_clearance_mm(base_from_grasp, connector_mm, gripper_width_mm: float) -> float:
    """How far the gripper's jaws stay from the connector point, mm (harness paper's width check).

    The jaws (``gripper_width_mm`` wide along the grasp x axis, i.e. along the harness) are
    centred on the grasp point; the clearance is the distance along x from the connector point
    to the nearer jaw edge, ``|x . (connector - grasp)| - gripper_width_mm / 2``. Negative: the
    jaws would close on the connector - the grasp is too close to it and must be rejected or
    moved along the harness.
    """
    T = np.asarray(base_from_grasp, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"base_from_grasp must be (4, 4), got {T.shape}")
    if not gripper_width_mm > 0:
        raise ValueError(f"gripper_width_mm must be > 0, got {gripper_width_mm}")
    c = np.asarray(connector_mm, dtype=float).reshape(3)
    return float(abs(np.dot(T[:3, 0], c - T[:3, 3])) - gripper_width_mm / 2)


def rotation_between(a, b) -> np.ndarray:
    """Rotation vector (3,) radians of the smallest rotation taking direction ``a`` onto ``b``
    (live-line paper Eqs. 8-10: axis a x b / |a x b|, angle atan2(|a x b|, a . b)); for opposite
    vectors the axis is any vector orthogonal to ``a``."""
    a = np.asarray(a, dtype=float).reshape(3)
    b = np.asarray(b, dtype=float).reshape(3)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        raise ValueError("rotation_between needs non-zero vectors")
    a, b = a / na, b / nb
    c = np.cross(a, b)
    s = np.linalg.norm(c)
    angle = np.arctan2(s, np.dot(a, b))
    if s < 1e-12:
        if np.dot(a, b) > 0:
            return np.zeros(3)
        helper = np.eye(3)[np.argmin(np.abs(a))]
        c = np.cross(a, helper)
        s = np.linalg.norm(c)
    return c / s * angle
