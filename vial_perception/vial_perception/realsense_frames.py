"""What realsense_camera does to a RealSense colour stream, without ROS or the library.

Sources of the facts used here:

- pyrealsense2 (librealsense ``wrappers/python``): ``rs.intrinsics`` has ``width``,
  ``height``, ``ppx``, ``ppy``, ``fx``, ``fy``, ``model`` (an ``rs.distortion``) and five
  ``coeffs``; ``pipeline.wait_for_frames(timeout_ms=5000)`` raises RuntimeError ("Frame didn't
  arrive within ...") when no frame comes; a frame's timestamp is in milliseconds, in the
  domain ``get_frame_timestamp_domain()`` names. librealsense ``rs_frame.h``: ``system_time``
  is "measured in relation to the OS system clock", ``global_time`` is the camera clock
  "converted to OS system clock", ``hardware_clock`` the camera's own clock.
- realsense-ros (``realsense2_camera/src/base_realsense_node.cpp``, ``updateStreamCalibData``)
  fills a CameraInfo from those intrinsics: K = [fx 0 ppx; 0 fy ppy; 0 0 1], R = identity,
  P = [K | 0], distortion model ``equidistant`` with 4 coefficients for
  ``kannala_brandt4``, else ``plumb_bob`` with the 5 coefficients. This module does the same,
  so a node of ours and realsense2_camera describe one camera identically. (The Brown-Conrady
  variants are not OpenCV's plumb_bob formula; the rack detector treats the colour image as
  undistorted anyway, ``vial_perception.projection``.)
- The simulated cell (ur5_driver_sim ``ur5_bridge``) publishes 640 x 480 rgb8 images and their
  camera_info (plumb_bob, five zero coefficients) on ``/camera/color/...`` with frame id
  ``camera_color_optical_frame``, 5 Hz by default (``camera_rate``).
"""

import math

import numpy as np

IMAGE_TOPIC = '/camera/color/image_raw'
INFO_TOPIC = '/camera/color/camera_info'
FRAME_ID = 'camera_color_optical_frame'
ENCODING = 'rgb8'
INSTALL_HINT = 'pip install pyrealsense2==2.59.1.11053'
# Timestamp domains (rs.timestamp_domain names) that are on the host's system clock.
SYSTEM_CLOCK_DOMAINS = ('system_time', 'global_time')
# [s] a device stamp further than this from the arrival is not trusted (a clock not synced).
MAX_STAMP_OFFSET = 1.0


class FrameError(ValueError):
    """A frame that cannot be published (wrong shape or type); the reason in words."""


def normalise_serial(value):
    """The serial as a string: '' stays '', an integer (``-p serial:=831612073525`` is parsed
    as one) becomes its digits, and a leading '_' (realsense-ros's way to keep digits a
    string) is dropped."""
    if isinstance(value, bool) or not isinstance(value, (str, int)):
        # A serial with a leading 0 reaches us as a float: -p serial:=012345678901 is 1.2e10.
        raise ValueError(f'parameter serial must be a string, got {value!r} (quote it: -p '
                         'serial:="\'<serial>\'")')
    text = str(value).strip()
    return text[1:] if text.startswith('_') else text


def check_settings(width, height, fps, publish_rate, frame_timeout, reconnect_period):
    """Raise ValueError naming the first parameter out of its range."""
    if not (isinstance(width, int) and isinstance(height, int)) or width < 2 or height < 2:
        raise ValueError(f'parameters width and height must be integers >= 2 px, got {width} '
                         f'x {height}')
    if not isinstance(fps, int) or isinstance(fps, bool) or not 1 <= fps <= 300:
        raise ValueError(f'parameter fps must be an integer 1..300 Hz, got {fps!r}')
    if not (math.isfinite(publish_rate) and publish_rate >= 0.0):
        raise ValueError(f'parameter publish_rate must be >= 0 Hz (0 = every frame), got '
                         f'{publish_rate:g}')
    if not (math.isfinite(frame_timeout) and 0.0 < frame_timeout <= 60.0):
        raise ValueError(f'parameter frame_timeout must be in (0, 60] s, got {frame_timeout:g}')
    if not (math.isfinite(reconnect_period) and 0.0 < reconnect_period <= 3600.0):
        raise ValueError(f'parameter reconnect_period must be in (0, 3600] s, got '
                         f'{reconnect_period:g}')


def choose_serial(wanted, connected):
    """The serial to open, or raise LookupError saying what is connected and what to do.

    Args:
        wanted: the configured serial; '' means the only RealSense connected.
        connected: (serial, name) of each device found.

    """
    serials = [serial for serial, _ in connected]
    found = ', '.join(f'{s} ({n})' for s, n in connected) if connected else 'none'
    if wanted:
        if wanted in serials:
            return wanted
        raise LookupError(f'RealSense {wanted} is not connected (connected RealSense devices: '
                          f'{found}): plug it in, or set the parameter serial to one of those')
    if len(serials) == 1:
        return serials[0]
    if not serials:
        raise LookupError('no RealSense device is connected: plug the D415 in (USB 3) and '
                          'check it with rs-enumerate-devices')
    raise LookupError(f'serial is empty but {len(serials)} RealSense devices are connected '
                      f'({found}): set the parameter serial to the wrist camera')


def camera_info_fields(width, height, fx, fy, ppx, ppy, model, coeffs):
    """The CameraInfo fields of a colour stream's intrinsics, as realsense-ros fills them.

    Args:
        width, height: image size [px].
        fx, fy, ppx, ppy: focal lengths and principal point [px].
        model: the ``rs.distortion`` name, e.g. 'inverse_brown_conrady'.
        coeffs: the five distortion coefficients.

    Returns:
        dict(width, height, distortion_model, d, k, r, p) of plain floats and ints.

    Raises:
        ValueError: intrinsics that are no camera (a focal length <= 0, a NaN).

    """
    values = [float(v) for v in (fx, fy, ppx, ppy)]
    coeffs = [float(c) for c in coeffs]
    if not all(math.isfinite(v) for v in values + coeffs) or values[0] <= 0 or values[1] <= 0:
        raise ValueError(f'device intrinsics are not a camera: fx {fx}, fy {fy}, ppx {ppx}, '
                         f'ppy {ppy}, coeffs {coeffs}')
    fx, fy, ppx, ppy = values
    if model == 'kannala_brandt4':
        distortion_model, d = 'equidistant', coeffs[:4]
    else:
        distortion_model, d = 'plumb_bob', (coeffs + [0.0] * 5)[:5]
    return dict(width=int(width), height=int(height), distortion_model=distortion_model, d=d,
                k=[fx, 0.0, ppx, 0.0, fy, ppy, 0.0, 0.0, 1.0],
                r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p=[fx, 0.0, ppx, 0.0, 0.0, fy, ppy, 0.0, 0.0, 0.0, 1.0, 0.0])


def check_color_frame(pixels, width, height):
    """The C-contiguous ``height x width x 3`` uint8 RGB array of a frame, or FrameError."""
    if not isinstance(pixels, np.ndarray):
        raise FrameError(f'frame data is a {type(pixels).__name__}, not an image array')
    if pixels.dtype != np.uint8:
        raise FrameError(f'frame has pixels of type {pixels.dtype}, expected uint8')
    if pixels.ndim != 3 or pixels.shape[2] != 3:
        raise FrameError(f'frame has shape {pixels.shape}, expected {height} x {width} x 3')
    if pixels.shape[:2] != (height, width):
        raise FrameError(f'frame is {pixels.shape[1]} x {pixels.shape[0]} px, expected '
                         f'{width} x {height} px')
    return np.ascontiguousarray(pixels)


def frame_stamp(timestamp_ms, domain, arrival):
    """The stamp of a frame [s since the epoch, system clock] and where it came from.

    The device's own stamp when its domain is on the system clock and it lies within
    MAX_STAMP_OFFSET of the arrival, else the arrival time (taken on the system clock when
    ``wait_for_frames`` returned).

    Returns:
        (seconds, 'device' or 'arrival').

    """
    if domain in SYSTEM_CLOCK_DOMAINS:
        device = float(timestamp_ms) * 1e-3
        if math.isfinite(device) and abs(device - arrival) <= MAX_STAMP_OFFSET:
            return device, 'device'
    return arrival, 'arrival'


class Decimator:
    """Picks the frames to publish from a stream of ``fps`` for ``publish_rate`` per second.

    ``publish_rate`` 0 or at least ``fps`` publishes every frame. Otherwise a frame is
    published when it is at most half a frame period before the next due time, which then
    moves on by 1 / publish_rate (from the frame, after a gap): 5 Hz of a 30 Hz stream is
    every sixth frame.
    """

    def __init__(self, publish_rate, fps):
        self._period = None if publish_rate <= 0.0 or publish_rate >= fps else 1.0 / publish_rate
        self._slack = 0.5 / fps
        self._next = None

    def reset(self):
        """Forget the schedule (a new connection)."""
        self._next = None

    def due(self, t):
        """True when the frame stamped ``t`` [s] is to be published."""
        if self._period is None:
            return True
        if self._next is not None and t < self._next - self._slack:
            return False
        if self._next is None or t - self._next >= self._period:
            self._next = t + self._period
        else:
            self._next += self._period
        return True
