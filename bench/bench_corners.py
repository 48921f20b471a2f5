"""Marker-corner accuracy on held-out-style renders (tests/heldout_render.py: 3x3 supersampled,
8-bit noise, OpenCV k1 = -0.2, 40 mm markers at 600-700 mm, views up to 55 degrees off axis and
three grazing ones): raxel's detector (without and with the camera model) against OpenCV's four
corner refinements.

Two sets of renders, so that the reported accuracy is not that of the renders a threshold was
tuned on:
(``tests/heldout_render.py``: ``TUNING_SET``, ``HELDOUT_SET``)
- the **tuning set** (seed 0, blur 0.6 px, noise 1.5 DN, grazing views at 62 / 70 / 78 deg): the
  detector's ``min_aspect`` (markers foreshortened beyond it are rejected) is swept over 0.40-0.70
  with the camera model, and the strictest value (the smallest tail) that still keeps every corner
  of the views up to 55 degrees (the detector's contract) is chosen;
- the **held-out set** (seed 1, blur 0.8 px, noise 2.5 DN, grazing views at 58 / 66 / 74 deg):
  every method is reported there, raxel with the tuned ``min_aspect`` (and the library default,
  if it differs).

    .venv/bin/python bench/bench_corners.py [--views 16] [--tuning-seed 0] [--heldout-seed 1]

``--real``: the calibration RMS (``cv2.calibrateCamera``) through raxel's chessboard / ChArUco
corners against ``findChessboardCornersSB`` and OpenCV's ``CharucoDetector`` on every real set of
``../shared/data`` (tests/real_corner_sets.py). ``--cell [POSES]``: the robot cell rendered by the
two independent renderers of tests/render_targets.py (tests/corner_cell.py): marker corners'
outward bias, extrinsics against the oracle and validation side errors, with the edge-growth
correction and without it (``edge_growth_mm=0``).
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

from heldout_render import HELDOUT_SET, TUNING_SET, HeldoutCamera  # noqa: E402

SWEEP = (0.40, 0.45, 0.50, 0.55, 0.60, 0.65, 0.70)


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


def score(shots, fn):
    """(errors (n,) px, rejected, worst (max error, view deg), seconds) of ``fn(img) -> ({id: uv}, n_rejected)``."""
    errors, rejected, worst, secs = [], 0, (0.0, None), 0.0
    for img, truth, ang in shots:
        t0 = time.perf_counter()
        found, n_rej = fn(img)
        secs += time.perf_counter() - t0
        rejected += n_rej
        e = [float(np.linalg.norm(uv - truth[fid])) for fid, uv in found.items()]
        errors += e
        if e and max(e) > worst[0]:
            worst = (max(e), ang)
    return np.array(errors), rejected, worst, secs


def tune_min_aspect(shots, target, model, options):
    """(chosen min_aspect, rows (value, found, of them in views <= 55 deg, rejected, p99, max)): the
    strictest value (the smallest tail) that still keeps every corner of the views up to 55 degrees
    that the loosest value keeps (the detector's contract)."""
    from rigs.detection import detect_target

    rows = []
    for a in SWEEP:
        o = replace(options, min_aspect=a)
        regular = sum(len(detect_target(img, target, model, o)) for img, _, ang in shots if ang <= 55.0 + 1e-9)
        e, rej, _, _ = score(shots, lambda img: (lambda d: (d.as_dict(), len(d.rejected)))(detect_target(img, target, model, o)))
        rows.append((a, len(e), regular, rej, float(np.percentile(e, 99)), float(e.max())))
    chosen = max(r[0] for r in rows if r[2] == rows[0][2])
    return chosen, rows


def real_table() -> None:
    from real_corner_sets import METHODS, calibration_rms, real_sets

    print("| real set | images | raxel RMS (views) | findChessboardCornersSB | CharucoDetector |")
    print("|---|---|---|---|---|")
    for name, (files, target) in real_sets().items():
        cells = []
        for m in ("raxel", "findChessboardCornersSB", "CharucoDetector"):
            r = None if (m == "CharucoDetector" and target.type != "charuco") else calibration_rms(files, target, METHODS[m])
            cells.append("-" if r is None else f"{r[0]:.4f} px ({r[1]})")
        print(f"| {name} | {len(files)} | " + " | ".join(cells) + " |")


def cell_table(poses: int) -> None:
    from corner_cell import LOOKS, run_cell

    from rigs.detection import DetectionOptions

    print("| renderer | corners | outward bias px | growth um | camera error mm (oracle) | side error mean / std mm |")
    print("|---|---|---|---|---|---|")
    for renderer in LOOKS:
        for label, opt in (("corrected", None), ("edge_growth_mm=0", DetectionOptions(edge_growth_mm=0.0))):
            run = run_cell(renderer, options=opt, poses=poses)
            b, se, n = run.outward_bias()
            ext, orc = run.extrinsics(), run.oracle()
            side = run.side_errors_mm()
            cams = ", ".join(f"{ext[c]:.4f} ({orc[c]:.4f})" for c in ext)
            print(f"| {renderer} {label} | {n} | {b:+.4f} +- {se:.4f} | {1000 * np.nanmean(run.growth_mm()):+.1f} | {cams} | "
                  f"{side.mean():+.4f} / {side.std():.4f} |")


def main(argv=None) -> int:
    import cv2

    from rigs import PinholeCamera
    from rigs.detection import DetectionOptions, detect_target
    from rigs.target import Target

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=16, help="regular views (0-55 deg) per set, plus the 3 grazing ones")
    ap.add_argument("--tuning-seed", type=int, default=TUNING_SET.seed)
    ap.add_argument("--heldout-seed", type=int, default=HELDOUT_SET.seed)
    ap.add_argument("--real", action="store_true", help="only the real chessboard / ChArUco sets")
    ap.add_argument("--cell", type=int, nargs="?", const=14, default=None, metavar="POSES",
                    help="only the robot cell on the independent renderers (POSES robot poses, default 14)")
    args = ap.parse_args(argv)
    if args.real or args.cell:
        if args.real:
            real_table()
        if args.cell:
            cell_table(args.cell)
        return 0
    if args.tuning_seed == args.heldout_seed:
        ap.error("the tuning and held-out seeds must differ")
    tuning, heldout = replace(TUNING_SET, seed=args.tuning_seed), replace(HELDOUT_SET, seed=args.heldout_seed)
    cam = HeldoutCamera()
    target = Target(type="aruco-grid", dictionary="DICT_4X4_50", markers=(4, 3), marker_mm=40.0, separation_mm=10.0)
    model = PinholeCamera(cam.size, cam.K, cam.dist)
    default = DetectionOptions()

    shots = tuning.shots(args.views)
    chosen, rows = tune_min_aspect(shots, target, model, default)
    print(f"{tuning.name}: seed {tuning.seed}, blur {tuning.blur_px} px, noise {tuning.noise} DN, "
          f"{len(shots)} views ({48 * len(shots)} corners), grazing {', '.join(f'{g:g}' for g in tuning.grazing_deg)} deg; "
          "min_aspect sweep, raxel edges + model:\n")
    print("| min_aspect (rejects beyond ~deg) | found | of them in views <= 55 deg | rejected | p99 | max |")
    print("|---|---|---|---|---|---|")
    for a, n, regular, rej, p99, mx in rows:
        mark = " (chosen)" if a == chosen else ""
        print(f"| {a:.2f} ({np.degrees(np.arccos(a / (2 - a))):.0f}){mark} | {n} | {regular} | {rej} | {p99:.3f} px | {mx:.3f} px |")
    print(f"\nchosen min_aspect {chosen:.2f} (library default {default.min_aspect:.2f})\n")

    shots = heldout.shots(args.views)
    tuned = replace(default, min_aspect=chosen)
    detect = lambda o, m: lambda img: (lambda d: (d.as_dict(), len(d.rejected)))(detect_target(img, target, m, o))  # noqa: E731
    methods = {
        f"raxel edges (min_aspect {chosen:.2f})": detect(tuned, None),
        f"raxel edges + model (min_aspect {chosen:.2f})": detect(tuned, model),
    }
    if chosen != default.min_aspect:
        methods[f"raxel edges + model (default {default.min_aspect:.2f})"] = detect(default, model)
    methods |= {
        "OpenCV NONE": lambda img: opencv_corners(img, target.dictionary, cv2.aruco.CORNER_REFINE_NONE),
        "OpenCV SUBPIX": lambda img: opencv_corners(img, target.dictionary, cv2.aruco.CORNER_REFINE_SUBPIX),
        "OpenCV CONTOUR": lambda img: opencv_corners(img, target.dictionary, cv2.aruco.CORNER_REFINE_CONTOUR),
        "OpenCV APRILTAG": lambda img: opencv_corners(img, target.dictionary, cv2.aruco.CORNER_REFINE_APRILTAG),
    }
    angles = [s[2] for s in shots]
    print(f"{heldout.name}: seed {heldout.seed}, blur {heldout.blur_px} px, noise {heldout.noise} DN, "
          f"{len(shots)} views ({48 * len(shots)} corners), view angles {min(angles):.0f}-{max(angles):.0f} deg\n")
    print("| corners vs truth | found | rejected | median | p90 | p99 | > 0.3 px | > 0.5 px | > 1 px | max (view deg) | ms/image |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, fn in methods.items():
        e, rejected, worst, secs = score(shots, fn)
        if not len(e):
            print(f"| {name} | 0 | - |")
            continue
        print(f"| {name} | {len(e)} | {rejected} | {np.median(e):.3f} px | {np.percentile(e, 90):.3f} px | "
              f"{np.percentile(e, 99):.3f} px | {(e > 0.3).sum()} | {(e > 0.5).sum()} | {(e > 1).sum()} | "
              f"{e.max():.3f} px ({worst[1]:.0f}) | {1000 * secs / len(shots):.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
