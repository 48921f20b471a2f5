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
    from rigs.commands import add_response_options

    s = cli.calib.add_parser("extrinsic", help="rig poses in the robot base frame from a robot-held ArUco target (ICP)")
    add_response_options(s)
    s.add_argument("capdir", metavar="CAPDIR", help="captures: CAPDIR/<camera>/NNNN.png at robot pose index NNNN")
    s.add_argument("--rig", required=True, help="rig TOML with every camera's model (poses are not used)")
    s.add_argument("--target", required=True, help="target TOML (raxel.target) of the robot-held board (with "
                                                   "--eye-in-hand: the static one; a spec string works too)")
    s.add_argument("--robot-poses", required=True, metavar="POSES",
                   help="robot poses: JSON (raxel.robot-poses v1), CSV with named columns (index,x,y,z,qw,qx,qy,qz in "
                        "mm; UR x_m,y_m,z_m,rx,ry,rz; ABB q1..q4; KUKA a,b,c: docs/FORMATS.md) or the UR scripts' text "
                        "export (.txt: N: Rotation: [rad] Translation: [m])")
    s.add_argument("--ee-from-target", metavar="JSON",
                   help="the mount (target in the flange frame): a JSON file with 'ee_from_target' (4x4 mm); "
                        "required for CSV poses unless --estimate-mount, overrides the poses file's")
    s.add_argument("--estimate-mount", action="store_true",
                   help="also estimate ee_from_target (robot-world hand-eye seed when no mount is given; needs robot "
                        "poses rotating about 2+ axes)")
    s.add_argument("--robot-sigma-mm", type=float, default=0.5, metavar="MM",
                   help="the robot's positioning accuracy per axis (default 0.5 mm): in the consistency test and the "
                        "prior of --correct-robot-poses")
    s.add_argument("--robot-sigma-deg", type=float, default=0.1, metavar="DEG",
                   help="the robot's orientation accuracy per axis (default 0.1 deg)")
    s.add_argument("--correct-robot-poses", action="store_true",
                   help="estimate a 6-DoF correction of every robot pose jointly, with the prior --robot-sigma-mm/-deg; "
                        "prints Table 1 before and after and the bad poses (beyond 3 sigma)")
    s.add_argument("--correct-joint-offsets", action="store_true",
                   help="instead, estimate a zero offset of every joint (prior --joint-sigma-deg), the poses computed "
                        "from --kinematics and the poses file's joint columns (each reported pose is checked against "
                        "its joints' pose); Table 1 before and after, the offsets with their sigmas")
    s.add_argument("--kinematics", default="ur5e", metavar="ROBOT",
                   help="the robot's DH table for --correct-joint-offsets: ur3e, ur5e (default), ur10e or a "
                        "raxel.robot-kinematics TOML file")
    s.add_argument("--joint-sigma-deg", type=float, default=0.1, metavar="DEG",
                   help="prior of the joint offsets, deg per joint (default 0.1)")
    s.add_argument("--accept-inconsistent", action="store_true",
                   help="write the rig even when the residuals are beyond what the corner noise and the robot accuracy "
                        "predict (they are refused otherwise, with the likely cause)")
    s.add_argument("--loss", choices=("huber", "cauchy", "linear"), default="huber", help="robust loss of the refinement")
    s.add_argument("--icp-only", action="store_true", help="stop after point-to-line ICP (no joint refinement)")
    s.add_argument("--skip-empty", action="store_true",
                   help="leave out images without target corners (the default; kept for old scripts): they are listed, "
                        "and only a camera keeping fewer than 3 views fails")
    s.add_argument("--eye-in-hand", action="store_true",
                   help="cameras on the flange, a static target: estimate every ee_from_camera and base_from_target "
                        "(rig frame = flange); seeded by OpenCV's hand-eye solvers, compared by leave-one-out")
    s.add_argument("--no-leave-one-out", action="store_true",
                   help="eye-in-hand: skip the leave-one-pose-out comparison with OpenCV's hand-eye solvers")
    s.add_argument("-o", "--output", required=True,
                   help="calibrated rig TOML (rig frame = robot base frame; with --eye-in-hand the flange)")
    s.add_argument("--plots", metavar="DIR", help="report folder: summary.json, view_residuals.png "
                                                  "(default OUTPUT_STEM-report beside the rig)")
    s.set_defaults(func=_cmd_calib_extrinsic)
    from .simulate_command import register as register_simulate

    register_simulate(cli)  # raxel simulate target: the scene this command reads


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


def _cv_table(result) -> list[str]:
    rows = [(n, c.cross_validation) for n, c in result.cameras.items() if c.cross_validation]
    if not rows:
        return []
    lines = [f"leave-one-pose-out ({result.cv_folds} folds): each pose's corners predicted by the calibration without it",
             f"{'camera':10s} {'in-sample mm':>12s} {'held-out mm':>11s} {'noise mm':>8s} {'expected mm':>11s} "
             f"{'in-sample px':>12s} {'held-out px':>11s} {'noise px':>8s}  worst pose"]
    for n, cv in rows:
        lines.append(f"{n:10s} {cv['in_sample_rmse_mm']:12.4f} {cv['rmse_mm']:11.4f} {cv['noise_rmse_mm']:8.4f} "
                     f"{cv['expected_rmse_mm']:11.4f} {cv['in_sample_rmse_px']:12.3f} {cv['rmse_px']:11.3f} "
                     f"{cv['noise_rmse_px']:8.3f}  {cv['worst_fold']} ({cv['worst_fold_rmse_mm']:.4f} mm)")
    return lines


def _kinematic_table(result) -> list[str]:
    import numpy as np

    k = result.kinematic
    lines = [f"robot kinematic correction (prior {k.sigma_mm:g} mm, {k.sigma_deg:g} deg per axis): Table 1 before -> after",
             f"{'camera':10s} {'RMSE mm':>8s} {'max mm':>8s} -> {'RMSE mm':>8s} {'max mm':>8s}  camera moved mm"]
    for n, c in result.cameras.items():
        b = k.before[n]
        moved = float(np.linalg.norm(np.asarray(b["base_from_camera"])[:3, 3] - c.base_from_camera[:3, 3]))
        lines.append(f"{n:10s} {b['rmse_mm']:8.4f} {b['max_mm']:8.4f} -> {c.rmse_mm:8.4f} {c.max_mm:8.4f}  {moved:.4f}")
    t = np.linalg.norm(k.translation_mm, axis=1)
    r = np.linalg.norm(k.rotation_deg, axis=1)
    if k.joint_offsets_deg is not None:
        lines[0] = (f"robot joint offsets ({k.kinematics}, prior {', '.join(f'{v:g}' for v in k.joint_prior_deg)} deg): "
                    "Table 1 before -> after")
        lines.insert(1, "  joint offsets deg: " + ", ".join(f"j{j + 1} {q:+.4f} +- {s:.4f}" for j, (q, s) in
                                                       enumerate(zip(k.joint_offsets_deg, k.joint_offsets_sigma_deg))))
        lines.append(f"  the poses move: RMS {np.sqrt(np.mean(t ** 2)):.4f} mm, {np.sqrt(np.mean(r ** 2)):.5f} deg")
        return lines
    lines.append(f"  corrections: RMS {np.sqrt(np.mean(t ** 2)):.4f} mm, {np.sqrt(np.mean(r ** 2)):.5f} deg; "
                 f"largest pose {int(k.indices[np.argmax(k.sigma_units)])} ({k.sigma_units.max():.2f} sigma units)")
    for i, why in k.bad_poses.items():
        lines.append(f"  bad pose {i}: {why}")
    return lines


def _refusal(result, diagnosis, verdict, args) -> str:
    bad = [(n, c.consistency) for n, c in result.cameras.items() if c.consistency and not c.consistency.consistent]
    cams = "; ".join(f"camera {n!r} RMSE {t.rmse_mm:.3g} mm where {t.expected_rmse_mm:.3g} mm is expected "
                     f"(chi-square {t.chi2:.4g} > {t.limit:.4g}, {t.dof} dof)" for n, t in bad)
    return (f"the robot poses do not fit the images ({verdict['normalized_rms']:.1f}x beyond the noise): {cams} from the "
            f"corner noise and the robot accuracy ({args.robot_sigma_mm:g} mm, {args.robot_sigma_deg:g} deg); "
            f"{diagnosis.text()}; no rig written (--accept-inconsistent writes it anyway)")


def _cmd_calib_extrinsic(args, cli) -> int:
    if args.eye_in_hand:
        from .hand_eye_command import run_eye_in_hand

        return run_eye_in_hand(args, cli)
    import numpy as np

    from rigs import load_rig, load_target
    from rigs.commands import response_options
    from rigs.detection import DetectionOptions
    from rigs.robot_poses import read_robot_poses

    from .calibrate import ExtrinsicOptions, calibrate_extrinsics
    from .detect import detect_captures
    from .report import checked_outputs, correction_options, write_outputs
    from .verdict import diagnose_beyond, extrinsic_verdict

    out, report = checked_outputs(args)
    detection = DetectionOptions(**response_options(args))  # checked before any work
    correction = correction_options(args)
    rig = load_rig(args.rig)
    target = load_target(args.target)
    poses = read_robot_poses(args.robot_poses, _mount(args), require_mount=not args.estimate_mount)
    options = ExtrinsicOptions(estimate_mount=args.estimate_mount, loss=args.loss, refine=not args.icp_only,
                               robot_sigma_mm=args.robot_sigma_mm, robot_sigma_deg=args.robot_sigma_deg,
                               **correction)
    observations = detect_captures(args.capdir, rig, target, cli.progress, indices=poses.indices,
                                   min_views=options.min_views, options=detection)
    try:
        result = calibrate_extrinsics(rig, target, poses, observations, options)
    except ValueError as err:
        raise ValueError(f"{args.capdir}: {err}") from None
    diagnosis = diagnose_beyond(result, rig, target, poses, observations, options)
    verdict = extrinsic_verdict(result.cameras, args.robot_sigma_mm, args.robot_sigma_deg, diagnosis=diagnosis,
                                bad_poses=list(result.kinematic.bad_poses) if result.kinematic is not None else None)
    if not result.consistent and not args.accept_inconsistent:
        raise ValueError(f"{args.robot_poses}: {_refusal(result, diagnosis, verdict, args)}")

    print(f"{args.capdir}: {len(poses)} robot poses, {len(result.cameras)} cameras, target {target.name!r} "
          f"({target.type}, {target.dictionary})")
    for cam, paths in observations.skipped.items():
        print(f"  {cam}: target not seen in {len(paths)} image(s), left out: {', '.join(p.name for p in paths)}")
    for line in _table(result):
        print(line)
    for line in _cv_table(result):
        print(line)
    if result.kinematic is not None:
        for line in _kinematic_table(result):
            print(line)
    if not result.consistent:
        print("  warning: the residuals are beyond what the corner noise and the robot accuracy predict "
              "(--accept-inconsistent): " + ", ".join(f"{n} {c.consistency.rmse_mm:.3g} mm > "
                                                      f"{c.consistency.rmse_limit_mm:.3g} mm"
                                                      for n, c in result.cameras.items() if not c.consistency.consistent))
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
        moved = (f"moved {np.linalg.norm(m[:3, 3] - d[:3, 3]):.3f} mm and {ang:.4f} deg from the given one"
                 if poses.mount_given else "no mount given: seeded by robot-world hand-eye")
        print(f"mount ee_from_target estimated: {moved}; t = [{', '.join(f'{v:.3f}' for v in m[:3, 3])}] mm")

    calibrated = result.rig(rig)
    cams = {}
    for name, cam in calibrated.cameras.items():
        if name in result.cameras:
            c = result.cameras[name]
            cal = {"method": "extrinsic-icp", "robot_poses": str(Path(args.robot_poses).name), "views": c.n_views,
                   "corners": c.n_corners, "icp_iterations": c.icp_iterations, "rmse_mm": c.rmse_mm, "max_mm": c.max_mm,
                   "outlier_views": len(c.outliers), "mount_estimated": result.mount_estimated,
                   "robot_poses_corrected": result.kinematic is not None}
            if c.cross_validation:
                cal["loo_rmse_mm"] = c.cross_validation["rmse_mm"]
            cam = type(cam)(cam.name, cam.model, cam.rig_from_camera, cam.model_path, cam.description, cal)
        cams[name] = cam
    calibrated = type(calibrated)(cams, calibrated.description, None)
    summary = dict(result.summary(), rig=str(args.rig), target=str(args.target), robot_poses=str(args.robot_poses),
                   capdir=str(args.capdir), output=str(out), loss=args.loss,
                   robot_sigma_mm=args.robot_sigma_mm, robot_sigma_deg=args.robot_sigma_deg,
                   robot_rotation=poses.rotation, consistent=result.consistent,
                   skipped_images={cam: [p.name for p in paths] for cam, paths in observations.skipped.items()},
                   verdict=verdict)
    from rigs.marker_edges import growth_line, growth_summary

    growth = growth_summary(d for views in observations.values() for d in views.values())
    if growth is not None:
        summary["edge_growth"] = growth
        print(growth_line(growth))

    write_outputs(out, report, summary, calibrated, result)
    print(f"calibrated rig -> {out} (rig frame = robot base frame); report (summary.json, view_residuals.png) in {report}/")
    from rigs.verdict import verdict_line

    print(verdict_line(verdict))
    return 0
