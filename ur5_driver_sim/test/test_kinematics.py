"""Tests of the UR5 kinematics and the rotation helpers (pure numpy, no ROS)."""

import math

import numpy as np
import pytest

from ur5_driver_sim import kinematics
from vial_common import transforms

# UR5 (CB3) DH values typed again here from Universal Robots, "DH Parameters for
# calculations of kinematics and dynamics", so a typo in the module cannot test itself.
D1, A2, A3, D4, D5, D6 = 0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823

POS_TOL = 1e-9  # m, the brief's round-trip tolerance
ROT_TOL = 1e-9  # rad

JOINT_SETS = [
    (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    (0.3, -1.2, 1.5, -0.7, 1.1, 2.0),
    (-2.5, -0.4, -2.0, 1.9, -0.6, -3.0),
    (math.pi, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0),
    (1.0, 2.0, 3.0, -1.0, -2.0, -3.0),
    (5.5, -6.0, 0.1, 4.0, 0.2, -5.0),
]


def _rot_z(theta):
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _rot_x(alpha):
    c, s = math.cos(alpha), math.sin(alpha)
    return np.array([[1.0, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]])


def _trans(x, y, z):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def _hand_dh_forward(q):
    """Flange pose as the literal product of Rz(q) Tz(d) Tx(a) Rx(alpha), link by link."""
    links = [(0.0, math.pi / 2, D1), (A2, 0.0, 0.0), (A3, 0.0, 0.0),
             (0.0, math.pi / 2, D4), (0.0, -math.pi / 2, D5), (0.0, 0.0, D6)]
    T = np.eye(4)
    for (a, alpha, d), theta in zip(links, q):
        T = T @ _rot_z(theta) @ _trans(0, 0, d) @ _trans(a, 0, 0) @ _rot_x(alpha)
    return T


def _pose_error(T0, T1):
    """Return (position error in m, rotation error in rad) between two transforms."""
    return (float(np.linalg.norm(T0[:3, 3] - T1[:3, 3])),
            transforms.rotation_angle_between(T0[:3, :3], T1[:3, :3]))


def _random_rotation(rng):
    q = rng.normal(size=4)
    return transforms.matrix_from_quat(q / np.linalg.norm(q))


def _tool():
    """A flange -> TCP transform like a gripper's: 15 cm out, turned about z and tilted."""
    T = _rot_z(0.4) @ _rot_x(0.1)
    T[:3, 3] = (0.01, -0.02, 0.15)
    return T


# Constants and forward kinematics -------------------------------------------------------

def test_constants_match_published_dh_table():
    assert kinematics.DH_A == (0.0, A2, A3, 0.0, 0.0, 0.0)
    assert kinematics.DH_D == (D1, 0.0, 0.0, D4, D5, D6)
    assert kinematics.DH_ALPHA == (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
    assert kinematics.JOINT_NAMES == (
        'shoulder_pan_joint', 'shoulder_lift_joint', 'elbow_joint', 'wrist_1_joint',
        'wrist_2_joint', 'wrist_3_joint')


def test_dh_transform_is_rz_tz_tx_rx():
    for a, alpha, d, theta in [(0.3, 0.7, -0.2, 1.1), (-0.4, -1.5, 0.09, -2.9), (0, 0, 0, 0)]:
        expected = _rot_z(theta) @ _trans(0, 0, d) @ _trans(a, 0, 0) @ _rot_x(alpha)
        np.testing.assert_allclose(kinematics.dh_transform(a, alpha, d, theta), expected,
                                   atol=1e-15)


@pytest.mark.parametrize('q', JOINT_SETS)
def test_forward_matches_hand_written_dh_product(q):
    np.testing.assert_allclose(kinematics.forward(q), _hand_dh_forward(q), atol=1e-12)


def test_forward_at_zero_is_the_published_stretched_pose():
    # Sign convention (DH base frame used as base_link): at q = 0 the arm lies along -x, the
    # flange is offset to -y by d4 + d6 and sits d5 below the shoulder height d1, so its z
    # is slightly negative; tool0's z axis points along -y and its y axis along +z.
    T = kinematics.forward(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], (A2 + A3, -(D4 + D6), D1 - D5), atol=1e-6)
    np.testing.assert_allclose(T[:3, 3], (-0.81725, -0.19145, -0.005491), atol=1e-6)
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_forward_upright_pose_by_hand():
    # Shoulder lift and wrist 1 at -90 deg hold the upper arm, forearm and wrist 1 link
    # vertical: the flange is at the height d1 - a2 - a3 + d5 above the base, on the y axis.
    T = kinematics.forward((0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0))
    np.testing.assert_allclose(T[:3, 3], (0.0, -(D4 + D6), D1 - A2 - A3 + D5), atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], (0.0, -1.0, 0.0), atol=1e-12)


def test_shoulder_pan_rotates_about_base_z():
    q = np.array(JOINT_SETS[1])
    T0 = kinematics.forward(q)
    T1 = kinematics.forward(q + (0.8, 0, 0, 0, 0, 0))
    np.testing.assert_allclose(T1, _rot_z(0.8) @ T0, atol=1e-12)


def test_forward_with_tool_appends_the_tool_transform():
    q = JOINT_SETS[2]
    np.testing.assert_allclose(kinematics.forward(q, tool=_tool()),
                               _hand_dh_forward(q) @ _tool(), atol=1e-12)


def test_link_frames_are_the_cumulative_dh_products():
    q = JOINT_SETS[1]
    frames = kinematics.link_frames(q)
    assert len(frames) == 7
    np.testing.assert_array_equal(frames[0], np.eye(4))
    expected = np.eye(4)
    for i in range(6):
        expected = expected @ kinematics.dh_transform(
            kinematics.DH_A[i], kinematics.DH_ALPHA[i], kinematics.DH_D[i], q[i])
        np.testing.assert_allclose(frames[i + 1], expected, atol=1e-15)
    np.testing.assert_allclose(frames[6], kinematics.forward(q), atol=1e-15)
    # Frame 0's origin is the base, frame 1's is on the shoulder at height d1.
    np.testing.assert_allclose(frames[1][:3, 3], (0.0, 0.0, D1), atol=1e-15)


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(7)
    h = 1e-6
    for tool in (None, _tool()):
        for _ in range(5):
            q = rng.uniform(-math.pi, math.pi, 6)
            J = kinematics.jacobian(q, tool=tool)
            T = kinematics.forward(q, tool=tool)
            for i in range(6):
                dq = np.zeros(6)
                dq[i] = h
                Tp = kinematics.forward(q + dq, tool=tool)
                Tm = kinematics.forward(q - dq, tool=tool)
                np.testing.assert_allclose(J[:3, i], (Tp[:3, 3] - Tm[:3, 3]) / (2 * h),
                                           atol=1e-8)
                # Angular velocity: the axial vector of dR/dq R^T.
                W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ T[:3, :3].T
                np.testing.assert_allclose(J[3:, i], (W[2, 1], W[0, 2], W[1, 0]), atol=1e-8)


# Inverse kinematics -------------------------------------------------------------------

def _assert_all_solutions_reach(T, solutions, tool=None):
    assert solutions.ndim == 2 and solutions.shape[1] == 6
    assert 1 <= len(solutions) <= 8
    assert np.all(solutions <= math.pi) and np.all(solutions > -math.pi)
    for sol in solutions:
        pos_err, rot_err = _pose_error(kinematics.forward(sol, tool=tool), T)
        assert pos_err < POS_TOL, (sol, pos_err)
        assert rot_err < ROT_TOL, (sol, rot_err)


def _contains(solutions, q):
    return min(np.max(np.abs(kinematics.wrap_angle(s - q))) for s in solutions) < 1e-7


def test_ik_round_trip_random_configurations():
    rng = np.random.default_rng(12345)
    n_eight = 0
    for _ in range(400):
        q = rng.uniform(-math.pi, math.pi, 6)
        T = kinematics.forward(q)
        solutions = kinematics.inverse(T)
        _assert_all_solutions_reach(T, solutions)
        assert _contains(solutions, q), q
        n_eight += len(solutions) == 8
    # Most of the workspace has all eight branches; a bug that loses some would show here.
    assert n_eight > 250


def test_ik_round_trip_with_tool():
    rng = np.random.default_rng(99)
    tool = _tool()
    for _ in range(100):
        q = rng.uniform(-math.pi, math.pi, 6)
        T = kinematics.forward(q, tool=tool)
        solutions = kinematics.inverse(T, tool=tool)
        _assert_all_solutions_reach(T, solutions, tool=tool)
        assert _contains(solutions, q)


def test_ik_eight_distinct_solutions_in_a_typical_pose():
    q = np.array((0.3, -1.2, 1.5, -0.7, 1.1, 2.0))
    solutions = kinematics.inverse(kinematics.forward(q))
    assert len(solutions) == 8
    for i in range(8):
        for j in range(i + 1, 8):
            assert np.max(np.abs(kinematics.wrap_angle(solutions[i] - solutions[j]))) > 1e-3


def test_ik_wrist_singularity_uses_the_requested_q6():
    # q5 = 0: joint 6's axis is parallel to joints 2-4, only q2 + q3 + q4 + q6 matters.
    q = np.array((0.4, -1.0, 1.2, -0.5, 0.0, 0.9))
    T = kinematics.forward(q)
    for q6_choice in (0.0, 0.9, -2.0):
        solutions = kinematics.inverse(T, q6_singular=q6_choice)
        _assert_all_solutions_reach(T, solutions)
        singular = [s for s in solutions if abs(math.sin(s[4])) < 1e-9]
        assert singular
        for s in singular:
            assert s[5] == pytest.approx(q6_choice, abs=1e-12)
    # The +-q5 pair of the singular shoulder branch coincides and is reported once.
    solutions = kinematics.inverse(T)
    assert len(solutions) == 6
    for i in range(len(solutions)):
        for j in range(i + 1, len(solutions)):
            assert np.max(np.abs(kinematics.wrap_angle(solutions[i] - solutions[j]))) > 1e-6
    # With the right q6 the original configuration comes back.
    assert _contains(kinematics.inverse(T, q6_singular=0.9), q)


@pytest.mark.parametrize('q5', [1e-12, 1e-9, 1e-7, 1e-4, math.pi - 1e-9, -1e-7])
def test_ik_near_wrist_singularity_still_round_trips(q5):
    q = np.array((0.4, -1.0, 1.2, -0.5, q5, 0.9))
    T = kinematics.forward(q)
    _assert_all_solutions_reach(T, kinematics.inverse(T, q6_singular=0.9))
    sol = kinematics.inverse_nearest(T, q)
    assert _pose_error(kinematics.forward(sol), T)[0] < POS_TOL
    assert np.max(np.abs(sol - q)) < 1e-4


def test_ik_elbow_stretched_boundary():
    q = np.array((0.2, -0.6, 0.0, 0.4, 1.0, -0.3))  # q3 = 0: elbow straight, edge of reach
    T = kinematics.forward(q)
    solutions = kinematics.inverse(T)
    _assert_all_solutions_reach(T, solutions)
    assert _contains(solutions, q)


def test_ik_unreachable_poses_give_no_solution():
    far = np.eye(4)
    far[:3, 3] = (1.5, 0.3, 0.4)  # beyond a2 + a3 + wrist lengths from the shoulder
    assert kinematics.inverse(far).shape == (0, 6)
    assert kinematics.inverse_nearest(far, np.zeros(6)) is None
    # Wrist centre inside the cylinder of radius d4 around joint 1: no shoulder solution.
    inside = np.eye(4)
    inside[:3, 3] = (0.02, 0.0, 0.3 + D6)
    assert kinematics.inverse(inside).shape == (0, 6)
    assert kinematics.inverse_nearest(inside, np.zeros(6)) is None


def test_inverse_nearest_returns_the_reference_configuration():
    rng = np.random.default_rng(3)
    for _ in range(100):
        q = rng.uniform(-2 * math.pi, 2 * math.pi, 6)
        sol = kinematics.inverse_nearest(kinematics.forward(q), q)
        np.testing.assert_allclose(sol, q, atol=1e-7)


def test_inverse_nearest_is_continuous_along_a_path():
    # A joint path that crosses q5 = 0 (wrist singularity) and wraps several joints past pi.
    t = np.linspace(0.0, 1.0, 801)
    path = np.stack([0.5 + 3.5 * t, -1.3 + 0.4 * t, 1.6 - 0.5 * t, -1.0 + 4.0 * t,
                     0.6 - 1.2 * t, 2.5 + 1.5 * t], axis=1)
    q_prev = path[0]
    for q in path[1:]:
        sol = kinematics.inverse_nearest(kinematics.forward(q), q_prev)
        assert sol is not None
        # Steps of the path are about 5 mrad per joint; a branch flip would jump by > 0.1.
        assert np.max(np.abs(sol - q_prev)) < 0.02
        pos_err, rot_err = _pose_error(kinematics.forward(sol), kinematics.forward(q))
        assert pos_err < POS_TOL and rot_err < ROT_TOL
        q_prev = sol
    np.testing.assert_allclose(q_prev, path[-1], atol=1e-6)


def test_inverse_nearest_respects_joint_limits():
    q = np.array((0.3, -1.2, 1.5, -0.7, 1.1, 2.0))
    T = kinematics.forward(q)
    # Reference near q but limits that forbid its wrist 3 value: another 2 pi shift or
    # another branch must be chosen, inside the limits.
    limits = [(-2 * math.pi, 2 * math.pi)] * 5 + [(-4.5, 0.0)]
    sol = kinematics.inverse_nearest(T, q, joint_limits=limits)
    assert sol is not None
    assert -4.5 <= sol[5] <= 0.0
    # The nearest admissible one is the flipped wrist (q5 -> -q5, q6 -> q6 - pi), which is
    # closer than q6 - 2 pi on the same branch.
    np.testing.assert_allclose(sol[4:], (-q[4], q[5] - math.pi), atol=1e-9)
    assert _pose_error(kinematics.forward(sol), T)[0] < POS_TOL
    # Limits that no solution meets: None.
    tight = [(qi - 1e-3, qi + 1e-3) for qi in q[:5]] + [(-0.1, 0.1)]
    assert kinematics.inverse_nearest(T, q, joint_limits=tight) is None


def test_default_limits_keep_solutions_within_two_pi():
    q_ref = np.array((6.0, -6.0, 3.0, 6.2, -6.2, 6.28))
    sol = kinematics.inverse_nearest(kinematics.forward(q_ref), q_ref)
    assert np.all(np.abs(sol) <= 2 * math.pi)


# Bad input ------------------------------------------------------------------------------

@pytest.mark.parametrize('func', [kinematics.forward, kinematics.jacobian,
                                  kinematics.link_frames])
def test_nan_joint_angles_are_rejected(func):
    with pytest.raises(ValueError, match='finite'):
        func((0.0, float('nan'), 0.0, 0.0, 0.0, 0.0))


@pytest.mark.parametrize('q', [(0.0,) * 5, np.zeros((2, 6)), 'abcdef'])
def test_malformed_joint_angles_are_rejected(q):
    with pytest.raises(ValueError, match='joint angles'):
        kinematics.forward(q)


def test_nan_pose_is_rejected():
    T = kinematics.forward(np.zeros(6))
    T[0, 3] = float('nan')
    with pytest.raises(ValueError, match='finite'):
        kinematics.inverse(T)
    with pytest.raises(ValueError, match='finite'):
        kinematics.inverse_nearest(T, np.zeros(6))
    with pytest.raises(ValueError, match='finite'):
        kinematics.inverse_nearest(kinematics.forward(np.zeros(6)),
                                   (0, 0, 0, 0, 0, float('inf')))


def test_non_rigid_pose_or_tool_is_rejected():
    T = kinematics.forward(np.zeros(6))
    T[:3, :3] *= 1.1
    with pytest.raises(ValueError, match='rotation'):
        kinematics.inverse(T)
    with pytest.raises(ValueError, match='tool'):
        kinematics.forward(np.zeros(6), tool=np.diag((1.0, 1.0, -1.0, 1.0)))
    with pytest.raises(ValueError, match='shape'):
        kinematics.inverse(np.eye(3))


def test_bad_joint_limits_are_rejected():
    T = kinematics.forward(np.zeros(6))
    with pytest.raises(ValueError, match='joint_limits'):
        kinematics.inverse_nearest(T, np.zeros(6), joint_limits=[(1.0, -1.0)] * 6)
    with pytest.raises(ValueError, match='joint_limits'):
        kinematics.inverse_nearest(T, np.zeros(6), joint_limits=[(0.0, 1.0)] * 5)


# Rotation helpers -----------------------------------------------------------------------

def test_quaternion_order_is_wxyz():
    half = math.sqrt(0.5)
    np.testing.assert_allclose(transforms.quat_from_matrix(_rot_z(math.pi / 2)[:3, :3]),
                               (half, 0.0, 0.0, half), atol=1e-15)
    np.testing.assert_allclose(transforms.matrix_from_quat((half, half, 0.0, 0.0)),
                               _rot_x(math.pi / 2)[:3, :3], atol=1e-15)


def test_quaternion_round_trip_and_hemisphere():
    rng = np.random.default_rng(5)
    rotations = [_random_rotation(rng) for _ in range(200)]
    # Angles of pi exercise the non-trace pivots of Shepperd's method.
    rotations += [_rot_x(math.pi)[:3, :3], _rot_z(math.pi)[:3, :3],
                  (_rot_z(math.pi) @ _rot_x(math.pi / 2))[:3, :3], np.eye(3)]
    for R in rotations:
        q = transforms.quat_from_matrix(R)
        assert q[0] >= 0.0
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
        np.testing.assert_allclose(transforms.matrix_from_quat(q), R, atol=1e-14)
        np.testing.assert_allclose(transforms.matrix_from_quat(-q), R, atol=1e-14)


def test_pose_matrix_round_trip():
    rng = np.random.default_rng(6)
    for _ in range(50):
        R = _random_rotation(rng)
        p = rng.normal(size=3)
        T = transforms.pose_to_matrix(p, transforms.quat_from_matrix(R))
        p2, q2 = transforms.matrix_to_pose(T)
        np.testing.assert_allclose(p2, p, atol=1e-15)
        np.testing.assert_allclose(transforms.matrix_from_quat(q2), R, atol=1e-14)
        np.testing.assert_allclose(transforms.invert_transform(T) @ T, np.eye(4), atol=1e-14)


def test_slerp_endpoints_midpoint_and_shortest_arc():
    q0 = transforms.quat_from_matrix(np.eye(3))
    q1 = transforms.quat_from_matrix(_rot_z(2.0)[:3, :3])
    np.testing.assert_allclose(transforms.quat_slerp(q0, q1, 0.0), q0, atol=1e-15)
    np.testing.assert_allclose(transforms.quat_slerp(q0, q1, 1.0), q1, atol=1e-15)
    mid = transforms.matrix_from_quat(transforms.quat_slerp(q0, q1, 0.5))
    np.testing.assert_allclose(mid, _rot_z(1.0)[:3, :3], atol=1e-14)
    # -q1 is the same rotation: slerp must still take the 2 rad arc, not the 2 pi - 2 one.
    mid = transforms.matrix_from_quat(transforms.quat_slerp(q0, -q1, 0.25))
    np.testing.assert_allclose(mid, _rot_z(0.5)[:3, :3], atol=1e-14)
    # Nearly equal quaternions (linear fallback) stay unit and in between.
    q_tiny = transforms.quat_from_matrix(_rot_z(1e-12)[:3, :3])
    q = transforms.quat_slerp(q0, q_tiny, 0.5)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)


def test_rotation_angle_between_is_precise_at_small_and_large_angles():
    for angle in (0.0, 1e-10, 1e-6, 0.3, 2.0, math.pi - 1e-9):
        R0 = _rot_x(0.7)[:3, :3]
        R1 = R0 @ _rot_z(angle)[:3, :3]
        assert transforms.rotation_angle_between(R0, R1) == pytest.approx(angle, abs=1e-15,
                                                                          rel=1e-9)


def test_transform_helpers_reject_bad_input():
    with pytest.raises(ValueError, match='non-zero'):
        transforms.matrix_from_quat((0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match='finite'):
        transforms.matrix_from_quat((1.0, float('nan'), 0.0, 0.0))
    with pytest.raises(ValueError, match='rotation'):
        transforms.quat_from_matrix(np.diag((1.0, 1.0, -1.0)))
    with pytest.raises(ValueError, match='finite'):
        transforms.quat_slerp((1, 0, 0, 0), (0, 1, 0, 0), float('nan'))
    with pytest.raises(ValueError, match='shape'):
        transforms.pose_to_matrix((0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
