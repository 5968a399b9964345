"""digit_driver: one real DIGIT tactile sensor published as the simulated cell publishes it.

The real cell's counterpart of the DIGIT streams of ur5_driver_sim's bridge: ``digit_tracker``
cannot tell the two apart. One node per sensor (run two, e.g. ``-r __node:=digit_driver_left``
and ``..._right``, with ``config/digit_driver.yaml``).

Topics
    publishes ``/digit/<side>/image_raw`` (sensor_msgs/Image, rgb8, 320 x 240 at QVGA,
    frame_id ``digit_<side>``, reliable, depth 5: the bridge's DIGIT QoS), stamped with the
    system clock when the library hands the frame over (the arrival; the exposure was a
    little earlier, by an uncompensated USB and driver latency).

The sensor is read through the ``digit-interface`` package (0.2.1), an OPTIONAL dependency:
it is imported when the node starts, and a missing library is a fatal ``cannot start: ...``
with the pip line to install it, exit status 2. The frame layout and the library facts this
node relies on are in ``vial_tactile.digit_frames``.

Faults (none stops the node; a sensor reconnect cannot move the arm, so retrying is safe)
    - The serial is not connected (or, with ``serial`` empty, not exactly one DIGIT is): an
      error naming it and the serials that are connected, and a new attempt every
      ``reconnect_period`` s. The error is repeated when the situation changes, else every
      30 s.
    - The library raises while streaming (an unplugged sensor: ``get_frame`` raises when
      OpenCV's ``read()`` fails): an error, the stream stops (downstream monitors take the
      silence for a fault and stop the arm), the device is released and reopened as above.
    - A frame of another size or type than the stream's: dropped and logged (at most one line
      per 5 s, with the count), never published.
"""

import threading

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile, QoSReliabilityPolicy

from sensor_msgs.msg import Image
from vial_common.node_main import run_node
from vial_common.parameters import declare_read_only
from vial_common.reconnect import ErrorRepeat, read_with_reconnect

from vial_tactile import digit_frames

# [s wall] an unchanged connection error is logged again after this long.
ERROR_REPEAT = 30.0
# [s wall] at most one line per this long about dropped frames.
DROP_LOG_PERIOD = 5.0

# name: (default, description with unit, (low, high) closed range or None). The defaults are
# those of config/digit_driver.yaml (a test checks that both agree).
PARAMETERS = {
    'serial': ('', "the DIGIT's serial, e.g. D20001; '' = the only DIGIT connected", None),
    'side': ('', "'left' or 'right': publishes /digit/<side>/image_raw, frame_id "
             'digit_<side> (required)', None),
    'rate': (60.0, 'frame rate [Hz]: 60 or 30 at QVGA, 30 or 15 at VGA', (1.0, 60.0)),
    'resolution': ('QVGA', "'QVGA' (320 x 240, the simulated cell's) or 'VGA' (640 x 480)",
                   None),
    'intensity': (15, 'LED intensity [0..15] (15 = full, what connect() sets)', (0, 15)),
    'rotate_180': (False, 'turn every frame by 180 degrees (a sensor mounted the other way '
                   'up on its finger)', None),
    'reconnect_period': (2.0, 'a missing or lost sensor is opened again this often [s]',
                         (0.1, 3600.0)),
}


class StartupError(RuntimeError):
    """A parameter or a missing library the node cannot start with."""


def import_library():
    """Import ``digit_interface``, or raise StartupError saying how to install it."""
    try:
        import digit_interface
    except ImportError as e:
        missing = getattr(e, 'name', None)
        if missing == 'digit_interface':
            raise StartupError(
                f'digit_interface is not installed: {digit_frames.INSTALL_HINT}') from None
        if missing == 'pyudev':
            raise StartupError('pyudev (which digit_interface needs to find DIGITs) is not '
                               'installed: pip install pyudev') from None
        raise StartupError(f'digit_interface cannot be imported: {e}') from None
    return digit_interface


class DigitDriver(Node):
    """Streams one DIGIT to ``/digit/<side>/image_raw``."""

    def __init__(self):
        super().__init__('digit_driver')
        try:
            p = declare_read_only(self, PARAMETERS)
            self._size = digit_frames.check_settings(
                p['side'], p['resolution'], p['rate'], p['intensity'], p['reconnect_period'])
        except ValueError as e:
            raise StartupError(str(e)) from None
        self._p = p
        self._lib = import_library()
        self._topic = digit_frames.topic(p['side'])
        self._frame_id = digit_frames.frame_id(p['side'])
        # As ur5_bridge publishes the DIGIT frames: reliable, depth 5 (best-effort readers,
        # qos_profile_sensor_data, still match).
        self._pub = self.create_publisher(
            Image, self._topic, QoSProfile(depth=5, reliability=QoSReliabilityPolicy.RELIABLE))
        # The system clock whatever use_sim_time says: a real sensor lives in real time.
        self._clock = Clock(clock_type=ClockType.SYSTEM_TIME)
        self._stop = threading.Event()
        self._errors = ErrorRepeat(ERROR_REPEAT)
        self._dropped = 0
        if self._size != digit_frames.CONTRACT_SIZE:
            self.get_logger().warning(
                f'{p["resolution"]} frames are {self._size[0]} x {self._size[1]} px; the '
                'simulated cell (and digit_tracker by default) use 320 x 240: set the '
                "tracker's image_width and image_height to match")
        self.get_logger().info(
            f"publishing {self._topic} ({p['resolution']} {self._size[0]} x {self._size[1]} "
            f"rgb8, {p['rate']:g} Hz, LED {p['intensity']}) from DIGIT "
            f"{p['serial'] or '(the only one connected)'}")
        self._thread = threading.Thread(target=self._run, name='digit_capture', daemon=True)
        self._thread.start()

    def close(self):
        """Stop the capture thread and release the sensor (at shutdown)."""
        self._stop.set()
        # A read returns within a frame period; the release right after.
        self._thread.join(timeout=5.0)

    # The capture thread ------------------------------------------------------------------

    def _run(self):
        for device, (raw, stamp) in read_with_reconnect(
                self._stop, self._p['reconnect_period'], self._connect, self._read,
                self._release, self._lost):
            try:
                rgb = digit_frames.to_sim_layout(raw, *self._size,
                                                 rotate_180=self._p['rotate_180'])
            except digit_frames.FrameError as e:
                self._drop(device.serial, e)
                continue
            if not self._stop.is_set():
                self._publish(rgb, stamp)

    def _read(self, device):
        """The next raw frame and its stamp (the arrival); raises when the sensor is lost."""
        raw = device.get_frame(transpose=True)  # raises a plain Exception when read() fails
        if raw is None:
            raise RuntimeError('the library returned no frame')
        return raw, self._clock.now().to_msg()

    def _lost(self, device, error):
        self.get_logger().error(
            f'DIGIT {device.serial} lost: {error}; {self._topic} stopped, reopening every '
            f"{self._p['reconnect_period']:g} s")

    def _connect(self):
        """Open the configured DIGIT; None (the reason logged) when it cannot be opened."""
        period = self._p['reconnect_period']
        retry = f'retrying every {period:g} s'
        try:
            connected = [str(d['serial']) for d in self._lib.DigitHandler.list_digits()]
        except Exception as e:
            self._error(f'cannot list the connected DIGITs: {e}; {retry}')
            return None
        try:
            serial = digit_frames.choose_serial(self._p['serial'], connected)
        except LookupError as e:
            self._error(f'{e}; {retry}')
            return None
        device = None
        try:
            device = self._lib.Digit(serial)
            device.connect()
            device.set_resolution(self._lib.Digit.STREAMS[self._p['resolution']])
            device.set_fps(int(round(self._p['rate'])))
            device.set_intensity(int(self._p['intensity']))
        except Exception as e:
            if device is not None:
                self._release(device)
            self._error(f'cannot open DIGIT {serial}: {e}; {retry}')
            return None
        self._errors.clear()
        revision = getattr(device, 'revision', '?')
        self.get_logger().info(
            f'DIGIT {serial} open ({getattr(device, "dev_name", "?")}, revision {revision}): '
            f'streaming to {self._topic}')
        if isinstance(revision, int) and revision < 200:
            # digit_interface 0.2.1 set_intensity divides the level by 17 on such firmware.
            self.get_logger().warning(
                f'DIGIT {serial} has firmware revision {revision} (< 200): the library scales '
                'its LED intensity down (LEDs about off); update the DIGIT firmware')
        return device

    def _release(self, device):
        try:
            device.disconnect()
        except Exception as e:
            self.get_logger().warning(f'releasing DIGIT {device.serial}: {e}')

    def _error(self, text):
        """Log a connection error, again only when it changed or ERROR_REPEAT has passed."""
        if self._errors.due(text):
            self.get_logger().error(text)

    def _drop(self, serial, error):
        self._dropped += 1
        self.get_logger().error(
            f'DIGIT {serial}: frame dropped, not published ({error}); {self._dropped} dropped '
            'so far', throttle_duration_sec=DROP_LOG_PERIOD)

    def _publish(self, rgb, stamp):
        msg = Image()
        msg.header.stamp = stamp
        msg.header.frame_id = self._frame_id
        msg.height, msg.width = int(rgb.shape[0]), int(rgb.shape[1])
        msg.encoding = digit_frames.ENCODING
        msg.step = msg.width * 3
        msg.data = rgb.tobytes()
        self._pub.publish(msg)


def main(args=None):
    """Run the driver until Ctrl-C."""
    run_node(DigitDriver, 'digit_driver', StartupError, num_threads=2,
             close=lambda node: node.close(), args=args)


if __name__ == '__main__':
    main()
