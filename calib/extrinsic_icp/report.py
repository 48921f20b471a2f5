"""Writing an extrinsic calibration's outputs: the rig and its report folder, so that a failure leaves
neither half-written (used by ``raxel calib extrinsic`` in both modes)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["write_outputs", "checked_outputs", "correction_options"]


def checked_outputs(args) -> tuple[Path, Path]:
    """(rig TOML, report folder) of ``calib extrinsic``'s ``-o`` / ``--plots``, checked before any
    work (both modes), and the robot accuracy options' range."""
    from calib import check_outputs

    out = Path(args.output)
    if out.suffix.lower() != ".toml":
        raise ValueError(f"{out}: the calibrated rig is a TOML file: give -o NAME.toml")
    report = Path(args.plots) if args.plots else out.with_name(out.stem + "-report")
    check_outputs((out, "-o", "file"), (report, "--plots" if args.plots else "-o (its report folder)", "folder"))
    if not (args.robot_sigma_mm > 0 and args.robot_sigma_deg > 0):
        raise ValueError(f"--robot-sigma-mm and --robot-sigma-deg must be > 0, got {args.robot_sigma_mm:g} and "
                         f"{args.robot_sigma_deg:g}")
    return out, report


def correction_options(args) -> dict:
    """The robot-correction fields of ``ExtrinsicOptions`` from ``calib extrinsic``'s options (both
    modes): per-pose corrections, or joint offsets with the kinematics loaded (``--kinematics``)."""
    if not args.correct_joint_offsets:
        return {"correct_robot_poses": args.correct_robot_poses}
    from rigs.kinematics import load_kinematics

    if args.correct_robot_poses:
        raise ValueError("--correct-robot-poses and --correct-joint-offsets are alternatives: give one")
    if not args.joint_sigma_deg > 0:
        raise ValueError(f"--joint-sigma-deg must be > 0, got {args.joint_sigma_deg:g}")
    return {"correct_joint_offsets": True, "kinematics": load_kinematics(args.kinematics),
            "joint_sigma_deg": args.joint_sigma_deg}


def write_outputs(out: Path, report: Path, summary: dict, calibrated, result) -> None:
    """Render the report (summary.json, view_residuals.png of ``result``) into a temporary folder,
    write the rig atomically, then move the report into place."""
    import os
    import shutil
    import tempfile

    from rigs import save_rig
    from rigs.fileio import write_json

    from .plots import plot_view_residuals

    report.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{report.name}.", suffix=".part", dir=report.parent))
    try:
        write_json(tmp / "summary.json", summary)
        plot_view_residuals(result, tmp / "view_residuals.png")
        save_rig(calibrated, out)
        report.mkdir(parents=True, exist_ok=True)
        for f in sorted(tmp.iterdir()):
            os.replace(f, report / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
