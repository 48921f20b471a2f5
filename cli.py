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
    from rigs.capture import write_image
    from rigs.simulate import Sensor, render, stage_poses, view_plane

    screen = load_screen("monitor-27in-4k")
    ctx.log(f"rig: {len(ctx.truth_rig.cameras)} cameras (simulated truth, {ctx.scale:g} x 4056x3040); "
            f"screen: {screen.name} {screen.resolution[0]}x{screen.resolution[1]} @ {screen.pitch_mm} mm")
    checker = ((np.add.outer(np.arange(screen.resolution[1]) // 120, np.arange(screen.resolution[0]) // 120) % 2) * 255).astype(np.uint8)
    rows = []
    for name, cam in ctx.truth_rig.cameras.items():
        pose = stage_poses(screen, [300.0])[0]
        view = view_plane(cam.model, pose, screen)
        img = render(view, checker, Sensor(), ctx.rng)
        write_image(ctx.out / "scene" / f"{name}_screen_300mm.png", (img << 4).astype(np.uint16))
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


DEMO_STAGES = [("scene", _demo_scene)]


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
