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
