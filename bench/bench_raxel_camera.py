"""Speed of the raxel model's pixel_to_ray and project against the OpenCV-style pinhole, in one run.

The model is the per-pixel ray field of the shipped Pi HQ truth lens (non-central) at full
resolution (4056x3040, or ``--scale``); 1e6 random sub-pixel positions and points 450-650 mm along
their rays. Speeds are points per second and the ratio to ``PinholeCamera`` (its closed-form
projection and Newton undistortion) measured in the same run; the issue's floor is 1e5 points/s
each way on 2 cores.

Run: ``.venv/bin/python bench/bench_raxel_camera.py [--points 1000000] [--scale 1]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rigs import RaxelCamera, load_rig  # noqa: E402
from rigs.raxel_camera import lines_from_rays  # noqa: E402
from timing import best_of  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--scale", type=float, default=1.0)
    args = ap.parse_args()
    truth = load_rig()["cam0"].model
    if args.scale != 1:
        truth = truth.scaled(args.scale)
    w, h = truth.image_size
    t0 = time.perf_counter()
    o, d = truth.pixel_to_ray(truth.pixel_grid())
    model = RaxelCamera(lines_from_rays(o, d).reshape(h, w, 4), np.ones((h, w), bool))
    del o, d
    print(f"model {w}x{h} from the truth lens in {time.perf_counter() - t0:.1f} s")
    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 0], [w - 1, h - 1], (args.points, 2))
    model.project(np.array([[0.0, 0.0, 500.0]]))  # compile the kernels, build the look-up seed
    pinhole = truth.pinhole
    t_ray, (origins, directions) = best_of(lambda: model.pixel_to_ray(uv))
    t_ray_pin, _ = best_of(lambda: pinhole.pixel_to_ray(uv))
    X = origins + directions * rng.uniform(450, 650, (len(uv), 1))
    t_proj, back = best_of(lambda: model.project(X))
    t_proj_pin, _ = best_of(lambda: pinhole.project(X))
    err = np.linalg.norm(back - uv, axis=1)
    _, d_true = truth.pixel_to_ray(uv[:100000])
    ang = np.linalg.norm(directions[:100000] - d_true, axis=1)
    n = len(uv)
    print(f"{n} points, {w}x{h} model")
    print("                 points/s   ratio to pinhole (time)")
    print(f"  pixel_to_ray  {n / t_ray:10.3g}   {t_ray / t_ray_pin:.2f}x   (pinhole {n / t_ray_pin:.3g}/s)")
    print(f"  project       {n / t_proj:10.3g}   {t_proj / t_proj_pin:.2f}x   (pinhole {n / t_proj_pin:.3g}/s)")
    print(f"  round trip |project(pixel_to_ray(uv)) - uv|: max {np.nanmax(err):.2e} px, NaN {np.isnan(err).sum()}")
    print(f"  bicubic vs the lens between pixel centres: max direction error {ang.max():.2e} rad")


if __name__ == "__main__":
    main()
