"""UR5 (CB3) forward and analytic inverse kinematics from the published DH parameters.

Frames:
    ``base_link`` is the DH base frame of the UR5 (z up along joint 1, x such that at
    q = 0 the arm points along -x). This is the frame the UR controller and the UR ROS driver
    call ``base``; ur_description's own ``base_link`` is that frame turned by pi about z, but
    this project uses the DH base directly and calls it ``base_link`` (see DESIGN.md 4).
    ``tool0`` is the flange frame (DH frame 6): z out of the flange.
    A ``tool`` argument is a 4x4 flange -> TCP transform (``tool0`` -> TCP).

Sign convention at q = 0 (checked in the tests): the flange sits at
x = a2 + a3 = -0.81725, y = -(d4 + d6) = -0.19145, z = d1 - d5 = -0.005491 m in ``base_link``,
i.e. the arm stretches out along -x and the flange is half a centimetre *below* the base
frame's origin, with tool0's z axis pointing along -y.

Quaternions, where used (see :mod:`ur5_driver_sim.transforms`), are (w, x, y, z).

Pure numpy: no rclpy, no MuJoCo.
"""

import math

import numpy as np

from vial_common.transforms import check_transform
from vial_common.transforms import invert_transform

JOINT_NAMES = ('shoulder_pan_joint', 'shoulder_lift_joint', 'elbow_joint', 'wrist_1_joint',
               'wrist_2_joint', 'wrist_3_joint')

# Standard DH parameters of the UR5 (CB3), in m and rad. Source: Universal Robots,
# "DH Parameters for calculations of kinematics and dynamics" (support article, UR5 table).
DH_A = (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
DH_D = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
DH_ALPHA = (math.pi / 2.0, 0.0, 0.0, math.pi / 2.0, -math.pi / 2.0, 0.0)

# UR5 (CB3) working range is +-360 deg on every joint. Source: Universal Robots, UR5
# technical specifications (CB3 data sheet), "Working range".
DEFAULT_JOINT_LIMITS = ((-2.0 * math.pi, 2.0 * math.pi),) * 6

# |sin(q5)| below this is treated as the wrist singularity: z5 is then +-z1, so joint 6's
# axis is parallel to those of joints 2-4 and only q6 + q2 + q3 + q4 is determined. Far
# below any configuration a controller would command on purpose, yet above the ~1e-16
# noise in the atan2 arguments, so a q6 computed outside it is not noise.
WRIST_SINGULAR_EPS = 1e-10

# Arguments of acos/asin that overshoot +-1 by up to this much (rounding at the edge of the
# workspace, or of the wrist's reach) are clamped instead of rejected.
_ACOS_CLAMP_TOL = 1e-10

# Two IK solutions closer than this (max abs joint difference after wrapping, rad) are one:
# at branch boundaries (elbow straight, wrist singular, shoulder on its circle) the +- pairs
# coincide and reporting both would only duplicate work for the caller.
_DUPLICATE_TOL = 1e-9

_A2, _A3 = DH_A[1], DH_A[2]
_D1, _D4, _D5, _D6 = DH_D[0], DH_D[3], DH_D[4], DH_D[5]


def _check_q(q, name='q'):
    """Return q as a (6,) float array, or raise ValueError saying what is wrong."""
    try:
        arr = np.asarray(q, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f'{name} must be 6 joint angles in rad: {exc}') from None
    if arr.shape != (6,):
        raise ValueError(f'{name} must be 6 joint angles in rad, got shape {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise ValueError(f'{name} must be finite joint angles (no NaN or inf), got '
                         f'{arr.tolist()}')
    return arr


def _check_tool(tool):
    """Return the validated tool transform, or None when there is no tool."""
    if tool is None:
        return None
    return check_transform(tool, 'tool (flange -> TCP transform)')


def wrap_angle(angle):
    """Wrap an angle (or array of angles) in rad to (-pi, pi]."""
    return math.pi - np.mod(math.pi - np.asarray(angle, dtype=float), 2.0 * math.pi)


def dh_transform(a, alpha, d, theta):
    """Return the standard DH transform Rz(theta) Tz(d) Tx(a) Rx(alpha) as a 4x4 array."""
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array([
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def link_frames(q):
    """Return the 7 DH frames in ``base_link``: identity, then the frame after each joint.

    Frame i is the product of the first i DH transforms, so frame 6 is ``tool0``. Joint i + 1
    rotates about the z axis of frame i, which is what an MJCF model needs to place its
    bodies and hinge axes so that it reproduces :func:`forward` exactly.

    Raises:
        ValueError: when q is not 6 finite numbers.

    """
    q = _check_q(q)
    frames = [np.eye(4)]
    for i in range(6):
        frames.append(frames[-1] @ dh_transform(DH_A[i], DH_ALPHA[i], DH_D[i], q[i]))
    return frames


def forward(q, tool=None):
    """Return the 4x4 pose of ``tool0`` (or of the TCP when ``tool`` is given) in base_link.

    Args:
        q: the 6 joint angles (rad) in :data:`JOINT_NAMES` order.
        tool: optional 4x4 ``tool0`` -> TCP transform.

    Raises:
        ValueError: when q is not 6 finite numbers or tool is not a rigid transform.

    """
    T = link_frames(q)[6]
    tool = _check_tool(tool)
    return T if tool is None else T @ tool


def jacobian(q, tool=None):
    """Return the 6x6 geometric Jacobian in base_link: rows (v_x, v_y, v_z, w_x, w_y, w_z).

    Column i maps joint i's rate (rad/s) to the linear velocity (m/s) of the TCP point (the
    flange origin without ``tool``) and the angular velocity (rad/s), both expressed in
    base_link.

    Raises:
        ValueError: when q is not 6 finite numbers or tool is not a rigid transform.

    """
    frames = link_frames(q)
    tool = _check_tool(tool)
    p_end = frames[6][:3, 3] if tool is None else (frames[6] @ tool)[:3, 3]
    J = np.zeros((6, 6))
    for i in range(6):
        z = frames[i][:3, 2]
        J[:3, i] = np.cross(z, p_end - frames[i][:3, 3])
        J[3:, i] = z
    return J


def _clamped(value):
    """Return value clamped to [-1, 1] if it overshoots by rounding only, else None."""
    if abs(value) > 1.0 + _ACOS_CLAMP_TOL:
        return None
    return max(-1.0, min(1.0, value))


def inverse(T, tool=None, q6_singular=0.0):
    """Return every analytic IK solution of the UR5 for a ``tool0`` (or TCP) pose.

    The closed form of Hawkins, "Analytic Inverse Kinematics for the Universal Robots
    UR-5/UR-10 Arms" (2013), re-derived for these DH frames: the shoulder branch (q1, two
    ways to put the wrist centre on the circle of radius d4), the wrist branch (+-q5) and
    the elbow branch (+-q3) give up to 8 solutions.

    Wrist singularity (|sin q5| < :data:`WRIST_SINGULAR_EPS`): the axes of joints 2, 3, 4
    and 6 are parallel and only their sum is determined; q6 is then set to ``q6_singular``
    (wrapped) and q4 absorbs the rest, so the solution still reproduces T.

    Args:
        T: 4x4 target pose in base_link, of ``tool0``, or of the TCP when ``tool`` is given.
        tool: optional 4x4 ``tool0`` -> TCP transform.
        q6_singular: the q6 (rad) to use at the wrist singularity.

    Returns:
        A (k, 6) array, k in 0..8, angles in (-pi, pi]; k = 0 when the pose is out of reach.
        Solutions that coincide (at branch boundaries) are reported once.

    Raises:
        ValueError: when T or tool is not a finite rigid transform, or q6_singular is not
            finite.

    """
    T = check_transform(T, 'T (target pose)')
    tool = _check_tool(tool)
    if not math.isfinite(q6_singular):
        raise ValueError(f'q6_singular must be finite, got {q6_singular}')
    if tool is not None:
        T = T @ invert_transform(tool)
    R = T[:3, :3]
    p = T[:3, 3]
    # Frame 5's origin: the flange origin moved back along the flange z axis (z5 = z6).
    p5 = p - _D6 * R[:, 2]
    r5 = math.hypot(p5[0], p5[1])
    if r5 < 1e-12:
        return np.zeros((0, 6))
    # Joint 2's axis z1 = (sin q1, -cos q1, 0); p5 . z1 = d4 since every offset from the base
    # up to frame 5 but d4 is perpendicular to z1.
    c = _clamped(_D4 / r5)
    if c is None:
        return np.zeros((0, 6))
    phi = math.atan2(p5[1], p5[0])
    delta = math.acos(c)
    solutions = []
    for q1 in (phi + delta + math.pi / 2.0, phi - delta + math.pi / 2.0):
        s1, c1 = math.sin(q1), math.cos(q1)
        T1_target = invert_transform(dh_transform(DH_A[0], DH_ALPHA[0], DH_D[0], q1)) @ T
        # z1 in flange coordinates is (s5 c6, -s5 s6, c5) (from R56 = Rz(q6) and R45).
        # Taking |s5| from its first two components, not sqrt(1 - c5^2), keeps q5 exact
        # near the wrist singularity, where acos would turn 1e-16 of rounding into 1e-8 rad
        # and make q6 pure noise. c5 needs no reach check: p5 . z1 = d4 by the choice of q1,
        # so p . z1 - d4 = d6 (z6 . z1) holds whatever the pose.
        x6_z1 = R[0, 0] * s1 - R[1, 0] * c1
        y6_z1 = R[0, 1] * s1 - R[1, 1] * c1
        z6_z1 = R[0, 2] * s1 - R[1, 2] * c1
        q5_abs = math.atan2(math.hypot(x6_z1, y6_z1), z6_z1)
        for q5 in (q5_abs, -q5_abs):
            s5 = math.sin(q5)
            if abs(s5) < WRIST_SINGULAR_EPS:
                q6 = float(wrap_angle(q6_singular))
            else:
                q6 = math.atan2(-y6_z1 / s5, x6_z1 / s5)
            T45 = dh_transform(DH_A[4], DH_ALPHA[4], DH_D[4], q5)
            T56 = dh_transform(DH_A[5], DH_ALPHA[5], DH_D[5], q6)
            T14 = T1_target @ invert_transform(T45 @ T56)
            # The planar 2R arm of joints 2, 3 in frame 1: frame 4's origin is frame 3's
            # plus d4 along z1, so its x, y are those of frame 3's origin.
            x, y = T14[0, 3], T14[1, 3]
            c3 = _clamped((x * x + y * y - _A2 * _A2 - _A3 * _A3) / (2.0 * _A2 * _A3))
            if c3 is None:
                continue
            for q3 in (math.acos(c3), -math.acos(c3)):
                q2 = math.atan2(y, x) - math.atan2(_A3 * math.sin(q3), _A2 + _A3 * math.cos(q3))
                # Frame 4's x axis in frame 1 is at angle q2 + q3 + q4 about z1.
                q234 = math.atan2(T14[1, 0], T14[0, 0])
                q4 = q234 - q2 - q3
                solutions.append((q1, q2, q3, q4, q5, q6))
    if not solutions:
        return np.zeros((0, 6))
    solutions = wrap_angle(solutions)
    # Drop solutions equal (modulo 2 pi) to an earlier one, all pairs compared at once.
    diff = np.abs(wrap_angle(solutions[:, None, :] - solutions[None, :, :])).max(axis=2)
    duplicate = np.tril(diff < _DUPLICATE_TOL, k=-1).any(axis=1)
    return solutions[~duplicate]


def _check_limits(joint_limits):
    """Return joint limits as a (6, 2) array (the UR5 default for None), or raise."""
    if joint_limits is None:
        joint_limits = DEFAULT_JOINT_LIMITS
    try:
        limits = np.asarray(joint_limits, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f'joint_limits must be 6 (lower, upper) pairs in rad: {exc}') from None
    if limits.shape != (6, 2) or np.any(np.isnan(limits)) or np.any(limits[:, 0] > limits[:, 1]):
        raise ValueError(f'joint_limits must be 6 (lower, upper) pairs with lower <= upper, '
                         f'got {limits.tolist()}')
    return limits


def inverse_nearest(T, q_ref, tool=None, joint_limits=None):
    """Return the IK solution nearest to ``q_ref`` within the joint limits, or None.

    Every analytic solution of :func:`inverse` is taken to its 2 pi shift per joint nearest
    to ``q_ref`` that lies within ``joint_limits``; the one with the smallest Euclidean
    joint distance to ``q_ref`` wins. At the wrist singularity q6 is kept at ``q_ref[5]``
    so a path through it stays continuous.

    Args:
        T: 4x4 target pose in base_link (of ``tool0``, or of the TCP when ``tool`` is given).
        q_ref: 6 reference joint angles (rad), usually the current ones.
        tool: optional 4x4 ``tool0`` -> TCP transform.
        joint_limits: 6 (lower, upper) pairs in rad; default +-2 pi on every joint (UR5).

    Returns:
        A (6,) array of joint angles (not wrapped: they follow q_ref), or None when the
        pose is out of reach or no solution fits the limits.

    Raises:
        ValueError: on non-finite or malformed T, q_ref, tool or joint_limits.

    """
    q_ref = _check_q(q_ref, 'q_ref')
    limits = _check_limits(joint_limits)
    solutions = inverse(T, tool=tool, q6_singular=q_ref[5])
    if len(solutions) == 0:
        return None
    two_pi = 2.0 * math.pi
    lower, upper = limits[:, 0], limits[:, 1]
    # Per joint, the admissible shifts sol + 2 pi k form a run k_lo..k_hi of evenly spaced
    # values, so the one nearest to q_ref is the unconstrained nearest shift clipped to that
    # run. The 1e-12 lets a solution that sits on a limit up to rounding count as inside it.
    k_lo = np.ceil((lower - 1e-12 - solutions) / two_pi)
    k_hi = np.floor((upper + 1e-12 - solutions) / two_pi)
    admissible = np.all(k_lo <= k_hi, axis=1)
    if not np.any(admissible):
        return None
    k = np.clip(np.round((q_ref - solutions) / two_pi), k_lo, k_hi)
    shifted = np.clip(solutions + two_pi * k, lower, upper)
    dist = np.linalg.norm(shifted - q_ref, axis=1)
    dist[~admissible] = np.inf
    return shifted[int(np.argmin(dist))]
