"""bridge_messages.pose_msg: MuJoCo's quaternion, the same pose as the validating converter."""

import math

import numpy as np
import pytest

from ur5_driver_sim.bridge_messages import pose_msg
from vial_common.transforms import matrix_to_pose, pose_to_matrix


def random_transforms(n, seed=3):
    rng = np.random.default_rng(seed)
    out = []
    for q in rng.normal(size=(n, 4)):
        out.append(pose_to_matrix(rng.uniform(-1, 1, 3), q / np.linalg.norm(q)))
    # Rotations by pi about each axis: the quaternion's w is zero (the sign convention's edge).
    for axis in np.eye(3):
        out.append(pose_to_matrix((0.1, 0.2, 0.3), (0.0, *axis)))
    return out


def test_pose_msg_matches_matrix_to_pose():
    for T in random_transforms(200):
        msg = pose_msg(T)
        p, q = matrix_to_pose(T)
        got = np.array([msg.orientation.w, msg.orientation.x, msg.orientation.y,
                        msg.orientation.z])
        assert got[0] >= 0.0
        assert np.allclose((msg.position.x, msg.position.y, msg.position.z), p, atol=1e-15)
        # The same rotation (q and -q are one rotation when w is 0).
        assert min(np.abs(got - q).max(), np.abs(got + q).max()) < 1e-12, (got, q)


@pytest.mark.parametrize('bad', [np.full((4, 4), math.nan), np.eye(3)])
def test_pose_msg_refuses_what_is_not_a_finite_transform(bad):
    with pytest.raises(ValueError, match='finite 4x4'):
        pose_msg(bad)
