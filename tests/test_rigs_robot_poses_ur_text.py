"""The UR scripts' text export of robot poses (rigs/robot_poses_ur_text.py), read by content through
read_robot_poses, with the real UR5e set's own file."""

import numpy as np
import pytest

from conftest import shared_data
from rigs import rotvec_to_matrix
from rigs.robot_poses import read_robot_poses

SAMPLE = """0:
Rotation:
[-3.0785117149353027, 0.001408824697136879, -0.0184481143951416]
Translation:
[-0.14490629732608795, 0.19395717978477478, 0.47780242562294006]

1:
Rotation:
[0.5, -0.25, 1.0]
Translation:
[0.1, -0.2, 0.3]


"""


def test_sample_is_read_in_mm_with_rotation_vectors(tmp_path):
    (tmp_path / "poses.txt").write_text(SAMPLE)
    p = read_robot_poses(tmp_path / "poses.txt")
    assert p.indices.tolist() == [0, 1]
    assert np.allclose(p.pose(1)[:3, 3], [100.0, -200.0, 300.0])
    assert np.allclose(p.pose(1)[:3, :3], rotvec_to_matrix([0.5, -0.25, 1.0]))
    assert np.allclose(p.ee_from_target, np.eye(4))


@pytest.mark.parametrize("text, message", [
    (SAMPLE.replace("[0.5, -0.25, 1.0]", "[0.5, -0.25]"), r"poses.txt:9: pose 1: Rotation"),
    (SAMPLE.replace("[0.1, -0.2, 0.3]", "[0.1, x, 0.3]"), r"poses.txt:11: pose 1: Translation \(m\)"),
    (SAMPLE.replace("Translation:\n[0.1", "Position:\n[0.1"), r"poses.txt:7: pose 1 needs 'Rotation:'"),
    (SAMPLE + "two:\n", r"poses.txt:\d+: expected a pose index"),
    (SAMPLE.replace("1:\n", "0:\n"), "duplicate pose index 0"),
])
def test_malformed_exports_name_the_line_and_pose(tmp_path, text, message):
    (tmp_path / "poses.txt").write_text(text)
    with pytest.raises(ValueError, match=message):
        read_robot_poses(tmp_path / "poses.txt")


def test_other_text_files_are_refused(tmp_path):
    (tmp_path / "poses.txt").write_text("x y z\n1 2 3\n")
    with pytest.raises(ValueError, match="not a known robot-poses text file"):
        read_robot_poses(tmp_path / "poses.txt")


def test_the_real_export_as_it_is():
    folder = shared_data("ur5e-eye-in-hand")
    p = read_robot_poses(folder / "images_transformation_info.txt")
    assert len(p) == 41 and p.indices.tolist() == list(range(41))
    assert np.allclose(p.pose(0)[:3, 3], [-144.90629732608795, 193.95717978477478, 477.80242562294006])
    # the flange is 280-520 mm from the base over the board, camera looking down (flange z down)
    assert (np.linalg.norm(p.base_from_ee[:, :3, 3], axis=1) > 250).all()
    assert (p.base_from_ee[:, 2, 2] < -0.5).all()
