"""``raxel triangulate`` and ``raxel validate aruco``: each command's options beside its body.

``register(cli)`` adds them to the command line (see ``cli.CommandLine``).
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["register"]


def register(cli) -> None:
    """Add ``triangulate`` and ``validate aruco`` to ``cli.commands``."""
    s = cli.commands.add_parser("triangulate", help="triangulate keypoints seen by several cameras of a calibrated rig")
    s.add_argument("--rig", required=True, help="calibrated rig TOML (models + rig_from_camera)")
    s.add_argument("keypoints", help="keypoints.json (raxel.keypoints: pixels per camera by id)")
    s.add_argument("-o", "--output", required=True, help="points.json (raxel.points, mm, rig frame)")
    s.add_argument("--max-rmse", type=float, help="robust: drop the worst ray while a point's RMSE exceeds this, mm")
    s.add_argument("--pixel-sigma", type=float,
                   help="keypoint noise, pixels: enters the ray weights and each point's covariance (with models that carry "
                        "calibration covariance, rays are weighted by it and the covariance is always written)")
    s.add_argument("--max-rmse-ratio", type=float, default=5.0,
                   help="flag a point 'inconsistent' when its RMSE exceeds this many times what the keypoint noise "
                        "(--pixel-sigma, else 1 px) predicts (default 5)")
    s.add_argument("--robot-poses", metavar="POSES",
                   help="cameras on the flange (an eye-in-hand rig): keypoints of views CAMERA@POSE_INDEX at these "
                        "robot poses (any robot-poses format); points in the robot base frame")
    s.set_defaults(func=_cmd_triangulate)

    s = cli.commands.add_parser("validate", help="metrology validation of a calibrated rig")
    targets = s.add_subparsers(dest="validate_command", required=True, metavar="TARGET")
    v = targets.add_parser("aruco", help="triangulate an ArUco/ChArUco target's corners and compare its lengths with nominal")
    v.add_argument("--rig", required=True, help="calibrated rig TOML")
    v.add_argument("--target", required=True, help="target spec TOML")
    v.add_argument("capdir", help="captures: CAPDIR/<camera>/<shot>.png (same shot names across cameras)")
    v.add_argument("-o", "--output", required=True, help="report folder")
    v.add_argument("--refine", default="edges", choices=["edges", "subpix", "contour", "none"], help="corner refinement")
    from rigs.commands import add_response_options

    add_response_options(v)
    v.add_argument("--max-rmse", type=float, help="robust: drop the worst ray while a point's RMSE exceeds this, mm")
    v.set_defaults(func=_cmd_validate_aruco)
    from .simulate_command import register as register_simulate

    register_simulate(cli)  # raxel simulate validation: the scene validate aruco reads


def _cmd_triangulate(args, cli) -> int:
    from rigs import load_rig

    import numpy as np

    from . import expected_rmse_mm
    from .keypoint_files import inconsistent, load_keypoints, save_points
    from .pixels import _checked

    if args.pixel_sigma is not None and not args.pixel_sigma > 0:
        raise ValueError(f"--pixel-sigma must be > 0 pixels, got {args.pixel_sigma}")
    if not args.max_rmse_ratio > 0:
        raise ValueError(f"--max-rmse-ratio must be > 0, got {args.max_rmse_ratio}")
    if args.max_rmse is not None and not args.max_rmse > 0:
        raise ValueError(f"--max-rmse must be > 0 mm, got {args.max_rmse}")
    rig = load_rig(args.rig)
    ids, keypoints = load_keypoints(args.keypoints)
    if args.robot_poses:
        from rigs.robot_poses import read_robot_poses

        from .robot_poses import posed_rig

        try:
            rig = posed_rig(rig, read_robot_poses(args.robot_poses, require_mount=False), keypoints)
        except (KeyError, ValueError) as err:
            raise ValueError(f"{args.keypoints}: {err.args[0] if err.args else err} (--robot-poses {args.robot_poses})") from None
    try:
        _checked(rig, keypoints, ids)
    except ValueError as err:
        raise ValueError(f"{args.keypoints}: {err} (rig {args.rig})") from None
    points, rmse, info, cov, uncertainty, note = _solve_with_uncertainty(rig, keypoints, args.pixel_sigma, args.max_rmse)
    sigma = args.pixel_sigma or 1.0
    expected = expected_rmse_mm(rig, keypoints, points, sigma, used=info.used)
    save_points(args.output, ids, points, rmse, info, list(keypoints), cov, expected_rmse_mm=expected,
                max_rmse_ratio=args.max_rmse_ratio, rig=str(args.rig), keypoints=str(args.keypoints), uncertainty=uncertainty,
                robot_poses=args.robot_poses, points_frame="robot base" if args.robot_poses else None)
    ok = (info.status == 0) & np.isfinite(points).all(axis=1)
    bad = ok & inconsistent(rmse, expected, args.max_rmse_ratio)
    frame = " (robot base frame)" if args.robot_poses else ""
    print(f"{int((ok & ~bad).sum())}/{len(ids)} points triangulated{frame}, {int(bad.sum())} inconsistent -> {args.output}")
    print(f"  {note}")
    if bad.any():
        worst = sorted(np.flatnonzero(bad), key=lambda i: -rmse[i] / expected[i])
        listing = ", ".join(f"{ids[i]} (RMSE {rmse[i]:.3f} mm, {rmse[i] / expected[i]:.0f}x)" for i in worst[:8])
        print(f"  inconsistent (RMSE > {args.max_rmse_ratio:g}x the {expected[worst[0]]:.3g} mm that {sigma:g} px of keypoint "
              f"noise predicts; keypoints that do not correspond?): {listing}{' ...' if len(worst) > 8 else ''}")
    return 0


def _solve_with_uncertainty(rig, keypoints, pixel_sigma, max_rmse):
    """Points, rmse, info, covariance (N, 3, 3) mm^2 or None, the ``uncertainty`` record of points.json
    and a line for the user. Rays are weighted by their calibration covariance (+ keypoint noise)
    when every camera's model carries one; otherwise equally, and the covariance is keypoint noise
    only (with ``pixel_sigma``), said so in the record and the line."""
    from . import closest_point, covariance_from_pixels, rays_from_pixels, weighted_from_pixels, without_ray_covariance

    lacking = without_ray_covariance(rig, keypoints)
    noise = f" + {pixel_sigma:g} px keypoint noise" if pixel_sigma else ""
    if not lacking:
        r = weighted_from_pixels(rig, keypoints, pixel_sigma or 0.0, max_rmse_mm=max_rmse)
        record = {"weights": "calibration", "covariance_includes": ["calibration"] + (["keypoint noise"] if pixel_sigma else []),
                  "pixel_sigma": pixel_sigma, "cameras_without_covariance": []}
        note = (f"rays weighted by 1 / their variance at the point (calibration covariance{noise}); covariance_mm2 per point"
                + ("" if pixel_sigma else " (calibration only: give --pixel-sigma to add the keypoint noise)"))
        return r.points, r.rmse, r.info, r.covariance, record, note
    origins, directions = rays_from_pixels(rig, keypoints)
    points, rmse, info = closest_point(origins, directions, return_info=True, max_rmse_mm=max_rmse)
    cov = None
    if pixel_sigma:
        cov = covariance_from_pixels(rig, keypoints, points, pixel_sigma, weights=info.used.astype(float), calibration=False)
    record = {"weights": "equal", "covariance_includes": ["keypoint noise"] if pixel_sigma else [],
              "pixel_sigma": pixel_sigma, "cameras_without_covariance": lacking}
    note = (f"{', '.join(lacking)}: no calibration covariance in the model, rays equally weighted; "
            + (f"covariance_mm2 from the {pixel_sigma:g} px keypoint noise only (the calibration's own error not included)"
               if pixel_sigma else "no covariance_mm2 (give --pixel-sigma for the keypoint-noise part)"))
    return points, rmse, info, cov, record, note


def _print_validation(name: str, summary: dict) -> None:
    le, rm = summary["length_error_mm"], summary["rmse_mm"]
    if not le:
        print(f"  {name:18s} {summary['points']:6d} points, no complete edge to measure")
        return
    err = summary.get("point_error_mm", {}).get("rms")
    print(f"  {name:18s} {summary['points']:6d} {rm['median']:8.3f} {rm['p95']:8.3f} {le['mean']:+8.3f} {le['std']:7.3f} "
          f"{le['max_abs']:7.3f}" + (f" {err:8.3f}" if err is not None else ""))


def _report_empty_cameras(target, detections, paths, capdir) -> None:
    """Cameras in none of whose images the target was found, in one line naming the dictionary
    searched and any other that finds markers in a few of their images (``rigs.dictionary_probe``):
    an error when it is every camera, a warning otherwise."""
    from rigs.dictionary_probe import no_marker_message, probe_dictionaries
    from rigs.images import read_grey

    cams = sorted({cam for per_cam in detections.values() for cam in per_cam})
    empty = {}
    for cam in cams:
        dets = [per_cam[cam] for per_cam in detections.values() if cam in per_cam]
        if not any(len(d) or len(getattr(d, "marker_ids", ())) or len(getattr(d, "foreign_marker_ids", ())) for d in dets):
            empty[cam] = [paths[shot][cam] for shot in sorted(paths) if cam in paths[shot]]
    if not empty:
        return
    n = sum(len(v) for v in empty.values())
    where = f"any of the {n} images of {', '.join(empty)}"
    if target.type == "chessboard":
        line = f"no chessboard of {target.inner_corners[0]}x{target.inner_corners[1]} inner corners found in {where}"
    else:  # a few images, one camera after the other
        rounds = [p for k in range(3) for v in empty.values() if k < len(v) for p in [v[k]]][:3]
        probe = [read_grey(p) for p in rounds]
        line = no_marker_message(target.dictionary, where, probe_dictionaries(probe, exclude=target.dictionary), len(probe))
    if len(empty) == len(cams):
        raise ValueError(f"{capdir}: {line}")
    print(f"  warning: {line}")


def _cmd_validate_aruco(args, cli) -> int:
    from rigs import load_rig
    from rigs.commands import response_options
    from rigs.target import load_target

    from .shots import read_truth_poses, shot_paths
    from .validation import DetectionOptions, detect_shots, validate_target, write_validation_report

    response = response_options(args)

    rig = load_rig(args.rig)
    target = load_target(args.target)
    paths = shot_paths(args.capdir, rig.names)
    with cli.progress(total=sum(len(v) for v in paths.values()), desc="detect", unit="image") as bar:
        detections = detect_shots(args.capdir, rig.names, target, DetectionOptions(refine=args.refine, **response), bar.update, rig=rig)
    from rigs.target_layout import check_layout

    _report_empty_cameras(target, detections, paths, args.capdir)
    layout = check_layout(target, {f"{cam}/{paths[shot][cam].name}": (det, rig[cam].model)
                                   for shot, per_cam in detections.items() for cam, det in per_cam.items()}, args.target)
    result = validate_target(rig, target, detections, truth=read_truth_poses(args.capdir), max_rmse_mm=args.max_rmse)
    from rigs.marker_edges import growth_line, growth_summary

    growth = growth_summary(d for per_cam in detections.values() for d in per_cam.values())
    extra = {"rig": str(args.rig), "capdir": str(args.capdir), "layout_check": layout} | ({"edge_growth": growth} if growth else {})
    summary = write_validation_report(result, args.output, extra=extra)
    if growth:
        print(growth_line(growth))
    print(f"  {'rig':18s} {'points':>6s} {'RMSE med':>8s} {'RMSE p95':>8s} {'len-nom':>8s} {'std':>7s} {'max|e|':>7s}"
          + (f" {'err rms':>8s}" if "point_error_mm" in summary else "") + "   (mm)")
    _print_validation(Path(args.rig).stem, summary)
    lacking = result.uncertainty["cameras_without_covariance"]
    if lacking:
        print(f"  {', '.join(lacking)}: no calibration covariance in the model - rays weighted by the corner sigma alone, "
              "no point covariance")
    else:
        chi2 = summary.get("point_error_chi2")
        print("  rays weighted by 1 / their variance at the point (calibration covariance + corner sigma); per-corner "
              "covariance in points.csv" + (f"; error chi2 mean {chi2['mean']:.2f} (3 expected)" if chi2 else ""))
    pe = summary.get("pair_length_error_mm")
    if pe:
        print(f"  all {pe['pairs']} pairs of corners up to {pe['max_nominal_mm']:.1f} mm: length error mean "
              f"{pe['mean']:+.3f} mm, std {pe['std']:.3f} mm, max |e| {pe['max_abs']:.3f} mm"
              + (f"; {result.scale_fit.text()}" if result.scale_fit is not None else ""))
    print(f"report -> {args.output}/ (validation.json, points.csv, edges.csv, rmse_scatter.png, length_error_hist.png, "
          "length_error_vs_length.png)")
    from rigs.verdict import verdict_line

    print(verdict_line(summary["verdict"]))
    return 0
