"""``raxel simulate validation``: validation shots of a printed target with their truth, what
``raxel validate aruco`` reads - to rehearse a metrology validation.

Layout written (atomically): the shots of :mod:`triangulate.shots` (``OUT/<camera>/shot_NN.png``,
``OUT/truth.json`` = ``raxel.validation-truth`` v1), plus ``OUT/rig.toml`` (the rendered rig: true
models at ``--scale`` and true poses) and ``OUT/target.toml``. The target poses are
:func:`triangulate.shots.target_poses_in_bin`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["register"]


def register(cli) -> None:
    """Add ``simulate validation`` to ``cli.simulate``."""
    from rigs.commands import add_printed_target_options

    s = cli.simulate.add_parser(
        "validation", help="validation shots of a target + truth.json, for validate aruco",
        description="Render every camera of a rig seeing a printed target at N poses in the bin (face up, turned and "
                    "tilted at random), with the true target poses (truth.json) and the rendered rig (rig.toml): "
                    "what raxel validate aruco reads.")
    add_printed_target_options(s)
    s.add_argument("--shots", type=int, default=8, metavar="N", help="how many target poses (a count, 1-500)")
    s.add_argument("--max-tilt", type=float, default=20.0, help="largest tilt of the target from face up, deg (0-60)")
    s.add_argument("-o", "--output", required=True, help="capture folder: OUT/CAMERA/shot_NN.png, truth.json")
    s.set_defaults(func=_cmd_simulate_validation)


def _cmd_simulate_validation(args, cli) -> int:
    import math

    from rigs import render_target, save_target
    from rigs.commands import printed_target_scene, target_line
    from rigs.fileio import atomic_dir, check_output_dir
    from rigs.simulate_runs import cost_lines, removed_on_failure, sensor_line, write_truth_rig

    from .shots import render_shot_images, target_poses_in_bin, write_validation_truth

    if not 1 <= args.shots <= 500:
        raise ValueError(f"--shots must be a count between 1 and 500, got {args.shots}")
    if not (math.isfinite(args.max_tilt) and 0 <= args.max_tilt <= 60):
        raise ValueError(f"--max-tilt must be an angle in deg between 0 and 60, got {args.max_tilt:g}")
    out = Path(args.output)
    check_output_dir(out, args.overwrite)
    rig, target, sensor, dpi = printed_target_scene(args)
    rng = np.random.default_rng(args.seed)
    poses = target_poses_in_bin(target, args.shots, rng, tilt_deg=args.max_tilt)
    shots = {f"shot_{i:02d}": T for i, T in enumerate(poses)}

    print(f"simulate validation: {len(rig.names)} cameras {', '.join(rig.names)} of {Path(args.rig)} (x{args.scale:g}); "
          + target_line(target, dpi), flush=True)
    centre = np.array([*np.divide(target.size_mm, 2), 0.0])
    for shot, T in shots.items():
        c = T[:3, :3] @ centre + T[:3, 3]
        tilt = float(np.degrees(np.arccos(np.clip(-T[2, 2], -1, 1))))
        seen = [n for n in rig.names if np.isfinite(rig.project(n, c[None])).all()
                and rig[n].model.in_image(rig.project(n, c[None])).all()]
        print(f"  {shot}: target centre ({c[0]:.0f}, {c[1]:.0f}, {c[2]:.0f}) mm (rig frame), tilt {tilt:.1f} deg; "
              f"centre seen by {len(seen)} of {len(rig.names)} cameras")
    print(sensor_line(sensor, args.supersample))
    for line in cost_lines([(len(shots), c.model.image_size, len(shots)) for c in rig.cameras.values()],
                           supersample=args.supersample):
        print(line, flush=True)

    rendered = render_target(target, dpi, margin_mm=10.0)
    with removed_on_failure(out), cli.progress(total=len(shots) * len(rig.names), desc="simulate validation",
                                               unit="image") as bar:
        with atomic_dir(out, args.overwrite) as tmp:
            render_shot_images(rig, rendered, shots, tmp, rng, sensor=sensor, supersample=args.supersample,
                               progress=bar.update)
            write_validation_truth(tmp, shots, target.to_toml())
            write_truth_rig(rig, tmp, f"simulated by raxel simulate validation (x{args.scale:g}): the true models and poses")
            save_target(target, tmp / "target.toml")
    print(f"{len(shots)} shots x {len(rig.names)} cameras -> {out}/ (CAMERA/shot_NN.png, truth.json, rig.toml, target.toml)")
    print(f"next: raxel validate aruco --rig {out / 'rig.toml'} --target {out / 'target.toml'} {out} -o validation-report")
    return 0
