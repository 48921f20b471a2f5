"""live-line: the pose of an overhead conductor from a binocular camera (live-line robot).

The library calls, in order::

    line1 = triangulate.fit_line_ransac(pixels_of(mask1), inlier_px, band_bin_px=6)  # RANSAC + LSQ
    line2 = triangulate.fit_line_ransac(pixels_of(mask2), inlier_px, band_bin_px=6)
    line3d, _ = triangulate.line_from_parallel_views(line1, line2, rows, focal_px=f,
                                                     principal_point=c, baseline_mm=b)  # Z = f b / d
    line3d = triangulate.line_from_views(model, model, camera1_from_camera2, line1, line2)  # general
    rvec = triangulate.rotation_between([0, 1, 0], line3d.direction)    # camera y -> conductor
    camera_from_clamp, _ = triangulate.solve_pnp(model, marker_points, marker_uv, "epnp")  # and "sqpnp"

The masks stand in for the paper's segmentation network: rendered from the true conductor with
boundary noise, holes, speckle and false-positive blobs (:func:`examples.scenes.conductor_mask`);
the four marker pixels are their projections with Gaussian noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import invert, matrix_to_rotvec, transform_points
from triangulate import Line2D, Line3D, fit_line_ransac, line_from_parallel_views, line_from_views, rotation_between, solve_pnp

from .scenes import ConductorScene, conductor_mask, conductor_scene

__all__ = ["LiveLineResult", "run", "report", "table", "write_overlay"]

MARKER_SIGMA_PX = 0.3


@dataclass(frozen=True)
class LiveLineResult:
    scene: ConductorScene
    masks: list
    lines: list  # Line2D per camera
    parallel: Line3D
    general: Line3D
    camera_from_clamp: dict  # PnP method -> (4, 4) mm
    marker_uv: np.ndarray


def _oriented(d) -> np.ndarray:
    d = np.asarray(d, dtype=float)
    return d if d[1] >= 0 else -d


def run(seed: int = 0, *, scale: float = 0.25, inlier_px: float = 12.0) -> LiveLineResult:
    """Simulate (seeded), fit both lines, range them both ways, solve the clamp's pose by EPnP
    (the paper's) and by SQPnP (raxel's default; with only four points EPnP's seed can leave the
    Levenberg-Marquardt polish in a wrong local minimum).

    ``inlier_px``: RANSAC inlier distance; a 25 mm conductor at >= 1.2 m is at most ~20 px wide
    at scale 0.25, so 12 px (scaled with ``scale``) keeps all of it and little else.
    """
    rng = np.random.default_rng(seed)
    scene = conductor_scene(rng, scale=scale)
    masks = [conductor_mask(scene, k, rng) for k in (0, 1)]
    thr = inlier_px * scale / 0.25
    lines = []
    for m in masks:
        v, u = np.nonzero(m)
        uv = np.column_stack([u, v]).astype(float)
        lines.append(fit_line_ransac(uv, thr, rng=rng, iterations=300, band_bin_px=6.0))
    cam = scene.camera
    v_lo = max(np.nonzero(m)[0][line.inliers].min() for m, line in zip(masks, lines))
    v_hi = min(np.nonzero(m)[0][line.inliers].max() for m, line in zip(masks, lines))
    rows = np.linspace(v_lo, v_hi, 60)
    parallel, _ = line_from_parallel_views(lines[0], lines[1], rows, focal_px=cam.K[0, 0], principal_point=cam.K[:2, 2],
                                           baseline_mm=scene.baseline_mm)
    general = line_from_views(cam, cam, scene.camera1_from_camera2, lines[0], lines[1])
    X = scene.marker_points
    uv = cam.project(transform_points(scene.camera_from_marker, X)) + rng.normal(0, MARKER_SIGMA_PX, (4, 2))
    poses = {m: solve_pnp(cam, X, uv, m)[0] for m in ("epnp", "sqpnp")}
    return LiveLineResult(scene, masks, lines, parallel, general, poses, uv)


def _rotvec_deg(direction) -> np.ndarray:
    return np.degrees(rotation_between([0.0, 1.0, 0.0], _oriented(direction)))


def report(result: LiveLineResult) -> dict:
    """Distance (camera 1 to the conductor, mm), the rotation vector's x / z components (deg),
    and the clamp pose's translation (mm) and rotation (deg) errors, against the truth."""
    s = result.scene
    truth_d = float(np.linalg.norm(s.point))
    truth_rv = _rotvec_deg(s.direction)
    out = {"truth": {"distance_mm": truth_d, "rotvec_x_deg": truth_rv[0], "rotvec_z_deg": truth_rv[2]}, "methods": {}}
    for name, line in (("triangle similarity", result.parallel), ("general stereo", result.general)):
        rv = _rotvec_deg(line.direction)
        out["methods"][name] = {
            "distance_mm": line.distance_to(np.zeros(3)), "distance_err_mm": line.distance_to(np.zeros(3)) - truth_d,
            "rotvec_x_deg": rv[0], "rotvec_z_deg": rv[2],
            "rotvec_x_err_deg": rv[0] - truth_rv[0], "rotvec_z_err_deg": rv[2] - truth_rv[2],
            "direction_err_deg": float(np.degrees(np.arccos(min(1.0, abs(float(line.direction @ s.direction)))))),
        }
    out["pnp"] = {}
    for method, T in result.camera_from_clamp.items():
        D = invert(s.camera_from_marker) @ T
        out["pnp"][method] = {"translation_err_mm": float(np.linalg.norm(T[:3, 3] - s.camera_from_marker[:3, 3])),
                              "rotation_err_deg": float(np.degrees(np.linalg.norm(matrix_to_rotvec(D[:3, :3]))))}
    out["line_rms_px"] = [line.rms_px for line in result.lines]
    return out


def table(rep: dict) -> list[str]:
    t = rep["truth"]
    lines = [f"truth: distance {t['distance_mm']:.1f} mm, rotation vector x {t['rotvec_x_deg']:.2f} deg, z {t['rotvec_z_deg']:.2f} deg",
             f"  {'ranging':20s} {'distance':>9s} {'error':>8s} {'rv x':>7s} {'err':>7s} {'rv z':>7s} {'err':>7s} {'dir err':>8s}  (mm, deg)"]
    for name, m in rep["methods"].items():
        lines.append(f"  {name:20s} {m['distance_mm']:9.1f} {m['distance_err_mm']:+8.2f} {m['rotvec_x_deg']:7.2f} "
                     f"{m['rotvec_x_err_deg']:+7.3f} {m['rotvec_z_deg']:7.2f} {m['rotvec_z_err_deg']:+7.3f} {m['direction_err_deg']:8.3f}")
    for method, e in rep["pnp"].items():
        lines.append(f"  {method.upper():5s} on the 4 clamp markers ({MARKER_SIGMA_PX} px noise): translation "
                     f"{e['translation_err_mm']:.2f} mm, rotation {e['rotation_err_deg']:.2f} deg")
    return lines


def write_overlay(result: LiveLineResult, path) -> None:
    """PNG of both masks with the RANSAC inliers and fitted lines (and the clamp markers in camera 1)."""
    from .plots import figure, save_figure

    fig, axs = figure(1, 2, (13, 5))
    w, h = result.scene.camera.image_size
    for k, ax in enumerate(axs[0]):
        line: Line2D = result.lines[k]
        ax.imshow(result.masks[k], cmap="gray", interpolation="nearest")
        v, u = np.nonzero(result.masks[k])
        ax.plot(u[~line.inliers], v[~line.inliers], ",", color="tab:red")
        t = np.array([-2 * (w + h), 2 * (w + h)])
        ax.plot(line.point[0] + t * line.direction[0], line.point[1] + t * line.direction[1], "c-", lw=1, label="RANSAC + LSQ")
        if k == 0:
            ax.plot(*result.marker_uv.T, "y+", ms=10, mew=2, label="clamp markers")
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_title(f"camera {k + 1}: mask (outliers red), line rms {line.rms_px:.1f} px", fontsize=10)
        ax.legend(loc="upper right", fontsize=8)
    save_figure(fig, path)
