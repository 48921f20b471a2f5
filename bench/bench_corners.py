"""Marker-corner accuracy on held-out-style renders (tests/heldout_render.py: 3x3 supersampled,
blur 0.6 px, 8-bit noise, OpenCV k1 = -0.2, 40 mm markers at 600-700 mm, views up to 55 degrees
off axis and three grazing ones at 62-78 degrees): raxel's detector (without and with the camera
model) against OpenCV's four corner refinements.

    .venv/bin/python bench/bench_corners.py [--views 16] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from heldout_render import HeldoutCamera, Renderer, heldout_views  # noqa: E402


def opencv_corners(img, dictionary, method):
    import cv2

    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = method
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)), p)
    corners, ids, _ = det.detectMarkers(img)
    out = {}
    if ids is not None:
        for mid, c in zip(ids.ravel(), corners):
            if mid < 12:
                for k, uv in enumerate(np.asarray(c, float).reshape(4, 2)):
                    out[4 * int(mid) + k] = uv
    return out, 0


def main(argv=None) -> int:
    import cv2

    from rigs import PinholeCamera
    from rigs.detection import detect_target
    from rigs.target import Target

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cam = HeldoutCamera()
    rng = np.random.default_rng(args.seed)
    poses, angles = heldout_views(rng, args.views)
    renderer = Renderer(cam, "DICT_4X4_50")
    target = Target(type="aruco-grid", dictionary="DICT_4X4_50", markers=(4, 3), marker_mm=40.0, separation_mm=10.0)
    model = PinholeCamera(cam.size, cam.K, cam.dist)
    methods = {
        "raxel edges": lambda img: (lambda d: (d.as_dict(), len(d.rejected)))(detect_target(img, target)),
        "raxel edges + model": lambda img: (lambda d: (d.as_dict(), len(d.rejected)))(detect_target(img, target, model)),
        "OpenCV NONE": lambda img: opencv_corners(img, target.dictionary, cv2.aruco.CORNER_REFINE_NONE),
        "OpenCV SUBPIX": lambda img: opencv_corners(img, target.dictionary, cv2.aruco.CORNER_REFINE_SUBPIX),
        "OpenCV CONTOUR": lambda img: opencv_corners(img, target.dictionary, cv2.aruco.CORNER_REFINE_CONTOUR),
        "OpenCV APRILTAG": lambda img: opencv_corners(img, target.dictionary, cv2.aruco.CORNER_REFINE_APRILTAG),
    }
    errors = {m: [] for m in methods}
    rejected = {m: 0 for m in methods}
    worst = {m: (0.0, None) for m in methods}
    secs = {m: 0.0 for m in methods}
    for T, ang in zip(poses, angles):
        img = renderer.render(T, rng)
        truth = renderer.truth(T)
        for name, fn in methods.items():
            t0 = time.perf_counter()
            found, n_rej = fn(img)
            secs[name] += time.perf_counter() - t0
            rejected[name] += n_rej
            e = [float(np.linalg.norm(uv - truth[fid])) for fid, uv in found.items()]
            errors[name] += e
            if e and max(e) > worst[name][0]:
                worst[name] = (max(e), ang)
    total = 48 * len(poses)
    print(f"{len(poses)} views ({total} corners), view angles {min(angles):.0f}-{max(angles):.0f} deg\n")
    print("| corners vs truth | found | rejected | median | p90 | p99 | > 0.3 px | > 0.5 px | > 1 px | max (view deg) | ms/image |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in methods:
        e = np.array(errors[name])
        if not len(e):
            print(f"| {name} | 0 | - |")
            continue
        print(f"| {name} | {len(e)} | {rejected[name]} | {np.median(e):.3f} px | {np.percentile(e, 90):.3f} px | "
              f"{np.percentile(e, 99):.3f} px | {(e > 0.3).sum()} | {(e > 0.5).sum()} | {(e > 1).sum()} | "
              f"{e.max():.3f} px ({worst[name][1]:.0f}) | {1000 * secs[name] / len(poses):.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
