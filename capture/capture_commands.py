"""``raxel capture patterns | latency | status | target`` and ``raxel camera-agent``: options beside bodies.

``add_capture_commands(cli)`` adds them (called from ``capture.commands.register``'s caller,
``cli.py``); every hardware or heavy library is imported inside the bodies.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

__all__ = ["add_capture_commands", "parse_camera_option"]

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def parse_camera_option(text: str) -> tuple[str, str]:
    """``NAME=SPEC`` of ``--camera`` -> (name, spec); the name is the camera's folder."""
    name, sep, spec = text.partition("=")
    if not sep or not _NAME.match(name) or not spec:
        raise ValueError(f"--camera {text!r}: expected NAME=SPEC (e.g. cam0=picamera2:0, cam1=remote:http://pi1:8766), "
                         f"NAME of letters, digits, _ . -")
    return name, spec


def _cameras(options: list[str]) -> dict[str, str]:
    specs = {}
    for text in options or []:
        name, spec = parse_camera_option(text)
        if name in specs:
            raise ValueError(f"--camera: camera {name} given twice")
        specs[name] = spec
    if not specs:
        raise ValueError("--camera NAME=SPEC: give at least one camera")
    return specs


def add_capture_commands(cli) -> None:
    """Add ``capture patterns``, ``capture latency``, ``capture status``, ``capture target`` and ``camera-agent``."""
    s = cli.commands.add_parser("capture", help="capture the monitor poses and the robot-held target with the rig's cameras")
    actions = s.add_subparsers(dest="capture_command", required=True, metavar="ACTION")

    def cameras_and_exposure(t):
        t.add_argument("--camera", action="append", metavar="NAME=SPEC",
                       help="a camera (repeatable): NAME=picamera2:0, NAME=opencv:0, NAME=sim:cam0?scale=0.125, "
                            "NAME=remote:http://HOST:8766 (a raxel camera-agent)")
        t.add_argument("--exposure-us", type=float, default=20000.0, help="exposure of every camera, microseconds")
        t.add_argument("--gain", type=float, default=1.0, help="analogue gain of every camera (>= 1)")

    t = actions.add_parser("patterns", help="one monitor pose: show every frame, trigger every camera, write "
                                            "CAPDIR/<camera>/<pose>/NNNN.png (resumes an interrupted pose)")
    t.add_argument("--sequence", required=True, help="the sequence.json the player (raxel show) serves")
    t.add_argument("--player", required=True, help="the player's URL (raxel show), e.g. http://monitor-pc:8765")
    cameras_and_exposure(t)
    t.add_argument("--pose", required=True, help="the pose's folder name, e.g. pose_00 (what raxel decode reads by default)")
    t.add_argument("--settle-ms", type=float, help="wait after the player's 'presented' answer before the trigger "
                                                   "(default: the measured latency + 25 %%, at least + 10 ms)")
    t.add_argument("--latency", help="latency file of raxel capture latency (default: CAPDIR/latency.json)")
    t.add_argument("-o", "--output", required=True, help="capture folder CAPDIR")
    t.add_argument("--status", action="store_true", help="after the pose, print raxel capture status (coverage, "
                                                         "distance and tilt of every pose, what is missing)")
    t.set_defaults(func=_cmd_patterns)

    t = actions.add_parser("latency", help="measure each camera's display + capture latency with flat levels; "
                                           "write CAPDIR/latency.json")
    t.add_argument("--player", required=True, help="the player's URL (raxel show)")
    cameras_and_exposure(t)
    t.add_argument("--trials", type=int, default=8, help="dark-to-bright switches")
    t.add_argument("--max-latency-ms", type=float, default=250.0, help="longest latency expected (each level is held this long)")
    t.add_argument("-o", "--output", required=True, help="capture folder CAPDIR (or a .json file)")
    t.set_defaults(func=_cmd_latency)

    t = actions.add_parser("status", help="per camera: coverage of the captured monitor poses, their distance and tilt, "
                                          "what calib generic still needs (text + status.png)")
    t.add_argument("capdir", metavar="CAPDIR", help="capture folder of raxel capture patterns")
    t.add_argument("--camera", action="append", metavar="NAME", help="only this camera (repeatable; default: every one)")
    t.add_argument("--sequence", help="sequence.json (default: the one the poses' .capture.json name)")
    t.add_argument("--screen", default="monitor-27in-4k", help="the monitor (shipped screen or screens TOML; its pitch "
                                                               "at the sequence's size gives the distances in mm)")
    t.add_argument("--pitch-mm", type=float, help="screen pixel pitch of the sequence's frames, mm (instead of --screen)")
    t.add_argument("--scale", type=float, default=0.25, help="resolution factor of the fast decode")
    t.add_argument("-o", "--output", help="coverage PNG (default CAPDIR/status.png)")
    t.set_defaults(func=_cmd_status)

    t = actions.add_parser("target", help="the robot-held target at every robot pose: CAPDIR/<camera>/NNNN.png + "
                                          "CAPDIR/poses.json, what raxel calib extrinsic reads")
    cameras_and_exposure(t)
    src = t.add_mutually_exclusive_group(required=True)
    src.add_argument("--robot", metavar="MODULE:FUNCTION",
                     help="FUNCTION(index) moves the robot to pose index and returns base_from_ee (4x4 mm), None when "
                          "done (MODULE importable, or FILE.py)")
    src.add_argument("--robot-poses", metavar="POSES", help="poses file (raxel.robot-poses JSON, CSV, UR text): before "
                                                            "each pose, move the robot there and press Enter")
    src.add_argument("--manual", action="store_true",
                     help="move the robot, press Enter and type its pose (x y z mm rx ry rz rad, or 16 numbers)")
    t.add_argument("--count", type=int, help="--robot: at most this many poses")
    t.add_argument("--target", help="target TOML or spec (e.g. aruco:4x3:40mm:10mm:DICT_4X4_50): show its detection per "
                                    "camera after each pose")
    t.add_argument("--rig", help="rig TOML with the cameras' models: the detection also gives the view angle")
    t.add_argument("--ee-from-target", metavar="JSON", help="the mount (a JSON with 'ee_from_target'), stored in "
                                                            "poses.json (default: none, calib extrinsic --estimate-mount)")
    t.add_argument("-o", "--output", required=True, help="capture folder CAPDIR")
    t.set_defaults(func=_cmd_target)

    t = cli.commands.add_parser("camera-agent", help="serve one camera over HTTP for raxel capture (run it on each Pi)")
    t.add_argument("--backend", default="picamera2:0", help="the camera's spec: picamera2:0, opencv:0, sim:cam0?...")
    t.add_argument("--host", default="0.0.0.0", help="address to listen on (0.0.0.0: every interface)")
    t.add_argument("--port", type=int, default=8766, help="port (0: any free port, printed)")
    t.set_defaults(func=_cmd_agent)


def _open_all(specs: dict[str, str], stack) -> dict:
    from .cameras import open_camera

    cams = {}
    for name, spec in specs.items():
        cam = open_camera(spec)
        stack.enter_context(cam)
        cams[name] = cam
    return cams


def _cmd_patterns(args, cli) -> int:
    import contextlib
    import math

    from patterns import load_sequence

    from .latency import read_latency, settle_from_latency
    from .pattern_capture import capture_pose
    from .player_client import PlayerClient

    specs = _cameras(args.camera)
    if not _NAME.match(args.pose):
        raise ValueError(f"--pose {args.pose!r}: a folder name of letters, digits, _ . - (e.g. pose_00)")
    capdir = Path(args.output)
    if capdir.exists() and not capdir.is_dir():
        raise ValueError(f"-o/--output: {capdir} exists and is not a folder")
    seq = load_sequence(args.sequence)
    if args.settle_ms is not None:
        if not (math.isfinite(args.settle_ms) and args.settle_ms >= 0):
            raise ValueError(f"--settle-ms: expected a time >= 0 ms, got {args.settle_ms}")
        settle, how = args.settle_ms / 1000, f"settle {args.settle_ms:g} ms (--settle-ms)"
    else:
        path = Path(args.latency) if args.latency else capdir / "latency.json"
        if not path.is_file():
            raise ValueError(f"{path}: no latency file: run raxel capture latency -o {capdir} first, or give --settle-ms")
        settle, how = settle_from_latency(read_latency(path), specs, path)
    player = PlayerClient(args.player)
    with contextlib.ExitStack() as stack:
        cams = _open_all(specs, stack)
        bar = stack.enter_context(cli.progress(total=len(seq.frames), desc=f"capture {args.pose}", unit="frame"))
        result = capture_pose(player, cams, specs, seq, Path(args.sequence), capdir, args.pose, settle_s=settle,
                              exposure_us=args.exposure_us, gain=args.gain, progress=bar.update,
                              on_resume=lambda k: bar.update(k))
    print(how)
    if args.status:
        _print_status(capdir, list(specs), None, None, "monitor-27in-4k", 0.25, capdir / "status.png", cli)
    if result.captured == 0:
        print(f"pose {args.pose}: all {result.total} frames already captured in {capdir} (nothing to do)")
        return 0
    resumed = f", resumed at frame {result.resumed_from}" if result.resumed_from else ""
    cams_s = max(result.camera_seconds.values(), default=0.0)
    over = result.seconds_per_frame - settle - cams_s - result.show_seconds
    print(f"pose {args.pose}: {result.captured} frames x {len(specs)} camera(s){resumed}; "
          f"{1000 * result.seconds_per_frame:.1f} ms per frame = player {1000 * result.show_seconds:.1f} + settle "
          f"{1000 * settle:.1f} + cameras {1000 * cams_s:.1f} + coordinator {1000 * over:.1f} ms")
    for name in specs:
        print(f"  {name}: {capdir / name / args.pose}/ (+ {args.pose}.capture.json)")
    return 0


def _cmd_latency(args, cli) -> int:
    import contextlib

    from .latency import measure_latency, settle_from_latency, write_latency
    from .player_client import PlayerClient

    specs = _cameras(args.camera)
    if args.trials < 1:
        raise ValueError(f"--trials: expected at least 1, got {args.trials}")
    if not args.max_latency_ms > 0:
        raise ValueError(f"--max-latency-ms: expected > 0, got {args.max_latency_ms}")
    out = Path(args.output)
    path = out if out.suffix == ".json" else out / "latency.json"
    player = PlayerClient(args.player)
    with contextlib.ExitStack() as stack:
        cams = _open_all(specs, stack)
        for cam in cams.values():
            cam.configure(args.exposure_us, args.gain, pose="latency", player=args.player)
        bar = stack.enter_context(cli.progress(total=args.trials, desc="latency", unit="trial"))
        result = measure_latency(player, cams, trials=args.trials, max_latency_s=args.max_latency_ms / 1000,
                                 progress=bar.update)
    write_latency(path, result, args.player, specs)
    print("camera   latency (ms)   bracket (ms)     capture (ms)")
    for name, row in result.items():
        lo, hi = row["bracket_ms"]
        print(f"{name:8s} {row['latency_ms']:10.1f}   {lo:6.1f} - {hi:6.1f}   {row['capture_ms']:10.1f}")
    settle, how = settle_from_latency({"cameras": result}, specs, path)
    print(f"{path}: written; capture patterns will use {how.split(' from ')[0]}")
    return 0


def _print_status(capdir: Path, cameras, sequence_path, pitch_mm, screen, scale, png, cli) -> None:
    from patterns import load_sequence

    from .coverage import camera_status, status_text, write_status_png
    from .pattern_capture import read_pose_metadata

    statuses = []
    for name in cameras:
        metas = sorted((capdir / name).glob("*.capture.json"))
        if not metas:
            raise ValueError(f"{capdir / name}: no <pose>.capture.json (not captured by raxel capture patterns)")
        seq_path = Path(sequence_path) if sequence_path else Path(read_pose_metadata(metas[0])["sequence"]["path"])
        seq = load_sequence(seq_path)
        if pitch_mm is not None:
            pitch = (pitch_mm, pitch_mm)
        else:
            from rigs import load_screen

            base = load_screen(screen)
            w_mm, h_mm = base.size_mm
            pitch = (w_mm / seq.screen_size[0], h_mm / seq.screen_size[1])
        with cli.progress(total=len(metas), desc=f"status {name}", unit="pose") as bar:
            st = camera_status(capdir, name, seq, pitch, scale=scale, progress=bar.update)
        statuses.append(st)
        print(status_text(st))
    write_status_png(statuses, png)
    print(f"coverage maps: {png}")


def _cmd_status(args, cli) -> int:
    import math

    capdir = Path(args.capdir)
    if not capdir.is_dir():
        raise FileNotFoundError(f"{capdir}: no such capture folder")
    if not (math.isfinite(args.scale) and 0.02 <= args.scale <= 1):
        raise ValueError(f"--scale: expected a resolution factor in [0.02, 1], got {args.scale}")
    if args.pitch_mm is not None and not (math.isfinite(args.pitch_mm) and args.pitch_mm > 0):
        raise ValueError(f"--pitch-mm: expected a pitch > 0 mm, got {args.pitch_mm}")
    cameras = args.camera or sorted(p.name for p in capdir.iterdir() if p.is_dir() and any(p.glob("*.capture.json")))
    if not cameras:
        raise ValueError(f"{capdir}: no camera folder with captured poses (<camera>/<pose>.capture.json)")
    _print_status(capdir, cameras, args.sequence, args.pitch_mm, args.screen, args.scale,
                  Path(args.output) if args.output else capdir / "status.png", cli)
    return 0


def _cmd_target(args, cli) -> int:
    import contextlib

    from .target_capture import RobotSource, capture_target, robot_function

    specs = _cameras(args.camera)
    capdir = Path(args.output)
    if capdir.exists() and not capdir.is_dir():
        raise ValueError(f"-o/--output: {capdir} exists and is not a folder")
    if args.count is not None and args.count < 1:
        raise ValueError(f"--count: expected at least 1, got {args.count}")
    target = models = mount = None
    if args.target:
        from rigs.target import parse_target

        target = parse_target(args.target)
    if args.rig:
        from rigs import load_rig

        rig = load_rig(args.rig)
        models = {n: rig[n].model for n in specs if n in rig.cameras}
    if args.ee_from_target:
        import numpy as np

        from rigs.fileio import read_json

        mount = np.asarray(read_json(args.ee_from_target, "mount file").get("ee_from_target"), dtype=float)
        if mount.shape != (4, 4):
            raise ValueError(f"{args.ee_from_target}: 'ee_from_target' must be a 4x4 matrix (mm)")
    if args.robot:
        source = RobotSource(function=robot_function(args.robot), count=args.count)
    elif args.robot_poses:
        from rigs.robot_poses import read_robot_poses

        poses = read_robot_poses(args.robot_poses, require_mount=False)
        source = RobotSource(poses=poses)
        if mount is None and poses.mount_given:
            mount = poses.ee_from_target
    else:
        source = RobotSource(manual=True)
    with contextlib.ExitStack() as stack:
        cams = _open_all(specs, stack)
        for cam in cams.values():
            cam.configure(args.exposure_us, args.gain, pose="target")
        done = capture_target(cams, capdir, source, target=target, models=models, ee_from_target=mount,
                              report=lambda text: print(text, flush=True))
    print(f"{len(done)} robot poses x {len(specs)} camera(s) in {capdir}/ (poses.json); next: raxel calib extrinsic "
          f"{capdir} --robot-poses {capdir / 'poses.json'} --rig RIG --target TARGET"
          + (" --estimate-mount" if mount is None else "") + " -o rig.toml")
    return 0


def _cmd_agent(args, cli) -> int:
    import time

    from .camera_agent import serve_camera

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port: expected 0-65535, got {args.port}")
    agent = serve_camera(args.backend, args.host, args.port)
    print(f"camera-agent: {agent.camera.camera_id} at {agent.url}", flush=True)
    try:
        while True:
            time.sleep(3600)
    finally:
        agent.close()
        print("camera-agent: stopped", file=sys.stderr)
