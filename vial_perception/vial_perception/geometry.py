"""Small rigid-transform helpers for the node: quaternions, roll-pitch-yaw, 4 x 4 poses.

Quaternions here are in the ROS message order ``(x, y, z, w)``. Roll-pitch-yaw is the URDF /
REP-103 convention ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (the scenario's ``camera.mount_rpy``
uses the same). No rclpy.
"""

import math

import numpy as np

from vial_common.transforms import matrix_from_rpy


def rpy_matrix(roll, pitch, yaw):
    """Return the rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` [rad] (vial_common.transforms)."""
    return matrix_from_rpy((roll, pitch, yaw))


def rpy_from_matrix(R):
    """Return ``(roll, pitch, yaw)`` [rad] with ``rpy_matrix(roll, pitch, yaw) == R``.

    Pitch in [-pi/2, pi/2]; at pitch = +-pi/2 (gimbal lock) roll is 0 and yaw takes the rest.
    """
    R = np.asarray(R, dtype=np.float64)
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    if abs(R[2, 0]) < 1.0 - 1e-12:
        return (math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0]))
    return (0.0, pitch, math.atan2(-R[0, 1], R[1, 1]))


def transform(xyz, rpy=(0.0, 0.0, 0.0)):
    """Return the 4 x 4 transform of a translation [m] and roll-pitch-yaw [rad]."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1)
    rpy = np.asarray(rpy, dtype=np.float64).reshape(-1)
    finite = np.all(np.isfinite(xyz)) and np.all(np.isfinite(rpy))
    if xyz.shape != (3,) or rpy.shape != (3,) or not finite:
        raise ValueError(f'need 3 finite xyz and 3 finite rpy values, got {xyz} {rpy}')
    T = np.eye(4)
    T[:3, :3] = rpy_matrix(*rpy)
    T[:3, 3] = xyz
    return T


def quaternion_matrix(x, y, z, w):
    """Return the rotation of the quaternion ``(x, y, z, w)`` (normalised first).

    Raises:
        ValueError: a zero or non-finite quaternion.

    """
    q = np.array([w, x, y, z], dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not (np.isfinite(norm) and norm > 1e-9):
        raise ValueError(f'not a rotation quaternion: (x, y, z, w) = ({x}, {y}, {z}, {w})')
    w, x, y, z = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_quaternion(R):
    """Return the ``(x, y, z, w)`` quaternion of a rotation matrix (w >= 0)."""
    R = np.asarray(R, dtype=np.float64)
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        w, x = 0.25 * s, (R[2, 1] - R[1, 2]) / s
        y, z = (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x = (R[2, 1] - R[1, 2]) / s, 0.25 * s
        y, z = (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s
        y, z = 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s
        y, z = (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0.0 else -q


def pose_matrix(position, orientation):
    """Return the 4 x 4 pose of a position (x, y, z) and a quaternion (x, y, z, w)."""
    position = np.asarray(position, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(position)):
        raise ValueError(f'pose position must be finite, got {position.tolist()}')
    T = np.eye(4)
    T[:3, :3] = quaternion_matrix(*orientation)
    T[:3, 3] = position
    return T


def invert(T):
    """Return the inverse of a rigid 4 x 4 transform."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def camera_from_tcp(T_base_tcp, T_tool0_tcp, T_tool0_camera):
    """Return the camera pose in base_link from the TCP pose, the tool offset and hand-eye.

    ``T_base_camera = T_base_tcp  inv(T_tool0_tcp)  T_tool0_camera``: the arm reports its TCP,
    the hand-eye calibration gives the camera relative to the flange (tool0).
    """
    return np.asarray(T_base_tcp) @ invert(T_tool0_tcp) @ np.asarray(T_tool0_camera)
