"""Robot joint-offset correction on a simulated UR5e, both modes (``calib/extrinsic_icp/joint_synthetic.py``).

The true flange poses of the cells of ``bench_extrinsic`` (eye-to-hand: 3 cameras at 1/4 scale, a
robot-held 4 x 3 grid of 40 mm markers, 14 poses) and ``bench_hand_eye`` (eye-in-hand: a 1280 x 720
camera on the flange, a static 7 x 5 ChArUco board, 12 poses) are reached by UR5e joint angles; the
encoders are off by 0.05-0.1 deg per joint, the robot reports the joints and their poses; corners
with 0.1 px noise. Each mode is calibrated trusting the robot, with per-pose corrections (prior
0.2 mm / 0.05 deg) and with joint offsets (prior 0.1 deg): the estimated offsets with their sigmas,
the cameras' distance to the truth in the data's gauge (joint 1, and in eye-in-hand joint 6, are
not identifiable: tests/test_calib_extrinsic_joint_offsets.py) and Table 1.

With ``--loo``: also eye-in-hand leave-one-pose-out at 10 poses against OpenCV's solvers (raxel with
joint offsets predicts a held-out pose through its joints plus the fold's offsets; ~5 min more).

Run: ``.venv/bin/python bench/bench_joint_offsets.py [--loo]``
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calib.extrinsic_icp import ExtrinsicOptions, calibrate_extrinsics  # noqa: E402
from calib.extrinsic_icp.hand_eye import calibrate_eye_in_hand  # noqa: E402
from calib.extrinsic_icp.hand_eye_synthetic import hand_eye_cell, observe  # noqa: E402
from calib.extrinsic_icp.joint_synthetic import with_joint_offsets  # noqa: E402
from calib.extrinsic_icp.synthetic import pose_errors, project_corners, robot_cell  # noqa: E402
from rigs import make_transform, rotvec_to_matrix  # noqa: E402
from rigs.kinematics import BUILT_IN  # noqa: E402

UR5E = BUILT_IN["ur5e"]
OFFSETS_DEG = np.array([0.08, -0.06, 0.1, -0.07, 0.09, -0.05])
OPTS = ExtrinsicOptions(robot_sigma_mm=0.2, robot_sigma_deg=0.05, cross_validate=False)
VARIANTS = {"trusting the robot": {}, "per-pose corrections": {"correct_robot_poses": True},
            "joint offsets": {"correct_joint_offsets": True, "kinematics": UR5E, "joint_sigma_deg": 0.1}}


def _rz(deg):
    return make_transform(rotvec_to_matrix([0.0, 0.0, np.radians(deg)]), np.zeros(3))


def _offsets(k):
    print("  joint offsets deg (true / estimated +- sigma): " + ", ".join(
        f"j{j + 1} {t:+.3f} / {e:+.4f} +- {s:.4f}" for j, (t, e, s) in
        enumerate(zip(OFFSETS_DEG, k.joint_offsets_deg, k.joint_offsets_sigma_deg))))


def eye_to_hand():
    sim = with_joint_offsets(robot_cell(scale=0.25, n_poses=14, seed=0), UR5E, OFFSETS_DEG)
    cell, obs = sim.cell, project_corners(sim.cell, 0.1, rng=1)
    gauge = _rz(-OFFSETS_DEG[0])
    print("\neye-to-hand, UR5e, 3 cameras, 14 poses, 0.1 px corners; camera error mm / deg (truth in the gauge), Table 1")
    for label, kw in VARIANTS.items():
        res = calibrate_extrinsics(cell.rig, cell.target, sim.reported, obs, replace(OPTS, **kw))
        errs = {n: pose_errors(gauge @ cell.rig.rig_from_camera(n), c.base_from_camera) for n, c in res.cameras.items()}
        print(f"{label:22s} " + "  ".join(f"{n} {e[0]:.4f} / {e[1]:.4f}, RMSE {res.cameras[n].rmse_mm:.4f} mm"
                                          for n, e in errs.items()))
        if kw.get("correct_joint_offsets"):
            _offsets(res.kinematic)


def eye_in_hand():
    sim = with_joint_offsets(hand_eye_cell(12, seed=0), UR5E, OFFSETS_DEG)
    cell = sim.cell
    obs = observe(cell, 0.1, rng=1)
    truth = _rz(OFFSETS_DEG[5]) @ cell.ee_from_camera("cam")
    target = _rz(-OFFSETS_DEG[0]) @ cell.base_from_target
    print("\neye-in-hand, UR5e, 1 camera, 12 poses, 0.1 px corners; ee_from_camera and base_from_target error mm / deg")
    for label, kw in VARIANTS.items():
        res = calibrate_eye_in_hand(cell.rig, cell.target, sim.reported, obs, replace(OPTS, **kw))
        e, w = pose_errors(truth, res.ee_from_camera["cam"]), pose_errors(target, res.base_from_target)
        print(f"{label:22s} ee_from_camera {e[0]:.4f} / {e[1]:.4f}, base_from_target {w[0]:.4f} / {w[1]:.4f}, "
              f"RMS {res.rms_px['cam']:.4f} px")
        if kw.get("correct_joint_offsets"):
            _offsets(res.extrinsics.kinematic)


def eye_in_hand_loo():
    from calib.extrinsic_icp.hand_eye import leave_one_out

    sim = with_joint_offsets(hand_eye_cell(10, seed=0), UR5E, OFFSETS_DEG)
    obs = observe(sim.cell, 0.1, rng=1)
    for label in ("trusting the robot", "joint offsets"):
        loo = leave_one_out(sim.cell.rig, sim.cell.target, sim.reported, obs,
                            replace(OPTS, cross_validate=True, **VARIANTS[label]))
        print(f"\neye-in-hand leave-one-pose-out, 10 poses, raxel {label}:")
        print("\n".join(loo.table()))


if __name__ == "__main__":
    eye_to_hand()
    eye_in_hand()
    if "--loo" in sys.argv[1:]:
        eye_in_hand_loo()
