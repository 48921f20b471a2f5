"""Eye-in-hand: raxel against OpenCV's hand-eye solvers by leave-one-pose-out prediction.

1. Simulated (``calib/extrinsic_icp/hand_eye_synthetic.py``): a 1280 x 720 pinhole on the flange,
   a static 7 x 5 ChArUco board, corners with 0.1 px noise, robot poses with 0.05 mm (per axis,
   base frame) and 0.01 deg (per axis, about the flange) noise. Every robot pose is held out in
   turn; each solver calibrates on the rest and predicts the held-out view's corners: RMS pixel
   error and RMS point-to-ray distance (mm). raxel twice: trusting the robot poses, and with a
   correction of every robot pose under the stated accuracy as prior (``robot_sigma``). The noise
   floor: the truth's own prediction of every view through the noisy robot pose. Also each
   solver's distance to the truth on all poses.
2. Real (``../shared/data/ur5e-eye-in-hand``, skipped when absent): a RealSense D415 on a UR5e,
   41 views, the robot's own text export; the pinhole model from the upstream intrinsics
   (rational, 8 coefficients) and from raxel's pinhole calibration of the same 41 views (opencv5).

Run: ``.venv/bin/python bench/bench_hand_eye.py [--views 12] [--no-real]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calib.extrinsic_icp.hand_eye import calibrate_eye_in_hand, leave_one_out, predict_view  # noqa: E402
from calib.extrinsic_icp.hand_eye_synthetic import hand_eye_cell, observe  # noqa: E402
from calib.extrinsic_icp.synthetic import perturb_poses, pose_errors  # noqa: E402

REAL = ROOT.parent / "shared" / "data" / "ur5e-eye-in-hand"
REAL_TARGET = "charuco:7x5:25.62mm:20.56mm:generated-17-5x5-seed42"
UPSTREAM_K = [[922.41770926, 0, 619.18681009], [0, 922.41770926, 356.45980936], [0, 0, 1]]
UPSTREAM_DIST = [8.03864759e-01, 2.90457877e+01, 1.47496025e-03, -7.24355893e-04, 1.00284872e+02, 8.26320117e-01,
                 2.76013510e+01, 1.02548027e+02]


ROBOT_SIGMA = (0.05, 0.01)  # mm, deg per axis


def simulated(views: int, seed: int = 0, square_mm: float = 40.0, distance_mm: float = 450.0):
    cell = hand_eye_cell(views, seed, square_mm=square_mm, distance_mm=distance_mm)
    rng = np.random.default_rng(seed + 1)
    obs = observe(cell, 0.1, rng)
    noisy = perturb_poses(cell.poses, rng, translation_mm=ROBOT_SIGMA[0], rotation_rad=np.deg2rad(ROBOT_SIGMA[1]))
    print(f"\n1. simulated: {views} views, board 7x5 x {square_mm:g} mm at {distance_mm:g} mm, 0.1 px corners, "
          f"robot {ROBOT_SIGMA[0]} mm / {ROBOT_SIGMA[1]} deg per axis")
    truth = cell.ee_from_camera("cam")
    res = calibrate_eye_in_hand(cell.rig, cell.target, noisy, obs)
    rows = {"raxel (trusts robot)": (res.ee_from_camera["cam"], res.base_from_target)}
    rows |= {m: (s.ee_from_camera, s.base_from_target) for m, s in res.seeds["cam"].items()}
    res_r = calibrate_eye_in_hand(cell.rig, cell.target, noisy, obs, robot_sigma=ROBOT_SIGMA)
    rows["raxel + robot errors"] = (res_r.ee_from_camera["cam"], res_r.base_from_target)
    print(f"{'solver':22s} {'ee_from_camera mm':>18s} {'deg':>8s} {'base_from_target mm':>20s} {'deg':>8s}")
    for m, (X, W) in rows.items():
        e, w = pose_errors(truth, X), pose_errors(cell.base_from_target, W)
        print(f"{m:22s} {e[0]:18.4f} {e[1]:8.4f} {w[0]:20.4f} {w[1]:8.4f}")
    _, P = cell.target.features()
    err = [predict_view(cell.rig["cam"].model, truth, cell.base_from_target, noisy.pose(i), P, obs["cam"][i].uv)
           for i in noisy.indices]
    floor = [float(np.sqrt(np.mean(np.concatenate([e[k] for e in err]) ** 2))) for k in (0, 1)]
    for label, sigma in (("raxel trusting the robot poses", None), ("raxel with robot pose errors", ROBOT_SIGMA)):
        t = time.perf_counter()
        loo = leave_one_out(cell.rig, cell.target, noisy, obs, robot_sigma=sigma)
        print(f"leave-one-pose-out, {label} ({loo.folds} folds, {time.perf_counter() - t:.0f} s):")
        print("\n".join(loo.table()))
    print(f"noise floor (the truth through the noisy robot poses): {floor[0]:.4f} px, {floor[1]:.4f} mm; "
          f"raxel / floor {loo.rms_px['raxel']['cam'] / floor[0]:.3f} px, {loo.rms_mm['raxel']['cam'] / floor[1]:.3f} mm; "
          f"best OpenCV / floor {loo.rms_px['raxel']['cam'] / loo.ratio('cam')[0] / floor[0]:.3f} px")
    return loo


def real():
    from rigs import PinholeCamera, Rig, RigCamera, parse_target
    from rigs.detection import detect_target
    from rigs.images import read_grey
    from rigs.robot_poses import read_robot_poses

    target = parse_target(REAL_TARGET)
    poses = read_robot_poses(REAL / "images_transformation_info.txt")
    files = {int(i): REAL / "images" / f"{int(i)}_Color.png" for i in poses.indices}
    images = {i: read_grey(p) for i, p in files.items()}
    models = {"upstream rational": PinholeCamera((1280, 720), UPSTREAM_K, UPSTREAM_DIST),
              "raxel opencv5": _raxel_pinhole(target, list(files.values()))}
    out = {}
    for label, model in models.items():
        rig = Rig({"cam": RigCamera("cam", model)})
        obs = {"cam": {i: d for i, img in images.items() if len((d := detect_target(img, target, model)).ids) >= 6}}
        print(f"\n2. real UR5e eye-in-hand, intrinsics {label}: {len(obs['cam'])} views, "
              f"{sum(len(d.ids) for d in obs['cam'].values())} corners")
        res = calibrate_eye_in_hand(rig, target, poses, obs)
        print("in-sample RMS px: " + ", ".join(f"{m} {s.rms_px:.3f}" for m, s in res.seeds["cam"].items())
              + f", raxel {res.rms_px['cam']:.3f}")
        for what, sigma in (("trusting the robot poses", None), ("with robot pose errors 0.1 mm / 0.05 deg", (0.1, 0.05))):
            t = time.perf_counter()
            loo = leave_one_out(rig, target, poses, obs, robot_sigma=sigma)
            print(f"leave-one-pose-out, raxel {what} ({loo.folds} folds, {time.perf_counter() - t:.0f} s):")
            print("\n".join(loo.table()))
            out[(label, what)] = loo
    return out


def _raxel_pinhole(target, paths):
    """raxel's pinhole calibration (opencv5) of the 41 views (``raxel calib pinhole``)."""
    from calib.pinhole import CalibrationOptions, calibrate_camera, detect_files, parse_board

    found = detect_files(parse_board(target.spec), paths)
    return calibrate_camera(found.detections, found.image_size, CalibrationOptions(model="opencv5")).camera


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--no-real", action="store_true")
    a = ap.parse_args()
    simulated(a.views)
    if not a.no_real and REAL.is_dir():
        real()
