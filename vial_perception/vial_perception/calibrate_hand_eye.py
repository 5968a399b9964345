"""vial_calibrate_hand_eye: the wrist camera's hand-eye calibration, run by the arm.

    vial_calibrate_hand_eye                          # against the graph up (vial_system)
    vial_calibrate_hand_eye --file ~/cell/hand_eye.yaml --distance 0.35
    vial_calibrate_hand_eye --board my_board.yaml --no-truth     # a real cell

A lab runs it once the camera is mounted, with a ChArUco board (``--board``, default the
simulated cell's: vial_perception/config/charuco_board.yaml) lying flat on the bench in the
camera's view from where the arm stands:

1. a frame from the start pose: the board must be in view (else the tool refuses and moves
   nothing); its pose there, with the nominal mount (``camera_mount_*`` of ``--params``),
   centres the plan;
2. the arm visits the views of ``hand_eye.plan_views`` (tilted 0, 20 and 30 degrees about
   several axes and rolled about the optical axis, at ``--distance`` from the board's centre);
   at each, once the arm has rested ``--settle`` seconds (the stamps of /ur5/tcp_pose, so the
   simulated clock or the robot's), the first image stamped after that and the TCP pose at
   its stamp are taken; a view the arm cannot reach, or where the board is not seen well, is
   skipped with the reason;
3. the arm goes back to the start pose;
4. ``hand_eye.solve``: the five closed forms of ``cv2.calibrateHandEye`` are compared and the
   best one (least scatter of the board's pose across views) starts a joint refinement of
   mount and board on the reprojection error of every corner; the residuals are printed;
5. a result that ``hand_eye.refusals`` rejects (too few views, poses too alike, residuals over
   the limits) is not written: the old file stays, the exit status is 1;
6. otherwise the mount is written to ``--file`` (rack_detector's ``camera_calibration_file``);
7. in simulation, where ``/sim/truth`` is published, the result is compared with the cell's
   true mount: over ``--max-translation-error`` (0.3 mm) or ``--max-rotation-error``
   (0.05 deg) exits 1 (the file is written all the same: the residuals passed).

Exit status: 0 a calibration written (and verified where a truth exists), 1 refused or
failed, 2 bad arguments or files. The routine (:class:`Routine`) is plain Python against two
small interfaces, ``arm`` (``tcp()``, ``move(T_base_tcp)``) and ``camera``
(``frame_after_rest(settle)`` -> (grey image, Intrinsics, T_base_tcp at its stamp)); the tool
wires them to ROS.
"""

import argparse
import dataclasses
import math
import os
import sys
import threading
import time

import cv2
import numpy as np
import yaml

from vial_perception import geometry
from vial_perception import hand_eye

DEFAULT_FILE = '~/.ros/vial_perception/hand_eye_calibration.yaml'
TRUTH_TRANSLATION = 0.0003      # [m] the bar against the simulated cell's truth
TRUTH_ROTATION_DEG = 0.05       # [deg]


class MoveFailed(RuntimeError):
    """A move the arm refused or could not finish (unreachable, stopped); the view is skipped."""


@dataclasses.dataclass
class Observation:
    """One used view: the tool pose and the board seen there."""

    tool_pose: np.ndarray
    view: hand_eye.BoardView


class Routine:
    """The calibration routine on an arm and a camera (see the module doc)."""

    def __init__(self, arm, camera, spec, tcp_offset, nominal_mount, log=print,
                 min_corners=hand_eye.MIN_CORNERS, settle=0.5):
        """``tcp_offset``: tool0 -> TCP (4x4); ``nominal_mount``: tool0 -> optical (4x4)."""
        self.arm, self.camera, self.spec, self.log = arm, camera, spec, log
        self.tcp_offset = np.asarray(tcp_offset, dtype=float)
        self.nominal_mount = np.asarray(nominal_mount, dtype=float)
        self.min_corners, self.settle = int(min_corners), float(settle)
        self._board = spec.board()

    def _look(self):
        gray, intrinsics, T_tcp = self.camera.frame_after_rest(self.settle)
        view = hand_eye.detect_board(self.spec, gray, intrinsics, self.min_corners,
                                     board=self._board)
        return view, intrinsics, T_tcp @ geometry.invert(self.tcp_offset)

    def run(self, distance=hand_eye.DEFAULT_DISTANCE, views=hand_eye.DEFAULT_VIEWS):
        """Take the views and solve; return (Solution, [Observation], Intrinsics).

        Raises:
            hand_eye.BoardNotSeen: the board is not (well) in view from the start pose.
            hand_eye.CalibrationError: too few views to solve at all.

        """
        start_tcp = self.arm.tcp()
        try:
            first, intrinsics, A0 = self._look()
        except hand_eye.BoardNotSeen as e:
            raise hand_eye.BoardNotSeen(
                f'from the start pose: {e}. Move the arm so that the camera sees the whole '
                'board, then run again (nothing was moved)') from None
        B0 = A0 @ self.nominal_mount @ first.T_cam_board
        self.log(f'start: board seen ({len(first.ids)} corners, {first.rms:.3f} px), '
                 f'{first.T_cam_board[2, 3]:.3f} m from the camera')
        plan = hand_eye.plan_views(B0, self.spec, A0 @ self.nominal_mount, distance, views)
        observations = []
        try:
            for i, (T_cam, (tilt, azimuth, roll)) in enumerate(zip(plan, views)):
                what = f'view {i + 1}/{len(plan)} (tilt {tilt:g}, azimuth {azimuth:g}, ' \
                       f'roll {roll:g} deg)'
                target = T_cam @ geometry.invert(self.nominal_mount) @ self.tcp_offset
                try:
                    self.arm.move(target)
                    view, intrinsics_i, A = self._look()
                except (MoveFailed, hand_eye.BoardNotSeen) as e:
                    self.log(f'{what}: skipped: {e}')
                    continue
                if not intrinsics_i.same_camera(intrinsics):
                    raise hand_eye.CalibrationError(
                        'the camera_info changed during the calibration: calibrate again')
                observations.append(Observation(A, view))
                self.log(f'{what}: {len(view.ids)} corners, {view.rms:.3f} px')
        finally:
            try:
                self.arm.move(start_tcp)
            except MoveFailed as e:
                self.log(f'could not go back to the start pose: {e}')
        solution = hand_eye.solve([o.tool_pose for o in observations],
                                  [o.view for o in observations], intrinsics)
        return solution, observations, intrinsics


def format_solution(solution):
    """Return the lines the tool prints about a solution."""
    r = solution.residuals
    X = solution.X
    rpy = geometry.rpy_from_matrix(X[:3, :3])
    lines = ['closed forms (board scatter over the views before refinement):']
    for name, m in solution.methods.items():
        lines.append(f'  {name:10s} ' + (f'{m.scatter_mm:.3f} mm, {m.scatter_deg:.4f} deg'
                                         if m.X is not None else f'failed: {m.error}'))
    lines.append(f'refined from {solution.initial_method}: mount xyz '
                 f'[{", ".join(f"{v:.5f}" for v in X[:3, 3])}] m, rpy '
                 f'[{", ".join(f"{v:.5f}" for v in rpy)}] rad')
    lines.append(f'residuals: reprojection {r.reprojection_px:.3f} px RMS (worst view '
                 f'{r.worst_view_px:.3f} px) over {r.corners} corners in {r.views} views; '
                 f'board scatter {r.scatter_mm:.3f} mm, {r.scatter_deg:.4f} deg; views turn '
                 f'by up to {solution.rotation_deg:.1f} deg, axis spread '
                 f'{solution.axis_spread:.2f}')
    return lines


def format_truth_errors(solution, X_true):
    """Lines giving each closed form's mount error against a known true mount."""
    lines = ['closed forms against the simulated truth (before refinement):']
    for name, m in solution.methods.items():
        if m.X is not None:
            dt, dr = hand_eye.mount_error(m.X, X_true)
            lines.append(f'  {name:10s} {1000 * dt:.3f} mm, {math.degrees(dr):.4f} deg')
    return lines


# --- ROS ------------------------------------------------------------------------------------

def _matrix(pose, what='/ur5/tcp_pose'):
    """4x4 of a geometry_msgs/Pose; CalibrationError naming ``what`` for a bad quaternion."""
    p, q = pose.position, pose.orientation
    try:
        return geometry.pose_matrix((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))
    except ValueError as e:
        raise hand_eye.CalibrationError(f'bad pose on {what}: {e}') from None


def _ns(stamp):
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class RosCell:
    """The arm (/ur5/move_linear, /ur5/tcp_pose) and camera topics of a running graph."""

    def __init__(self, node, speed, acceleration, timeout=10.0, move_timeout=60.0):
        """Create the action client and the subscriptions on ``node``."""
        from collections import deque
        from geometry_msgs.msg import PoseStamped
        from rclpy.callback_groups import ReentrantCallbackGroup
        from rclpy.qos import QoSProfile, QoSReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image
        from vial_common.action_client import SafeActionClient
        from vial_msgs.action import MoveLinear
        from vial_msgs.msg import SceneTruth
        self._node, self._timeout, self._move_timeout = node, timeout, move_timeout
        self._speed, self._acceleration = speed, acceleration
        self._goal_type = MoveLinear.Goal
        self._ok = MoveLinear.Result.ERROR_NONE
        group = ReentrantCallbackGroup()
        reliable = QoSProfile(depth=2, reliability=QoSReliabilityPolicy.RELIABLE)
        self._cond = threading.Condition()
        self._poses = deque(maxlen=500)
        self._image = self._info = self._truth = None
        self._move = SafeActionClient(node, MoveLinear, '/ur5/move_linear', callback_group=group)
        node.create_subscription(PoseStamped, '/ur5/tcp_pose', self._on_pose,
                                 QoSProfile(depth=50, reliability=QoSReliabilityPolicy.RELIABLE),
                                 callback_group=group)
        node.create_subscription(Image, '/camera/color/image_raw', self._keep('_image'),
                                 reliable, callback_group=group)
        # A software-triggered camera (the simulated one under vial_system) renders only the
        # frames asked for; a streaming one serves no trigger and nothing is asked.
        from vial_perception.camera_trigger import CameraTrigger
        self._trigger = CameraTrigger(node)
        node.create_subscription(CameraInfo, '/camera/color/camera_info', self._keep('_info'),
                                 reliable, callback_group=group)
        node.create_subscription(SceneTruth, '/sim/truth', self._keep('_truth'), reliable,
                                 callback_group=group)

    def _on_pose(self, msg):
        with self._cond:
            self._poses.append((_ns(msg.header.stamp), msg.pose))
            self._cond.notify_all()

    def _keep(self, name):
        def store(msg):
            with self._cond:
                setattr(self, name, msg)
                self._cond.notify_all()
        return store

    def _wait(self, ready, what, timeout=None):
        timeout = self._timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                value = ready()
                if value is not None:
                    return value
                left = deadline - time.monotonic()
                if left <= 0:
                    raise hand_eye.CalibrationError(f'{what} within {timeout:g} s')
                self._cond.wait(min(left, 0.05))

    def tcp(self):
        """The newest TCP pose (4x4, base_link)."""
        return _matrix(self._wait(lambda: self._poses[-1][1] if self._poses else None,
                                  'no /ur5/tcp_pose (is the UR5 bridge running?)'))

    def move(self, T_base_tcp):
        """Move linearly to a TCP pose; MoveFailed when refused or not reached."""
        if not self._move.wait_for_server(timeout_sec=self._timeout):
            raise hand_eye.CalibrationError('/ur5/move_linear is not served (is the UR5 bridge '
                                            'running?)')
        goal = self._goal_type(target=self._pose(T_base_tcp), speed=float(self._speed),
                               acceleration=float(self._acceleration), guarded=False)
        sent = self._move.send_goal_async(goal)
        handle = self._until(sent, self._timeout, 'no answer to the move goal')
        if handle is None or not handle.accepted:
            raise MoveFailed('the bridge rejected the move goal (another move running?)')
        result = self._until(handle.get_result_async(), self._move_timeout,
                             'the move did not end').result
        if result.error_code != self._ok or not result.success:
            raise MoveFailed(f'move failed ({result.error_code}): {result.message}')

    @staticmethod
    def _pose(T):
        from geometry_msgs.msg import Point, Pose, Quaternion
        x, y, z, w = geometry.matrix_quaternion(T[:3, :3])
        return Pose(position=Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                    orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)))

    @staticmethod
    def _until(future, timeout, what):
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                raise hand_eye.CalibrationError(f'{what} within {timeout:g} s')
            time.sleep(0.01)
        return future.result()

    def frame_after_rest(self, settle):
        """After ``settle`` s at rest (TCP stamps), the next frame and the TCP at its stamp."""
        arrived = self._wait(lambda: self._poses[-1][0] if self._poses else None,
                             'no /ur5/tcp_pose')
        rested = arrived + int(settle * 1e9)
        self._wait(lambda: True if self._poses[-1][0] >= rested else None,
                   f'/ur5/tcp_pose did not advance {settle:g} s (is the cell running?)',
                   timeout=self._timeout + settle * 10)

        def rested_frame():
            if self._image is not None and _ns(self._image.header.stamp) >= rested:
                return self._image
            self._trigger.request()
            return None
        self._trigger.start()
        image = self._wait(
            rested_frame,
            'no camera image after the arm came to rest (is /camera/color/image_raw '
            'published?)')
        stamp = _ns(image.header.stamp)
        info = self._wait(lambda: self._info, 'no /camera/color/camera_info: the intrinsics '
                          'are missing')
        try:
            intrinsics = hand_eye.Intrinsics.from_values(info.width, info.height, info.k, info.d)
        except ValueError as e:
            raise hand_eye.CalibrationError(f'/camera/color/camera_info: {e}') from None
        # The poses' callbacks may lag the image's: wait for the samples around its stamp.
        self._wait(lambda: True if self._poses[-1][0] >= stamp else None,
                   'no /ur5/tcp_pose stamped after the image')
        with self._cond:
            poses = list(self._poses)
        nearest = min(poses, key=lambda p: abs(p[0] - stamp))
        if abs(nearest[0] - stamp) > 20_000_000:
            raise hand_eye.CalibrationError(f'no /ur5/tcp_pose within 20 ms of the image stamp '
                                            f'({abs(nearest[0] - stamp) * 1e-9:.3f} s)')
        gray = _grey(image)
        return gray, intrinsics, _matrix(nearest[1])

    def truth(self, wait):
        """The newest /sim/truth, waiting up to ``wait`` s; None where nothing publishes it."""
        deadline = time.monotonic() + wait
        with self._cond:
            while self._truth is None and time.monotonic() < deadline:
                self._cond.wait(0.05)
            return self._truth


def _grey(image):
    """The grey image of a sensor_msgs/Image; CalibrationError for one that cannot be read."""
    from vial_perception import image_io
    try:
        rgb = image_io.decode(image.encoding, image.width, image.height, image.step,
                              image.data)
    except ValueError as e:
        raise hand_eye.CalibrationError(f'/camera/color/image_raw: {e}') from None
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def _share(*parts):
    from ament_index_python.packages import get_package_share_directory
    return os.path.join(get_package_share_directory('vial_perception'), *parts)


def load_detector_params(path):
    """Return (tcp_offset, nominal mount) 4x4 from a rack_detector parameter file."""
    try:
        with open(path, encoding='utf-8') as stream:
            data = yaml.safe_load(stream)
        params = data['rack_detector']['ros__parameters']
        tcp = geometry.transform(params['tcp_offset_xyz'], params['tcp_offset_rpy'])
        mount = geometry.transform(params['camera_mount_xyz'], params['camera_mount_rpy'])
    except OSError as e:
        raise hand_eye.CalibrationFileError(f'--params {path}: {e.strerror}') from None
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as e:
        raise hand_eye.CalibrationFileError(
            f'--params {path}: needs rack_detector.ros__parameters with tcp_offset_xyz/_rpy '
            f'and camera_mount_xyz/_rpy ({type(e).__name__}: {e})') from None
    return tcp, mount


def _parser():
    parser = argparse.ArgumentParser(
        prog='vial_calibrate_hand_eye', description=__doc__.split('\n\n')[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split('\n\n', 1)[1])
    parser.add_argument('--file', default=DEFAULT_FILE,
                        help="where to write the calibration (rack_detector's "
                             'camera_calibration_file; default %(default)s)')
    parser.add_argument('--board', default=None,
                        help='the board file (default share/vial_perception/config/'
                             'charuco_board.yaml, the simulated cell\'s board)')
    parser.add_argument('--params', default=None,
                        help="rack_detector's parameter file: tcp_offset_* and the nominal "
                             'camera_mount_* (default the installed config/rack_detector.yaml)')
    parser.add_argument('--distance', type=float, default=hand_eye.DEFAULT_DISTANCE,
                        help='camera to board centre in the views [m] (default %(default)g)')
    parser.add_argument('--speed', type=float, default=0.1, help='tool speed [m/s]')
    parser.add_argument('--acceleration', type=float, default=0.5, help='[m/s^2]')
    parser.add_argument('--settle', type=float, default=0.5,
                        help='rest before a frame is taken [s] (default %(default)g)')
    parser.add_argument('--min-corners', type=int, default=hand_eye.MIN_CORNERS)
    parser.add_argument('--min-views', type=int, default=hand_eye.MIN_VIEWS)
    parser.add_argument('--max-reprojection', type=float, default=hand_eye.MAX_REPROJECTION_PX,
                        help='[px] RMS (default %(default)g)')
    parser.add_argument('--max-scatter-mm', type=float, default=hand_eye.MAX_SCATTER_MM)
    parser.add_argument('--max-scatter-deg', type=float, default=hand_eye.MAX_SCATTER_DEG)
    parser.add_argument('--no-truth', action='store_true',
                        help='do not look for /sim/truth (a real cell has none)')
    parser.add_argument('--max-translation-error', type=float, default=TRUTH_TRANSLATION,
                        help='[m] against the simulated truth (default %(default)g)')
    parser.add_argument('--max-rotation-error', type=float, default=TRUTH_ROTATION_DEG,
                        help='[deg] against the simulated truth (default %(default)g)')
    return parser


def _check_args(args):
    positive = {'--distance': args.distance, '--speed': args.speed,
                '--acceleration': args.acceleration, '--max-reprojection': args.max_reprojection,
                '--max-scatter-mm': args.max_scatter_mm, '--max-scatter-deg': args.max_scatter_deg,
                '--max-translation-error': args.max_translation_error,
                '--max-rotation-error': args.max_rotation_error}
    for name, value in positive.items():
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f'{name} must be a positive number, got {value:g}')
    if not (math.isfinite(args.settle) and args.settle >= 0):
        raise ValueError(f'--settle must be 0 or more, got {args.settle:g}')
    if not 0.15 <= args.distance <= 1.0:
        raise ValueError(f'--distance {args.distance:g} m is outside 0.15-1.0 m')
    if args.min_corners < 6 or args.min_views < 3:
        raise ValueError('--min-corners must be 6 or more and --min-views 3 or more')


def main(argv=None):
    """Run the calibration against the graph up; see the module doc for the exit status."""
    args = _parser().parse_args(argv)
    try:
        _check_args(args)
        spec = hand_eye.load_board(args.board or _share('config', 'charuco_board.yaml'))
        tcp_offset, nominal = load_detector_params(args.params or _share('config',
                                                                         'rack_detector.yaml'))
    except (ValueError, hand_eye.CalibrationFileError) as e:
        print(f'vial_calibrate_hand_eye: {e}', file=sys.stderr)
        return 2
    limits = hand_eye.Limits(min_views=args.min_views, max_reprojection_px=args.max_reprojection,
                             max_scatter_mm=args.max_scatter_mm,
                             max_scatter_deg=args.max_scatter_deg)
    import rclpy
    from vial_common.executors import QueueAwareExecutor
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('vial_calibrate_hand_eye', context=context)
    # The stock MultiThreadedExecutor can leave a callback queued for seconds (executors.py).
    executor = QueueAwareExecutor(num_threads=3, context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()

    def log(line):
        print(line, flush=True)
        node.get_logger().info(line)
    try:
        cell = RosCell(node, args.speed, args.acceleration)
        routine = Routine(cell, cell, spec, tcp_offset, nominal, log=log,
                          min_corners=args.min_corners, settle=args.settle)
        solution, _, intrinsics = routine.run(args.distance)
        for line in format_solution(solution):
            log(line)
        reasons = hand_eye.refusals(solution, limits)
        if reasons:
            print('vial_calibrate_hand_eye: not written (' + '; '.join(reasons) + f'); '
                  f'{args.file} left as it was', file=sys.stderr)
            return 1
        path = hand_eye.write_calibration(args.file, solution.X, intrinsics, solution)
        log(f'written to {path}')
        truth = None if args.no_truth else cell.truth(wait=2.0)
        if truth is None:
            log('no /sim/truth: the residuals above are the check')
            return 0
        X_true = _matrix(truth.camera_mount, '/sim/truth camera_mount')
        for line in format_truth_errors(solution, X_true):
            log(line)
        dt, dr = hand_eye.mount_error(solution.X, X_true)
        dn, drn = hand_eye.mount_error(nominal, X_true)
        ok = dt <= args.max_translation_error and math.degrees(dr) <= args.max_rotation_error
        log(f'against the simulated truth: {1000 * dt:.3f} mm, {math.degrees(dr):.4f} deg '
            f'(bar {1000 * args.max_translation_error:g} mm, {args.max_rotation_error:g} deg); '
            f'the nominal mount was {1000 * dn:.3f} mm, {math.degrees(drn):.4f} deg off: '
            + ('verified' if ok else 'NOT verified'))
        return 0 if ok else 1
    except hand_eye.CalibrationError as e:
        print(f'vial_calibrate_hand_eye: {e}', file=sys.stderr)
        node.get_logger().error(str(e))
        return 1
    finally:
        executor.shutdown(timeout_sec=5)
        spinner.join(timeout=5)
        node.destroy_node()
        context.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
