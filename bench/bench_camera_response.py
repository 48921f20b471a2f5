"""Marker corners under a non-linear camera response: the outward bias (markers seen larger: > 0),
the corner RMS error and the measured edge growth, with the image taken as linear (the default,
``response_gamma=1``) and linearised with the camera's gamma (``DetectionOptions.response_gamma``),
on both independent renderers of tests/render_targets.py (area coverage + Gaussian PSF; rotated
jittered samples + defocus disk, pedestal), one camera of the robot cell, its first POSES poses,
for each of SEEDS noise / jitter seeds. Also the detection CPU time with and without the
linearisation (their ratio). ``--black``: the look's pedestal is given too (``response_black``).

    .venv/bin/python bench/bench_camera_response.py [--seeds 1,2] [--poses 4] [--black]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: look -> changes from tests/corner_cell.LOOKS (the renderer's own blur, levels and noise)
VARIANTS = {
    "linear": {},
    "gamma 1.8": dict(gamma=1.8),
    "gamma 2.2": dict(gamma=2.2),
    "gamma 1/2.2": dict(gamma=1 / 2.2),
    "ink +30 um": dict(ink_mm=0.03),
    "ink +30 um, gamma 2.2": dict(ink_mm=0.03, gamma=2.2),
}


def main(argv=None) -> int:
    from calib.extrinsic_icp.synthetic import robot_cell
    from corner_cell import LOOKS
    from render_targets import RENDERERS, outward_errors
    from rigs import invert
    from rigs.detection import DetectionOptions, detect_target

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2", help="noise seeds (comma-separated)")
    ap.add_argument("--poses", type=int, default=4)
    ap.add_argument("--black", action="store_true",
                    help="also give the look's pedestal as response_black when the gamma is given")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    cell = robot_cell(n_poses=14, seed=0)
    cam = cell.rig.names[0]
    model = cell.rig[cam].model
    print(f"one camera ({cam}), {args.poses} poses x seeds {seeds}\n")
    print("| renderer, look | response_gamma | outward bias px | corner RMS px | growth um (min..max) |")
    print("|---|---|---|---|---|")
    secs = {1.0: 0.0, "given": 0.0}
    for rn in RENDERERS:
        r = RENDERERS[rn](model, cell.target)
        for name, change in VARIANTS.items():
            look = replace(LOOKS[rn], **change)
            shots = []
            for seed in seeds:
                rng = np.random.default_rng(seed)
                for i in cell.poses.indices[:args.poses]:
                    T = invert(cell.rig.rig_from_camera(cam)) @ cell.base_from_target(int(i))
                    shots.append((r.render(T, rng, look), r.truth(T)))
            for g in dict.fromkeys([1.0, look.gamma]):
                o, e, growth = [], [], []
                for img, truth in shots:
                    t0 = time.process_time()
                    black = look.pedestal if (args.black and g != 1.0) else 0.0
                    det = detect_target(img, cell.target, model, DetectionOptions(response_gamma=g, response_black=black))
                    if look.gamma != 1.0:
                        secs[1.0 if g == 1.0 else "given"] += time.process_time() - t0
                    a, b = outward_errors(det, truth)
                    o.extend(a)
                    e.extend(b)
                    growth.append(1000 * det.edge_growth_mm)
                o, e = np.array(o), np.array(e)
                print(f"| {rn}, {name} | {g:.3g} | {o.mean():+.4f} +- {o.std() / np.sqrt(len(o)):.4f} ({len(o)}) | "
                      f"{np.sqrt(np.mean(e ** 2)):.4f} | {np.mean(growth):+.1f} ({min(growth):+.1f}..{max(growth):+.1f}) |",
                      flush=True)
    print(f"\ndetection CPU time on the gamma looks, linearised / not: {secs['given'] / secs[1.0]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
