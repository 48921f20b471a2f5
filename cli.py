"""raxel command line: ``raxel SUBCOMMAND ...`` (``raxel --help`` lists them).

Each command parses its options, calls the library and writes files. Heavy libraries are
imported inside the commands so that ``--help`` is instant. A user error (bad file, bad option)
prints one line naming the file or option and exits with status 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

USER_ERRORS = (ValueError, OSError, KeyError)


def _progress(iterable=None, **kwargs):
    """A tqdm progress bar on stderr (quiet when stderr is not a terminal and RAXEL_PROGRESS=0)."""
    import os

    from tqdm import tqdm

    disable = os.environ.get("RAXEL_PROGRESS", "") == "0"
    return tqdm(iterable, disable=disable, leave=False, dynamic_ncols=True, **kwargs)


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    return w, h


# ----------------------------------------------------------------------------------------------
# raxel info


def _cmd_info(args) -> int:
    import json

    from rigs import load_camera, load_rig

    path = Path(args.file)
    if path.suffix == ".toml":
        rig = load_rig(path)
        print(f"rig {path}: {len(rig.cameras)} cameras")
        for name, cam in rig.cameras.items():
            state = "calibrated" if cam.rig_from_camera is not None else "no rig_from_camera"
            print(f"  {name}: {type(cam.model).__name__} {cam.model.image_size[0]}x{cam.model.image_size[1]} ({state})")
    else:
        print(json.dumps(load_camera(path).to_dict(), indent=1))
    return 0


# ----------------------------------------------------------------------------------------------
# raxel simulate


def _cmd_simulate(args) -> int:
    import numpy as np

    from rigs import load_rig, load_screen
    from rigs.capture import read_frame_images, simulate_stage_captures
    from rigs.simulate import Sensor

    rig = load_rig(args.rig)
    screen = load_screen(args.screen)
    frames = read_frame_images(args.frames, screen)
    sensor = Sensor(bit_depth=args.bit_depth, noise=not args.no_noise, blur_sigma_px=args.blur)
    distances = np.linspace(args.near, args.far, args.poses)
    names = args.camera or rig.names
    rng = np.random.default_rng(args.seed)
    for name in names:
        model = rig[name].model
        if args.scale != 1:
            model = model.scaled(args.scale)
        with _progress(total=len(distances) * len(frames), desc=f"simulate {name}", unit="frame") as bar:
            simulate_stage_captures(
                model, screen, frames, distances, sensor, Path(args.output) / name, rng, progress=bar.update
            )
        print(f"{name}: {len(distances)} poses x {len(frames)} frames -> {Path(args.output) / name}")
    return 0


# ----------------------------------------------------------------------------------------------
# raxel triangulate / target render / validate aruco


def _cmd_triangulate(args) -> int:
    from rigs import load_rig
    from triangulate import closest_point, covariance_from_pixels, rays_from_pixels
    from triangulate.keypoint_files import load_keypoints, save_points

    rig = load_rig(args.rig)
    ids, keypoints = load_keypoints(args.keypoints)
    origins, directions = rays_from_pixels(rig, keypoints)
    points, rmse, info = closest_point(origins, directions, return_info=True, max_rmse_mm=args.max_rmse)
    cov = covariance_from_pixels(rig, keypoints, points, args.pixel_sigma, weights=info.used.astype(float)) if args.pixel_sigma else None
    save_points(args.output, ids, points, rmse, info, list(keypoints), cov, rig=str(args.rig), keypoints=str(args.keypoints))
    ok = int((info.status == 0).sum())
    print(f"{ok}/{len(ids)} points triangulated -> {args.output}")
    return 0


def _cmd_target_render(args) -> int:
    from rigs.target import load_target, render_target, write_print_png

    target = load_target(args.target)
    rendered = render_target(target, args.dpi, args.margin)
    write_print_png(args.output, rendered)
    w, h = rendered.plane.size_mm
    print(f"{target.type} {target.markers[0]}x{target.markers[1]}: {rendered.plane.resolution[0]}x{rendered.plane.resolution[1]} px "
          f"at {args.dpi:g} dpi = {w:.1f} x {h:.1f} mm -> {args.output}")
    return 0


def _print_validation(name: str, summary: dict) -> None:
    le, rm = summary["length_error_mm"], summary["rmse_mm"]
    if not le:
        print(f"  {name:18s} {summary['points']:6d} points, no complete edge to measure")
        return
    err = summary.get("point_error_mm", {}).get("rms")
    print(f"  {name:18s} {summary['points']:6d} {rm['median']:8.3f} {rm['p95']:8.3f} {le['mean']:+8.3f} {le['std']:7.3f} "
          f"{le['max_abs']:7.3f}" + (f" {err:8.3f}" if err is not None else ""))


def _cmd_validate_aruco(args) -> int:
    from rigs import load_rig
    from rigs.target import load_target
    from triangulate.shots import read_truth_poses, shot_paths
    from triangulate.validation import DetectionOptions, detect_shots, validate_target, write_validation_report

    rig = load_rig(args.rig)
    target = load_target(args.target)
    n_images = sum(len(v) for v in shot_paths(args.capdir, rig.names).values())
    with _progress(total=n_images, desc="detect", unit="image") as bar:
        detections = detect_shots(args.capdir, rig.names, target, DetectionOptions(refine=args.refine), bar.update)
    result = validate_target(rig, target, detections, truth=read_truth_poses(args.capdir), max_rmse_mm=args.max_rmse)
    summary = write_validation_report(result, args.output, extra={"rig": str(args.rig), "capdir": str(args.capdir)})
    print(f"  {'rig':18s} {'points':>6s} {'RMSE med':>8s} {'RMSE p95':>8s} {'len-nom':>8s} {'std':>7s} {'max|e|':>7s}"
          + (f" {'err rms':>8s}" if "point_error_mm" in summary else "") + "   (mm)")
    _print_validation(Path(args.rig).stem, summary)
    print(f"report -> {args.output}/ (validation.json, points.csv, edges.csv, rmse_scatter.png, length_error_hist.png)")
    return 0


# ----------------------------------------------------------------------------------------------
# raxel calib pinhole | rig, raxel convert


def _expand_images(patterns) -> list[Path]:
    """Image paths from file names and glob patterns (in the given order, each pattern sorted)."""
    import glob

    paths = []
    for pattern in patterns:
        hits = sorted(glob.glob(pattern)) if any(c in pattern for c in "*?[") else [pattern]
        if not hits:
            raise FileNotFoundError(f"{pattern}: no images match")
        paths += [Path(h) for h in hits]
    return paths


def _load_pinhole_option(path, option: str):
    """The pinhole model at ``path`` (.json/.yml/.cameramodel), given through ``option``."""
    from calib.pinhole import load_pinhole
    from rigs import PinholeCamera

    model = load_pinhole(path)
    if not isinstance(model, PinholeCamera):
        raise ValueError(f"{path}: {option} needs a pinhole model, got {type(model).__name__}")
    return model


def _calibration_options(args):
    from calib.pinhole import CalibrationOptions

    initial = _load_pinhole_option(args.initial, "--initial") if args.initial else None
    return CalibrationOptions(model=args.model, zero_tangent=args.zero_tangent, fix_aspect=args.fix_aspect,
                              fix_principal_point=args.fix_principal_point, initial=initial,
                              outlier_factor=None if args.keep_outliers else args.outlier_factor,
                              max_view_rms_px=args.max_view_rms, min_views=args.min_views)


def _detect(board, paths, label: str, min_views: int):
    from calib.pinhole import detect_files

    with _progress(total=len(paths), desc=f"detect {label}", unit="image") as bar:
        found = detect_files(board, paths, progress=bar.update)
    print(f"{label}: board {board.spec} found in {len(found.detections)} of {len(paths)} images "
          f"({found.image_size[0]}x{found.image_size[1]})")
    for name, reason in found.failed.items():
        print(f"  skipped {found.paths[name]}: {reason}")
    if len(found.detections) < min_views:
        failed = ", ".join(found.paths[n].name for n in list(found.failed)[:8]) + (" ..." if len(found.failed) > 8 else "")
        raise ValueError(f"{label}: board {board.spec} found in {len(found.detections)} of {len(paths)} images, "
                         f"need {min_views} (not found in: {failed})")
    return found


def _print_camera(camera, std=None) -> None:
    from calib.pinhole.calibrate import PARAMETER_NAMES

    values = [camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2], *camera.dist]
    for name, value in zip(PARAMETER_NAMES, values):
        sd = f" +- {std[name]:.3g}" if std and name in std else ""
        print(f"  {name:6s} {value:14.6g}{sd}")


def _cmd_calib_pinhole(args) -> int:
    from calib.pinhole import calibrate_camera, parse_board, save_pinhole
    from calib.pinhole.plots import plot_coverage, plot_residuals
    from rigs.fileio import write_json

    board = parse_board(args.board)
    options = _calibration_options(args)
    found = _detect(board, _expand_images(args.images), "camera", options.min_views)
    result = calibrate_camera(found.detections, found.image_size, options)
    print(f"{options.model}: RMS {result.rms_px:.4f} px over {len(result.views)} views, "
          f"coverage {100 * result.coverage_fraction:.0f} % of the image")
    _print_camera(result.camera, result.std)
    print("  view                      points  RMS (px)")
    for v in result.views:
        print(f"  {v.name:24s}  {len(v.uv):6d}  {v.rms_px:8.4f}")
    for name, reason in result.rejected.items():
        print(f"  rejected {name}: {reason}")
    out = Path(args.output)
    save_pinhole(result.camera, out)
    report = dict(result.summary(), board=board.spec, images={n: str(p) for n, p in found.paths.items()},
                  skipped=found.failed)
    write_json(out.with_name(out.stem + "-report.json"), report)
    if not args.no_plots:
        plots = Path(args.plots) if args.plots else out.with_name(out.stem + "-plots")
        plot_residuals(result, plots / "residuals.png")
        plot_coverage(result, plots / "coverage.png")
        print(f"plots in {plots}/")
    print(f"camera model -> {out}")
    return 0


def _cmd_calib_rig(args) -> int:
    from calib.pinhole import RigOptions, calibrate_rig, frame_key, parse_board
    from rigs import save_rig
    from rigs.fileio import write_json

    board = parse_board(args.board)
    options = RigOptions(intrinsics=_calibration_options(args), refine_intrinsics=not args.fix_intrinsics, method=args.method)
    detections, sizes = {}, {}
    for item in args.camera:
        name, sep, pattern = item.partition("=")
        if not sep or not name or not pattern:
            raise ValueError(f"--camera {item!r}: expected NAME=GLOB (e.g. left='left*.jpg')")
        if name in detections:
            raise ValueError(f"--camera {name!r} given twice")
        found = _detect(board, _expand_images([pattern]), name, options.intrinsics.min_views)
        keyed = {}
        for image, det in found.detections.items():
            key = frame_key(image)
            if key in keyed:
                raise ValueError(f"camera {name!r}: images {keyed[key][0]} and {image} both map to frame {key!r}")
            keyed[key] = (image, det)
        detections[name] = {k: d for k, (_, d) in keyed.items()}
        sizes[name] = found.image_size
    if len(detections) < 2:
        raise ValueError("calib rig needs at least two --camera NAME=GLOB")
    known = {}
    for item in args.intrinsics or []:
        name, sep, path = item.partition("=")
        if not sep or name not in detections:
            raise ValueError(f"--intrinsics {item!r}: expected NAME=MODEL with NAME one of {', '.join(detections)}")
        known[name] = _load_pinhole_option(path, "--intrinsics")
    result = calibrate_rig(detections, sizes, options, known=known or None)
    print(f"{result.method}: RMS {result.rms_px:.4f} px")
    names = list(result.cameras)
    print("  camera   RMS (px)  single-camera RMS  position in rig frame (mm)")
    for n in names:
        t = result.rig_from_camera[n][:3, 3]
        print(f"  {n:8s} {result.camera_rms_px[n]:8.4f}  {result.single[n].rms_px:17.4f}  ({t[0]:9.3f}, {t[1]:9.3f}, {t[2]:9.3f})")
        for view, reason in result.single[n].rejected.items():
            print(f"    rejected {view}: {reason}")
    for pair, b in result.summary()["baselines_mm"].items():
        print(f"  baseline {pair}: {b:.3f} mm")
    out = Path(args.output)
    save_rig(result.to_rig(f"calibrated from {board.spec} by raxel calib rig ({result.method}); rig frame = camera {names[0]}"), out)
    write_json(out.with_name(out.stem + "-report.json"), dict(result.summary(), board=board.spec))
    if not args.no_plots:
        from calib.pinhole.plots import plot_coverage, plot_residuals

        plots = Path(args.plots) if args.plots else out.with_name(out.stem + "-plots")
        for n in names:
            plot_residuals(result.single[n], plots / f"{n}-residuals.png")
            plot_coverage(result.single[n], plots / f"{n}-coverage.png")
        print(f"plots (single-camera fits) in {plots}/")
    print(f"rig -> {out}")
    return 0


def _add_calib_options(s) -> None:
    from rigs import DISTORTION_MODELS

    s.add_argument("--board", required=True, help="board spec (chessboard:9x6:30mm, charuco:5x7:40mm:20mm:DICT_6X6_250, "
                   "aruco:5x7:40mm:10mm:DICT_6X6_250) or a board .toml")
    s.add_argument("--model", default="opencv5", choices=list(DISTORTION_MODELS), help="distortion variant (default opencv5)")
    s.add_argument("--zero-tangent", action="store_true", help="fix p1 = p2 = 0")
    s.add_argument("--fix-aspect", action="store_true", help="keep fx / fy fixed")
    s.add_argument("--fix-principal-point", action="store_true", help="keep the principal point fixed")
    s.add_argument("--initial", help="seed camera model (.json/.yml/.cameramodel), e.g. from a datasheet")
    s.add_argument("--outlier-factor", type=float, default=3.0, help="reject views above this many times the median view RMS")
    s.add_argument("--max-view-rms", type=float, help="reject views above this RMS, px")
    s.add_argument("--keep-outliers", action="store_true", help="do not reject views by RMS")
    s.add_argument("--min-views", type=int, default=3, help="fewest views to calibrate with")


def _add_calib_pinhole(methods) -> None:
    s = methods.add_parser("pinhole", help="calibrate one OpenCV pinhole camera from board images")
    _add_calib_options(s)
    s.add_argument("images", nargs="+", help="board images (files or glob patterns)")
    s.add_argument("-o", "--output", required=True, help="camera model: .json (raxel), .yml/.xml (OpenCV) or .cameramodel (mrcal)")
    s.add_argument("--plots", help="folder for residuals.png and coverage.png (default OUTPUT-plots)")
    s.add_argument("--no-plots", action="store_true", help="write no plots")
    s.set_defaults(func=_cmd_calib_pinhole)


def _add_calib_rig(methods) -> None:
    s = methods.add_parser("rig", help="calibrate a stereo or multi-camera rig from simultaneous board images")
    _add_calib_options(s)
    s.add_argument("--camera", action="append", required=True, metavar="NAME=GLOB",
                   help="images of one camera (repeat per camera; frames match by the last number in the file name)")
    s.add_argument("--fix-intrinsics", action="store_true", help="keep the single-camera intrinsics in the joint solve")
    s.add_argument("--intrinsics", action="append", metavar="NAME=MODEL",
                   help="calibrated model of a camera (repeat for every camera): only the extrinsics are solved")
    s.add_argument("--method", default="auto", choices=["auto", "stereo", "bundle", "multiview"],
                   help="joint solver: stereoCalibrate (2 cameras), scipy bundle adjustment, or OpenCV 5 calibrateMultiview "
                        "(needs full board views); auto = stereo for 2 cameras, bundle for more")
    s.add_argument("--plots", help="folder for per-camera residuals and coverage PNGs (default OUTPUT-plots)")
    s.add_argument("--no-plots", action="store_true", help="write no plots")
    s.add_argument("-o", "--output", required=True, help="rig TOML (camera models are written beside it)")
    s.set_defaults(func=_cmd_calib_rig)


def _cmd_calib_datasheet(args) -> int:
    from calib.pinhole import SENSORS, SensorSpec, datasheet_camera, save_pinhole

    if args.sensor in SENSORS:
        sensor = SENSORS[args.sensor]
    elif args.resolution and args.pitch_um:
        sensor = SensorSpec(name=args.sensor, resolution=args.resolution, pixel_pitch_mm=args.pitch_um / 1000.0)
    else:
        raise ValueError(f"unknown sensor {args.sensor!r} (shipped: {', '.join(SENSORS)}; or give --resolution and --pitch-um)")
    crop = None
    if args.crop:
        try:
            crop = tuple(int(v) for v in args.crop.split(","))
        except ValueError:
            crop = ()
        if len(crop) != 4:
            raise ValueError(f"--crop {args.crop!r}: expected X0,Y0,WIDTH,HEIGHT in full-resolution pixels")
    camera = datasheet_camera(sensor, args.focal_mm, binning=args.binning, crop=crop)
    save_pinhole(camera, args.output)
    print(f"{sensor.name}, {args.focal_mm:g} mm lens: {camera.image_size[0]}x{camera.image_size[1]}, "
          f"f = {camera.K[0, 0]:.3f} px, c = ({camera.K[0, 2]:.2f}, {camera.K[1, 2]:.2f}) px -> {args.output}")
    return 0


def _add_calib_datasheet(methods) -> None:
    s = methods.add_parser("datasheet", help="pinhole model from a sensor datasheet and a lens focal length")
    s.add_argument("--sensor", default="rpi-hq", help="shipped sensor (rpi-hq, rpi-v2, rpi-v3) or a name with --resolution/--pitch-um")
    s.add_argument("--focal-mm", type=float, default=6.0, help="lens focal length, mm (default 6)")
    s.add_argument("--resolution", type=_parse_size, help="full sensor resolution WIDTHxHEIGHT, pixels")
    s.add_argument("--pitch-um", type=float, help="pixel pitch, micrometres")
    s.add_argument("--binning", type=int, default=1, help="read-out binning factor")
    s.add_argument("--crop", help="read-out window X0,Y0,WIDTH,HEIGHT in full-resolution pixels")
    s.add_argument("-o", "--output", required=True, help="camera model: .json, .yml/.xml or .cameramodel")
    s.set_defaults(func=_cmd_calib_datasheet)


#: ``raxel calib METHOD``: each entry adds one method to the ``calib`` group (append to extend).
CALIB_METHODS = [_add_calib_datasheet, _add_calib_pinhole, _add_calib_rig]


def _cmd_convert(args) -> int:
    from calib.pinhole import ApproximationOptions, fit_pinhole, load_pinhole, save_pinhole
    from calib.pinhole.plots import plot_error_map
    from rigs import PinholeCamera

    model = load_pinhole(args.input)
    if isinstance(model, PinholeCamera) and args.model is None:
        camera = model
    else:
        depths = tuple(args.depth_mm) if args.depth_mm else None
        fit = fit_pinhole(model, ApproximationOptions(model=args.model or "opencv8", depths_mm=depths, fit_centre=args.fit_centre))
        camera = fit.camera
        where = "at infinity" if depths is None else "at " + ", ".join(f"{d:g}" for d in depths) + " mm"
        print(f"{type(model).__name__} -> {camera.distortion_model}: approximation error {where}: "
              f"RMS {fit.rms_px:.4f} px, max {fit.max_px:.4f} px")
        if args.fit_centre:
            x, y, z = fit.centre_mm
            print(f"pinhole centre in the model's frame: ({x:.4f}, {y:.4f}, {z:.4f}) mm "
                  "(rig_from_pinhole = rig_from_camera @ translation(centre))")
        if args.error_map:
            plot_error_map(fit, args.error_map)
            print(f"error map -> {args.error_map}")
    save_pinhole(camera, args.output)
    print(f"{args.input} -> {args.output}")
    return 0


# ----------------------------------------------------------------------------------------------
# raxel patterns generate / raxel decode


def _screen_size(text: str) -> tuple[int, int]:
    """WIDTHxHEIGHT or a shipped screen name."""
    if "x" in text.lower() and text.lower().replace("x", "").isdigit():
        return _parse_size(text)
    from rigs import load_screen

    return load_screen(text).resolution


def _cmd_patterns_generate(args) -> int:
    from patterns import make_sequence, write_sequence

    try:
        periods = [float(v) for v in args.periods.split(",")]
    except ValueError:
        raise ValueError(f"--periods: expected comma-separated numbers, got {args.periods!r}") from None
    seq = make_sequence(_screen_size(args.screen), periods=periods, shifts=args.shifts, axes=tuple(args.axes.split(",")),
                        white_black=args.white_black, gamma=args.gamma, bit_depth=args.bit_depth)
    with _progress(total=len(seq.frames), desc="frames", unit="frame") as bar:
        path = write_sequence(seq, args.output, progress=bar.update)
    w, h = seq.screen_size
    print(f"{len(seq.frames)} frames {w}x{h} ({len(seq.groups())} groups) -> {path}")
    return 0


def _cmd_decode(args) -> int:
    import numpy as np

    from patterns import DecodeOptions, RegistrationWriter, decode_pose_folder, frame_files, load_sequence, pose_folders

    seq = load_sequence(args.sequence)
    options = DecodeOptions(method=args.method, min_posterior=args.min_posterior, max_phase_sigma=args.max_phase_sigma,
                            saturation=args.saturation, noise=args.noise, threads=args.threads)
    poses = pose_folders(args.capture)
    for pose in poses:  # check every folder before decoding any (strict, and no half-written output)
        frame_files(pose, seq)
    if args.plots:
        from patterns.plots import plot_pose
    with RegistrationWriter(args.output, seq) as out, _progress(total=len(poses) * len(seq.frames), desc="decode", unit="frame") as bar:
        for pose in poses:
            bar.set_postfix_str(pose.name)
            dec = decode_pose_folder(pose, seq, options, progress=bar.update)
            out.add(pose.name, dec, source=str(pose))
            if args.plots:
                plot_pose(dec, Path(args.plots) / f"{pose.name}.png", title=str(pose))
            sx, sy = (np.nanmedian(dec.sigma[..., a]) if dec.valid.any() else float("nan") for a in (0, 1))
            bar.write(f"{pose.name}: {100 * dec.valid.mean():5.1f} % valid, median sigma {sx:.3f} / {sy:.3f} screen px")
    print(f"{len(poses)} poses -> {args.output}")
    return 0


# ----------------------------------------------------------------------------------------------
# raxel demo


class DemoContext:
    """What the demo stages share: the simulated rig (ground truth), the report folder, results."""

    def __init__(self, out: Path, scale: float, seed: int):
        import numpy as np

        from rigs import load_rig

        self.out = out
        self.scale = scale
        self.rng = np.random.default_rng(seed)
        full = load_rig()
        self.truth_rig = full.with_cameras(
            **{n: type(c)(n, c.model.scaled(scale), c.rig_from_camera, None, c.description) for n, c in full.cameras.items()}
        )
        self.report: dict = {"scale": scale, "seed": seed, "stages": {}}

    def log(self, text: str = "") -> None:
        print(text, flush=True)


def _demo_scene(ctx: DemoContext) -> None:
    """Stage 1: the simulated rig and screen, with a geometric self-check of the simulator."""
    import numpy as np

    from rigs import load_screen, transform_points
    from rigs.capture import write_sensor_image
    from rigs.simulate import Sensor, render, stage_poses, view_plane

    screen = load_screen("monitor-27in-4k")
    ctx.log(f"rig: {len(ctx.truth_rig.cameras)} cameras (simulated truth, {ctx.scale:g} x 4056x3040); "
            f"screen: {screen.name} {screen.resolution[0]}x{screen.resolution[1]} @ {screen.pitch_mm} mm")
    checker = ((np.add.outer(np.arange(screen.resolution[1]) // 120, np.arange(screen.resolution[0]) // 120) % 2) * 255).astype(np.uint8)
    rows = []
    for name, cam in ctx.truth_rig.cameras.items():
        pose = stage_poses(screen, [300.0])[0]
        view = view_plane(cam.model, pose, screen)
        sensor = Sensor()
        write_sensor_image(ctx.out / "scene" / f"{name}_screen_300mm.png", render(view, checker, sensor, ctx.rng), sensor.bit_depth)
        hit = view.hit
        uv = cam.model.pixel_grid().reshape(hit.shape + (2,))[hit]
        xy = view.screen_xy[hit]
        plane_pts = np.column_stack([xy * screen.pitch_mm, np.zeros(len(xy))])
        err = np.linalg.norm(cam.model.project(transform_points(pose, plane_pts)) - uv, axis=1)
        rows.append((name, 100 * hit.mean(), float(err.max())))
    ctx.log("  camera  sees screen at 300 mm  max |project(ray hit) - pixel|")
    for name, cover, err in rows:
        ctx.log(f"  {name:6s}  {cover:6.1f} %               {err:.2e} px")
    ctx.report["stages"]["scene"] = {n: {"screen_coverage_pct": c, "max_reprojection_px": e} for n, c, e in rows}


def _demo_pinhole(ctx: DemoContext) -> None:
    """Stage 2: the Pi HQ datasheet model (the seed of later stages) against each truth camera,
    and a simulated ChArUco calibration of the first camera."""
    import numpy as np

    from calib.pinhole import ApproximationOptions, CalibrationOptions, calibrate_camera, fit_pinhole, parse_board, pi_hq_camera
    from calib.pinhole.synthetic import board_poses, render_boards

    def error_px(model, truth, depth_mm=600.0):
        """RMS and max |model.project - pixel| for the truth's rays, at depth_mm along z."""
        uv = truth.pixel_grid()[::7]
        o, ray = truth.pixel_to_ray(uv)
        err = np.linalg.norm(model.project(o + ray * ((depth_mm - o[:, 2]) / ray[:, 2])[:, None]) - uv, axis=1)
        return float(np.sqrt(np.nanmean(err**2))), float(np.nanmax(err))

    seed = pi_hq_camera(6.0).scaled(ctx.scale)
    fx, cx, cy = seed.K[0, 0], seed.K[0, 2], seed.K[1, 2]
    ctx.log(f"datasheet seed: Raspberry Pi HQ 4056x3040, 1.55 um, 6 mm lens, x{ctx.scale:g} -> "
            f"{seed.image_size[0]}x{seed.image_size[1]}: f = {fx:.2f} px, c = ({cx:.2f}, {cy:.2f}) px, no distortion")
    ctx.log("  camera  dfx (px)  dfy (px)  dcx (px)  dcy (px)  |seed - truth| over the image at 600 mm: RMS / max (px)")
    report = {"K": seed.K.tolist(), "image_size": list(seed.image_size), "cameras": {}}
    for name, cam in ctx.truth_rig.cameras.items():
        d = seed.K - getattr(cam.model, "pinhole", cam.model).K
        rms, worst = error_px(seed, cam.model)
        ctx.log(f"  {name:6s}  {d[0, 0]:8.2f}  {d[1, 1]:8.2f}  {d[0, 2]:8.2f}  {d[1, 2]:8.2f}  {rms:8.2f} / {worst:.2f}")
        report["cameras"][name] = {"dfx_px": d[0, 0], "dfy_px": d[1, 1], "dcx_px": d[0, 2], "dcy_px": d[1, 2],
                                   "rms_px": rms, "max_px": worst}
    # the board path on one camera: simulated ChArUco prints -> calibrated pinhole, against the
    # truth and against the best pinhole any calibration could reach (fit to the truth's rays)
    name = ctx.truth_rig.names[0]
    truth = ctx.truth_rig[name].model
    inner = getattr(truth, "pinhole", truth)  # the truth lens's ray directions
    board = parse_board("charuco:9x7:30mm:22mm:DICT_5X5_100")
    poses = board_poses(truth, board, 10, distance_mm=550.0, rng=ctx.rng, spread=0.7, max_tilt_deg=45.0)
    found = {f"view{k}": det for k, img in enumerate(render_boards(truth, board, poses, rng=ctx.rng))
             if (det := board.detect(img)) is not None}
    calibrated = calibrate_camera(found, truth.image_size, CalibrationOptions(model="opencv5", initial=seed))
    best = fit_pinhole(truth, ApproximationOptions(model="opencv5", grid=(64, 48), depths_mm=(600.0,)))
    sd = calibrated.std
    ctx.log(f"  {name}: {board.spec} x {len(found)} views: board RMS {calibrated.rms_px:.3f} px, "
            f"fx {calibrated.camera.K[0, 0]:.2f} +- {sd['fx']:.2f}, cx {calibrated.camera.K[0, 2]:.2f} +- {sd['cx']:.2f} px "
            f"(truth {inner.K[0, 0]:.2f}, {inner.K[0, 2]:.2f})")
    ctx.log("    pinhole model vs truth (rays at 600 mm)   RMS (px)  max (px)")
    board_report = {"views": len(found), "board_rms_px": calibrated.rms_px}
    for label, model in [("datasheet seed", seed), ("board calibration (opencv5)", calibrated.camera),
                         ("best opencv5 fit to the truth's rays", best.camera)]:
        rms, worst = error_px(model, truth)
        ctx.log(f"    {label:38s} {rms:9.3f} {worst:9.3f}")
        board_report[label] = {"rms_px": rms, "max_px": worst}
    report["board_calibration"] = {name: board_report}
    ctx.report["stages"]["pinhole"] = report


def _demo_validation(ctx: DemoContext) -> None:
    """Stage: metrology validation (harness paper Sec. 3.1) - a robot-held 40 mm ArUco grid in the
    bin, seen by the demo rig; lengths measured with the true rig and with two deliberately wrong ones."""
    import numpy as np

    from calib.pinhole import pi_hq_camera
    from rigs import PupilShiftCamera, RigCamera
    from rigs.target import Target, render_target, save_target
    from triangulate.shots import simulate_validation_shots, target_poses_in_bin
    from triangulate.validation import detect_shots, validate_target, write_validation_report

    out = ctx.out / "validation"
    target = Target(type="aruco-grid", dictionary="DICT_4X4_50", markers=(4, 3), marker_mm=40.0, separation_mm=10.0, name="aruco-4x3-40mm")
    save_target(target, out / "target.toml")
    rig = ctx.truth_rig
    first = next(iter(rig.cameras.values())).model
    fx = (first.pinhole if isinstance(first, PupilShiftCamera) else first).K[0, 0]
    dpi = 2 * 25.4 * fx / 600.0  # texture pitch ~ half a camera pixel at 600 mm; each pixel integrates 2 x 2 rays
    rendered = render_target(target, dpi, margin_mm=10.0)
    poses = target_poses_in_bin(target, 8, ctx.rng)
    shots = simulate_validation_shots(rig, rendered, poses, out / "captures", ctx.rng, target_text=target.to_toml())
    detections = detect_shots(out / "captures", rig.names, target)
    seen = [len(f) // 4 for per in detections.values() for f in per.values()]
    ctx.log(f"{len(shots)} shots x {len(rig.cameras)} cameras ({first.image_size[0]}x{first.image_size[1]} px), "
            f"{target.markers[0]}x{target.markers[1]} markers of {target.marker_mm:g} mm; markers found per image: "
            f"min {min(seen)}, mean {np.mean(seen):.1f}")

    seed = pi_hq_camera(6.0).scaled(ctx.scale)
    variants = {
        "truth": rig,
        "central (no pupil shift)": rig.with_cameras(**{n: RigCamera(n, c.model.pinhole, c.rig_from_camera) for n, c in rig.cameras.items()}),
        "datasheet pinhole": rig.with_cameras(**{n: RigCamera(n, seed, c.rig_from_camera) for n, c in rig.cameras.items()}),
    }
    ctx.log("  rig                        points  RMSE med  RMSE p95  side-40 mean   std  max|e|  |p - truth| rms (mm)")
    report = {}
    for name, variant in variants.items():
        result = validate_target(variant, target, detections, truth=shots)
        folder = out / name.split(" ")[0]
        summary = write_validation_report(result, folder, title=name, extra={"rig": name})
        le, rm, pe = summary["length_error_mm"], summary["rmse_mm"], summary["point_error_mm"]
        ctx.log(f"  {name:26s} {summary['points']:6d} {rm['median']:8.3f} {rm['p95']:8.3f} {le['mean']:+10.3f} {le['std']:7.3f} "
                f"{le['max_abs']:7.3f} {pe['rms']:10.3f}")
        report[name] = {k: summary[k] for k in ("points", "edges", "rmse_mm", "length_error_mm", "point_error_mm")}
        report[name]["folder"] = str(folder.relative_to(ctx.out))
    ctx.report["stages"]["validation"] = {"target": target.to_toml(), "dpi": dpi, "shots": len(shots), "rigs": report}


def _demo_patterns(ctx: DemoContext) -> None:
    """Stage: phase-shift patterns on the monitor on a linear stage, decoded per camera against truth.

    The 4K monitor is simulated through a quarter-resolution texture of the same physical size
    (960x540 at 0.6216 mm), which keeps the rendering within the demo's budget.
    """
    import numpy as np

    from patterns import DecodeOptions, PhaseDecoder, RegistrationWriter, make_sequence, render_frame
    from patterns.plots import plot_pose
    from rigs import load_screen
    from rigs.simulate import Sensor, pixel_rays, stage_poses, texture_luminance, view_plane

    out = ctx.out / "patterns"
    screen = load_screen("monitor-27in-4k").scaled(0.25)
    seq = make_sequence(screen.resolution, periods=(1, 4, 16, 64), shifts=12, gamma=screen.gamma, bit_depth=16)
    seq.save(out / "sequence.json")
    lum = [(f.index, texture_luminance(render_frame(seq, f), screen)) for f in seq.frames]
    distances = np.linspace(220.0, 420.0, 8)
    sensor = Sensor()
    ctx.log(f"{len(seq.frames)} frames (x, y) x periods 1,4,16,64 x 12 shifts, gamma-2.2 pre-compensated; screen texture "
            f"{screen.resolution[0]}x{screen.resolution[1]} @ {screen.pitch_mm:.4f} mm; {len(distances)} stage poses "
            f"{distances[0]:.0f}-{distances[-1]:.0f} mm; 12-bit sensor with Poisson-Gaussian noise")
    ctx.log("  camera  poses  coverage  |e| med (px / um)  |e| p95 (px / um)  sigma med (px)  med|e/sigma| / 0.674  gross  valid off-screen")
    report = {}
    fine = np.array(seq.screen_size) / 64.0
    poses = stage_poses(screen, distances)  # camera_from_screen: the same stage in front of every camera
    for name, cam in ctx.truth_rig.cameras.items():
        path = out / name / "registration.h5"
        errs, zs, sig = [], [], []
        seen = covered = gross = off_valid = 0
        rays = pixel_rays(cam.model)
        with RegistrationWriter(path, seq) as writer:
            for i, pose in enumerate(poses):
                view = view_plane(rays, pose, screen)
                decoder = PhaseDecoder(seq, view.screen_xy.shape[:2], DecodeOptions(saturation=sensor.max_dn))
                for index, texture in lum:
                    decoder.add(index, sensor.capture(view.sample(texture, 0.02), ctx.rng))
                dec = decoder.result()
                writer.add(f"pose_{i:02d}", dec, source=f"demo {name} stage {distances[i]:.0f} mm")
                if i == 0:
                    plot_pose(dec, out / name / "pose_00.png", title=f"{name} at {distances[0]:.0f} mm", truth_xy=view.screen_xy)
                truth = view.screen_xy
                hit = view.hit
                ok = dec.valid & hit
                e = dec.screen_xy[ok] - truth[ok]
                seen += hit.sum()
                covered += ok.sum()
                off_valid += (dec.valid & ~hit).sum()
                gross += int((np.abs(e) > fine / 2).any(axis=1).sum())
                errs.append(np.linalg.norm(e, axis=1))
                zs.append(np.abs(e / dec.sigma[ok]))
                sig.append(np.linalg.norm(dec.sigma[ok], axis=1))
        e, z, s = np.concatenate(errs), np.concatenate(zs), np.concatenate(sig)
        um = 1000 * screen.pitch_mm
        zr = np.median(z, axis=0) / 0.6745
        row = {"poses": len(poses), "coverage_pct": 100 * covered / seen, "error_median_px": np.median(e),
               "error_p95_px": np.percentile(e, 95), "sigma_median_px": np.median(s), "z_ratio_xy": zr.tolist(),
               "gross_errors": gross, "valid_off_screen": int(off_valid), "registration": str(path.relative_to(ctx.out))}
        report[name] = row
        ctx.log(f"  {name:6s} {len(poses):5d}  {row['coverage_pct']:7.2f} %  {np.median(e):6.4f} / {np.median(e) * um:5.2f}"
                f"      {row['error_p95_px']:6.4f} / {row['error_p95_px'] * um:5.2f}       {row['sigma_median_px']:6.4f}"
                f"          {zr[0]:.2f} / {zr[1]:.2f}            {gross:5d}  {off_valid:5d}")
    ctx.log("  (|e/sigma| ratio 1 = honest sigma; y exceeds it slightly: the simulator interpolates the 8.4 px fine "
            "fringes of the reduced texture linearly, a deterministic error the noise model does not know)")
    ctx.report["stages"]["patterns"] = {"sequence": str((out / "sequence.json").relative_to(ctx.out)),
                                        "distances_mm": distances.tolist(), "cameras": report}


DEMO_STAGES = [("scene", _demo_scene), ("pinhole", _demo_pinhole), ("patterns", _demo_patterns), ("validation", _demo_validation)]


def _cmd_demo(args) -> int:
    import json

    from rigs.fileio import write_json

    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    ctx = DemoContext(out, args.scale, args.seed)
    t_all = time.perf_counter()
    known = [name for name, _ in DEMO_STAGES]
    unknown = set(args.only or []) - set(known)
    if unknown:
        raise ValueError(f"--only: unknown stage {sorted(unknown)[0]!r} (stages: {', '.join(known)})")
    for name, stage in DEMO_STAGES:
        if args.only and name not in args.only:
            continue
        ctx.log(f"\n== {name} ==")
        t0 = time.perf_counter()
        stage(ctx)
        ctx.report["stages"].setdefault(name, {})["seconds"] = round(time.perf_counter() - t0, 2)
    ctx.report["seconds"] = round(time.perf_counter() - t_all, 2)
    write_json(out / "report.json", json.loads(json.dumps(ctx.report, default=float)))
    ctx.log(f"\ndemo finished in {ctx.report['seconds']:.1f} s; report in {out}/")
    return 0


# ----------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from rigs.rig import DEFAULT_RIG

    p = argparse.ArgumentParser(prog="raxel", description="Camera calibration and 3D metrology with per-pixel ray models.")
    p.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("info", help="describe a camera model or rig file")
    s.add_argument("file", help="camera model (.json, .h5) or rig (.toml)")
    s.set_defaults(func=_cmd_info)

    s = sub.add_parser("simulate", help="render captures of a screen showing a frame sequence, for every camera of a rig")
    s.add_argument("--rig", default=str(DEFAULT_RIG), help="rig TOML (default: the built-in Pi HQ rig)")
    s.add_argument("--frames", required=True, help="folder of frames to display (0000.png, 0001.png, ... in display order)")
    s.add_argument("--screen", default="monitor-27in-4k", help="shipped screen name or screens TOML")
    s.add_argument("--camera", action="append", help="only this camera (repeatable)")
    s.add_argument("--poses", type=int, default=10, help="monitor distances along the linear stage")
    s.add_argument("--near", type=float, default=220.0, help="nearest monitor distance, mm")
    s.add_argument("--far", type=float, default=420.0, help="farthest monitor distance, mm")
    s.add_argument("--scale", type=float, default=1.0, help="camera resolution factor (e.g. 0.125)")
    s.add_argument("--bit-depth", type=int, default=12)
    s.add_argument("--blur", type=float, default=0.0, help="optical blur sigma, camera pixels")
    s.add_argument("--no-noise", action="store_true", help="noise-free captures")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("-o", "--output", required=True, help="capture folder: OUT/CAMERA/pose_NN/NNNN.png")
    s.set_defaults(func=_cmd_simulate)

    s = sub.add_parser("triangulate", help="triangulate keypoints seen by several cameras of a calibrated rig")
    s.add_argument("--rig", required=True, help="calibrated rig TOML (models + rig_from_camera)")
    s.add_argument("keypoints", help="keypoints.json (raxel.keypoints: pixels per camera by id)")
    s.add_argument("-o", "--output", required=True, help="points.json (raxel.points, mm, rig frame)")
    s.add_argument("--max-rmse", type=float, help="robust: drop the worst ray while a point's RMSE exceeds this, mm")
    s.add_argument("--pixel-sigma", type=float, help="keypoint noise, pixels: adds each point's covariance")
    s.set_defaults(func=_cmd_triangulate)

    s = sub.add_parser("target", help="printed targets (raxel.target TOML)")
    tsub = s.add_subparsers(dest="target_command", required=True, metavar="ACTION")
    t = tsub.add_parser("render", help="write a printable target image at true scale")
    t.add_argument("target", help="target spec TOML")
    t.add_argument("-o", "--output", required=True, help="PNG (with its print resolution)")
    t.add_argument("--dpi", type=float, default=600.0)
    t.add_argument("--margin", type=float, default=10.0, help="white margin, mm")
    t.set_defaults(func=_cmd_target_render)

    s = sub.add_parser("validate", help="metrology validation of a calibrated rig")
    vsub = s.add_subparsers(dest="validate_command", required=True, metavar="TARGET")
    v = vsub.add_parser("aruco", help="triangulate an ArUco/ChArUco target's corners and compare its lengths with nominal")
    v.add_argument("--rig", required=True, help="calibrated rig TOML")
    v.add_argument("--target", required=True, help="target spec TOML")
    v.add_argument("capdir", help="captures: CAPDIR/<camera>/<shot>.png (same shot names across cameras)")
    v.add_argument("-o", "--output", required=True, help="report folder")
    v.add_argument("--refine", default="edges", choices=["edges", "subpix", "contour", "none"], help="corner refinement")
    v.add_argument("--max-rmse", type=float, help="robust: drop the worst ray while a point's RMSE exceeds this, mm")
    v.set_defaults(func=_cmd_validate_aruco)

    calib = sub.add_parser("calib", help="calibrate cameras: raxel calib METHOD ... (raxel calib --help lists them)")
    methods = calib.add_subparsers(dest="calib_command", required=True, metavar="METHOD")
    for add_method in CALIB_METHODS:
        add_method(methods)

    s = sub.add_parser("convert", help="convert a camera model between raxel JSON, OpenCV YAML and mrcal (fitting a pinhole to other models)")
    s.add_argument("input", help="camera model: .json/.h5 (raxel), .yml/.yaml/.xml (OpenCV), .cameramodel (mrcal)")
    s.add_argument("output", help="pinhole model: .json, .yml/.yaml/.xml or .cameramodel")
    s.add_argument("--model", help="fit this OpenCV variant (default: keep a pinhole as is, opencv8 for other models)")
    s.add_argument("--depth-mm", type=float, action="append", help="fit non-central models at this working distance (repeatable)")
    s.add_argument("--fit-centre", action="store_true", help="also fit the pinhole's centre (non-central models, with --depth-mm)")
    s.add_argument("--error-map", help="PNG of the approximation error")
    s.set_defaults(func=_cmd_convert)

    s = sub.add_parser("patterns", help="phase-shift patterns to show on the monitor")
    psub = s.add_subparsers(dest="patterns_command", required=True, metavar="ACTION")
    t = psub.add_parser("generate", help="write sequence.json and one PNG per frame (0000.png, ... in display order)")
    t.add_argument("--screen", required=True, help="WIDTHxHEIGHT pixels, or a shipped screen name")
    t.add_argument("--periods", default="1,4,16,64", help="period counts across the screen, comma-separated")
    t.add_argument("--shifts", type=int, default=12, help="phase shifts per frequency")
    t.add_argument("--axes", default="x,y", help="x, y or x,y")
    t.add_argument("--white-black", action="store_true", help="append a white and a black frame")
    t.add_argument("--gamma", type=float, help="pre-compensate this display gamma (e.g. 2.2)")
    t.add_argument("--bit-depth", type=int, choices=(8, 16), default=8)
    t.add_argument("-o", "--output", required=True, help="output folder")
    t.set_defaults(func=_cmd_patterns_generate)

    s = sub.add_parser("decode", help="decode captures of a phase-shift sequence into registration.h5")
    s.add_argument("capture", help="capture folder holding pose_*/NNNN.{png,tif,dng,npy}")
    s.add_argument("--sequence", required=True, help="sequence.json of the displayed frames")
    s.add_argument("--method", choices=("probabilistic", "hierarchical"), default="probabilistic", help="temporal unwrapping")
    s.add_argument("--min-posterior", type=float, default=0.99, help="minimum fringe-order posterior probability")
    s.add_argument("--max-phase-sigma", type=float, default=0.3, help="maximum phase noise of any frequency, radians")
    s.add_argument("--saturation", type=float, help="clipping level in image units (default: detected, pixels piled up at the top value)")
    s.add_argument("--noise", type=float, help="intensity noise sigma, image units (default: from the fit residuals)")
    s.add_argument("--threads", type=int, default=2)
    s.add_argument("-o", "--output", required=True, help="registration.h5 to write")
    s.add_argument("--plots", help="folder for one PNG per pose (screen x, y, sigma, modulation per camera pixel)")
    s.set_defaults(func=_cmd_decode)

    s = sub.add_parser("demo", help="run the whole pipeline on the built-in simulated Pi HQ rig")
    s.add_argument("-o", "--output", default="raxel-demo", help="report folder")
    s.add_argument("--scale", type=float, default=0.125, help="camera resolution factor")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--only", action="append", metavar="STAGE", help="run only this stage (repeatable; later stages may need earlier ones)")
    s.set_defaults(func=_cmd_demo)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as err:
        if args.debug:
            raise
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"raxel: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("raxel: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
