"""Pinhole calibration speed and accuracy against OpenCV, every figure measured in the same run.

* Rig calibration: three cameras of a simulated rig see a full 8x6 ChArUco board (0.1 px corner
  noise) in N frames. raxel's bundle adjustment (``calibrate_rig(method="bundle")``) against
  OpenCV 5 ``cv2.calibrateMultiview`` (``method="multiview"``), both after the same single-camera
  calibrations: wall time of the whole call and rig pose errors against the truth.
* Pinhole approximation of a non-central lens (the shipped Pi HQ cam0 truth, 1/2 scale):
  ``fit_pinhole`` (LM on the rays; centre fixed at the model's origin, or fitted) against
  ``cv2.calibrateCamera`` on the same rays cut at three depths as virtual planar targets (whose
  free poses let it move the centre too): wall time and reprojection RMS over the image.

Usage::

    .venv/bin/python bench/bench_pinhole.py [--frames 20]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _rig_data(frames: int, rng):
    from calib.pinhole import parse_board
    from calib.pinhole.synthetic import observe_board, ring_rig

    cams, rig_from_camera = ring_rig(3)
    board = parse_board("charuco:8x6:30mm:22mm:DICT_5X5_100")
    return cams, rig_from_camera, observe_board(cams, rig_from_camera, board.object_points, frames, rng, full_views=True)


def _pose_errors(result, rig_from_camera):
    from calib.pinhole.synthetic import relative_pose_errors

    err = relative_pose_errors(result.rig_from_camera, rig_from_camera)
    return float(err[:, 0].max()), float(err[:, 1].max())


def bench_rig(frames: int) -> dict:
    from calib.pinhole import RigOptions, calibrate_rig

    cams, rig_from_camera, dets = _rig_data(frames, np.random.default_rng(0))
    sizes = {n: c.image_size for n, c in cams.items()}
    out = {}
    for method in ("bundle", "multiview"):
        t0 = time.perf_counter()
        result = calibrate_rig(dets, sizes, RigOptions(method=method))
        seconds = time.perf_counter() - t0
        rot, trans = _pose_errors(result, rig_from_camera)
        out[method] = {"seconds": seconds, "rms_px": result.rms_px, "max_rotation_error_deg": rot, "max_position_error_mm": trans}
    out["time_ratio_bundle_over_multiview"] = out["bundle"]["seconds"] / out["multiview"]["seconds"]
    return out


def bench_approximation() -> dict:
    import cv2

    from calib.pinhole import ApproximationOptions, fit_pinhole
    from rigs import load_rig

    truth = load_rig()["cam0"].model.scaled(0.5)
    depths = (300.0, 550.0, 800.0)
    t0 = time.perf_counter()
    fit = fit_pinhole(truth, ApproximationOptions(model="opencv5", depths_mm=depths))
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    free = fit_pinhole(truth, ApproximationOptions(model="opencv5", depths_mm=depths, fit_centre=True))
    t_free = time.perf_counter() - t0
    # OpenCV: the same sampled rays cut at each depth are one planar 'view' each
    uv = fit.uv.reshape(-1, 2)
    t0 = time.perf_counter()
    o, d = truth.pixel_to_ray(uv)
    obj, img = [], []
    for z in depths:
        p = o + d * ((z - o[:, 2]) / d[:, 2])[:, None]
        obj.append(np.column_stack([p[:, :2], np.zeros(len(p))]).astype(np.float32))
        img.append(uv.astype(np.float32).reshape(-1, 1, 2))
    f0 = truth.pinhole.K[0, 0]
    K0 = np.array([[f0, 0, truth.image_size[0] / 2], [0, f0, truth.image_size[1] / 2], [0, 0, 1]])
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, tuple(truth.image_size), K0, np.zeros(5),
                                             flags=cv2.CALIB_USE_INTRINSIC_GUESS,
                                             criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-14))
    t_cv = time.perf_counter() - t0
    return {"fit_pinhole": {"seconds": t_ours, "rms_px": fit.rms_px, "max_px": fit.max_px},
            "fit_pinhole(fit_centre=True)": {"seconds": t_free, "rms_px": free.rms_px, "max_px": free.max_px,
                                             "centre_mm": free.centre_mm.tolist()},
            "cv2.calibrateCamera (virtual planes, poses free)": {"seconds": t_cv, "rms_px": float(rms)},
            "time_ratio_ours_over_opencv": t_ours / t_cv}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20)
    args = p.parse_args()
    print(json.dumps({"rig": bench_rig(args.frames), "approximation": bench_approximation()}, indent=1))


if __name__ == "__main__":
    main()
