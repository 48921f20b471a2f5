"""``raxel simulate target``: robot-held target captures with their truth, what ``raxel calib
extrinsic`` reads - to rehearse an extrinsic calibration, the robot-accuracy options included.

Layout written (atomically: the folder appears complete or not at all)::

    OUT/<camera>/NNNN.png   16-bit PNG (sensor values left-aligned), camera <camera> at robot pose NNNN
    OUT/poses.json          raxel.robot-poses v1: the poses as the robot reports them (with --robot-noise-*)
                            and the true mount ee_from_target
    OUT/truth.json          raxel.robot-cell-truth v1: true rig_from_camera per camera, ee_from_target,
                            base_from_ee per pose index, the robot noise added, the target TOML text
    OUT/rig.toml            the rendered rig (true models at --scale, rig.CAMERA.json / .h5 beside it)
    OUT/target.toml         the printed target

The cell is :func:`calib.extrinsic_icp.synthetic.robot_cell` (target face up over the bin, every
corner in every image) rendered by :func:`~calib.extrinsic_icp.synthetic.render_capture_images`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["register", "read_cell_truth", "TRUTH_FORMAT"]

TRUTH_FORMAT = "raxel.robot-cell-truth"


def register(cli) -> None:
    """Add ``simulate target`` to ``cli.simulate``."""
    from rigs.commands import add_printed_target_options

    s = cli.simulate.add_parser(
        "target", help="robot-held target captures + poses.json + truth, for calib extrinsic",
        description="Render every camera of a rig seeing a robot-held target at N robot poses over the bin (the "
                    "target face up, every corner in every image), with the robot poses (poses.json, optionally "
                    "with robot noise) and the truth (truth.json: the true camera poses and mount; rig.toml: the "
                    "rendered rig): what raxel calib extrinsic reads.")
    add_printed_target_options(s)
    s.add_argument("--robot-poses", type=int, default=14, metavar="N", help="how many robot poses (a count, 3-500)")
    s.add_argument("--max-tilt", type=float, default=25.0, help="largest tilt of the target from face up, deg (5-60)")
    s.add_argument("--robot-noise-mm", type=float, default=0.0, metavar="MM",
                   help="Gaussian error per axis added to the reported robot positions (base frame), mm")
    s.add_argument("--robot-noise-deg", type=float, default=0.0, metavar="DEG",
                   help="Gaussian error per axis added to the reported robot orientations (about the flange), deg")
    s.add_argument("-o", "--output", required=True, help="capture folder: OUT/CAMERA/NNNN.png, poses.json, truth.json")
    s.set_defaults(func=_cmd_simulate_target)


def read_cell_truth(path) -> dict:
    """``truth.json`` of ``raxel simulate target``: ``{"rig_from_camera": {camera: (4, 4)},
    "ee_from_target": (4, 4), "base_from_ee": {index: (4, 4)}, "robot_noise_mm", "robot_noise_deg"}``
    (mm, numpy arrays); raises ``ValueError`` naming the file when it is not that format."""
    from rigs.fileio import check_format, read_json

    data = read_json(path, "simulated cell truth")
    check_format(data, path, TRUTH_FORMAT, (1,))
    try:
        return {"rig_from_camera": {k: np.asarray(v, float) for k, v in data["rig_from_camera"].items()},
                "ee_from_target": np.asarray(data["ee_from_target"], float),
                "base_from_ee": {int(k): np.asarray(v, float) for k, v in data["base_from_ee"].items()},
                "robot_noise_mm": float(data["robot_noise_mm"]), "robot_noise_deg": float(data["robot_noise_deg"])}
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise ValueError(f"{path}: invalid {TRUTH_FORMAT} file ({err})") from None


def _check(args) -> None:
    import math

    if not 3 <= args.robot_poses <= 500:
        raise ValueError(f"--robot-poses must be a count between 3 and 500, got {args.robot_poses}")
    if not (math.isfinite(args.max_tilt) and 5 <= args.max_tilt <= 60):
        raise ValueError(f"--max-tilt must be an angle in deg between 5 and 60, got {args.max_tilt:g}")
    for option, value, top in (("--robot-noise-mm", args.robot_noise_mm, 50.0), ("--robot-noise-deg", args.robot_noise_deg, 10.0)):
        if not (math.isfinite(value) and 0 <= value <= top):
            raise ValueError(f"{option} must be between 0 and {top:g}, got {value:g}")


def _cmd_simulate_target(args, cli) -> int:
    from rigs import save_target
    from rigs.commands import printed_target_scene, target_line
    from rigs.fileio import atomic_dir, check_output_dir, write_json
    from rigs.robot_poses import write_robot_poses
    from rigs.simulate_runs import cost_lines, removed_on_failure, sensor_line, write_truth_rig

    from .synthetic import perturb_poses, render_capture_images, robot_cell

    _check(args)
    out = Path(args.output)
    check_output_dir(out, args.overwrite)
    rig, target, sensor, dpi = printed_target_scene(args)
    rng = np.random.default_rng(args.seed)
    cell = robot_cell(1.0, args.robot_poses, args.seed, rig=rig, target=target, tilt_deg=args.max_tilt)
    reported = perturb_poses(cell.poses, rng, translation_mm=args.robot_noise_mm,
                             rotation_rad=float(np.radians(args.robot_noise_deg)))

    print(f"simulate target: {len(rig.names)} cameras {', '.join(rig.names)} of {Path(args.rig)} (x{args.scale:g}); "
          + target_line(target, dpi), flush=True)
    centres = np.array([cell.base_from_target(int(i))[:3, :3] @ [*np.divide(target.size_mm, 2), 0.0]
                        + cell.base_from_target(int(i))[:3, 3] for i in cell.poses.indices])
    tilts = [float(np.degrees(np.arccos(np.clip(-cell.base_from_target(int(i))[2, 2], -1, 1)))) for i in cell.poses.indices]
    print(f"{len(cell.poses)} robot poses over the bin: target centre x {centres[:, 0].min():.0f}..{centres[:, 0].max():.0f}, "
          f"y {centres[:, 1].min():.0f}..{centres[:, 1].max():.0f}, z {centres[:, 2].min():.0f}..{centres[:, 2].max():.0f} mm "
          f"(rig frame), tilt {min(tilts):.1f}-{max(tilts):.1f} deg from face up; mount ee_from_target t = "
          f"[{', '.join(f'{v:.1f}' for v in cell.poses.ee_from_target[:3, 3])}] mm")
    moved = np.array([np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in zip(reported.base_from_ee, cell.poses.base_from_ee)])
    if args.robot_noise_mm or args.robot_noise_deg:
        print(f"robot noise in poses.json: {args.robot_noise_mm:g} mm and {args.robot_noise_deg:g} deg per axis "
              f"(positions moved by {np.sqrt(np.mean(moved ** 2)):.3f} mm RMS); truth.json has the true poses")
    else:
        print("robot noise: none (poses.json holds the true poses)")
    print(sensor_line(sensor, args.supersample))
    n = len(cell.poses)
    for line in cost_lines([(n, c.model.image_size, n) for c in rig.cameras.values()], supersample=args.supersample):
        print(line, flush=True)

    with removed_on_failure(out), cli.progress(total=n * len(rig.names), desc="simulate target", unit="image") as bar:
        with atomic_dir(out, args.overwrite) as tmp:
            render_capture_images(cell, tmp, rng, sensor=sensor, supersample=args.supersample, dpi=dpi, progress=bar.update)
            write_robot_poses(tmp / "poses.json", reported)
            write_json(tmp / "truth.json", {
                "format": TRUTH_FORMAT, "version": 1, "target": target.to_toml(),
                "rig_from_camera": {name: rig.rig_from_camera(name) for name in rig.names},
                "ee_from_target": cell.poses.ee_from_target,
                "base_from_ee": {str(int(i)): T for i, T in zip(cell.poses.indices, cell.poses.base_from_ee)},
                "robot_noise_mm": args.robot_noise_mm, "robot_noise_deg": args.robot_noise_deg})
            write_truth_rig(rig, tmp, f"simulated by raxel simulate target (x{args.scale:g}): the true models and poses")
            save_target(target, tmp / "target.toml")
    print(f"{n} robot poses x {len(rig.names)} cameras -> {out}/ (CAMERA/NNNN.png, poses.json, truth.json, rig.toml, "
          "target.toml)")
    sigma = (f" --robot-sigma-mm {max(args.robot_noise_mm, 0.01):g} --robot-sigma-deg {max(args.robot_noise_deg, 0.001):g}"
             if args.robot_noise_mm or args.robot_noise_deg else "")
    print(f"next: raxel calib extrinsic {out} --rig {out / 'rig.toml'} --target {out / 'target.toml'} "
          f"--robot-poses {out / 'poses.json'}{sigma} -o calibrated-rig.toml")
    return 0
