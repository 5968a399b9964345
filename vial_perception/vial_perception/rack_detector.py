"""rack_detector: the paper's rack detection (Hough candidates, CNN filter) as a ROS 2 node.

Serves ``/rack_detector/detect`` (vial_msgs/srv/DetectRack) and publishes every result on
``/rack_detector/detection`` (vial_msgs/msg/RackDetection) and a drawing of it on
``/rack_detector/debug_image``. The algorithm is ``detector.detect``; this module only wires
it to topics and parameters.

Decisions documented here:

- A request is answered from the first camera image stamped AFTER the request arrived (node
  clock: ``/clock`` under ``use_sim_time``), waiting up to ``image_timeout`` of wall time: a
  detection must see the scene as it is once the arm has stopped, not a frame taken on the
  way. No image at all, or none newer in time, is a ``success: false`` with the reason.
- The camera pose is the arm's TCP pose (the ``/ur5/tcp_pose`` sample nearest the image
  stamp, within ``pose_tolerance``) times the inverse tool offset (``tcp_offset_*``, tool0 to
  TCP) times the NOMINAL hand-eye calibration (``camera_mount_*``, tool0 to the optical
  frame). The true camera may sit elsewhere; the detector cannot know and must not.
- With ``camera_calibration_file`` set, the mount is that file's (``vial_calibrate_hand_eye``
  writes it) and ``camera_mount_*`` are not used; a file that cannot be read, or is not a
  hand-eye calibration, stops the node at start with the reason. The file names the camera
  it was made with: a camera_info of another size or intrinsics is refused at every request
  (``success: false``), never projected with a mount measured on another camera.
- Pixels are projected onto the plane ``z = rack_height`` (the nominal ``r_z``).
- Bad input is never a crash: no image, no camera_info, an image whose encoding is not rgb8
  or bgr8 or whose size differs from camera_info's, no pose near the image stamp, a camera
  that does not look down at the rack plane, no rack in view, every slot occupied: each is
  answered (and published) with ``success: false``, the reason in ``message``, and a log line.
- Subscriptions are reliable: the bridge's 0.9 MB frames are mostly lost to a best-effort
  reader on this middleware.
- The image and the TCP poses are read when a request needs them (``vial_common.polled``),
  not taken by a callback per message: between requests no 0.9 MB frame is deserialised and
  no 125 Hz pose costs a callback. The subscriptions stay matched the whole time, so a
  request waits for the camera's next frame only, as with a streaming camera: subscribing
  per request would add the middleware's discovery (wall time) to every detection, and
  simulated time runs on meanwhile (measured: +0.6 s of trial runtime a descent).
"""

import collections
import os
import threading
import time

import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
import torch

from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from sensor_msgs.msg import CameraInfo, Image
from vial_msgs.msg import RackDetection, SlotCandidate
from vial_msgs.srv import DetectRack
from vial_common.node_main import run_node
from vial_common.threaded_clock import take_clock_in_a_thread
from vial_common.polled import PolledSubscription

from vial_perception import camera_trigger
from vial_perception import classifier
from vial_perception import detector
from vial_perception import geometry
from vial_perception import hand_eye
from vial_perception import image_io

WEIGHTS_NAME = os.path.join('weights', 'slot_classifier.pt')

# name: (default, description, range or None). Defaults as in config/rack_detector.yaml,
# matching the reference scenario's camera mount, tool offset and rack.
PARAMETERS = {
    'weights': ('', 'slot classifier weight file; empty for the shipped '
                'share/vial_perception/weights/slot_classifier.pt', None),
    'rack_height': (0.020, 'nominal height r_z of the rack top in base_link [m]', (-1.0, 2.0)),
    'slot_diameter': (0.017, 'nominal slot (hole) diameter [m]', (0.001, 0.2)),
    'slot_pitch': (0.025, 'nominal slot centre distance [m]; bounds without neighbours',
                   (0.001, 0.5)),
    'camera_mount_xyz': ([0.0, -0.09, 0.04], 'hand-eye calibration: tool0 -> '
                         'camera_color_optical_frame translation [m]', None),
    'camera_mount_rpy': ([0.0, 0.0, 0.0], 'hand-eye calibration: tool0 -> optical frame '
                         'roll, pitch, yaw [rad] (R = Rz Ry Rx)', None),
    'camera_calibration_file': ('', 'hand-eye calibration file of vial_calibrate_hand_eye; '
                                'when set, its mount replaces camera_mount_xyz / _rpy', None),
    'tcp_offset_xyz': ([0.0, 0.0, 0.15], 'tool0 -> TCP translation [m] (the frame '
                       '/ur5/tcp_pose reports)', None),
    'tcp_offset_rpy': ([0.0, 0.0, 0.0], 'tool0 -> TCP roll, pitch, yaw [rad]', None),
    'hough_dp': (1.0, 'Hough inverse accumulator resolution [1]', (1.0, 4.0)),
    'hough_param1': (100.0, 'Hough upper Canny threshold [grey levels]', (1.0, 1000.0)),
    'hough_param2': (12.0, 'Hough accumulator votes a centre needs (low = over-sensitive)',
                     (1.0, 1000.0)),
    'hough_blur': (5, 'odd Gaussian blur kernel before Hough [px]; 0 or 1 none', (0, 31)),
    'radius_tolerance': (0.4, 'Hough radius range relative half-width around the expected '
                         'slot radius [1]', (0.0, 0.95)),
    'min_dist_fraction': (0.25, 'Hough min_dist relative to the expected radius [1]',
                          (0.01, 10.0)),
    'in_rack_threshold': (0.5, 'p_in_rack above which a candidate is a slot [1]', (0.0, 0.99)),
    'vacant_threshold': (0.5, 'p_vacant above which a slot is vacant [1]', (0.0, 0.99)),
    'dedupe_fraction': (0.5, 'candidates closer than this times the radius are one slot [1]',
                        (0.01, 5.0)),
    'min_rack_slots': (3, 'in-rack slots needed to call the rack in view', (1, 1000)),
    'refine_centre': (True, "refine the target's centre to sub-pixel precision", None),
    'vacancy_vote': (True, "a slot's vacancy is the p_in_rack-weighted vote of its duplicate "
                     'candidates, not one crop alone', None),
    'image_timeout': (2.0, 'longest wait for an image newer than the request [s wall]',
                      (0.0, 60.0)),
    'companion_timeout': (1.0, 'after the image, longest wait for its camera_info and a TCP '
                          'pose at its stamp [s wall]', (0.0, 60.0)),
    'pose_tolerance': (0.02, 'largest |TCP pose stamp - image stamp| accepted [s]',
                       (0.0, 10.0)),
    'threads': (1, 'torch CPU threads for the CNN', (1, 64)),
    'seed': (0, 'seed of the random tie-break between equal scores', (0, 2 ** 31 - 1)),
    'publish_debug_image': (True, 'publish /rack_detector/debug_image', None),
    'camera_trigger_service': (camera_trigger.DEFAULT_SERVICE, 'a software-triggered '
                               "camera's std_srvs/Trigger, asked for each awaited frame when "
                               "it is served (the simulated cell's); '' = never ask", None),
}

RELIABLE = QoSProfile(depth=2, reliability=QoSReliabilityPolicy.RELIABLE)
# TCP samples the middleware keeps for the polled reader: 8 s at the bridge's 125 Hz, deep
# enough that a request waiting on a loaded host (half a second was seen) still finds the
# sample of its image's stamp.
POSE_HISTORY = 1000
INFO_HISTORY = 10     # camera_info messages kept, to find the one of an image's stamp


def _ns(stamp):
    """Return a builtin_interfaces/Time in integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _pose_msg(T):
    x, y, z, w = geometry.matrix_quaternion(T[:3, :3])
    return Pose(position=Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)))


def _point(p):
    return Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))


class RackDetector(Node):
    """Detects the target rack's free slots in the wrist-camera image on request."""

    def __init__(self):
        """Declare the parameters, load the weights, create the interfaces.

        Raises:
            ValueError: a bad parameter (named in the message).
            OSError: the weight file cannot be read (``classifier.WeightFileError`` included).

        """
        super().__init__('rack_detector')
        take_clock_in_a_thread(self)    # /clock without an executor round a message
        self._declare_parameters()
        get = self.get_parameter
        params = {name: get(name).value for name in PARAMETERS}
        self._config = detector.config_from_parameters(params)
        self._mount = self._transform(params, 'camera_mount')
        self._calibration = None        # the calibration file's camera section, when loaded
        path = params['camera_calibration_file']
        if path:
            path = os.path.expanduser(path)
            try:
                self._mount, data = hand_eye.load_calibration(path)
            except hand_eye.CalibrationFileError as e:
                raise ValueError(f'camera_calibration_file: {e}') from None
            self._calibration = (path, data['camera'])
        self._tool = self._transform(params, 'tcp_offset')
        self._image_timeout = float(params['image_timeout'])
        # The bridge publishes the image before its camera_info, and the three travel on
        # separate topics: the companions of an image may arrive after it.
        self._companion_timeout = float(params['companion_timeout'])
        self._pose_tolerance_ns = int(round(float(params['pose_tolerance']) * 1e9))
        self._publish_debug = bool(params['publish_debug_image'])
        self._rng = np.random.default_rng(int(params['seed']))
        torch.set_num_threads(int(params['threads']))
        path = params['weights'] or self._shipped_weights()
        self._model = classifier.load_weights(path)
        self._weights = path

        self._cond = threading.Condition()
        self._image = None          # newest sensor_msgs/Image
        self._infos = collections.deque(maxlen=INFO_HISTORY)   # newest sensor_msgs/CameraInfo
        self._poses = collections.deque(maxlen=POSE_HISTORY)   # (stamp ns, PoseStamped)

        sensing = MutuallyExclusiveCallbackGroup()
        serving = MutuallyExclusiveCallbackGroup()
        self._image_sub = PolledSubscription(self, Image, '/camera/color/image_raw', depth=1)
        self._trigger = camera_trigger.CameraTrigger(self, params['camera_trigger_service'])
        self.create_subscription(CameraInfo, '/camera/color/camera_info', self._on_info,
                                 RELIABLE, callback_group=sensing)
        # Read when an image needs its pose (vial_common.polled), not a callback per 125 Hz
        # sample: the middleware keeps the newest POSE_HISTORY of them.
        self._pose_sub = PolledSubscription(self, PoseStamped, '/ur5/tcp_pose',
                                            depth=POSE_HISTORY)
        results = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
        self._pub_detection = self.create_publisher(RackDetection, '/rack_detector/detection',
                                                    results)
        self._pub_debug = self.create_publisher(Image, '/rack_detector/debug_image', RELIABLE)
        self.create_service(DetectRack, '/rack_detector/detect', self._on_detect,
                            callback_group=serving)
        meta = getattr(self._model, 'metadata', {}) or {}
        accuracy = meta.get('holdout_accuracy')
        self.get_logger().info(
            f'ready: weights {path}'
            + (f' (held-out accuracy {", ".join(f"{100 * a:.1f} %" for a in accuracy)})'
               if accuracy else '')
            + f', r_z {self._config.rack_height:g} m, slot {self._config.slot_diameter:g} m, '
            + (f'camera mount from {self._calibration[0]}' if self._calibration else
               'nominal camera mount (camera_mount_xyz / _rpy)'))

    # Set-up ------------------------------------------------------------------------------

    def _declare_parameters(self):
        for name, (default, description, bounds) in PARAMETERS.items():
            descriptor = ParameterDescriptor(description=description, read_only=True)
            if bounds is not None and isinstance(default, float):
                descriptor.floating_point_range = [
                    FloatingPointRange(from_value=float(bounds[0]), to_value=float(bounds[1]),
                                       step=0.0)]
            elif bounds is not None and isinstance(default, int) and \
                    not isinstance(default, bool):
                descriptor.integer_range = [
                    IntegerRange(from_value=int(bounds[0]), to_value=int(bounds[1]), step=1)]
            try:
                self.declare_parameter(name, default, descriptor)
            except ParameterException as e:
                detail = e.args[0] if e.args else str(e)
                raise ValueError(f'parameter {name} refused: {detail}') from None

    @staticmethod
    def _transform(params, prefix):
        xyz, rpy = params[prefix + '_xyz'], params[prefix + '_rpy']
        try:
            return geometry.transform(list(xyz), list(rpy))
        except (TypeError, ValueError) as e:
            raise ValueError(f'parameters {prefix}_xyz / {prefix}_rpy: {e}') from None

    @staticmethod
    def _shipped_weights():
        from ament_index_python.packages import get_package_share_directory
        return os.path.join(get_package_share_directory('vial_perception'), WEIGHTS_NAME)

    # Inputs ------------------------------------------------------------------------------

    def _on_info(self, msg):
        with self._cond:
            self._infos.append(msg)
            self._cond.notify_all()

    def _take_image(self):
        """The newest frame received since the last look, into ``_image`` (lock held)."""
        frames = self._image_sub.take()
        if frames:
            self._image = frames[-1]

    def _take_poses(self):
        """Move the TCP samples received since the last call into the history (lock held)."""
        for msg in self._pose_sub.take():
            self._poses.append((_ns(msg.header.stamp), msg))

    def _info_for(self, stamp_ns):
        """Return the camera_info of the image's stamp, else the newest one, else None."""
        for info in reversed(self._infos):
            if _ns(info.header.stamp) == stamp_ns:
                return info
        return self._infos[-1] if self._infos else None

    def _companions_ready(self, stamp_ns):
        """Return True when the image's camera_info and a TCP pose at its stamp are in."""
        info = any(_ns(i.header.stamp) == stamp_ns for i in self._infos)
        self._take_poses()
        return info and bool(self._poses) and \
            self._poses[-1][0] >= stamp_ns - self._pose_tolerance_ns

    def _wait_image(self, after_ns):
        """Return ``(image, info, None)`` of the first image stamped at or after ``after_ns``.

        At, too: a simulated cell that holds time between the workflow's steps renders the
        frame asked for at the held time, which is the request's (ur5_bridge, /sim/hold).
        Or ``(None, None, reason)`` when none came within ``image_timeout``.
        """
        deadline = time.monotonic() + self._image_timeout
        self._trigger.start()
        with self._cond:
            while True:
                self._take_image()
                image = self._image
                if image is not None and _ns(image.header.stamp) >= after_ns:
                    stamp = _ns(image.header.stamp)
                    grace = time.monotonic() + self._companion_timeout
                    while not self._companions_ready(stamp) and time.monotonic() < grace:
                        self._cond.wait(0.002)      # the poses wake nothing: look again
                    return image, self._info_for(stamp), None
                self._trigger.request()     # a triggered camera renders the frame asked for
                left = deadline - time.monotonic()
                if left <= 0.0:
                    break
                self._cond.wait(min(left, 0.002))   # a polled frame wakes nothing
        if image is None:
            return None, None, (f'no image received on /camera/color/image_raw within '
                                f'{self._image_timeout:g} s')
        return None, None, (
            f'no image stamped at or after the request (t = {after_ns * 1e-9:.3f} s) within '
            f'{self._image_timeout:g} s; the newest is stamped '
            f'{_ns(image.header.stamp) * 1e-9:.3f} s (is use_sim_time set as for the camera?)')

    def _pose_at(self, stamp_ns):
        """Return the TCP pose sample nearest ``stamp_ns`` within tolerance, or a reason."""
        with self._cond:
            self._take_poses()
            samples = list(self._poses)
        if not samples:
            return None, 'no /ur5/tcp_pose received: the camera pose is unknown'
        stamps = np.array([s for s, _ in samples], dtype=np.int64)
        i = int(np.argmin(np.abs(stamps - stamp_ns)))
        gap = abs(int(stamps[i]) - stamp_ns)
        if gap > self._pose_tolerance_ns:
            return None, (f'no /ur5/tcp_pose within {self._pose_tolerance_ns * 1e-9:g} s of '
                          f'the image stamp (nearest {gap * 1e-9:.3f} s away; newest '
                          f'{(int(stamps[-1]) - stamp_ns) * 1e-9:+.3f} s from it)')
        pose = samples[i][1].pose
        try:
            T = geometry.pose_matrix((pose.position.x, pose.position.y, pose.position.z),
                                     (pose.orientation.x, pose.orientation.y,
                                      pose.orientation.z, pose.orientation.w))
        except ValueError as e:
            return None, f'bad /ur5/tcp_pose sample: {e}'
        return T, None

    @staticmethod
    def _intrinsics(info):
        """Return (K, (width, height)) of a CameraInfo, or raise ValueError."""
        K = np.array(info.k, dtype=np.float64).reshape(3, 3)
        if not (np.all(np.isfinite(K)) and K[0, 0] > 0.0 and K[1, 1] > 0.0
                and np.allclose(K[2], (0.0, 0.0, 1.0)) and K[1, 0] == 0.0):
            raise ValueError(f'camera_info K is not a camera matrix: {list(info.k)}')
        if info.width < 2 or info.height < 2:
            raise ValueError(f'camera_info size {info.width} x {info.height} is invalid')
        return K, (int(info.width), int(info.height))

    def _check_calibrated_camera(self, info):
        """Raise ValueError when the loaded calibration was made with another camera."""
        if self._calibration is None:
            return
        path, camera = self._calibration
        try:
            hand_eye.check_camera(camera, hand_eye.Intrinsics.from_values(
                info.width, info.height, info.k, info.d), path)
        except hand_eye.CalibrationFileError as e:
            raise ValueError(f'camera_calibration_file does not fit this camera: {e}') from None

    # The service -------------------------------------------------------------------------

    def _on_detect(self, request, response):
        after = self.get_clock().now().nanoseconds
        image_msg, info, reason = self._wait_image(after)
        detection = None
        header = None
        rgb = None
        if reason is None:
            header = image_msg.header
            if info is None:
                reason = 'no camera_info received on /camera/color/camera_info'
        if reason is None:
            try:
                K, size = self._intrinsics(info)
                self._check_calibrated_camera(info)
                rgb = image_io.decode(image_msg.encoding, image_msg.width, image_msg.height,
                                      image_msg.step, image_msg.data, expected_size=size)
            except ValueError as e:
                reason = str(e)
        if reason is None:
            T_tcp, reason = self._pose_at(_ns(header.stamp))
        if reason is None:
            T_camera = geometry.camera_from_tcp(T_tcp, self._tool, self._mount)
            try:
                detection = detector.detect(rgb, K, T_camera, self._model, self._config,
                                            self._rng, refine=bool(request.refine))
            except ValueError as e:   # a malformed pose or K that slipped through
                reason = f'detection failed: {e}'
        msg = self._detection_msg(detection, header, bool(request.refine), reason)
        self._pub_detection.publish(msg)
        if detection is not None and self._publish_debug:
            self._publish_debug_image(rgb, detection, header)
        response.success = msg.success
        response.message = msg.message
        response.detection = msg
        if msg.success:
            t = msg.target
            self.get_logger().info(
                f'detect (refine={request.refine}): {msg.message}; target ({t.x:.4f}, '
                f'{t.y:.4f}, {t.z:.4f}) m, bounds {msg.bound_width * 1e3:.1f} x '
                f'{msg.bound_height * 1e3:.1f} mm, '
                f'{1e3 * detection.timing.get("total", 0.0):.0f} ms')
        else:
            self.get_logger().warn(f'detect (refine={request.refine}) failed: {msg.message}')
        return response

    def _detection_msg(self, detection, header, refined, reason):
        msg = RackDetection()
        if header is not None:
            msg.header.stamp = header.stamp
        msg.header.frame_id = 'base_link'
        msg.refined = refined
        msg.target_index = -1
        msg.rack_height = float(self._config.rack_height)
        if detection is None:
            msg.success = False
            msg.message = reason
            return msg
        msg.success = bool(detection.success)
        msg.message = detection.message
        for i in range(len(detection.circles)):
            u, v, r = detection.circles[i]
            msg.candidates.append(SlotCandidate(
                u=float(u), v=float(v), radius=float(r),
                p_in_rack=float(detection.p_in_rack[i]), p_vacant=float(detection.p_vacant[i]),
                score=float(detection.score[i]), position=_point(detection.points[i])))
        if detection.success:
            msg.target_index = int(detection.target_index)
            msg.target = _point(detection.target_point)
            msg.neighbour_indices = [int(i) for i in detection.neighbour_indices]
            msg.bound_width = float(detection.bound_width)
            msg.bound_height = float(detection.bound_height)
            msg.slot_spacing = float(detection.slot_spacing)
        msg.camera_pose = _pose_msg(detection.camera_pose)
        return msg

    def _publish_debug_image(self, rgb, detection, header):
        drawn = image_io.draw_detection(rgb, detection, self._config)
        out = Image()
        out.header = header
        out.height, out.width = int(drawn.shape[0]), int(drawn.shape[1])
        out.encoding = 'rgb8'
        out.step = out.width * 3
        out.data = drawn.tobytes()
        self._pub_debug.publish(out)


def main(args=None):
    """Run the node until Ctrl-C."""
    run_node(RackDetector, 'rack_detector', (ValueError, OSError), num_threads=4, args=args)


if __name__ == '__main__':
    main()
