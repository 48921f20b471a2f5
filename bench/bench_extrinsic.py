"""Extrinsics from a robot-held target: accuracy and time against OpenCV on one simulated cell.

1. Mount estimation (robot-world hand-eye) on projected corners with pixel and robot noise, the
   mount given 3 mm / 1.5 deg wrong: raxel's joint refinement (``estimate_mount=True``, all
   cameras and the mount together) against ``cv2.calibrateRobotWorldHandEye`` (SHAH, LI; one
   camera at a time, from per-view PnP target poses).
2. Rendered images (1/4-scale non-central Pi HQ rig, 14 poses): raxel corners + ICP only, raxel
   corners + joint refinement, and OpenCV CORNER_REFINE_SUBPIX corners + one solvePnP per camera
   over all views (the camera's pinhole; points in the base frame).

Run: ``.venv/bin/python bench/bench_extrinsic.py [--scale 0.25] [--no-images]``
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calib.extrinsic_icp import ExtrinsicOptions, calibrate_extrinsics  # noqa: E402
from calib.extrinsic_icp.synthetic import (perturb_poses, pose_errors, project_corners, render_captures,  # noqa: E402
                                           robot_cell)
from rigs import invert, make_transform, rotvec_to_matrix  # noqa: E402


def _row(name, errs, seconds):
    dt = [e[0] for e in errs]
    dr = [e[1] for e in errs]
    return f"{name:34s} {np.mean(dt):9.4f} {np.max(dt):9.4f} {np.mean(dr):9.5f} {np.max(dr):9.5f} {seconds:8.3f}"


def bench_mount(cell, pixel_sigma=0.1, robot_mm=0.05, robot_rad=5e-5, seed=0):
    import cv2

    truth_mount = cell.poses.ee_from_target
    wrong = truth_mount @ make_transform(rotvec_to_matrix(np.deg2rad([1.0, -0.8, 0.7])), [2.0, -1.5, 1.5])
    given = perturb_poses(cell.poses, seed, translation_mm=robot_mm, rotation_rad=robot_rad, ee_from_target=wrong)
    obs = project_corners(cell, pixel_sigma, rng=seed + 1)
    print(f"\n1. mount estimation: pixel noise {pixel_sigma} px, robot noise {robot_mm} mm / {robot_rad:g} rad, "
          f"mount given {pose_errors(truth_mount, wrong)[0]:.2f} mm / {pose_errors(truth_mount, wrong)[1]:.2f} deg off")
    print(f"{'method':34s} {'cam mm':>9s} {'max':>9s} {'cam deg':>9s} {'max':>9s} {'time s':>8s}   mount mm / deg")
    calibrate_extrinsics(cell.rig, cell.target, given, obs, ExtrinsicOptions(estimate_mount=True))  # compile
    t = time.perf_counter()
    res = calibrate_extrinsics(cell.rig, cell.target, given, obs, ExtrinsicOptions(estimate_mount=True))
    sec = time.perf_counter() - t
    errs = [pose_errors(cell.rig.rig_from_camera(n), c.base_from_camera) for n, c in res.cameras.items()]
    m = pose_errors(truth_mount, res.ee_from_target)
    print(_row("raxel joint (all cameras + mount)", errs, sec) + f"   {m[0]:.4f} / {m[1]:.5f}")
    ids, X = cell.target.features()
    for method in ("SHAH", "LI"):
        errs, mounts, sec = [], [], 0.0
        for name in cell.rig.names:
            model = cell.rig[name].model
            R_tc, t_tc, R_eb, t_eb = [], [], [], []
            for i, T_be in zip(given.indices, given.base_from_ee):
                det = obs[name][int(i)]
                _, d = model.pixel_to_ray(det.uv)
                xy = d[:, :2] / d[:, 2:3]
                _, rvec, tvec = cv2.solvePnP(X, xy, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
                rvec, tvec = cv2.solvePnPRefineLM(X, xy, np.eye(3), None, rvec, tvec)
                camera_from_target = make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
                target_from_camera = invert(camera_from_target)
                ee_from_base = invert(T_be)
                R_tc.append(target_from_camera[:3, :3].copy()); t_tc.append(target_from_camera[:3, 3].reshape(3, 1).copy())
                R_eb.append(ee_from_base[:3, :3].copy()); t_eb.append(ee_from_base[:3, 3].reshape(3, 1).copy())
            t = time.perf_counter()
            # OpenCV: cTw wTb = cTg gTb with c = our target, w = our camera, g = flange, b = base
            R_wb, t_wb, R_cg, t_cg = cv2.calibrateRobotWorldHandEye(R_tc, t_tc, R_eb, t_eb,
                                                                     method=getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{method}"))
            sec += time.perf_counter() - t
            camera_from_base = make_transform(R_wb, t_wb.ravel())
            target_from_ee = make_transform(R_cg, t_cg.ravel())
            errs.append(pose_errors(cell.rig.rig_from_camera(name), invert(camera_from_base)))
            mounts.append(pose_errors(truth_mount, invert(target_from_ee)))
        mm = np.mean([m[0] for m in mounts]), np.mean([m[1] for m in mounts])
        print(_row(f"OpenCV {method} (per camera, PnP views)", errs, sec) + f"   {mm[0]:.4f} / {mm[1]:.5f} (mean of 3)")


def bench_images(cell, scale):
    import cv2

    from calib.extrinsic_icp import detect_captures

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        cap = render_captures(cell, Path(tmp) / "cap", np.random.default_rng(0))
        print(f"\n2. rendered images ({scale:g} scale, {len(cell.poses)} poses x {len(cell.rig.names)} cameras, "
              f"rendered in {time.perf_counter() - t:.0f} s)")
        t = time.perf_counter()
        obs = detect_captures(cap, cell.rig, cell.target, skip_empty=True)
        t_det = time.perf_counter() - t
        print(f"{'method':34s} {'cam mm':>9s} {'max':>9s} {'cam deg':>9s} {'max':>9s} {'time s':>8s}   RMSE mm per camera")
        for label, opts in (("raxel corners + ICP only", ExtrinsicOptions(refine=False)),
                            ("raxel corners + joint refinement", ExtrinsicOptions())):
            t = time.perf_counter()
            res = calibrate_extrinsics(cell.rig, cell.target, cell.poses, obs, opts)
            sec = time.perf_counter() - t + t_det
            errs = [pose_errors(cell.rig.rig_from_camera(n), c.base_from_camera) for n, c in res.cameras.items()]
            print(_row(label, errs, sec) + "   " + ", ".join(f"{c.rmse_mm:.4f}" for c in res.cameras.values())
                  + "  (ICP iterations " + ", ".join(str(c.icp_iterations) for c in res.cameras.values()) + ")")
        ids_t, X = cell.target.features()
        index = {int(i): k for k, i in enumerate(ids_t)}
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        det = cv2.aruco.ArucoDetector(cell.target.cv_dictionary(), params)
        errs, t = [], time.perf_counter()
        from rigs.images import read_grey, to_uint8

        for name in cell.rig.names:
            pin = cell.rig[name].model.pinhole
            P, uv = [], []
            for i in cell.poses.indices:
                corners, mids, _ = det.detectMarkers(to_uint8(read_grey(cap / name / f"{int(i):04d}.png")))
                T = cell.poses.base_from_target(int(i))
                for c, m in zip(corners, np.ravel(mids) if mids is not None else []):
                    for k in range(4):
                        f = 4 * int(m) + k
                        if f in index:
                            P.append(T[:3, :3] @ X[index[f]] + T[:3, 3])
                            uv.append(c.reshape(4, 2)[k])
            P, uv = np.array(P), np.array(uv)
            _, rvec, tvec = cv2.solvePnP(P, uv, pin.K, np.asarray(pin.dist, float), flags=cv2.SOLVEPNP_SQPNP)
            rvec, tvec = cv2.solvePnPRefineLM(P, uv, pin.K, np.asarray(pin.dist, float), rvec, tvec)
            errs.append(pose_errors(cell.rig.rig_from_camera(name), invert(make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel()))))
        print(_row("OpenCV SUBPIX corners + solvePnP", errs, time.perf_counter() - t))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=0.25)
    ap.add_argument("--no-images", action="store_true", help="skip part 2 (rendering takes ~2 minutes at 1/4 scale)")
    args = ap.parse_args(argv)
    cell = robot_cell(scale=args.scale, n_poses=14, seed=0)
    print(f"cell: {len(cell.rig.names)} non-central Pi HQ cameras at {args.scale:g} scale "
          f"({cell.rig['cam0'].model.image_size[0]}x{cell.rig['cam0'].model.image_size[1]}), 4x3 x 40 mm markers, 14 poses")
    bench_mount(cell)
    if not args.no_images:
        bench_images(cell, args.scale)


if __name__ == "__main__":
    main()
