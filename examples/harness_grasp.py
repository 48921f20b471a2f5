"""harness-grasp: 6D grasp poses of harness segments in a bin seen by three cameras.

The library calls per bin configuration::

    sel = triangulate.drop_inconsistent_views(rig, detections, sigma_px)   # closest_point + RMSE;
                                                                          # drops the wrong view
    base_from_grasp = triangulate.grasp_pose(sel.points[0], sel.points[1])  # x on the bin plane,
                                                                          # z = base z, 2/3 of the way
    ok = triangulate.grasp_clearance_mm(base_from_grasp, sel.points[0], GRIPPER_WIDTH_MM) >= 0

The keypoint detections stand in for the paper's spline network: the true keypoints projected by
the shipped Pi HQ rig's (non-central) models, with Gaussian noise, and in some configurations one
camera's detections all displaced (:func:`examples.scenes.harness_scene`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import Rig, load_rig
from triangulate import ViewSelection, drop_inconsistent_views, grasp_clearance_mm, grasp_pose

from .scenes import HarnessScene, harness_scene

__all__ = ["GraspTrial", "HarnessGraspResult", "run", "report", "table", "write_overlay",
           "SIGMA_PX", "GRIPPER_WIDTH_MM", "TOLERANCE_MM", "TOLERANCE_DEG"]

SIGMA_PX = 0.5
GRIPPER_WIDTH_MM = 30.0
#: success: position within 2 mm and yaw within 3 deg - about 5 sigma of what 0.5 px of keypoint
#: noise gives (0.3 mm per keypoint at 600 mm; yaw over a first segment of >= 15 mm)
TOLERANCE_MM = 2.0
TOLERANCE_DEG = 3.0


@dataclass(frozen=True)
class GraspTrial:
    scene: HarnessScene
    selection: ViewSelection
    base_from_grasp: np.ndarray
    truth: np.ndarray
    clearance_mm: float
    truth_clearance_mm: float

    @property
    def position_err_mm(self) -> float:
        return float(np.linalg.norm(self.base_from_grasp[:3, 3] - self.truth[:3, 3]))

    @property
    def yaw_err_deg(self) -> float:
        a, b = self.base_from_grasp[:3, 0], self.truth[:3, 0]
        return float(np.degrees(abs(np.arctan2(a[0] * b[1] - a[1] * b[0], a[:2] @ b[:2]))))

    @property
    def accepted(self) -> bool:
        return self.clearance_mm >= 0

    @property
    def success(self) -> bool:
        return self.accepted and self.position_err_mm <= TOLERANCE_MM and self.yaw_err_deg <= TOLERANCE_DEG


@dataclass(frozen=True)
class HarnessGraspResult:
    rig: Rig
    trials: list


def run(seed: int = 0, *, trials: int = 50, scale: float = 0.25, p_wrong: float = 0.3) -> HarnessGraspResult:
    """``trials`` random bin configurations (seeded) on the shipped rig resampled by ``scale``."""
    if trials < 1:
        raise ValueError(f"--trials must be >= 1, got {trials}")
    rng = np.random.default_rng(seed)
    rig = load_rig().scaled(scale)
    out = []
    for _ in range(trials):
        scene = harness_scene(rig, rng, sigma_px=SIGMA_PX, p_wrong=p_wrong)
        sel = drop_inconsistent_views(rig, scene.detections, SIGMA_PX)
        T = grasp_pose(sel.points[0], sel.points[1])
        truth = grasp_pose(scene.keypoints[0], scene.keypoints[1])
        out.append(GraspTrial(scene, sel, T, truth, grasp_clearance_mm(T, sel.points[0], GRIPPER_WIDTH_MM),
                              grasp_clearance_mm(truth, scene.keypoints[0], GRIPPER_WIDTH_MM)))
    return HarnessGraspResult(rig, out)


def report(result: HarnessGraspResult) -> dict:
    t = result.trials
    pos = np.array([x.position_err_mm for x in t])
    yaw = np.array([x.yaw_err_deg for x in t])
    wrong = [x for x in t if x.scene.wrong_camera]
    return {
        "trials": len(t),
        "position_err_mm": {"median": float(np.median(pos)), "p95": float(np.percentile(pos, 95)), "max": float(pos.max())},
        "yaw_err_deg": {"median": float(np.median(yaw)), "p95": float(np.percentile(yaw, 95)), "max": float(yaw.max())},
        "wrong_view": {"configurations": len(wrong),
                       "dropped_correctly": sum(x.selection.dropped == (x.scene.wrong_camera,) for x in wrong),
                       "dropped_falsely": sum(bool(x.selection.dropped) for x in t if not x.scene.wrong_camera)},
        "width_check": {"rejected": sum(not x.accepted for x in t),
                        "agrees_with_truth": sum(x.accepted == (x.truth_clearance_mm >= 0) for x in t)},
        "success": {"count": sum(x.success for x in t), "accepted": sum(x.accepted for x in t),
                    "rate_of_accepted": float(np.mean([x.success for x in t if x.accepted])) if any(x.accepted for x in t) else 0.0,
                    "tolerance_mm": TOLERANCE_MM, "tolerance_deg": TOLERANCE_DEG},
    }


def table(rep: dict) -> list[str]:
    p, y, w, c, s = rep["position_err_mm"], rep["yaw_err_deg"], rep["wrong_view"], rep["width_check"], rep["success"]
    return [f"{rep['trials']} bin configurations, keypoint noise {SIGMA_PX} px, gripper width {GRIPPER_WIDTH_MM:g} mm",
            f"  grasp position error (mm): median {p['median']:.3f}  p95 {p['p95']:.3f}  max {p['max']:.3f}",
            f"  grasp yaw error (deg):     median {y['median']:.3f}  p95 {y['p95']:.3f}  max {y['max']:.3f}",
            f"  wrong view: {w['configurations']} configurations, dropped correctly {w['dropped_correctly']}, "
            f"views dropped without a wrong one {w['dropped_falsely']}",
            f"  width check: {c['rejected']} grasps too close to the connector rejected; agrees with the truth's "
            f"decision in {c['agrees_with_truth']}/{rep['trials']}",
            f"  success (accepted, within {s['tolerance_mm']:g} mm and {s['tolerance_deg']:g} deg): {s['count']}/{s['accepted']} "
            f"accepted grasps ({100 * s['rate_of_accepted']:.0f} %)"]


def write_overlay(result: HarnessGraspResult, path) -> None:
    """PNG: top view of the bin with every configuration's keypoints and grasp, and the first
    configuration's detections and reprojections in each camera."""
    from .plots import figure, save_figure

    names = result.rig.names
    fig, axs = figure(1, 1 + len(names), (5 * (1 + len(names)), 4.5))
    ax = axs[0][0]
    for x in result.trials:
        k = x.scene.keypoints
        ax.plot(k[:, 0], k[:, 1], "-", color="0.6", lw=1)
        ax.plot(k[0, 0], k[0, 1], "s", color="0.3", ms=3)
        g = x.base_from_grasp
        colour = "tab:green" if x.success else ("tab:orange" if not x.accepted else "tab:red")
        ax.arrow(g[0, 3], g[1, 3], 15 * g[0, 0], 15 * g[1, 0], color=colour, width=0.8)
    ax.set_aspect("equal")
    ax.set_xlim(-200, 200)
    ax.set_ylim(-150, 150)
    ax.set_title("bin (rig frame, mm): grasps ok / rejected / off", fontsize=10)
    first = result.trials[0]
    for ax, name in zip(axs[0][1:], names):
        w, h = result.rig[name].model.image_size
        det = first.scene.detections[name]
        back = result.rig.project(name, first.selection.points)
        ax.plot(*det.T, "o", mfc="none", color="tab:red" if name in first.selection.dropped else "tab:blue", label="detections")
        ax.plot(*back.T, "k+", label="triangulated, reprojected")
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_title(f"{name}{' (dropped)' if name in first.selection.dropped else ''}", fontsize=10)
        ax.legend(fontsize=8)
    save_figure(fig, path)
