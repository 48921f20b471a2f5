"""Robot-pose files: JSON and CSV round trips and the errors that name the file."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rigs.robot_poses import RobotPoses, read_robot_poses, write_robot_poses
from rigs import make_transform, rotvec_to_matrix


def _poses(n=4):
    rng = np.random.default_rng(0)
    T = np.array([make_transform(rotvec_to_matrix(rng.normal(size=3)), rng.uniform(-500, 500, 3)) for _ in range(n)])
    return RobotPoses(np.arange(n) * 2 + 1, T, make_transform(rotvec_to_matrix([0.1, 0.2, 0.3]), [1.0, 2.0, 90.0]))


def test_json_and_csv_round_trip(tmp_path):
    p = _poses()
    write_robot_poses(tmp_path / "poses.json", p)
    q = read_robot_poses(tmp_path / "poses.json")
    assert np.array_equal(q.indices, p.indices) and np.allclose(q.base_from_ee, p.base_from_ee, atol=1e-12)
    assert np.allclose(q.ee_from_target, p.ee_from_target)
    write_robot_poses(tmp_path / "poses.csv", p)
    assert (tmp_path / "poses.csv").read_text().splitlines()[0] == "index,x,y,z,qw,qx,qy,qz"
    r = read_robot_poses(tmp_path / "poses.csv", ee_from_target=p.ee_from_target)
    assert np.array_equal(r.indices, p.indices) and np.allclose(r.base_from_ee, p.base_from_ee, atol=1e-9)
    assert np.allclose(r.base_from_target(3), p.base_from_ee[1] @ p.ee_from_target)


def test_bad_files_are_named(tmp_path):
    p = tmp_path / "poses.json"
    with pytest.raises(FileNotFoundError, match="poses.json"):
        read_robot_poses(p)
    good = {"format": "raxel.robot-poses", "version": 1, "ee_from_target": np.eye(4).tolist(),
            "poses": [{"index": 0, "base_from_ee": np.eye(4).tolist()}]}
    for change, message in [({"format": "x"}, "format is 'x'"), ({"version": 2}, "version 2"),
                            ({"ee_from_target": [[1, 2]]}, "ee_from_target must be a 4x4"),
                            ({"poses": []}, "non-empty list"),
                            ({"poses": [{"index": 0}]}, r"poses\[0\] needs"),
                            ({"poses": [{"index": -1, "base_from_ee": np.eye(4).tolist()}]}, "non-negative integer"),
                            ({"poses": [{"index": 0, "base_from_ee": (2 * np.eye(4)).tolist()}]}, "pose 0 base_from_ee"),
                            ({"poses": good["poses"] * 2}, "duplicate pose index 0")]:
        p.write_text(json.dumps(good | change))
        with pytest.raises(ValueError, match=message) as err:
            read_robot_poses(p)
        assert str(p) in str(err.value)
    c = tmp_path / "poses.csv"
    c.write_text("index,x,y,z,qw,qx,qy,qz\n0,1,2,3,1,0,0,0\n")
    with pytest.raises(ValueError, match="has no mount"):
        read_robot_poses(c)
    c.write_text("index,x,y,z,qw\n0,1,2,3,1\n")
    with pytest.raises(ValueError, match="exactly one rotation in the header.*found none"):
        read_robot_poses(c, np.eye(4))
    c.write_text("index,x,y,z,qw,qx,qy,qz,rx,ry,rz\n0,1,2,3,1,0,0,0,0,0,0\n")
    with pytest.raises(ValueError, match="exactly one rotation.*found qw,qx,qy,qz; rx,ry,rz"):
        read_robot_poses(c, np.eye(4))
    c.write_text("index,x_cm,y_cm,z_m,qw,qx,qy,qz\n0,1,2,3,1,0,0,0\n")
    with pytest.raises(ValueError, match="translation columns mix units"):
        read_robot_poses(c, np.eye(4))
    c.write_text("index,x_ft,y,z,qw,qx,qy,qz\n0,1,2,3,1,0,0,0\n")
    with pytest.raises(ValueError, match="column 'x_ft': unknown length unit 'ft'"):
        read_robot_poses(c, np.eye(4))
    c.write_text("index,x,y,z,qw,qx,qy,qz\n0,1,2,3,2,0,0,0\n")
    with pytest.raises(ValueError, match=r"poses.csv:2: pose 0: the quaternion must be a unit"):
        read_robot_poses(c, np.eye(4))
    c.write_text("index,x,y,z,qw,qx,qy,qz\n0,1,2,a,1,0,0,0\n")
    with pytest.raises(ValueError, match=r"poses.csv:2: expected numbers"):
        read_robot_poses(c, np.eye(4))
    with pytest.raises(KeyError, match="no pose with index 8"):
        _poses().pose(8)


def _exports(T: np.ndarray, q_deg: np.ndarray) -> dict[str, str]:
    """One pose (4x4 mm) and its joint angles in the usual robot exports, written with scipy's
    rotation conversions (an independent source for the reader's own)."""
    from scipy.spatial.transform import Rotation

    r = Rotation.from_matrix(T[:3, :3])
    x, y, z = (float(v) for v in T[:3, 3])
    qx, qy, qz, qw = (float(v) for v in r.as_quat())
    rv = [float(v) for v in r.as_rotvec()]
    A, B, C = (float(v) for v in r.as_euler("ZYX", degrees=True))      # intrinsic Z, Y', X'': R = Rz(A) Ry(B) Rx(C)
    j = ",".join(f"{v:.12g}" for v in q_deg)
    jr = ",".join(f"{v:.12g}" for v in np.radians(q_deg))
    return {
        "raxel": f"index,x,y,z,qw,qx,qy,qz\n7,{x!r},{y!r},{z!r},{qw!r},{qx!r},{qy!r},{qz!r}\n",
        "ur": f"index,x_m,y_m,z_m,rx,ry,rz\n7,{x / 1000!r},{y / 1000!r},{z / 1000!r},{rv[0]!r},{rv[1]!r},{rv[2]!r}\n",
        "ur_rtde": "timestamp " + " ".join(f"actual_TCP_pose_{k}" for k in range(6)) + " "
                   + " ".join(f"actual_q_{k}" for k in range(6)) + "\n"
                   + f"12.5 {x / 1000!r} {y / 1000!r} {z / 1000!r} {rv[0]!r} {rv[1]!r} {rv[2]!r} " + jr.replace(",", " ") + "\n",
        "abb": f"Index;X [mm];Y [mm];Z [mm];q1;q2;q3;q4\n7;{x!r};{y!r};{z!r};{qw!r};{qx!r};{qy!r};{qz!r}\n",
        "kuka": f"index,X,Y,Z,A,B,C,j1,j2,j3,j4,j5,j6\n7,{x!r},{y!r},{z!r},{A!r},{B!r},{C!r},{j}\n",
        "kuka_rad": f"x\ty\tz\ta_rad\tb_rad\tc_rad\n{x!r}\t{y!r}\t{z!r}\t{float(np.radians(A))!r}\t{float(np.radians(B))!r}\t{float(np.radians(C))!r}\n",
    }


ROTATION = {"raxel": "quaternion", "abb": "quaternion", "ur": "rotation vector", "kuka": "euler ZYX"}


@given(st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3), st.lists(st.floats(-900.0, 900.0), min_size=3, max_size=3))
@settings(max_examples=40, deadline=None)
def test_every_robot_export_reads_as_the_same_pose(rotvec, t):
    import tempfile
    from pathlib import Path

    T = make_transform(rotvec_to_matrix(rotvec), t)
    q_deg = np.array([10.0, -80.0, 95.0, -100.0, -90.0, 33.0])
    with tempfile.TemporaryDirectory() as d:
        for name, text in _exports(T, q_deg).items():
            path = Path(d) / f"{name}.csv"
            path.write_text(text)
            p = read_robot_poses(path, require_mount=False)
            assert not p.mount_given and np.allclose(p.ee_from_target, np.eye(4))
            assert p.rotation == ROTATION[name.split("_")[0]], name
            assert list(p.indices) == ([0] if name in ("ur_rtde", "kuka_rad") else [7]), name
            # 1e-9 relative: the text keeps 17 digits; metres x 1000 loses none of a mm
            assert np.allclose(p.base_from_ee[0], T, atol=1e-8), (name, p.base_from_ee[0] - T)
            if name in ("kuka", "ur_rtde"):
                assert np.allclose(p.joints_rad[0], np.radians(q_deg), atol=1e-9)
            else:
                assert p.joints_rad is None
