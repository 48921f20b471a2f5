"""``raxel info``, ``raxel simulate``, ``raxel target render`` and ``raxel show-geometry``: each command's options beside its body;
and the options and checks that the simulated scenes of other packages share (``raxel simulate target`` /
``validation``, added to ``cli.simulate`` by ``calib.extrinsic_icp`` and ``triangulate``).

``register(cli)`` adds them to the command line (see ``cli.CommandLine``); heavy libraries are
imported inside the bodies so that ``raxel --help`` stays instant.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["register", "add_printed_target_options", "printed_target_scene", "target_line", "scaled_rig", "check_scale",
           "check_sensor_options"]


def register(cli) -> None:
    """Add ``info``, ``simulate``, ``target render`` and ``show-geometry`` to ``cli.commands``."""
    from .rig import DEFAULT_RIG

    s = cli.commands.add_parser("info", help="describe any file raxel reads or writes")
    s.add_argument("file", help="rig, target, board or screens (.toml); camera model, sequence, robot poses, points "
                                "or other raxel JSON; registration, raxel model or simulator truth (.h5); image "
                                "(.png, .tif, .npy); robot poses (.csv); OpenCV .yml / mrcal .cameramodel (described "
                                "by calib.pinhole); or an output folder")
    s.add_argument("--json", action="store_true", help="camera models: their JSON summary instead of text")
    s.set_defaults(func=_cmd_info)

    from .screens import screen_names

    s = cli.commands.add_parser(
        "simulate", help="render captures with their ground truth: a monitor showing frames (this command), a robot-held "
                         "target (simulate target), validation shots (simulate validation)",
        description="Render what every camera of a rig records, with the truth beside it, to rehearse each step of the "
                    "chain: monitor captures for decode + calib generic (this command: --frames, --poses stage or "
                    "free), robot-held target captures for calib extrinsic (raxel simulate target), validation shots "
                    "for validate aruco (raxel simulate validation). Each prints what it renders and its estimated "
                    "time and size before it starts; Ctrl-C leaves no partial output.")
    s.add_argument("--rig", default=str(DEFAULT_RIG), help="rig TOML (default: the built-in Pi HQ rig)")
    s.add_argument("--frames", help="folder of frames to display (0000.png, 0001.png, ... in display order; "
                                    "with a sequence.json, exactly the frames it lists); required")
    s.add_argument("--screen", default="monitor-27in-4k",
                   help=f"shipped screen ({', '.join(screen_names())}), WIDTHxHEIGHT@PITCH_MM (e.g. 1920x1080@0.311) "
                        "or screens TOML")
    s.add_argument("--camera", action="append", help="only this camera (repeatable)")
    s.add_argument("--poses", default="10", metavar="N|stage[:N]|free[:N]",
                   help="the monitor poses: N (a count, 1-1000; default 10) positions of a linear stage between --near and --far "
                        "(the default, also 'stage' or 'stage:N'); 'free' or 'free:N' = N tilted poses (up to --max-tilt) "
                        "at distances spread over --near..--far, for calib generic without a stage")
    s.add_argument("--near", type=float, default=220.0, help="nearest monitor distance, mm")
    s.add_argument("--far", type=float, default=420.0, help="farthest monitor distance, mm (>= --near)")
    s.add_argument("--max-tilt", type=float, default=30.0, help="free poses: the largest tilt of the monitor, deg")
    s.add_argument("--scale", type=float, default=1.0, help="camera resolution factor in (0, 1] (e.g. 0.125)")
    s.add_argument("--bit-depth", type=int, default=12)
    s.add_argument("--blur", type=float, default=0.0, help="optical blur sigma, camera pixels (>= 0)")
    s.add_argument("--no-noise", action="store_true", help="noise-free captures")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--overwrite", action="store_true",
                   help="write into an output folder raxel did not create (only the files raxel writes are replaced)")
    s.add_argument("-o", "--output", help="capture folder: OUT/CAMERA/pose_NN/NNNN.png; required")
    s.set_defaults(func=_cmd_simulate)
    # the other scenes are added by the packages that consume them (calib.extrinsic_icp, triangulate)
    cli.simulate = s.add_subparsers(dest="scene", metavar="[SCENE]", required=False,
                                    title="other scenes (raxel simulate SCENE --help)")

    s = cli.commands.add_parser("target", help="printed targets (raxel.target TOML)")
    actions = s.add_subparsers(dest="target_command", required=True, metavar="ACTION")
    t = actions.add_parser("render", help="write a printable target image at true scale")
    t.add_argument("target", help="target spec TOML")
    t.add_argument("-o", "--output", required=True, help="PNG (with its print resolution)")
    t.add_argument("--dpi", type=float, default=600.0,
                   help="print resolution (the PNG stores whole pixels per metre; edges are anti-aliased, sizes exact)")
    t.add_argument("--margin", type=float, default=10.0, help="white margin, mm")
    t.add_argument("--no-strip", action="store_true",
                   help="leave out the verification strip under the sheet (a scale bar in mm, the dictionary, sizes and ids to check the print with a ruler)")
    t.set_defaults(func=_cmd_target_render)

    s = cli.commands.add_parser(
        "show-geometry", help="draw a calibrated rig (camera frusta and axes, robot-held target, points) as PNG + PLY",
        description="Draw every camera's frustum (the rays of its 4 image corners and its centre, from the model, "
                    "non-central ones as they are) and axes (x red, y green, z blue), the camera names and the rig "
                    "frame's axes, in the rig frame; optionally the target corners at every robot pose and "
                    "triangulated points. Writes OUT.png (two views: from above and oblique, equal scale) and "
                    "OUT.ply (one triangle mesh with vertex colours: segments as thin prisms, points as small "
                    "octahedra) for any 3D viewer.")
    s.add_argument("rig", help="rig TOML with rig_from_camera for every camera")
    s.add_argument("--points", help="triangulated points (points.json of raxel triangulate, rig frame)")
    s.add_argument("--target", help="target spec TOML (raxel.target) held by the robot; needs --robot-poses")
    s.add_argument("--robot-poses", help="robot poses JSON (raxel.robot-poses: ee_from_target, base_from_ee per pose; "
                                         "base = rig frame); needs --target")
    s.add_argument("--frustum-mm", type=float, default=80.0, help="frustum length along each ray, mm (default 80)")
    s.add_argument("-o", "--output", required=True, help="scene.png; scene.ply is written beside it")
    s.set_defaults(func=_cmd_show_geometry)


def _cmd_info(args, cli) -> int:
    from .info import describe_file

    print(describe_file(args.file, as_json=args.json))
    return 0


def _check_simulate_options(args) -> tuple[str, int]:
    """Range checks of ``raxel simulate``'s numbers; each message names the option. Returns the
    poses' (kind, count)."""
    import math

    from .simulate_runs import parse_pose_spec

    if args.frames is None or args.output is None:
        raise ValueError("raxel simulate: --frames and -o/--output are required for monitor captures "
                         "(the other scenes: raxel simulate target / validation --help)")
    kind, count = parse_pose_spec(args.poses)
    if not (math.isfinite(args.near) and args.near > 0):
        raise ValueError(f"--near must be a distance in mm > 0 (the monitor in front of the camera), got {args.near:g}")
    if not (math.isfinite(args.far) and args.far >= args.near):
        raise ValueError(f"--far must be a distance in mm >= --near ({args.near:g}), got {args.far:g}")
    if count > 1 and args.far == args.near:
        raise ValueError(f"--far must be > --near for {count} poses (all would sit at {args.near:g} mm)")
    if not (math.isfinite(args.max_tilt) and 0 <= args.max_tilt <= 70):
        raise ValueError(f"--max-tilt must be an angle in deg between 0 and 70, got {args.max_tilt:g}")
    check_scale(args.scale)
    check_sensor_options(args)
    return kind, count


def check_scale(scale: float) -> None:
    """``--scale`` of every simulate mode."""
    import math

    if not (math.isfinite(scale) and 0 < scale <= 1):
        raise ValueError(f"--scale must be a resolution factor in (0, 1], got {scale:g}")


def check_sensor_options(args) -> None:
    """``--bit-depth`` and ``--blur`` of every simulate mode."""
    import math

    if not 1 <= args.bit_depth <= 16:
        raise ValueError(f"--bit-depth must be between 1 and 16 (16-bit PNG captures), got {args.bit_depth}")
    if not (math.isfinite(args.blur) and args.blur >= 0):
        raise ValueError(f"--blur must be a sigma in camera pixels >= 0, got {args.blur:g}")


def scaled_rig(rig, scale: float, names=None):
    """``rig`` (only ``names``) at ``--scale``; refuses a scale that leaves a camera less than 2 pixels."""
    from .rig import Rig

    rig = Rig({n: rig[n] for n in (names or rig.names)}, rig.description, rig.path)
    if scale == 1:
        return rig
    try:
        out = rig.scaled(scale)
    except NotImplementedError as err:
        raise ValueError(f"{rig.path or 'rig'}: --scale {scale:g}: {err}") from None
    for name, cam in out.cameras.items():
        if min(cam.model.image_size) < 2:
            raise ValueError(f"--scale {scale:g} leaves camera {name!r} a {cam.model.image_size[0]}x{cam.model.image_size[1]} image")
    return out


def add_response_options(p) -> None:
    """``--response-gamma`` / ``--response-black`` of the commands that detect ArUco grids
    (``calib extrinsic``, ``validate aruco``): the camera's response, undone before the marker
    sides are fitted (:func:`rigs.camera_response.linearise`)."""
    p.add_argument("--response-gamma", type=float, default=1.0, metavar="G",
                   help="the camera's response, encoded = linear^(1/G): ArUco marker sides are fitted in linear light "
                        "(1: raw or linear captures; 2.2: sRGB-encoded images, e.g. most webcams' JPEGs); "
                        "a wrong value biases the corners (docs/EXTRINSICS.md)")
    p.add_argument("--response-black", type=float, default=0.0, metavar="DN",
                   help="a black level (0-255 scale) the camera adds after its response, removed before linearising")


def response_options(args) -> dict:
    """``DetectionOptions`` keywords of :func:`add_response_options`' options, checked."""
    import math

    if not (math.isfinite(args.response_gamma) and 0.2 <= args.response_gamma <= 5):
        raise ValueError(f"--response-gamma must be a response exponent in [0.2, 5], got {args.response_gamma:g}")
    if not (math.isfinite(args.response_black) and 0 <= args.response_black < 255):
        raise ValueError(f"--response-black must be a black level in [0, 255) DN, got {args.response_black:g}")
    return {"response_gamma": float(args.response_gamma), "response_black": float(args.response_black)}


def add_printed_target_options(p, *, blur: float = 0.5) -> None:
    """The options every simulated scene of a printed target shares (``raxel simulate target`` and
    ``raxel simulate validation``)."""
    from .rig import DEFAULT_RIG

    p.add_argument("--rig", default=str(DEFAULT_RIG),
                   help="rig TOML with every camera's model and rig_from_camera (default: the built-in Pi HQ rig)")
    p.add_argument("--target", help="target TOML (raxel.target) or spec string (default: a 4 x 3 grid of 40 mm "
                                    "DICT_4X4_50 markers, 10 mm apart)")
    p.add_argument("--scale", type=float, default=1.0, help="camera resolution factor in (0, 1] (e.g. 0.125)")
    p.add_argument("--bit-depth", type=int, default=12)
    p.add_argument("--blur", type=float, default=blur, help="optical blur sigma, camera pixels (>= 0)")
    p.add_argument("--no-noise", action="store_true", help="noise-free captures")
    p.add_argument("--supersample", type=int, default=2, help="rays per pixel side integrated over each pixel (1-4)")
    p.add_argument("--dpi", type=float, help="print resolution of the target's texture (default: 2 texture pixels per "
                                             "camera pixel at 600 mm, at least 100)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true",
                   help="write into an output folder raxel did not create (only the files raxel writes are replaced)")


def printed_target_scene(args):
    """(rig at --scale with poses, target, sensor, dpi) of :func:`add_printed_target_options`'
    options, every one checked before any work."""
    import math

    from . import load_rig
    from .simulate import Sensor
    from .simulate_runs import print_dpi
    from .target import Target, load_target

    check_scale(args.scale)
    check_sensor_options(args)
    if not 1 <= args.supersample <= 4:
        raise ValueError(f"--supersample must be between 1 and 4 rays per pixel side, got {args.supersample}")
    if args.dpi is not None and not (math.isfinite(args.dpi) and 10 <= args.dpi <= 2400):
        raise ValueError(f"--dpi must be a print resolution between 10 and 2400, got {args.dpi:g}")
    rig = load_rig(args.rig)
    for name in rig.names:
        rig.rig_from_camera(name)  # every camera needs its pose
    target = (Target(type="aruco-grid", dictionary="DICT_4X4_50", markers=(4, 3), marker_mm=40.0, separation_mm=10.0,
                     name="aruco-4x3-40mm") if args.target is None else load_target(args.target))
    rig = scaled_rig(rig, args.scale)
    sensor = Sensor(bit_depth=args.bit_depth, noise=not args.no_noise, blur_sigma_px=args.blur)
    dpi = args.dpi if args.dpi is not None else print_dpi([c.model for c in rig.cameras.values()])
    return rig, target, sensor, dpi


def target_line(target, dpi: float) -> str:
    """The target in one line, as the simulate scenes print it."""
    w, h = target.size_mm
    size = f"{target.marker_mm:g} mm markers" if target.type == "aruco-grid" else f"{target.square_mm:g} mm squares"
    return (f"target {target.name or target.type!r}: {target.type} {target.markers[0]}x{target.markers[1]} "
            f"{target.dictionary}, {size}, {w:g} x {h:g} mm, printed at {dpi:.0f} dpi")


def _cmd_simulate(args, cli) -> int:
    import numpy as np

    from . import load_rig, load_screen
    from .capture import read_frame_images, simulate_stage_captures
    from .chain_scene import tilted_poses
    from .fileio import check_output_dir
    from .simulate import Sensor, stage_poses
    from .simulate_runs import cost_lines, pose_lines, removed_on_failure, sensor_line

    kind, count = _check_simulate_options(args)
    rig = load_rig(args.rig)
    try:
        screen = load_screen(args.screen)
    except ValueError as err:
        raise ValueError(f"--screen: {err}") from None
    names = args.camera or rig.names
    for name in names:
        rig[name]  # noqa: B018 - unknown camera names fail before any work
    out = Path(args.output)
    for name in names:  # every output folder is checked before any work starts
        check_output_dir(out / name, args.overwrite)
    frames = read_frame_images(args.frames, screen)
    rig = scaled_rig(rig, args.scale, list(dict.fromkeys(names)))
    sensor = Sensor(bit_depth=args.bit_depth, noise=not args.no_noise, blur_sigma_px=args.blur)
    if kind == "free":
        poses = tilted_poses(screen, count, distances_mm=(args.near, args.far), max_tilt_deg=args.max_tilt, seed=args.seed)
    else:
        poses = stage_poses(screen, np.linspace(args.near, args.far, count))
    print(f"simulate: {len(rig.names)} camera(s) {', '.join(rig.names)} of {Path(args.rig)} (x{args.scale:g}); screen "
          f"{screen.name} {screen.resolution[0]}x{screen.resolution[1]} px @ {screen.pitch_mm:g} mm showing "
          f"{len(frames)} frames of {Path(args.frames)}", flush=True)
    for line in pose_lines(kind, poses, screen) + [sensor_line(sensor)]:
        print(line)
    jobs = [(len(poses) * len(frames), c.model.image_size, len(poses)) for c in rig.cameras.values()]
    for line in cost_lines(jobs, texture_px=screen.resolution[0] * screen.resolution[1]):
        print(line, flush=True)
    rng = np.random.default_rng(args.seed)
    with removed_on_failure(out):
        for name, cam in rig.cameras.items():
            with cli.progress(total=len(poses) * len(frames), desc=f"simulate {name}", unit="frame") as bar:
                simulate_stage_captures(cam.model, screen, frames, None, sensor, out / name, rng, poses=poses,
                                        pose_kind=kind, progress=bar.update, overwrite=args.overwrite)
            print(f"{name}: {len(poses)} poses x {len(frames)} frames ({kind}) -> {out / name}/ (pose_NN/NNNN.png, "
                  "truth.h5, camera.json)", flush=True)
    return 0


def _cmd_target_render(args, cli) -> int:
    from .target import load_target, render_target, write_print_png

    target = load_target(args.target)
    rendered = render_target(target, args.dpi, args.margin)
    if not args.no_strip:
        from .print_strip import with_verification_strip

        rendered = with_verification_strip(rendered, target)
    write_print_png(args.output, rendered)
    w, h = rendered.plane.size_mm
    pitch = rendered.plane.pitch_mm
    if target.type == "aruco-grid":
        feature, size_mm = "marker", target.marker_mm
    elif target.type == "charuco":
        feature, size_mm = "square", target.square_mm
    else:
        feature, size_mm = "square", target.square_mm
    px = size_mm / pitch
    edges = "whole pixels" if abs(px - round(px)) < 1e-6 else "edges anti-aliased to the exact size"
    extra = f", marker {target.marker_mm:.3f} mm" if target.type == "charuco" else ""
    print(f"{target.type} {target.markers[0]}x{target.markers[1]}: {rendered.plane.resolution[0]}x{rendered.plane.resolution[1]} px "
          f"at {args.dpi:g} dpi (PNG {round(1000 / pitch)} px/m = {pitch * 1000:.4f} um/px) = {w:.3f} x {h:.3f} mm; "
          f"{feature} {size_mm:.3f} mm = {px:.3f} px ({edges}){extra} -> {args.output}")
    return 0


def _cmd_show_geometry(args, cli) -> int:
    from . import load_rig
    from .robot_poses import read_robot_poses
    from .scene import build_scene, read_points
    from .scene_plots import save_scene

    png = Path(args.output)
    if png.suffix.lower() != ".png":
        raise ValueError(f"{png}: -o must name a .png file (the .ply is written beside it)")
    if (args.target is None) != (args.robot_poses is None):
        raise ValueError("--target and --robot-poses go together (the target corners at every robot pose)")
    if not args.frustum_mm > 0:
        raise ValueError(f"--frustum-mm must be > 0, got {args.frustum_mm:g}")
    rig = load_rig(args.rig)
    target_points = poses = points = None
    if args.target is not None:
        from .target import load_target

        target = load_target(args.target)
        poses = read_robot_poses(args.robot_poses)
        target_points = target.features()[1]
    if args.points is not None:
        points = read_points(args.points)[1]
    scene = build_scene(rig, args.frustum_mm, target_points, poses, points, title=str(args.rig))
    png, ply = save_scene(scene, png)
    extra = []
    if poses is not None:
        extra.append(f"{len(target_points)} target corners x {len(poses.indices)} robot poses")
    if points is not None:
        extra.append(f"{len(points)} points")
    print(f"{len(rig.names)} cameras ({', '.join(rig.names)})" + "".join(f", {e}" for e in extra) + f" -> {png}, {ply}")
    return 0
