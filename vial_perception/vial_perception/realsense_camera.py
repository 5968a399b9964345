"""realsense_camera: the real wrist camera (D415 colour) published as the simulated cell's.

The real cell's counterpart of ur5_driver_sim's camera topics: ``rack_detector`` cannot tell
the two apart.

Topics
    publishes ``/camera/color/image_raw`` (sensor_msgs/Image, rgb8, ``width`` x ``height``)
    and then ``/camera/color/camera_info`` (sensor_msgs/CameraInfo, the device's own
    intrinsics, with the image's header), frame_id ``camera_color_optical_frame``, both
    reliable with depth 2 (the bridge's camera QoS), ``publish_rate`` times a second.

The stream runs at ``fps`` (30) and only every ``fps / publish_rate``-th frame is published
(5 Hz by default, the simulated cell's ``camera_rate``): the detector's timing and the 0.9 MB
frames' load on DDS are then those measured in simulation. The sensor has no mode that slow
(``rs-enumerate-devices`` lists its rates), and ``wait_for_frames`` hands over the newest
frame, so what is published is as fresh as at the full rate. ``publish_rate`` 0 (or >= fps)
publishes every frame.

Stamps are on the system clock: the device's own stamp when librealsense puts it in the
system clock's domain (``global_time``: the camera clock mapped to the host's, while the
sensor's ``global_time_enabled`` option is on; or ``system_time``) and it lies
within 1 s of the arrival, else the arrival time (the rack detector pairs an image with the
TCP pose at its stamp, so the capture time matters).

The camera is read through ``pyrealsense2`` (Intel RealSense SDK 2.59.1), an OPTIONAL
dependency: imported when the node starts; a missing library is a fatal ``cannot start: ...``
with the pip line, exit status 2. What is taken from the library is documented in
``vial_perception.realsense_frames``.

Faults (none stops the node; a camera reconnect cannot move the arm, so retrying is safe)
    - The serial is not connected (or, with ``serial`` empty, not exactly one RealSense is),
      or the pipeline does not start: an error naming the serial and the devices connected,
      and a new attempt every ``reconnect_period`` s (the error repeated when it changes,
      else every 30 s).
    - No frame within ``frame_timeout`` (an unplugged camera: ``wait_for_frames`` raises),
      or any other library error while streaming: an error, nothing is published (the
      detector's requests fail on "no image" instead of using a stale one), the pipeline is
      stopped and started again as above.
    - A frame of another size or type than configured: dropped and logged (at most one line
      per 5 s, with the count), never published.
"""

import threading

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
from rclpy.time import Time

from sensor_msgs.msg import CameraInfo, Image
from vial_common.node_main import run_node
from vial_common.parameters import declare_read_only
from vial_common.reconnect import ErrorRepeat, read_with_reconnect

from vial_perception import realsense_frames as frames

# [s wall] an unchanged connection error is logged again after this long.
ERROR_REPEAT = 30.0
# [s wall] at most one line per this long about dropped frames.
DROP_LOG_PERIOD = 5.0

# name: (default, description with unit, (low, high) closed range or None). The defaults are
# those of config/realsense_camera.yaml (a test checks that both agree).
PARAMETERS = {
    'serial': ('', "the camera's serial number; '' = the only RealSense connected (quote "
               "digits: -p serial:=\"'831612073525'\")", None),
    'width': (640, 'colour image width [px] (the simulated camera: 640)', (2, 4096)),
    'height': (480, 'colour image height [px] (the simulated camera: 480)', (2, 4096)),
    'fps': (30, 'colour stream frame rate [Hz] (rs-enumerate-devices lists the rates of '
            'each size)', (1, 300)),
    'publish_rate': (5.0, 'images published per second [Hz] (the simulated camera_rate); '
                     '0 = every frame', (0.0, 300.0)),
    'frame_timeout': (2.0, 'no frame for this long is a lost camera [s]', (0.01, 60.0)),
    'reconnect_period': (2.0, 'a missing or lost camera is opened again this often [s]',
                         (0.1, 3600.0)),
}


class StartupError(RuntimeError):
    """A parameter or a missing library the node cannot start with."""


def import_library():
    """Import ``pyrealsense2``, or raise StartupError saying how to install it."""
    try:
        import pyrealsense2
    except ImportError as e:
        if getattr(e, 'name', None) == 'pyrealsense2':
            raise StartupError(f'pyrealsense2 is not installed: {frames.INSTALL_HINT}') \
                from None
        # Seen on a bare Debian: "libusb-1.0.so.0: cannot open shared object file".
        raise StartupError(f'pyrealsense2 cannot be imported: {e} (a missing libusb: apt '
                           'install libusb-1.0-0)') from None
    return pyrealsense2


def _enum_name(value):
    """The name of a pyrealsense2 enum value ('inverse_brown_conrady')."""
    return getattr(value, 'name', None) or str(value).rsplit('.', 1)[-1]


class RealsenseCamera(Node):
    """Streams the colour camera of one RealSense to ``/camera/color/*``."""

    def __init__(self):
        super().__init__('realsense_camera')
        try:
            # All-digit serials arrive as integers from the command line: accepted, see
            # realsense_frames.normalise_serial.
            p = declare_read_only(self, PARAMETERS, dynamic_typing=('serial',))
            p['serial'] = frames.normalise_serial(p['serial'])
            frames.check_settings(p['width'], p['height'], p['fps'], p['publish_rate'],
                                  p['frame_timeout'], p['reconnect_period'])
        except ValueError as e:
            raise StartupError(str(e)) from None
        self._p = p
        self._rs = import_library()
        # As ur5_bridge publishes the camera: reliable, depth 2 (best-effort readers match).
        qos = QoSProfile(depth=2, reliability=QoSReliabilityPolicy.RELIABLE)
        self._pub_image = self.create_publisher(Image, frames.IMAGE_TOPIC, qos)
        self._pub_info = self.create_publisher(CameraInfo, frames.INFO_TOPIC, qos)
        # The system clock whatever use_sim_time says: a real camera lives in real time.
        self._clock = Clock(clock_type=ClockType.SYSTEM_TIME)
        self._decimator = frames.Decimator(p['publish_rate'], p['fps'])
        self._timeout_ms = max(1, int(round(p['frame_timeout'] * 1000)))
        self._stop = threading.Event()
        self._errors = ErrorRepeat(ERROR_REPEAT)
        self._dropped = 0
        self._stamp_source = None
        rate = f"{p['publish_rate']:g} Hz" if 0.0 < p['publish_rate'] < p['fps'] else \
            'every frame'
        self.get_logger().info(
            f"publishing {frames.IMAGE_TOPIC} and {frames.INFO_TOPIC} ({p['width']} x "
            f"{p['height']} rgb8, stream {p['fps']} Hz, published {rate}) from RealSense "
            f"{p['serial'] or '(the only one connected)'}")
        self._thread = threading.Thread(target=self._run, name='realsense_capture',
                                        daemon=True)
        self._thread.start()

    def close(self):
        """Stop the capture thread and the pipeline (at shutdown)."""
        self._stop.set()
        self._thread.join(timeout=self._p['frame_timeout'] + 5.0)

    # The capture thread ------------------------------------------------------------------

    def _run(self):
        for (_, serial, info), frame in read_with_reconnect(
                self._stop, self._p['reconnect_period'], self._connect, self._read,
                lambda stream: self._release(*stream[:2]), self._lost):
            if frame is None:
                continue                    # not due (publish_rate)
            pixels, stamp, source = frame
            try:
                rgb = frames.check_color_frame(pixels, self._p['width'], self._p['height'])
            except frames.FrameError as e:
                self._drop(serial, e)
                continue
            if source != self._stamp_source:
                self._stamp_source = source
                self.get_logger().info(
                    f'RealSense {serial}: frames stamped with the '
                    + ('device timestamp (system clock domain)' if source == 'device'
                       else 'arrival time (the device stamp is not on the system clock)'))
            if not self._stop.is_set():
                self._publish(rgb, stamp, info)

    def _read(self, stream):
        """(pixels, stamp [s], stamp source) of the next frame, None when it is not due;
        raises (pyrealsense2: RuntimeError) when the camera is lost."""
        frameset = stream[0].wait_for_frames(self._timeout_ms)
        arrival = self._clock.now().nanoseconds * 1e-9
        color = frameset.get_color_frame()
        if not color:
            raise RuntimeError('the frame set holds no colour frame')
        stamp, source = frames.frame_stamp(
            color.get_timestamp(), _enum_name(color.get_frame_timestamp_domain()), arrival)
        if not self._decimator.due(stamp):
            return None
        return np.asanyarray(color.get_data()), stamp, source

    def _lost(self, stream, error):
        self.get_logger().error(
            f'RealSense {stream[1]} lost: {error}; {frames.IMAGE_TOPIC} stopped, restarting '
            f"every {self._p['reconnect_period']:g} s")

    def _connect(self):
        """Start the pipeline; (pipeline, serial, CameraInfo), or None with the reason logged."""
        rs = self._rs
        p = self._p
        retry = f'retrying every {p["reconnect_period"]:g} s'
        try:
            connected = [(str(d.get_info(rs.camera_info.serial_number)),
                          str(d.get_info(rs.camera_info.name)))
                         for d in rs.context().query_devices()]
        except Exception as e:
            self._error(f'cannot list the connected RealSense devices: {e}; {retry}')
            return None
        try:
            serial = frames.choose_serial(p['serial'], connected)
        except LookupError as e:
            self._error(f'{e}; {retry}')
            return None
        started = False
        try:
            pipeline = rs.pipeline()
            config = rs.config()
            config.enable_device(serial)
            config.enable_stream(rs.stream.color, p['width'], p['height'], rs.format.rgb8,
                                 p['fps'])
            profile = pipeline.start(config)
            started = True
            intr = profile.get_stream(rs.stream.color).as_video_stream_profile() \
                .get_intrinsics()
            fields = frames.camera_info_fields(intr.width, intr.height, intr.fx, intr.fy,
                                               intr.ppx, intr.ppy, _enum_name(intr.model),
                                               list(intr.coeffs))
            if (fields['width'], fields['height']) != (p['width'], p['height']):
                raise RuntimeError(f"the stream's intrinsics are for {fields['width']} x "
                                   f"{fields['height']} px, not the {p['width']} x "
                                   f"{p['height']} asked for")
        except Exception as e:
            if started:
                self._release(pipeline, serial)
            self._error(f"cannot start RealSense {serial} colour {p['width']} x {p['height']} "
                        f"rgb8 at {p['fps']} Hz: {e} (rs-enumerate-devices lists the modes "
                        f'it has); {retry}')
            return None
        self._errors.clear()
        self._decimator.reset()
        info = CameraInfo()
        info.width, info.height = fields['width'], fields['height']
        info.distortion_model = fields['distortion_model']
        info.d = fields['d']
        info.k = fields['k']
        info.r = fields['r']
        info.p = fields['p']
        name = dict(connected).get(serial, '?')
        self.get_logger().info(
            f'RealSense {serial} ({name}) streaming: fx {fields["k"][0]:.2f}, fy '
            f'{fields["k"][4]:.2f}, ppx {fields["k"][2]:.2f}, ppy {fields["k"][5]:.2f} px, '
            f'{_enum_name(intr.model)} -> {fields["distortion_model"]} d {fields["d"]}')
        return pipeline, serial, info

    def _release(self, pipeline, serial):
        try:
            pipeline.stop()
        except Exception as e:
            self.get_logger().warning(f'stopping the RealSense {serial} pipeline: {e}')

    def _error(self, text):
        """Log a connection error, again only when it changed or ERROR_REPEAT has passed."""
        if self._errors.due(text):
            self.get_logger().error(text)

    def _drop(self, serial, error):
        self._dropped += 1
        self.get_logger().error(
            f'RealSense {serial}: frame dropped, not published ({error}); {self._dropped} '
            'dropped so far', throttle_duration_sec=DROP_LOG_PERIOD)

    def _publish(self, rgb, stamp, info):
        image = Image()
        image.header.stamp = Time(nanoseconds=int(round(stamp * 1e9)),
                                  clock_type=ClockType.SYSTEM_TIME).to_msg()
        image.header.frame_id = frames.FRAME_ID
        image.height, image.width = int(rgb.shape[0]), int(rgb.shape[1])
        image.encoding = frames.ENCODING
        image.step = image.width * 3
        image.data = rgb.tobytes()
        self._pub_image.publish(image)
        info.header = image.header
        self._pub_info.publish(info)


def main(args=None):
    """Run the camera driver until Ctrl-C."""
    run_node(RealsenseCamera, 'realsense_camera', StartupError, num_threads=2,
             close=lambda node: node.close(), args=args)


if __name__ == '__main__':
    main()
