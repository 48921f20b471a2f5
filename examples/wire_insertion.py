"""wire-insertion: the pose of a gripper-held wire's end and its label, from one camera moved by
the robot (switchgear wiring with the label facing up).

The library calls, in order::

    axis = triangulate.extract_wire(image / max_dn)                  # Algorithm 1, per image
    label = triangulate.label_position(triangulate.label_features(image, axis))   # Algorithm 2
    uv0, uv1 = triangulate.match_columns(axis0, axis1)               # one camera moved along its y
    points = triangulate.parallel_baseline(uv0, uv1, focal_px=f, principal_point=c, baseline_mm=70)
    tangent = triangulate.end_tangent(points, "last", n_fit)         # quadratic fit at the end
    sigma_s = triangulate.wire_end_frame(points[-1], tangent, toward_camera)
    sigma_w = triangulate.wire_end_frame(points[-1], tangent, triangulate.label_normal(label))

and the same end from ``triangulate.two_view`` (general two-view, optimal correction),
``triangulate.closest_point`` over the rays of three robot poses (n-ray, the ideal camera poses),
and ``triangulate.from_robot_poses`` over the same rays placed by what a cell knows: the robot's
reported flange poses (with its pose noise) and the camera's calibrated hand-eye ``ee_from_camera``
(``raxel calib extrinsic --eye-in-hand``) instead of an ideal 70 mm translation; its errors are
in the robot base frame (expressed in camera 0's axes), where the gripper acts. The images are
rendered by :mod:`examples.scenes`; nothing is learned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import Rig, RigCamera, invert, make_transform, rotate_vectors, rotvec_to_matrix, transform_points
from rigs.robot_poses import RobotPoses
from rigs.simulate import Sensor
from triangulate import (
    LABEL_POSITIONS, WireAxis, closest_point, end_tangent, extract_wire, from_robot_poses, label_features, label_normal,
    label_position, match_columns, parallel_baseline, tangent_angles, two_view, view_name, wire_end_frame,
)

from .scenes import WireScene, render_wire, wire_scene

__all__ = ["WireEstimate", "WireInsertionResult", "run", "report", "table", "write_overlay"]

SENSOR = Sensor(exposure=0.75, vignetting=0.1, blur_sigma_px=0.5)
#: the camera on the flange (true): 60 mm ahead of the flange, offset and turned
EE_FROM_CAMERA = make_transform(rotvec_to_matrix([0.02, -0.04, 1.57]), [30.0, -45.0, 60.0])


def _perturbed(T, rng, sigma_mm: float, sigma_deg: float) -> np.ndarray:
    """``T @ [exp(w) | dt]``: Gaussian rotation (deg per axis) and translation (mm per axis)."""
    return T @ make_transform(rotvec_to_matrix(np.deg2rad(rng.normal(scale=sigma_deg, size=3))),
                              rng.normal(scale=sigma_mm, size=3))

@dataclass(frozen=True)
class WireEstimate:
    """One method's result, camera-0 frame (mm): axis points (n, 3), the end point, the unit end
    tangent, and the frames ``camera_from_sigma_s`` / ``camera_from_sigma_w`` (4, 4)."""

    points: np.ndarray
    end: np.ndarray
    tangent: np.ndarray
    sigma_s: np.ndarray
    sigma_w: np.ndarray


@dataclass(frozen=True)
class WireInsertionResult:
    scene: WireScene
    images: list
    axes: list
    label: str
    features: object
    estimates: dict  # method name -> WireEstimate
    truth: WireEstimate


def _estimate(points: np.ndarray, label: str, n_fit: int) -> WireEstimate:
    tangent = end_tangent(points, "last", n_fit)
    end = points[-1]
    return WireEstimate(points, end, tangent, wire_end_frame(end, tangent, LABEL_POSITIONS["centred"]),
                        wire_end_frame(end, tangent, label_normal(label)))


def run(seed: int = 0, *, scale: float = 0.25, label: str | None = None, n_fit: int = 120,
        gradient: float = 0.3, shadow: float = 0.25, band: float = 0.3, hand_eye=None,
        hand_eye_error: tuple[float, float] = (0.1, 0.02), robot_sigma: tuple[float, float] = (0.05, 0.01)
        ) -> WireInsertionResult:
    """Simulate the scene (seeded), extract, decide the label, triangulate by four methods.

    ``n_fit``: axis samples (columns) of the quadratic end fit, scaled with ``scale`` from 0.25.
    ``hand_eye``: the calibrated ``ee_from_camera`` (4, 4) mm of the flange camera whose truth is
    :data:`EE_FROM_CAMERA`; None draws one ``hand_eye_error`` (mm, deg per axis) off the truth.
    ``robot_sigma``: (mm, deg per axis) noise of the robot's reported flange poses.
    """
    rng = np.random.default_rng(seed)
    scene = wire_scene(rng, scale=scale, label=label, gradient=gradient, shadow=shadow, band=band)
    images = [render_wire(scene, k, rng, sensor=SENSOR) for k in range(len(scene.base_from_camera))]
    axes: list[WireAxis] = []
    for k, img in enumerate(images):
        try:
            axes.append(extract_wire(img / SENSOR.max_dn))
        except ValueError as err:
            raise ValueError(f"image {k}: {err}") from None
        if axes[-1].stopped != "threshold":
            raise ValueError(f"image {k}: the wire end is not in the image")
    features = label_features(images[0] / SENSOR.max_dn, axes[0])
    decided = label_position(features)
    matched = [np.vstack([uv, a.end_uv]) for uv, a in zip(match_columns(*axes), axes)]
    cam = scene.camera
    n_fit = max(8, int(round(n_fit * scale / 0.25)))
    est = {}
    p = parallel_baseline(matched[0], matched[1], focal_px=cam.K[0, 0], principal_point=cam.K[:2, 2],
                          baseline_mm=scene.baseline_mm)
    est["parallel Z = f b / d"] = _estimate(p, decided, n_fit)
    p, _ = two_view(cam, cam, invert(scene.camera_from_camera0(1)), matched[0], matched[1])
    est["two-view (optimal)"] = _estimate(p, decided, n_fit)
    origins, directions = [], []
    for k, uv in enumerate(matched):
        o, d = cam.pixel_to_ray(uv)
        origins.append(transform_points(scene.base_from_camera[k], o))
        directions.append(rotate_vectors(scene.base_from_camera[k], d))
    p_base, _ = closest_point(np.stack(origins, axis=1), np.stack(directions, axis=1))
    est[f"n-ray ({len(matched)} poses)"] = _estimate(transform_points(invert(scene.base_from_camera[0]), p_base), decided, n_fit)
    ee_from_camera = _perturbed(EE_FROM_CAMERA, rng, *hand_eye_error) if hand_eye is None else np.asarray(hand_eye, float)
    reported = np.stack([_perturbed(T @ invert(EE_FROM_CAMERA), rng, *robot_sigma) for T in scene.base_from_camera])
    rig = Rig({"cam": RigCamera("cam", cam, ee_from_camera)}, "wire camera on the flange")
    p_base, _ = from_robot_poses(rig, RobotPoses(np.arange(len(matched)), reported, np.eye(4)),
                                 {view_name("cam", k): uv for k, uv in enumerate(matched)})
    est[f"robot poses + hand-eye ({len(matched)})"] = _estimate(
        transform_points(invert(scene.base_from_camera[0]), p_base), decided, n_fit)
    t = scene.end_tangent
    truth = WireEstimate(scene.centreline, scene.end_point, t, wire_end_frame(scene.end_point, t, LABEL_POSITIONS["centred"]),
                         wire_end_frame(scene.end_point, t, label_normal(scene.label)))
    return WireInsertionResult(scene, images, axes, decided, features, est, truth)


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def report(result: WireInsertionResult) -> dict:
    """Errors against the truth per method: end point (mm), tangent angles alpha / beta
    (Eqs. 16-17, in the base frame, deg), the axes of Sigma_w (deg)."""
    T0 = result.scene.base_from_camera[0]
    ta, tb = tangent_angles(rotate_vectors(T0, result.truth.tangent))
    out = {"label": result.label, "label_truth": result.scene.label, "methods": {}}
    for name, e in result.estimates.items():
        a, b = tangent_angles(rotate_vectors(T0, e.tangent))
        out["methods"][name] = {
            "end_mm": float(np.linalg.norm(e.end - result.truth.end)),
            "alpha_deg": float(np.degrees(a - ta)), "beta_deg": float(np.degrees(b - tb)),
            "tangent_deg": _angle_deg(e.tangent, result.truth.tangent),
            "sigma_w_axes_deg": [_angle_deg(e.sigma_w[:3, i], result.truth.sigma_w[:3, i]) for i in range(3)],
        }
    return out


def table(rep: dict) -> list[str]:
    lines = [f"label: {rep['label']} (truth {rep['label_truth']})",
             f"  {'method':26s} {'end (mm)':>8s} {'d alpha':>8s} {'d beta':>8s} {'tangent':>8s}  Sigma_w x/y/z (deg)"]
    for name, m in rep["methods"].items():
        ax = "/".join(f"{v:.2f}" for v in m["sigma_w_axes_deg"])
        lines.append(f"  {name:26s} {m['end_mm']:8.3f} {m['alpha_deg']:+8.3f} {m['beta_deg']:+8.3f} {m['tangent_deg']:8.3f}  {ax}")
    return lines


def write_overlay(result: WireInsertionResult, path) -> None:
    """PNG of the first two images with the traced edges, the axis, the end and the label decision."""
    from .plots import figure, save_figure

    fig, axs = figure(1, 2, (13, 5))
    for k, ax in enumerate(axs[0]):
        a = result.axes[k]
        ax.imshow(result.images[k], cmap="gray", interpolation="nearest")
        ax.plot(a.columns, a.top, "c-", lw=0.8, label="edges")
        ax.plot(a.columns, a.bottom, "c-", lw=0.8)
        ax.plot(a.columns, a.centre, "y-", lw=0.8, label="axis w_c")
        ax.plot(*a.end_uv, "r+", ms=14, mew=2, label="end")
        ax.set_title(f"pose {k} ({'+' if k else ''}{[0, result.scene.baseline_mm, result.scene.baseline_mm / 2][k]:g} mm along y)"
                     + (f"; label: {result.label}" if k == 0 else ""), fontsize=10)
        ax.legend(loc="upper right", fontsize=8)
    save_figure(fig, path)
