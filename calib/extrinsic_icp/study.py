"""The extrinsic study end to end on a simulated cell (for ``raxel demo``): render robot-held target
images for every camera, detect, calibrate, and compare with the truth."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rigs import Rig, RigCamera, save_rig, save_target

from .calibrate import ExtrinsicOptions, ExtrinsicResult, calibrate_extrinsics
from .synthetic import pose_errors, render_captures, robot_cell

__all__ = ["ExtrinsicStudy", "extrinsic_study"]


@dataclass(frozen=True)
class ExtrinsicStudy:
    """result : ExtrinsicResult; rig : the calibrated rig (models of ``calibration_rig``, poses in the
    base = rig frame); rows : Table 1 per camera with the errors against the truth (dicts);
    capdir : the rendered captures (``CAPDIR/<camera>/NNNN.png``, ``poses.json``)."""

    result: ExtrinsicResult
    rig: Rig
    rows: list[dict]
    capdir: Path

    def table(self) -> list[str]:
        """Table 1 as text lines (with the errors against the truth)."""
        out = [f"{'camera':8s} {'views':>5s} {'corners':>7s} {'ICP it':>6s} {'RMSE mm':>8s} {'max mm':>8s} "
               f"{'pos err mm':>10s} {'rot err deg':>11s}"]
        for r in self.rows:
            out.append(f"{r['camera']:8s} {r['views']:5d} {r['corners']:7d} {r['icp_iterations']:6d} {r['rmse_mm']:8.4f} "
                       f"{r['max_mm']:8.4f} {r['position_error_mm']:10.4f} {r['rotation_error_deg']:11.5f}")
        return out


def extrinsic_study(out_dir, truth_rig: Rig, *, calibration_rig: Rig | None = None, reference_rig: Rig | None = None,
                    n_poses: int = 14, seed: int = 0, supersample: int = 2, estimate_mount: bool = False,
                    progress=None) -> ExtrinsicStudy:
    """Render, detect and calibrate a robot cell whose cameras are ``truth_rig`` (models and poses).

    Parameters
    ----------
    out_dir : folder for ``captures/`` (images, ``poses.json``), ``target.toml`` and ``rig.toml`` (calibrated)
    truth_rig : the true cameras (already at the wanted resolution)
    calibration_rig : the models to calibrate with (e.g. from the pinhole or generic stage;
        same camera names and image sizes); default the true models
    n_poses, seed : robot poses drawn over the bin (default target: 4 x 3 x 40 mm markers)
    supersample : rendering rays per pixel side
    reference_rig : where the cameras truly are in the frames of the calibration models (a
        calibrated model's camera frame is its own, e.g. a raxel model's gauge); default ``truth_rig``
    estimate_mount : also estimate ``ee_from_target``
    progress : optional progress-bar factory for the detection
    """
    from .detect import detect_captures

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cell = robot_cell(scale=1.0, n_poses=n_poses, seed=seed, rig=truth_rig)
    capdir = render_captures(cell, out_dir / "captures", np.random.default_rng(seed), supersample=supersample)
    save_target(cell.target, out_dir / "target.toml")
    models = calibration_rig or Rig({n: RigCamera(n, c.model) for n, c in truth_rig.cameras.items()})
    obs = detect_captures(capdir, models, cell.target, progress, indices=cell.poses.indices)
    result = calibrate_extrinsics(models, cell.target, cell.poses, obs, ExtrinsicOptions(estimate_mount=estimate_mount))
    rig = result.rig(models)
    save_rig(rig, out_dir / "rig.toml")
    rows = []
    for name, c in result.cameras.items():
        dt, dr = pose_errors((reference_rig or truth_rig).rig_from_camera(name), c.base_from_camera)
        rows.append({"camera": name, "views": c.n_views, "corners": c.n_corners, "icp_iterations": c.icp_iterations,
                     "rmse_mm": c.rmse_mm, "max_mm": c.max_mm, "outlier_views": len(c.outliers),
                     "position_error_mm": dt, "rotation_error_deg": dr})
    return ExtrinsicStudy(result, rig, rows, capdir)
