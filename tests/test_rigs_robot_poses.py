"""Robot-pose files: JSON and CSV round trips and the errors that name the file."""

import json

import numpy as np
import pytest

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
    with pytest.raises(ValueError, match="lacks column"):
        read_robot_poses(c, np.eye(4))
    c.write_text("index,x,y,z,qw,qx,qy,qz\n0,1,2,3,2,0,0,0\n")
    with pytest.raises(ValueError, match=r"poses.csv:2: pose 0: the quaternion must be a unit"):
        read_robot_poses(c, np.eye(4))
    c.write_text("index,x,y,z,qw,qx,qy,qz\n0,1,2,a,1,0,0,0\n")
    with pytest.raises(ValueError, match=r"poses.csv:2: expected"):
        read_robot_poses(c, np.eye(4))
    with pytest.raises(KeyError, match="no pose with index 8"):
        _poses().pose(8)
