"""Rigid transforms: inverses, composition, rotation vectors, look_at."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rigs import invert, look_at, matrix_to_rotvec, rotvec_to_matrix, transform_from_rotvec, transform_points
from rigs.transforms import check_transform

vec3 = st.tuples(*[st.floats(-3.0, 3.0)] * 3).map(np.array)
trans = st.tuples(*[st.floats(-1000.0, 1000.0)] * 3).map(np.array)


@given(vec3, trans)
def test_inverse_and_composition(r, t):
    T = transform_from_rotvec(r, t)
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-9)
    p = np.array([[1.0, 2.0, 3.0], [-40.0, 5.0, 600.0]])
    np.testing.assert_allclose(transform_points(invert(T), transform_points(T, p)), p, atol=1e-9)
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


@given(vec3)
def test_rotvec_round_trip(r):
    if np.linalg.norm(r) >= np.pi - 1e-6:
        r = r / np.linalg.norm(r) * (np.pi - 1e-3)
    np.testing.assert_allclose(matrix_to_rotvec(rotvec_to_matrix(r)), r, atol=1e-9)


def test_rotvec_matches_rodrigues():
    import cv2

    r = np.array([0.3, -0.2, 0.9])
    np.testing.assert_allclose(rotvec_to_matrix(r), cv2.Rodrigues(r)[0], atol=1e-12)


def test_look_at_axes():
    T = look_at([0.0, -500.0, 300.0], [0.0, 0.0, 0.0], up=(0, 0, 1))
    eye = T[:3, 3]
    z = T[:3, 2]
    np.testing.assert_allclose(z, -eye / np.linalg.norm(eye), atol=1e-12)
    assert T[2, 1] < 0  # camera y (down in the image) points down in the world
    check_transform(T)


def test_check_transform_errors():
    with pytest.raises(ValueError, match="4x4"):
        check_transform(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = -1
    with pytest.raises(ValueError, match="proper rotation"):
        check_transform(bad, "rig_from_camera")
