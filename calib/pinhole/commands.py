"""``raxel calib datasheet | pinhole | rig`` and ``raxel convert``: each command's options beside its body.

``register(cli)`` adds the three methods to the shared ``raxel calib`` group (``cli.calib``) and
``convert`` to ``cli.commands`` (see ``cli.CommandLine``); heavy libraries are imported inside the
bodies so that ``raxel --help`` stays instant.
"""

from __future__ import annotations

import math
from pathlib import Path

__all__ = ["register"]


def register(cli) -> None:
    """Add ``calib datasheet``, ``calib pinhole``, ``calib rig`` and ``convert``."""
    _add_datasheet(cli.calib, cli)
    _add_pinhole(cli.calib)
    _add_rig(cli.calib)
    _add_convert(cli.commands)
    from rigs.info import register_describer  # light: rigs.info imports numpy only

    register_describer((".yml", ".yaml", ".xml", ".cameramodel"), _describe_model_file)


def _describe_model_file(path, as_json: bool) -> str:
    """``raxel info`` text (or JSON summary) of an OpenCV YAML/XML or mrcal ``.cameramodel`` camera model."""
    from rigs.info import describe_model

    from .interchange import load_pinhole

    return describe_model(load_pinhole(path), path, "OpenCV " + path.suffix.lstrip(".").upper()
                          if path.suffix.lower() != ".cameramodel" else "mrcal .cameramodel", as_json=as_json)


# ----------------------------------------------------------------------------------------------
# raxel calib datasheet


def _add_datasheet(methods, cli) -> None:
    s = methods.add_parser("datasheet", help="pinhole model from a sensor datasheet and a lens focal length")
    s.add_argument("--sensor", help="shipped sensor (rpi-hq, rpi-v2, rpi-v3; default rpi-hq), or a name for the sensor "
                   "that --resolution and --pitch-um describe (default 'custom')")
    s.add_argument("--focal-mm", type=float, default=6.0, help="lens focal length, mm (default 6)")
    s.add_argument("--resolution", type=cli.parse_size, help="full sensor resolution WIDTHxHEIGHT, pixels")
    s.add_argument("--pitch-um", type=float, help="pixel pitch, micrometres")
    s.add_argument("--binning", type=int, default=1, help="read-out binning factor")
    s.add_argument("--crop", help="read-out window X0,Y0,WIDTH,HEIGHT in full-resolution pixels")
    s.add_argument("-o", "--output", required=True, help="camera model: .json, .yml/.xml or .cameramodel")
    s.set_defaults(func=_cmd_calib_datasheet)


def _cmd_calib_datasheet(args, cli) -> int:
    from calib import check_outputs

    from . import SENSORS, SensorSpec, datasheet_camera, save_pinhole

    if args.pitch_um is not None and not (math.isfinite(args.pitch_um) and args.pitch_um > 0):
        raise ValueError(f"--pitch-um must be a positive number of micrometres, got {args.pitch_um}")
    custom = bool(args.resolution or args.pitch_um)
    if args.sensor in SENSORS and custom:
        raise ValueError(f"--sensor {args.sensor} is a shipped sensor with its own resolution and pitch: give a new "
                         "name with --resolution and --pitch-um, or leave those out")
    name = args.sensor or ("custom" if custom else "rpi-hq")
    if name in SENSORS:
        sensor = SENSORS[name]
    elif args.resolution and args.pitch_um:
        sensor = SensorSpec(name=name, resolution=args.resolution, pixel_pitch_mm=args.pitch_um / 1000.0)
    else:
        raise ValueError(f"unknown sensor {name!r} (shipped: {', '.join(SENSORS)}; or give --resolution and --pitch-um)")
    crop = None
    if args.crop:
        try:
            crop = tuple(int(v) for v in args.crop.split(","))
        except ValueError:
            crop = ()
        if len(crop) != 4:
            raise ValueError(f"--crop {args.crop!r}: expected X0,Y0,WIDTH,HEIGHT in full-resolution pixels")
    check_outputs((args.output, "-o", "file"))
    camera = datasheet_camera(sensor, args.focal_mm, binning=args.binning, crop=crop)
    save_pinhole(camera, args.output)
    print(f"{sensor.name}, {args.focal_mm:g} mm lens: {camera.image_size[0]}x{camera.image_size[1]}, "
          f"f = {camera.K[0, 0]:.3f} px, c = ({camera.K[0, 2]:.2f}, {camera.K[1, 2]:.2f}) px -> {args.output}")
    return 0


# ----------------------------------------------------------------------------------------------
# raxel calib pinhole | rig: shared options and steps


def _add_calib_options(s) -> None:
    from rigs import DISTORTION_MODELS

    s.add_argument("--board", required=True, help="board spec (chessboard:9x6:30mm, charuco:5x7:40mm:20mm:DICT_6X6_250, "
                   "aruco:5x7:40mm:10mm:DICT_6X6_250) or a raxel.board / raxel.target .toml")
    s.add_argument("--model", default="opencv5", choices=list(DISTORTION_MODELS), help="distortion variant (default opencv5)")
    s.add_argument("--zero-tangent", action="store_true", help="fix p1 = p2 = 0")
    s.add_argument("--fix-aspect", action="store_true", help="keep fx / fy fixed")
    s.add_argument("--fix-principal-point", action="store_true", help="keep the principal point fixed")
    s.add_argument("--initial", help="seed camera model (.json/.yml/.cameramodel), e.g. from a datasheet")
    s.add_argument("--outlier-factor", type=float, default=3.0, help="reject views above this many times the median view RMS")
    s.add_argument("--max-view-rms", type=float, help="reject views above this RMS, px")
    s.add_argument("--keep-outliers", action="store_true", help="do not reject views by RMS")
    s.add_argument("--min-views", type=int, default=3, help="fewest views to calibrate with")


def _outputs(args) -> tuple[Path, Path, Path | None]:
    """``(model, report, plots folder or None)`` of ``calib pinhole | rig``, checked writable before any work."""
    from calib import check_outputs

    out = Path(args.output)
    report = out.with_name(out.stem + "-report.json")
    plots = None if args.no_plots else (Path(args.plots) if args.plots else out.with_name(out.stem + "-plots"))
    check_outputs((out, "-o", "file"), (report, "-o (its report)", "file"), (plots, "--plots", "folder"))
    return out, report, plots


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
    from . import load_pinhole
    from rigs import PinholeCamera

    model = load_pinhole(path)
    if not isinstance(model, PinholeCamera):
        raise ValueError(f"{path}: {option} needs a pinhole model, got {type(model).__name__}")
    return model


def _calibration_options(args):
    from . import CalibrationOptions

    initial = _load_pinhole_option(args.initial, "--initial") if args.initial else None
    return CalibrationOptions(model=args.model, zero_tangent=args.zero_tangent, fix_aspect=args.fix_aspect,
                              fix_principal_point=args.fix_principal_point, initial=initial,
                              outlier_factor=None if args.keep_outliers else args.outlier_factor,
                              max_view_rms_px=args.max_view_rms, min_views=args.min_views)


def _detect(board, paths, label: str, min_views: int, progress, model=None, model_name=None):
    from . import detect_files

    with progress(total=len(paths), desc=f"detect {label}", unit="image") as bar:
        found = detect_files(board, paths, progress=bar.update, model=model, model_name=model_name)
    print(f"{label}: board {board.spec} found in {len(found.detections)} of {len(paths)} images "
          f"({found.image_size[0]}x{found.image_size[1]})")
    for name, reason in found.failed.items():
        print(f"  skipped {found.paths[name]}: {reason}")
    if len(found.detections) < min_views:
        failed = ", ".join(found.paths[n].name for n in list(found.failed)[:8]) + (" ..." if len(found.failed) > 8 else "")
        why = f"not found in: {failed}" if found.failed else f"--min-views {min_views}: give more images or lower it"
        if not found.detections and board.kind != "chessboard":  # which dictionary would find markers?
            from rigs.dictionary_probe import no_marker_message, probe_dictionaries
            from rigs.images import read_grey

            empty = [n for n, reason in found.failed.items() if reason.startswith("no ")]
            probe = [read_grey(found.paths[n]) for n in empty[:3]]
            if probe and len(empty) == len(paths):
                d = board.target.dictionary
                why += "; " + no_marker_message(d, f"any of the {len(paths)} images", probe_dictionaries(probe, exclude=d),
                                                len(probe), "the --board spec's")
        raise ValueError(f"{label}: board {board.spec} found in {len(found.detections)} of {len(paths)} images, "
                         f"need {min_views} ({why})")
    return found


def _print_camera(camera, std=None) -> None:
    from .calibrate import PARAMETER_NAMES

    values = [camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2], *camera.dist]
    for name, value in zip(PARAMETER_NAMES, values):
        sd = f" +- {std[name]:.3g}" if std and name in std else ""
        print(f"  {name:6s} {value:14.6g}{sd}")


# ----------------------------------------------------------------------------------------------
# raxel calib pinhole


def _add_pinhole(methods) -> None:
    s = methods.add_parser("pinhole", help="calibrate one OpenCV pinhole camera from board images")
    _add_calib_options(s)
    s.add_argument("images", nargs="+", help="board images (files or glob patterns)")
    s.add_argument("-o", "--output", required=True, help="camera model: .json (raxel), .yml/.xml (OpenCV) or .cameramodel (mrcal)")
    s.add_argument("--plots", help="folder for residuals.png and coverage.png (default OUTPUT-plots)")
    s.add_argument("--no-plots", action="store_true", help="write no plots")
    s.set_defaults(func=_cmd_calib_pinhole)


def _cmd_calib_pinhole(args, cli) -> int:
    from . import calibrate_camera, parse_board, save_pinhole
    from .plots import plot_coverage, plot_residuals
    from rigs.fileio import write_json

    board = parse_board(args.board)
    options = _calibration_options(args)
    out, report, plots = _outputs(args)
    found = _detect(board, _expand_images(args.images), "camera", options.min_views, cli.progress,
                    options.initial, f"{args.initial} (--initial)")
    result = calibrate_camera(found.detections, found.image_size, options)
    print(f"{options.model}: RMS {result.rms_px:.4f} px over {len(result.views)} views, "
          f"coverage {100 * result.coverage_fraction:.0f} % of the image")
    _print_camera(result.camera, result.std)
    print("  view                      points  RMS (px)")
    for v in result.views:
        print(f"  {v.name:24s}  {len(v.uv):6d}  {v.rms_px:8.4f}")
    for name, reason in result.rejected.items():
        print(f"  rejected {name}: {reason}")
    save_pinhole(result.camera, out)
    write_json(report, dict(result.summary(), board=board.spec, images={n: str(p) for n, p in found.paths.items()},
                            skipped=found.failed))
    if plots is not None:
        plot_residuals(result, plots / "residuals.png")
        plot_coverage(result, plots / "coverage.png")
        print(f"plots in {plots}/")
    print(f"camera model -> {out}")
    return 0


# ----------------------------------------------------------------------------------------------
# raxel calib rig


def _add_rig(methods) -> None:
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


def _cmd_calib_rig(args, cli) -> int:
    from . import RigOptions, calibrate_rig, frame_key, parse_board
    from rigs import save_rig
    from rigs.fileio import write_json

    board = parse_board(args.board)
    options = RigOptions(intrinsics=_calibration_options(args), refine_intrinsics=not args.fix_intrinsics, method=args.method)
    out, report, plots = _outputs(args)
    cameras = {}
    for item in args.camera:
        name, sep, pattern = item.partition("=")
        if not sep or not name or not pattern:
            raise ValueError(f"--camera {item!r}: expected NAME=GLOB (e.g. left='left*.jpg')")
        if name in cameras:
            raise ValueError(f"--camera {name!r} given twice")
        cameras[name] = pattern
    if len(cameras) < 2:
        raise ValueError("calib rig needs at least two --camera NAME=GLOB")
    known, known_paths = {}, {}
    for item in args.intrinsics or []:
        name, sep, path = item.partition("=")
        if not sep or name not in cameras:
            raise ValueError(f"--intrinsics {item!r}: expected NAME=MODEL with NAME one of {', '.join(cameras)}")
        known[name] = _load_pinhole_option(path, "--intrinsics")
        known_paths[name] = path
    detections, sizes = {}, {}
    for name, pattern in cameras.items():
        if name in known:
            model, model_name = known[name], f"{known_paths[name]} (--intrinsics {name}=)"
        else:
            model, model_name = options.intrinsics.initial, f"{args.initial} (--initial)"
        found = _detect(board, _expand_images([pattern]), name, options.intrinsics.min_views, cli.progress, model, model_name)
        keyed = {}
        for image, det in found.detections.items():
            key = frame_key(image)
            if key in keyed:
                raise ValueError(f"camera {name!r}: images {keyed[key][0]} and {image} both map to frame {key!r}")
            keyed[key] = (image, det)
        detections[name] = {k: d for k, (_, d) in keyed.items()}
        sizes[name] = found.image_size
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
    save_rig(result.to_rig(f"calibrated from {board.spec} by raxel calib rig ({result.method}); rig frame = camera {names[0]}"), out)
    write_json(report, dict(result.summary(), board=board.spec))
    if plots is not None:
        from .plots import plot_coverage, plot_residuals

        for n in names:
            plot_residuals(result.single[n], plots / f"{n}-residuals.png")
            plot_coverage(result.single[n], plots / f"{n}-coverage.png")
        print(f"plots (single-camera fits) in {plots}/")
    print(f"rig -> {out}")
    return 0


# ----------------------------------------------------------------------------------------------
# raxel convert


def _add_convert(commands) -> None:
    s = commands.add_parser("convert", help="convert a camera model between raxel JSON, OpenCV YAML and mrcal (fitting a pinhole to other models)")
    s.add_argument("input", help="camera model: .json/.h5 (raxel), .yml/.yaml/.xml (OpenCV), .cameramodel (mrcal)")
    s.add_argument("output", help="pinhole model: .json, .yml/.yaml/.xml or .cameramodel")
    s.add_argument("--model", help="fit this OpenCV variant (default: keep a pinhole as is, opencv8 for other models)")
    s.add_argument("--depth-mm", type=float, action="append", help="fit non-central models at this working distance (repeatable)")
    s.add_argument("--fit-centre", action="store_true",
                   help="also fit the pinhole's centre (non-central models, with two or more different --depth-mm); "
                        "the centre is stored in the output (model_from_pinhole: JSON field, OpenCV key, mrcal extrinsics)")
    s.add_argument("--error-map", help="PNG of the approximation error")
    s.set_defaults(func=_cmd_convert)


def _cmd_convert(args, cli) -> int:
    from . import ApproximationOptions, fit_pinhole, load_pinhole, save_pinhole
    from .plots import plot_error_map
    from rigs import PinholeCamera

    from calib import check_outputs

    check_outputs((args.output, "output", "file"), (args.error_map, "--error-map", "file"))
    if args.fit_centre and len(set(args.depth_mm or [])) < 2:
        raise ValueError(f"--fit-centre needs two or more different --depth-mm (got {len(set(args.depth_mm or []))}): at one "
                         "depth the centre's distance trades against the focal length and any centre on the axis fits")
    model = load_pinhole(args.input)
    model_from_pinhole = None
    if isinstance(model, PinholeCamera) and args.model is None:
        if args.error_map:
            raise ValueError(f"--error-map: {args.input} is a pinhole model, copied as is with no approximation error to map "
                             "(give --model VARIANT to fit another variant and map its error)")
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
            model_from_pinhole = fit.model_from_pinhole
            print(f"pinhole centre in the model's frame: ({x:.4f}, {y:.4f}, {z:.4f}) mm "
                  f"(rig_from_pinhole = rig_from_camera @ translation(centre); stored in {args.output} as model_from_pinhole)")
        if args.error_map:
            plot_error_map(fit, args.error_map)
            print(f"error map -> {args.error_map}")
    save_pinhole(camera, args.output, model_from_pinhole=model_from_pinhole)
    print(f"{args.input} -> {args.output}")
    return 0
