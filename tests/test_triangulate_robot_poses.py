"""Rays of a flange camera at several robot poses into the base frame (triangulate/robot_poses.py)
and raxel triangulate --robot-poses, against points placed by hand."""

import json

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import cli
from rigs import PinholeCamera, Rig, RigCamera, invert, look_at, make_transform, rotvec_to_matrix, save_rig
from rigs.robot_poses import RobotPoses, write_robot_poses
from triangulate import from_robot_poses, posed_rig, split_view_name, view_name

CAM = PinholeCamera((1280, 720), [[920.0, 0, 640], [0, 920.0, 360], [0, 0, 1]], [0.05, -0.1, 0, 0, 0.02])
EE_FROM_CAMERA = make_transform(rotvec_to_matrix([0.03, -0.02, 1.5]), [30.0, -40.0, 65.0])
POINTS = np.array([[400.0, 30.0, 5.0], [430.0, -20.0, 0.0], [380.0, 10.0, 40.0]])


def _poses(offsets_mm):
    """Flange poses putting the camera at 350 mm over the points, moved by ``offsets_mm`` (P, 3)."""
    base_from_camera = [look_at(np.array([400.0, 0.0, 350.0]) + o, [405.0, 5.0, 10.0], up=(1.0, 0.0, 0.0))
                        for o in np.asarray(offsets_mm, dtype=float)]
    return RobotPoses(np.arange(len(base_from_camera)) + 3, np.array([T @ invert(EE_FROM_CAMERA) for T in base_from_camera]),
                      np.eye(4))


def _pixels(poses, points):
    out = {}
    for i, B in zip(poses.indices, poses.base_from_ee):
        T = invert(B @ EE_FROM_CAMERA)
        out[view_name("cam", i)] = CAM.project(points @ T[:3, :3].T + T[:3, 3])
    return out


@settings(max_examples=15, deadline=None)
@given(moves=st.lists(st.tuples(*[st.floats(-60.0, 60.0)] * 3), min_size=2, max_size=4))
def test_exact_pixels_give_the_points_in_the_base_frame(moves):
    moves = np.array(moves)
    if np.linalg.norm(moves - moves[0], axis=1).max() < 20.0:  # a baseline of at least 20 mm
        moves[1] = moves[0] + [40.0, 0.0, 0.0]
    poses = _poses(moves)
    rig = Rig({"cam": RigCamera("cam", CAM, EE_FROM_CAMERA)})
    pts, rmse = from_robot_poses(rig, poses, _pixels(poses, POINTS))
    np.testing.assert_allclose(pts, POINTS, atol=1e-6)
    assert rmse.max() < 1e-6


def test_view_names_and_the_posed_rig():
    assert split_view_name("left cam@12") == ("left cam", 12)
    with pytest.raises(ValueError, match="is not CAMERA@POSE_INDEX"):
        split_view_name("cam12")
    poses = _poses([[0, 0, 0], [70, 0, 0]])
    rig = Rig({"cam": RigCamera("cam", CAM, EE_FROM_CAMERA)})
    posed = posed_rig(rig, poses, ["cam@4"])
    np.testing.assert_allclose(posed.rig_from_camera("cam@4"), poses.pose(4) @ EE_FROM_CAMERA)
    with pytest.raises(KeyError, match="no pose with index 9"):
        posed_rig(rig, poses, ["cam@9"])
    with pytest.raises(ValueError, match="not calibrated|rig_from_camera"):
        posed_rig(Rig({"cam": RigCamera("cam", CAM)}), poses, ["cam@3"])


def test_cli_triangulates_robot_pose_views_in_the_base_frame(tmp_path, capsys):
    poses = _poses([[0, 0, 0], [0, 70, 0], [0, 35, 0]])
    save_rig(Rig({"cam": RigCamera("cam", CAM, EE_FROM_CAMERA)}), tmp_path / "rig.toml")
    write_robot_poses(tmp_path / "poses.json", poses)
    uv = _pixels(poses, POINTS)
    kp = {"format": "raxel.keypoints", "version": 1,
          "cameras": {v: {f"p{k}": [float(a), float(b)] for k, (a, b) in enumerate(x)} for v, x in uv.items()}}
    (tmp_path / "kp.json").write_text(json.dumps(kp))
    args = ["triangulate", "--rig", str(tmp_path / "rig.toml"), str(tmp_path / "kp.json"), "-o", str(tmp_path / "pts.json"),
            "--robot-poses", str(tmp_path / "poses.json")]
    assert cli.main(args) == 0
    pts = json.loads((tmp_path / "pts.json").read_text())["points"]
    np.testing.assert_allclose([pts[f"p{k}"]["xyz"] for k in range(3)], POINTS, atol=1e-4)
    assert "robot base frame" in capsys.readouterr().out
    kp["cameras"]["cam@99"] = kp["cameras"].pop("cam@5")
    (tmp_path / "kp.json").write_text(json.dumps(kp))
    assert cli.main(args) == 2
    assert "no pose with index 99" in capsys.readouterr().err
