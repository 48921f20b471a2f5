"""DH forward kinematics (rigs/kinematics.py) against an independent product of exponentials of the
UR5e written here from its geometry, the documented zero pose, the two DH conventions against each
other, the kinematics file, the joint columns of the robot-pose files and the reported-pose check."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm

from rigs.kinematics import BUILT_IN, Kinematics, check_joint_poses, forward, load_kinematics
from rigs.robot_poses import RobotPoses, read_robot_poses, write_robot_poses

UR5E = BUILT_IN["ur5e"]
# The UR5e at zero joints (its DH table read geometrically: the arm stretched along -x, the flange
# facing -y): joint axes (direction, a point on the axis), mm, and the flange pose M.
D1, A2, A3, D4, D5, D6 = 162.5, -425.0, -392.2, 133.3, 99.7, 99.6
AXES = [((0, 0, 1), (0, 0, 0)), ((0, -1, 0), (0, 0, D1)), ((0, -1, 0), (A2, 0, D1)), ((0, -1, 0), (A2 + A3, 0, D1)),
        ((0, 0, -1), (A2 + A3, -D4, 0)), ((0, -1, 0), (A2 + A3, 0, D1 - D5))]
HOME = np.array([[1.0, 0, 0, A2 + A3], [0, 0, -1, -(D4 + D6)], [0, 1, 0, D1 - D5], [0, 0, 0, 1]])


def _poe(q) -> np.ndarray:
    """base_from_ee = exp([S1] q1) ... exp([S6] q6) M (space-frame screws, Lynch & Park)."""
    T = np.eye(4)
    for (w, p), qi in zip(AXES, q):
        w, p = np.array(w, float), np.array(p, float)
        v = -np.cross(w, p)
        S = np.zeros((4, 4))
        S[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
        S[:3, 3] = v
        T = T @ expm(S * qi)
    return T @ HOME


def test_zero_joints_give_the_documented_home_pose():
    # the flange at (a2 + a3, -(d4 + d6), d1 - d5) = (-817.2, -232.9, 62.8) mm
    assert np.allclose(UR5E(np.zeros(6)), HOME, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-np.pi, np.pi, allow_nan=False), min_size=6, max_size=6))
def test_dh_equals_an_independent_product_of_exponentials(q):
    assert np.abs(UR5E(np.array(q)) - _poe(q)).max() < 1e-9


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-np.pi, np.pi, allow_nan=False), min_size=12, max_size=12))
def test_modified_dh_of_the_same_arm_is_the_same_pose(v):
    # a standard row (a_i, alpha_i, d_i) is the modified row i + 1's (a, alpha) and row i's d: the
    # same chain written in Craig's convention, with a trailing fixed link as the tool
    q, qr = np.array(v[:6]), np.array(v[6:])
    a, d, al = np.array(UR5E.a_mm), np.array(UR5E.d_mm), np.array(UR5E.alpha_rad)
    craig = Kinematics("craig", "modified", (0.0, *a[:5]), tuple(d), (0.0, *al[:5]), (0.0,) * 6,
                       tool=tuple((np.array([[1, 0, 0, a[5]], [0, np.cos(al[5]), -np.sin(al[5]), 0],
                                             [0, np.sin(al[5]), np.cos(al[5]), 0], [0, 0, 0, 1]])).ravel()))
    assert np.abs(craig(q) - UR5E(q)).max() < 1e-9
    batch = forward(UR5E, np.stack([q, qr]))
    assert batch.shape == (2, 4, 4) and np.allclose(batch[1], UR5E(qr))


def test_jax_forward_is_numpy_forward():
    from rigs.jax_precision import float64

    q = np.radians([10.0, -80.0, 95.0, -100.0, -90.0, 30.0])

    @float64
    def jax_fk():
        import jax.numpy as jnp

        return np.asarray(forward(UR5E, jnp.asarray(q), jnp))

    assert np.abs(jax_fk() - UR5E(q)).max() < 1e-9


def test_kinematics_file_and_its_errors(tmp_path):
    f = tmp_path / "arm.toml"
    f.write_text('format = "raxel.robot-kinematics"\nversion = 1\nconvention = "standard"\n'
                 "a_mm = [0, -425, -392.2, 0, 0, 0]\nd_mm = [162.5, 0, 0, 133.3, 99.7, 99.6]\n"
                 "alpha_deg = [90, 0, 0, 90, -90, 0]\ntolerance_mm = 1.0\n")
    kin = load_kinematics(f)
    q = np.radians([5.0, -70.0, 80.0, -95.0, -90.0, 12.0])
    assert np.allclose(kin(q), UR5E(q)) and kin.tolerance_mm == 1.0
    assert load_kinematics("UR5e") is UR5E
    f.write_text('format = "raxel.robot-kinematics"\nversion = 1\nconvention = "standard"\na_mm = [0, 1]\n'
                 "d_mm = [1]\nalpha_deg = [0, 0]\n")
    with pytest.raises(ValueError, match="arm.toml: .*one value per joint"):
        load_kinematics(f)
    with pytest.raises(ValueError, match="not a built-in robot"):
        load_kinematics("ur7")


def test_joint_columns_are_read_written_and_checked(tmp_path):
    rng = np.random.default_rng(0)
    q = np.radians([0.0, -90.0, 90.0, -90.0, -90.0, 0.0]) + rng.uniform(-0.3, 0.3, (5, 6))
    poses = RobotPoses(np.arange(5), UR5E(q), np.eye(4), joints_rad=q)
    for name in ("p.json", "p.csv"):
        write_robot_poses(tmp_path / name, poses)
        back = read_robot_poses(tmp_path / name, np.eye(4))
        assert np.allclose(back.joints_rad, q, atol=1e-10), name
        check_joint_poses(UR5E, back.indices, back.base_from_ee, back.joints_rad, name)
    # joints in the wrong order (j1 <-> j2) are refused, naming the pose
    wrong = q.copy()
    wrong[3, [0, 1]] = wrong[3, [1, 0]]
    with pytest.raises(ValueError, match=r"p.csv: pose 3: the reported pose is .* mm .* from the pose of its joint"):
        check_joint_poses(UR5E, poses.indices, poses.base_from_ee, wrong, "p.csv")
    with pytest.raises(ValueError, match="5 joint columns, the kinematics 'ur5e' has 6"):
        check_joint_poses(UR5E, poses.indices, poses.base_from_ee, q[:, :5], "p.csv")
