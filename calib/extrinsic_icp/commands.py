"""``raxel calib extrinsic``: every camera of a rig in the robot base frame from a robot-held target.

``register(cli)`` adds the method to the shared ``raxel calib`` group; heavy libraries are
imported inside the body. Every bad input raises ``ValueError`` naming the file, camera and
images (one line, exit 2 by ``cli.main``'s policy) before anything is written: the report
(summary.json, PNG) is rendered into a temporary folder, the rig is written atomically, and the
report is moved into place last.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["register"]


def register(cli) -> None:
    """Add ``calib extrinsic``."""
    s = cli.calib.add_parser("extrinsic", help="rig poses in the robot base frame from a robot-held ArUco target (ICP)")
    s.add_argument("capdir", metavar="CAPDIR", help="captures: CAPDIR/<camera>/NNNN.png at robot pose index NNNN")
    s.add_argument("--rig", required=True, help="rig TOML with every camera's model (poses are not used)")
    s.add_argument("--target", required=True, help="target TOML (raxel.target) of the robot-held board (with "
                                                   "--eye-in-hand: the static one; a spec string works too)")
    s.add_argument("--robot-poses", required=True, metavar="POSES",
                   help="robot poses: JSON (raxel.robot-poses v1), CSV (index,x,y,z,qw,qx,qy,qz; mm) or the "
                        "UR scripts' text export (.txt: N: Rotation: [rad] Translation: [m])")
    s.add_argument("--ee-from-target", metavar="JSON",
                   help="the mount (target in the flange frame): a JSON file with 'ee_from_target' (4x4 mm); "
                        "required for CSV poses, overrides the poses file's")
    s.add_argument("--estimate-mount", action="store_true",
                   help="also estimate ee_from_target (robot-world hand-eye; needs robot poses rotating about 2+ axes)")
    s.add_argument("--loss", choices=("huber", "cauchy", "linear"), default="huber", help="robust loss of the refinement")
    s.add_argument("--icp-only", action="store_true", help="stop after point-to-line ICP (no joint refinement)")
    s.add_argument("--skip-empty", action="store_true", help="leave out images without target corners instead of failing")
    s.add_argument("--eye-in-hand", action="store_true",
                   help="cameras on the flange, a static target: estimate every ee_from_camera and base_from_target "
                        "(rig frame = flange); seeded by OpenCV's hand-eye solvers, compared by leave-one-out")
    s.add_argument("--robot-sigma-mm", type=float, metavar="MM",
                   help="eye-in-hand: the robot's pose accuracy per axis (mm); with --robot-sigma-deg, every robot pose "
                        "gets a correction with this prior, estimated jointly")
    s.add_argument("--robot-sigma-deg", type=float, metavar="DEG", help="eye-in-hand: the robot's rotation accuracy per axis")
    s.add_argument("--no-leave-one-out", action="store_true",
                   help="eye-in-hand: skip the leave-one-pose-out comparison with OpenCV's hand-eye solvers")
    s.add_argument("-o", "--output", required=True,
                   help="calibrated rig TOML (rig frame = robot base frame; with --eye-in-hand the flange)")
    s.add_argument("--plots", metavar="DIR", help="report folder: summary.json, view_residuals.png "
                                                  "(default OUTPUT_STEM-report beside the rig)")
    s.set_defaults(func=_cmd_calib_extrinsic)


def _mount(args):
    if args.ee_from_target is None:
        return None
    from rigs.fileio import read_json

    data = read_json(args.ee_from_target, "mount file")
    if "ee_from_target" not in data:
        raise ValueError(f"{args.ee_from_target}: no 'ee_from_target' (4x4, mm) in the file")
    return data["ee_from_target"]


def _table(result) -> list[str]:
    lines = [f"{'camera':10s} {'views':>5s} {'corners':>7s} {'ICP iter':>8s} {'RMSE mm':>8s} {'max mm':>8s}  outlier views"]
    for name, c in result.cameras.items():
        out = ", ".join(f"{i} ({r})" for i, r in c.outliers.items()) or "-"
        it = f"{c.icp_iterations}" + ("" if c.icp_converged else "*")
        lines.append(f"{name:10s} {c.n_views:5d} {c.n_corners:7d} {it:>8s} {c.rmse_mm:8.4f} {c.max_mm:8.4f}  {out}")
    return lines


def _cmd_calib_extrinsic(args, cli) -> int:
    if args.eye_in_hand:
        from .hand_eye_command import run_eye_in_hand

        return run_eye_in_hand(args, cli)
    if args.robot_sigma_mm is not None or args.robot_sigma_deg is not None:
        raise ValueError("--robot-sigma-mm / --robot-sigma-deg are used with --eye-in-hand")
    import numpy as np

    from calib import check_outputs
    from rigs import load_rig, load_target
    from rigs.robot_poses import read_robot_poses

    from .calibrate import ExtrinsicOptions, calibrate_extrinsics
    from .detect import detect_captures
    from .report import write_outputs

    out = Path(args.output)
    if out.suffix.lower() != ".toml":
        raise ValueError(f"{out}: the calibrated rig is a TOML file: give -o NAME.toml")
    report = Path(args.plots) if args.plots else out.with_name(out.stem + "-report")
    check_outputs((out, "-o", "file"), (report, "--plots" if args.plots else "-o (its report folder)", "folder"))
    rig = load_rig(args.rig)
    target = load_target(args.target)
    poses = read_robot_poses(args.robot_poses, _mount(args))
    observations = detect_captures(args.capdir, rig, target, cli.progress, indices=poses.indices,
                                   skip_empty=args.skip_empty)
    options = ExtrinsicOptions(estimate_mount=args.estimate_mount, loss=args.loss, refine=not args.icp_only)
    try:
        result = calibrate_extrinsics(rig, target, poses, observations, options)
    except ValueError as err:
        raise ValueError(f"{args.capdir}: {err}") from None

    print(f"{args.capdir}: {len(poses)} robot poses, {len(result.cameras)} cameras, target {target.name!r} "
          f"({target.type}, {target.dictionary})")
    for line in _table(result):
        print(line)
    for name, c in result.cameras.items():
        if c.corners_rejected or c.corners_downweighted:
            rej = ", ".join(f"{k} {v}" for k, v in c.corners_rejected.items()) or "none"
            print(f"  {name}: corners rejected: {rej}; down-weighted by the {args.loss} loss: {c.corners_downweighted}")
    if any(not c.icp_converged for c in result.cameras.values()):
        print(f"  * ICP stopped at {options.icp_iterations} iterations before converging (the refinement continues from there)")
    if options.refine and not result.refine_converged:
        print(f"  warning: the joint refinement stopped after {result.refine_steps} steps without converging")
    if result.mount_estimated:
        d = poses.ee_from_target
        m = result.ee_from_target
        ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3].T @ m[:3, :3]) - 1) / 2, -1, 1)))
        print(f"mount ee_from_target estimated: moved {np.linalg.norm(m[:3, 3] - d[:3, 3]):.3f} mm and {ang:.4f} deg "
              f"from the given one; t = [{', '.join(f'{v:.3f}' for v in m[:3, 3])}] mm")

    calibrated = result.rig(rig)
    cams = {}
    for name, cam in calibrated.cameras.items():
        if name in result.cameras:
            c = result.cameras[name]
            cal = {"method": "extrinsic-icp", "robot_poses": str(Path(args.robot_poses).name), "views": c.n_views,
                   "corners": c.n_corners, "icp_iterations": c.icp_iterations, "rmse_mm": c.rmse_mm, "max_mm": c.max_mm,
                   "outlier_views": len(c.outliers), "mount_estimated": result.mount_estimated}
            cam = type(cam)(cam.name, cam.model, cam.rig_from_camera, cam.model_path, cam.description, cal)
        cams[name] = cam
    calibrated = type(calibrated)(cams, calibrated.description, None)
    summary = dict(result.summary(), rig=str(args.rig), target=str(args.target), robot_poses=str(args.robot_poses),
                   capdir=str(args.capdir), output=str(out), loss=args.loss)

    write_outputs(out, report, summary, calibrated, result)
    print(f"calibrated rig -> {out} (rig frame = robot base frame); report (summary.json, view_residuals.png) in {report}/")
    return 0
