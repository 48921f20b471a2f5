"""``raxel calib extrinsic --eye-in-hand``: cameras on the flange, a static target (``hand_eye.py``).

Same inputs as the eye-to-hand command (``commands.py``): the rig's models, the target, the robot
poses (any format of ``rigs.robot_poses.read_robot_poses``; the mount options do not apply) and the
captures; writes the rig with ``rig_from_camera = ee_from_camera`` (rig frame = flange) and a report
whose ``summary.json`` holds ``base_from_target``, every OpenCV seed and the leave-one-out table.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["run_eye_in_hand"]


def run_eye_in_hand(args, cli) -> int:
    """The body of ``calib extrinsic --eye-in-hand`` (``args`` of ``commands.register``)."""
    from rigs import load_rig, parse_target
    from rigs.commands import response_options
    from rigs.detection import DetectionOptions
    from rigs.robot_poses import read_robot_poses

    from .calibrate import ExtrinsicOptions
    from .report import checked_outputs, correction_options, write_outputs
    from .detect import detect_captures
    from .hand_eye import calibrate_eye_in_hand, leave_one_out

    for flag, given in (("--ee-from-target", args.ee_from_target), ("--estimate-mount", args.estimate_mount)):
        if given:
            raise ValueError(f"{flag} is for a robot-held target; with --eye-in-hand the target is static and "
                             "base_from_target is estimated")
    out, report = checked_outputs(args)
    detection = DetectionOptions(**response_options(args))  # checked before any work
    correction = {k: v for k, v in correction_options(args).items() if k != "correct_robot_poses"}
    robot_sigma = (args.robot_sigma_mm, args.robot_sigma_deg) if args.correct_robot_poses else None
    rig = load_rig(args.rig)
    target = parse_target(args.target)
    poses = read_robot_poses(args.robot_poses)
    observations = detect_captures(args.capdir, rig, target, cli.progress, indices=poses.indices,
                                   skip_empty=args.skip_empty, options=detection)
    options = ExtrinsicOptions(loss=args.loss, refine=not args.icp_only, robot_sigma_mm=args.robot_sigma_mm,
                               robot_sigma_deg=args.robot_sigma_deg,  # the accuracy enters the verdict's test
                               **correction)
    try:
        result = calibrate_eye_in_hand(rig, target, poses, observations, options, robot_sigma=robot_sigma)
        loo = None if args.no_leave_one_out else leave_one_out(rig, target, poses, observations, options,
                                                               progress=cli.progress, robot_sigma=robot_sigma)
    except ValueError as err:
        raise ValueError(f"{args.capdir}: {err}") from None

    print(f"{args.capdir}: eye-in-hand, {len(poses)} robot poses, {len(result.ee_from_camera)} camera(s), static target "
          f"{target.name!r} ({target.type}, {target.dictionary})")
    print(f"{'camera':10s} {'solver':18s} {'RMS px':>8s}")
    for name, seeds in result.seeds.items():
        for m, s in seeds.items():
            print(f"{name:10s} {m:18s} {s.rms_px:8.3f}" + ("  (seed)" if m == result.seed_method else ""))
        c = result.extrinsics.cameras[name]
        print(f"{name:10s} {'raxel':18s} {result.rms_px[name]:8.3f}  point-to-ray RMSE {c.rmse_mm:.4f} mm, "
              f"{c.n_views} views, {c.n_corners} corners, outlier views: {', '.join(map(str, c.outliers)) or '-'}")
    if robot_sigma is not None:
        worst = sorted(result.pose_corrections.items(), key=lambda kv: -kv[1][0])[:3]
        print(f"robot pose corrections (prior {robot_sigma[0]:g} mm / {robot_sigma[1]:g} deg per axis): largest "
              + ", ".join(f"pose {i} {mm:.3f} mm / {deg:.4f} deg" for i, (mm, deg) in worst)
              + (f"; beyond 3 sigma (bad poses): {', '.join(map(str, result.bad_poses))}" if result.bad_poses else ""))
    k = result.extrinsics.kinematic
    if k is not None and k.joint_offsets_deg is not None:
        print(f"robot joint offsets ({k.kinematics}, prior {', '.join(f'{v:g}' for v in k.joint_prior_deg)} deg): "
              + ", ".join(f"j{j + 1} {q:+.4f} +- {s:.4f} deg" for j, (q, s) in
                          enumerate(zip(k.joint_offsets_deg, k.joint_offsets_sigma_deg))))
    if k is not None:
        print("Table 1 (dual fit, point-to-ray) before -> after the robot correction: " + "; ".join(
            f"{n} {k.before[n]['rmse_mm']:.4f} -> {c.rmse_mm:.4f} mm" for n, c in result.extrinsics.cameras.items()))
    b = result.base_from_target[:3, 3]
    print(f"base_from_target: t = [{', '.join(f'{v:.3f}' for v in b)}] mm")
    if loo is not None:
        print(f"leave-one-pose-out prediction of held-out views ({loo.folds} folds), RMS:")
        for line in loo.table():
            print("  " + line)
    cams = {}
    calibrated = result.rig(rig)
    for name, cam in calibrated.cameras.items():
        if name in result.ee_from_camera:
            c = result.extrinsics.cameras[name]
            cal = {"method": "eye-in-hand", "robot_poses": Path(args.robot_poses).name, "views": c.n_views,
                   "corners": c.n_corners, "rmse_mm": c.rmse_mm, "max_mm": c.max_mm, "rms_px": result.rms_px[name],
                   "outlier_views": len(c.outliers), "seed": result.seed_method,
                   "robot_pose_corrections": robot_sigma is not None,
                   "joint_offsets_corrected": bool(options.correct_joint_offsets)}
            cam = type(cam)(cam.name, cam.model, cam.rig_from_camera, cam.model_path, cam.description, cal)
        cams[name] = cam
    calibrated = type(calibrated)(cams, calibrated.description or "cameras on the robot flange (rig frame = flange)", None)
    from rigs.verdict import verdict_line

    from .verdict import extrinsic_verdict

    verdict = extrinsic_verdict(result.extrinsics.cameras, args.robot_sigma_mm, args.robot_sigma_deg,
                                bad_poses=result.bad_poses if result.extrinsics.kinematic is not None else None)
    summary = dict(result.summary(), rig=str(args.rig), target=str(args.target), robot_poses=str(args.robot_poses),
                   capdir=str(args.capdir), output=str(out), loss=args.loss, robot_sigma_mm=args.robot_sigma_mm,
                   robot_sigma_deg=args.robot_sigma_deg, verdict=verdict)
    if loo is not None:
        summary["leave_one_out"] = loo.summary()
    write_outputs(out, report, summary, calibrated, result.extrinsics)
    print(f"calibrated rig -> {out} (rig frame = the robot flange); report (summary.json, view_residuals.png) in {report}/")
    print(verdict_line(verdict))
    return 0
