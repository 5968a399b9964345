"""The UR controller's pose format against the project's 4x4 transforms, both ways."""

import math

import numpy as np
import pytest

from vial_common import transforms


def test_a_known_rotation_vector_gives_the_known_matrix():
    # 90 deg about +z: x goes to y.
    R = transforms.matrix_from_rotation_vector([0.0, 0.0, math.pi / 2])
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)


def test_the_tool_pointing_down_is_pi_about_x():
    # The pose every top-down grasp uses: tool z along -z of base_link; a UR pendant shows
    # it as rx = pi (or -pi), ry = rz = 0.
    T = transforms.pose_from_ur_vector([0.1, -0.4, 0.3, math.pi, 0.0, 0.0])
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)
    v = transforms.ur_vector_from_pose(T)
    np.testing.assert_allclose(np.abs(v[3:]), [math.pi, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(v[:3], [0.1, -0.4, 0.3])


@pytest.mark.parametrize('seed', range(20))
def test_poses_round_trip_both_ways(seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.0, math.pi - 1e-3)
    ur = np.concatenate([rng.uniform(-0.8, 0.8, 3), axis * angle])
    T = transforms.pose_from_ur_vector(ur)
    np.testing.assert_allclose(transforms.ur_vector_from_pose(T), ur, atol=1e-9)
    # and the quaternion the ROS messages carry agrees with the matrix
    p, q = transforms.matrix_to_pose(T)
    np.testing.assert_allclose(transforms.pose_to_matrix(p, q), T, atol=1e-12)


def test_a_bad_ur_pose_is_refused():
    with pytest.raises(ValueError):
        transforms.pose_from_ur_vector([0.0, 0.0, float('nan'), 0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        transforms.pose_from_ur_vector([0.0, 0.0, 0.0])


def test_matrix_from_rpy_is_rz_ry_rx():
    matrix_from_rpy = transforms.matrix_from_rpy
    r, p, y = 0.3, -0.2, 1.1
    c, s = math.cos, math.sin
    Rx = np.array([[1, 0, 0], [0, c(r), -s(r)], [0, s(r), c(r)]])
    Ry = np.array([[c(p), 0, s(p)], [0, 1, 0], [-s(p), 0, c(p)]])
    Rz = np.array([[c(y), -s(y), 0], [s(y), c(y), 0], [0, 0, 1]])
    assert np.allclose(matrix_from_rpy((r, p, y)), Rz @ Ry @ Rx, atol=1e-15)
    with pytest.raises(ValueError):
        matrix_from_rpy((0.0, float('nan'), 0.0))
