"""What every backend of the bridge shares: its messages' layouts and the gripper service.

The mujoco and urscript backends publish the same topics with the same layouts and answer
``/ur5/gripper`` the same way; these helpers are the one place both are written.
"""

import math
import threading

import mujoco
import numpy as np

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, Quaternion
from sensor_msgs.msg import CameraInfo, Image
from vial_msgs.srv import Gripper
from vial_common.transforms import pose_to_matrix

GRIPPER_STROKE = (0.0, 0.085)      # [m] Robotiq 2F-85 datasheet
GRIPPER_SPEED = (0.02, 0.15)       # [m/s] Robotiq 2F-85 datasheet
GRIPPER_FORCE = (20.0, 235.0)      # [N] Robotiq 2F-85 datasheet


def stamp_of(seconds):
    """builtin_interfaces/Time for a time in seconds (rounded to the nanosecond)."""
    sec, nanosec = divmod(int(round(seconds * 1e9)), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def seconds_of(stamp):
    """Seconds of a builtin_interfaces/Time."""
    return stamp.sec + stamp.nanosec * 1e-9


def pose_msg(T):
    """geometry_msgs/Pose of a 4x4 rigid transform from the simulation (quaternion w >= 0).

    MuJoCo's own matrix-to-quaternion (C speed, ~1 us against ~64 us for the validating
    ``transforms.matrix_to_pose``): the bridge converts the TCP pose 125 times a simulated
    second, from matrices MuJoCo made. Raises ValueError on a non-finite transform.
    """
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f'pose_msg needs a finite 4x4 transform, got {T.tolist()}')
    p = T[:3, 3]
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(T[:3, :3]).reshape(9))
    if q[0] < 0.0:
        q = -q
    return Pose(position=Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=Quaternion(w=float(q[0]), x=float(q[1]), y=float(q[2]),
                                       z=float(q[3])))


def matrix_of(pose):
    """4x4 transform of a geometry_msgs/Pose; raises ValueError on NaN or a zero quaternion."""
    p = np.array([pose.position.x, pose.position.y, pose.position.z], dtype=float)
    q = np.array([pose.orientation.w, pose.orientation.x, pose.orientation.y,
                  pose.orientation.z], dtype=float)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise ValueError('pose holds NaN or infinity')
    if np.linalg.norm(q) < 1e-6:
        raise ValueError('orientation quaternion is zero')
    return pose_to_matrix(p, q / np.linalg.norm(q))


def image_msg(rgb, stamp, frame_id):
    """sensor_msgs/Image (rgb8) of an (H, W, 3) uint8 array."""
    image = Image()
    image.header.stamp = stamp
    image.header.frame_id = frame_id
    image.height, image.width = int(rgb.shape[0]), int(rgb.shape[1])
    image.encoding = 'rgb8'
    image.step = image.width * 3
    image.data = rgb.tobytes()
    return image


def camera_info_msg(k, header, width, height):
    """sensor_msgs/CameraInfo of pinhole intrinsics ``k`` (fx, fy, cx, cy), no distortion."""
    info = CameraInfo()
    info.header = header
    info.height, info.width = int(height), int(width)
    info.distortion_model = 'plumb_bob'
    info.d = [0.0] * 5
    info.k = [k['fx'], 0.0, k['cx'], 0.0, k['fy'], k['cy'], 0.0, 0.0, 1.0]
    info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    info.p = [k['fx'], 0.0, k['cx'], 0.0, 0.0, k['fy'], k['cy'], 0.0, 0.0, 0.0, 1.0, 0.0]
    return info


def gripper_request_error(request):
    """Why a vial_msgs/Gripper request is malformed, or None (both backends check it)."""
    values = (request.width, request.speed, request.force)
    if not all(math.isfinite(v) for v in values):
        return 'width, speed and force must be finite'
    if request.command not in (Gripper.Request.COMMAND_MOVE, Gripper.Request.COMMAND_OPEN,
                               Gripper.Request.COMMAND_CLOSE):
        return f'unknown command {request.command}'
    if request.command == Gripper.Request.COMMAND_MOVE and not (
            GRIPPER_STROKE[0] <= request.width <= GRIPPER_STROKE[1]):
        return (f'width {1000 * request.width:g} mm outside the 2F-85 stroke of '
                f'0-{1000 * GRIPPER_STROKE[1]:g} mm')
    if request.speed != 0.0 and not GRIPPER_SPEED[0] <= request.speed <= GRIPPER_SPEED[1]:
        return (f'speed {request.speed:g} m/s outside {GRIPPER_SPEED[0]:g}-'
                f'{GRIPPER_SPEED[1]:g} m/s')
    if request.force != 0.0 and not GRIPPER_FORCE[0] <= request.force <= GRIPPER_FORCE[1]:
        return (f'force {request.force:g} N outside {GRIPPER_FORCE[0]:g}-'
                f'{GRIPPER_FORCE[1]:g} N')
    return None


class CommandSlot:
    """One command at a time: :meth:`claim` is an atomic check-and-set."""

    def __init__(self):
        self._lock = threading.Lock()
        self.busy = False

    def claim(self):
        with self._lock:
            if self.busy:
                return False
            self.busy = True
            return True

    def release(self):
        self.busy = False


def accept_one_move(slot, logger):
    """A MoveLinear goal callback's answer: a running move owns the arm, a second is rejected.

    Not queued (UR semantics would abort the first; a client that wants that cancels it
    first). The execute callback releases ``slot`` when its move ends.
    """
    from rclpy.action import GoalResponse
    if not slot.claim():
        logger.warn('move_linear goal rejected: another move is running')
        return GoalResponse.REJECT
    return GoalResponse.ACCEPT


def serve_gripper(request, response, slot, execute, logger, defaults, not_ready=None,
                  stroke=GRIPPER_STROKE):
    """The ``/ur5/gripper`` service of either backend.

    Refuses (``success`` false, the reason, a log line) a malformed request, one made while
    ``not_ready`` says why the gripper cannot move, or one while another runs; otherwise
    ``execute(width, speed, force, response)`` moves the fingers and fills the response.
    ``defaults``: (speed [m/s], force [N]) of a request that gives 0. ``stroke``: the
    (closed, open) widths [m] that COMMAND_CLOSE and COMMAND_OPEN go to (a real gripper's
    calibrated ones; the datasheet's 0-85 mm by default).
    """
    reason = gripper_request_error(request) or not_ready
    if reason is None and not slot.claim():
        reason = 'gripper busy with another command'
    if reason is not None:
        response.success = False
        response.message = reason
        logger.warn(f'gripper command refused: {reason}')
        return response
    try:
        width = {Gripper.Request.COMMAND_OPEN: stroke[1],
                 Gripper.Request.COMMAND_CLOSE: stroke[0]}.get(
            request.command, request.width)
        execute(width, request.speed or defaults[0], request.force or defaults[1], response)
        return response
    finally:
        slot.release()
