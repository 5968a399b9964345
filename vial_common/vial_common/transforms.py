"""Rotation and rigid-transform helpers shared by the simulator, the bridge and the orchestrator.

Besides quaternions and 4x4 transforms this module holds the UR controller's pose format: a
6-vector ``[x, y, z, rx, ry, rz]`` whose rotation part is a rotation vector (axis times angle,
rad), the format of RTDE's ``actual_TCP_pose`` and of URScript's ``p[...]`` poses
(:func:`pose_from_ur_vector`, :func:`ur_vector_from_pose`). The project's ``base_link`` is the
controller's base frame, so these are the only conversion between the two.

Quaternions are (w, x, y, z) everywhere in this package, MuJoCo's order (``mjData.xquat``,
MJCF ``quat=``), not the (x, y, z, w) order of ``geometry_msgs/Quaternion`` fields: convert at
the ROS message boundary, never inside these modules. Transforms are 4x4 homogeneous matrices
that map coordinates of the child frame into the parent frame.

Pure numpy: no rclpy, no MuJoCo.
"""

import math

import numpy as np

# A matrix is accepted as a rotation when R^T R is this close to identity (max abs element).
# Loose enough for poses that went through float32 ROS messages (about 1e-7 relative) and
# a few products, tight enough to reject a scaled or sheared matrix.
ORTHONORMAL_TOL = 1e-6

# Below this angle (rad) slerp falls back to a normalised linear blend: sin(theta) in the
# denominator loses all precision there, and the two formulas agree to far below 1e-12.
_SLERP_LINEAR_THRESHOLD = 1e-9


def _as_finite_array(value, shape, name):
    """Return ``value`` as a float array of ``shape``, or raise ValueError with the reason."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f'{name} must be numeric with shape {shape}: {exc}') from None
    if arr.shape != shape:
        raise ValueError(f'{name} must have shape {shape}, got {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise ValueError(f'{name} must be finite (no NaN or inf), got {arr.tolist()}')
    return arr


def check_rotation(R, name='R'):
    """Validate a 3x3 rotation matrix and return it as a float array.

    Raises:
        ValueError: when R is not 3x3, not finite, not orthonormal or is a reflection.

    """
    R = _as_finite_array(R, (3, 3), name)
    err = np.max(np.abs(R.T @ R - np.eye(3)))
    if err > ORTHONORMAL_TOL or np.linalg.det(R) <= 0.0:
        raise ValueError(
            f'{name} is not a proper rotation matrix (orthonormality error {err:.3g}, '
            f'determinant {np.linalg.det(R):.6g})')
    return R


def check_transform(T, name='T'):
    """Validate a 4x4 homogeneous rigid transform and return it as a float array.

    Raises:
        ValueError: when T is not 4x4, not finite, its last row is not [0, 0, 0, 1] or its
            rotation block is not a proper rotation.

    """
    T = _as_finite_array(T, (4, 4), name)
    if np.max(np.abs(T[3] - (0.0, 0.0, 0.0, 1.0))) > ORTHONORMAL_TOL:
        raise ValueError(f'{name} last row must be [0, 0, 0, 1], got {T[3].tolist()}')
    check_rotation(T[:3, :3], f'{name} rotation block')
    return T


def invert_transform(T):
    """Return the inverse of a rigid 4x4 transform (R^T, -R^T p), exact for rotations."""
    T = np.asarray(T, dtype=float)
    inv = np.eye(4)
    inv[:3, :3] = T[:3, :3].T
    inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return inv


def _normalized_quat(q, name='quaternion'):
    """Return q / |q| as a float array, or raise ValueError on bad or zero input."""
    q = _as_finite_array(q, (4,), name)
    norm = np.linalg.norm(q)
    if norm < 1e-12:
        raise ValueError(f'{name} must have non-zero norm, got {q.tolist()}')
    return q / norm


def quat_from_matrix(R):
    """Return the unit quaternion (w, x, y, z) of a 3x3 rotation matrix, with w >= 0.

    Shepperd's method: pick the largest of the four squared components as the pivot so the
    square root never sees a small, cancellation-prone argument.

    Raises:
        ValueError: when R is not a proper rotation matrix.

    """
    R = check_rotation(R)
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    pivots = (trace, R[0, 0], R[1, 1], R[2, 2])
    k = int(np.argmax(pivots))
    if k == 0:
        r = math.sqrt(max(1.0 + trace, 0.0))
        s = 0.5 / r
        q = (0.5 * r, (R[2, 1] - R[1, 2]) * s, (R[0, 2] - R[2, 0]) * s,
             (R[1, 0] - R[0, 1]) * s)
    elif k == 1:
        r = math.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0))
        s = 0.5 / r
        q = ((R[2, 1] - R[1, 2]) * s, 0.5 * r, (R[0, 1] + R[1, 0]) * s,
             (R[0, 2] + R[2, 0]) * s)
    elif k == 2:
        r = math.sqrt(max(1.0 - R[0, 0] + R[1, 1] - R[2, 2], 0.0))
        s = 0.5 / r
        q = ((R[0, 2] - R[2, 0]) * s, (R[0, 1] + R[1, 0]) * s, 0.5 * r,
             (R[1, 2] + R[2, 1]) * s)
    else:
        r = math.sqrt(max(1.0 - R[0, 0] - R[1, 1] + R[2, 2], 0.0))
        s = 0.5 / r
        q = ((R[1, 0] - R[0, 1]) * s, (R[0, 2] + R[2, 0]) * s, (R[1, 2] + R[2, 1]) * s,
             0.5 * r)
    q = np.array(q)
    q /= np.linalg.norm(q)
    # q and -q are the same rotation; a fixed hemisphere makes the output deterministic.
    return -q if q[0] < 0.0 else q


def matrix_from_quat(q):
    """Return the 3x3 rotation matrix of a quaternion (w, x, y, z); it is normalised first.

    Raises:
        ValueError: when q is not 4 finite numbers or has zero norm.

    """
    w, x, y, z = _normalized_quat(q)
    return np.array([
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ])


def pose_to_matrix(p, quat_wxyz):
    """Return the 4x4 transform of position ``p`` (3,) and orientation quaternion (w, x, y, z).

    Raises:
        ValueError: on a non-finite position or an invalid quaternion.

    """
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat(quat_wxyz)
    T[:3, 3] = _as_finite_array(p, (3,), 'position')
    return T


def matrix_to_pose(T):
    """Return (position (3,), quaternion (w, x, y, z) with w >= 0) of a 4x4 transform.

    Raises:
        ValueError: when T is not a valid rigid transform.

    """
    T = check_transform(T)
    return T[:3, 3].copy(), quat_from_matrix(T[:3, :3])


def quat_multiply(q0, q1):
    """Return the Hamilton product q0 * q1 of two (w, x, y, z) quaternions (apply q1 first)."""
    w0, x0, y0, z0 = q0
    w1, x1, y1, z1 = q1
    return np.array([
        w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
        w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
        w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
        w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
    ])


def quat_slerp(q0, q1, s):
    """Spherical linear interpolation between (w, x, y, z) quaternions, shortest arc.

    Args:
        q0: start quaternion (w, x, y, z), normalised here.
        q1: end quaternion (w, x, y, z), normalised here.
        s: path parameter; 0 gives q0, 1 gives q1 (or -q1, the same rotation, when the
            shortest arc needed the sign flip). Values outside [0, 1] extrapolate.

    Returns:
        The unit quaternion (w, x, y, z); its rotation angle from q0 is s times the angle
        between q0 and q1, so a linearly growing s gives a constant angular velocity.

    Raises:
        ValueError: on invalid quaternions or a non-finite s.

    """
    q0 = _normalized_quat(q0, 'q0')
    q1 = _normalized_quat(q1, 'q1')
    if not math.isfinite(s):
        raise ValueError(f'slerp parameter s must be finite, got {s}')
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        # q and -q are one rotation; flipping picks the arc below pi instead of above it.
        q1 = -q1
        dot = -dot
    # atan2 of the perpendicular part keeps the small angles that acos(dot) rounds away.
    theta = math.atan2(float(np.linalg.norm(q1 - dot * q0)), dot)
    if theta < _SLERP_LINEAR_THRESHOLD:
        q = (1.0 - s) * q0 + s * q1
    else:
        sin_theta = math.sin(theta)
        q = (math.sin((1.0 - s) * theta) * q0 + math.sin(s * theta) * q1) / sin_theta
    return q / np.linalg.norm(q)


def rotation_angle(R):
    """Return the rotation angle in [0, pi] of a 3x3 rotation matrix.

    Computed as 2 atan2(|v|, |w|) of its quaternion, which keeps full precision near 0 and
    near pi where acos((trace - 1) / 2) loses about half the digits.
    """
    q = quat_from_matrix(R)
    return 2.0 * math.atan2(float(np.linalg.norm(q[1:])), abs(float(q[0])))


def rotation_angle_between(R0, R1):
    """Return the angle in [0, pi] (rad) of the rotation that takes R0 to R1 (R0^T R1).

    Raises:
        ValueError: when either matrix is not a proper rotation.

    """
    R0 = check_rotation(R0, 'R0')
    R1 = check_rotation(R1, 'R1')
    return rotation_angle(R0.T @ R1)


def axis_angle_from_matrix(R):
    """Return (unit axis (3,), angle in [0, pi]) of a rotation; axis is +z for the identity."""
    q = quat_from_matrix(R)
    v = q[1:]
    norm = float(np.linalg.norm(v))
    angle = 2.0 * math.atan2(norm, float(q[0]))
    if norm < 1e-15:
        return np.array([0.0, 0.0, 1.0]), 0.0
    return v / norm, angle


def rotation_vector_from_matrix(R):
    """Return the rotation vector (axis * angle, angle in [0, pi]) of a rotation matrix.

    At an angle of pi the axis' sign is arbitrary (both vectors give the same rotation); the
    controller may report either.
    """
    axis, angle = axis_angle_from_matrix(check_rotation(R))
    return axis * angle


def matrix_from_rotation_vector(v):
    """Return the 3x3 rotation of a rotation vector (Rodrigues' formula)."""
    v = _as_finite_array(v, (3,), 'rotation vector')
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def matrix_from_rpy(rpy):
    """Return the rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` of ``rpy = (roll, pitch, yaw)`` [rad].

    The URDF / REP-103 convention, that of the scenario's ``camera.mount_rpy`` and of
    rack_detector's ``camera_mount_rpy``.
    """
    r, p, y = _as_finite_array(rpy, (3,), 'roll, pitch, yaw')
    cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p),
                              math.cos(y), math.sin(y))
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def pose_from_ur_vector(pose):
    """4x4 transform of a UR pose ``[x, y, z, rx, ry, rz]`` (m, rotation vector in rad)."""
    pose = _as_finite_array(pose, (6,), 'UR pose')
    T = np.eye(4)
    T[:3, :3] = matrix_from_rotation_vector(pose[3:])
    T[:3, 3] = pose[:3]
    return T


def ur_vector_from_pose(T):
    """UR pose ``[x, y, z, rx, ry, rz]`` of a 4x4 transform (what ``movel``/``moveL`` take)."""
    T = check_transform(T)
    return np.concatenate([T[:3, 3], rotation_vector_from_matrix(T[:3, :3])])
