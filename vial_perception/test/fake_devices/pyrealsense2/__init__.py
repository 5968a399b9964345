"""A fake ``pyrealsense2`` (2.59) for the tests: no USB, synthetic colour frames.

It implements the part of the real module's API that ``realsense_camera`` uses, with the same
names and behaviour (read from librealsense's ``wrappers/python`` bindings,
``pyrs_pipeline.cpp``, ``pyrs_context.cpp``, ``pyrs_types.cpp``): ``context().query_devices()``
and ``device.get_info(camera_info.serial_number)``; ``config.enable_device`` and
``enable_stream(stream, width, height, format, framerate)``; ``pipeline.start(config)``
returning a ``pipeline_profile`` (RuntimeError when no device matches),
``wait_for_frames(timeout_ms=5000)`` (RuntimeError "Frame didn't arrive within ..." when none
comes), ``stop()``; ``profile.get_stream(stream.color).as_video_stream_profile()
.get_intrinsics()`` (width, height, fx, fy, ppx, ppy, model, coeffs); a frame's
``get_data()``, ``get_width()``, ``get_height()``, ``get_timestamp()`` [ms] and
``get_frame_timestamp_domain()``. Enums are Python enums with the real value names.

Put its folder (``vial_perception/test/fake_devices``) first on PYTHONPATH. Configured by the
environment of the process:

``FAKE_RS_SERIALS``
    comma-separated serials connected (default ``123456789012``).
``FAKE_RS_SERIALS_FILE``
    if set, the serials are read from this file at every ``query_devices``, ``start`` and
    ``wait_for_frames`` instead (a test can plug a camera in and out); no file = none. A
    camera unplugged while streaming: ``wait_for_frames`` waits out its timeout and raises.
``FAKE_RS_NAME``
    the device name (default ``Intel RealSense D415``).
``FAKE_RS_INTRINSICS``
    ``fx,fy,ppx,ppy`` [px] of the colour stream (default ``615.1,615.3,321.4,238.9``).
``FAKE_RS_DISTORTION``, ``FAKE_RS_COEFFS``
    the distortion model name (default ``inverse_brown_conrady``) and its five coefficients
    (default all 0).
``FAKE_RS_FRAME_SIZE``
    ``WxH``: every frame has this size, whatever was asked (a misbehaving device).
``FAKE_RS_TIMESTAMP_DOMAIN``
    the frames' timestamp domain (default ``global_time``; their stamp is the system clock
    at the frame's making minus ``FAKE_RS_STAMP_OFFSET`` seconds, default 0).

A frame in ``rgb8`` (rows x columns = height x width): at row r, column c, red =
round(255 c / (W - 1)), green = round(255 r / (H - 1)), blue = the frame number modulo 256;
``bgr8`` holds the same colours in the other order.
"""

import enum
import os
import threading
import time

import numpy as np

__version__ = '2.59.1'
__full_version__ = '2.59.1.11053 (fake)'


class stream(enum.Enum):
    any = 0
    depth = 1
    color = 2
    infrared = 3


class format(enum.Enum):
    any = 0
    z16 = 1
    rgb8 = 5
    bgr8 = 6
    rgba8 = 7
    bgra8 = 8
    y8 = 9


class distortion(enum.Enum):
    none = 0
    modified_brown_conrady = 1
    inverse_brown_conrady = 2
    ftheta = 3
    brown_conrady = 4
    kannala_brandt4 = 5


class camera_info(enum.Enum):
    name = 0
    serial_number = 1
    firmware_version = 2
    product_line = 3


class timestamp_domain(enum.Enum):
    hardware_clock = 0
    system_time = 1
    global_time = 2


# Process-wide state of the fake hardware ----------------------------------------------

_lock = threading.Lock()
_frames_made = 0


def _connected():
    path = os.environ.get('FAKE_RS_SERIALS_FILE')
    if path:
        try:
            with open(path) as f:
                text = f.read()
        except OSError:
            return []
    else:
        text = os.environ.get('FAKE_RS_SERIALS', '123456789012')
    return [s.strip() for s in text.replace('\n', ',').split(',') if s.strip()]


def _next_frame_number():
    """Count a frame; return its number."""
    global _frames_made
    with _lock:
        _frames_made += 1
        return _frames_made


def synthetic_frame(width, height, number, fmt=format.rgb8):
    """The colour frame ``number``: red across, green down, blue the number."""
    cols = np.round(np.arange(width) * 255.0 / (width - 1)).astype(np.uint8)
    rows = np.round(np.arange(height) * 255.0 / (height - 1)).astype(np.uint8)
    rgb = np.empty((height, width, 3), np.uint8)
    rgb[:, :, 0] = cols[None, :]
    rgb[:, :, 1] = rows[:, None]
    rgb[:, :, 2] = number % 256
    return rgb[:, :, ::-1].copy() if fmt == format.bgr8 else rgb


# Devices ---------------------------------------------------------------------------------

class device:
    """A connected fake camera."""

    def __init__(self, serial):
        self._info = {
            camera_info.name: os.environ.get('FAKE_RS_NAME', 'Intel RealSense D415'),
            camera_info.serial_number: serial,
            camera_info.firmware_version: '5.16.0.1',
            camera_info.product_line: 'D400',
        }

    def supports(self, info):
        return info in self._info

    def get_info(self, info):
        if info not in self._info:
            raise RuntimeError(f'{info.name} is not supported by this device')
        return self._info[info]


class device_list(list):
    """What ``query_devices`` returns: a sequence of devices."""

    def size(self):
        return len(self)

    def front(self):
        return self[0]


class context:
    """Librealsense context: lists the connected devices."""

    def __init__(self, *args):
        pass

    def query_devices(self, *product_line):
        """A snapshot of the devices connected now."""
        return device_list(device(s) for s in _connected())

    @property
    def devices(self):
        return self.query_devices()


# Streams and frames ----------------------------------------------------------------------

class intrinsics:
    """Video stream intrinsics."""

    def __init__(self):
        self.width = 0
        self.height = 0
        self.ppx = 0.0
        self.ppy = 0.0
        self.fx = 0.0
        self.fy = 0.0
        self.model = distortion.none
        self.coeffs = [0.0] * 5

    def __repr__(self):
        return (f'[ {self.width}x{self.height}  p[{self.ppx} {self.ppy}]  f[{self.fx} '
                f'{self.fy}]  {self.model.name} {self.coeffs} ]')


class video_stream_profile:
    """The colour stream a pipeline runs."""

    def __init__(self, stream_type, width, height, fmt, fps):
        self._stream = stream_type
        self._width = width
        self._height = height
        self._format = fmt
        self._fps = fps

    def as_video_stream_profile(self):
        return self

    def stream_type(self):
        return self._stream

    def format(self):
        return self._format

    def fps(self):
        return self._fps

    def width(self):
        return self._width

    def height(self):
        return self._height

    def get_intrinsics(self):
        values = os.environ.get('FAKE_RS_INTRINSICS', '615.1,615.3,321.4,238.9')
        fx, fy, ppx, ppy = (float(v) for v in values.split(','))
        coeffs = os.environ.get('FAKE_RS_COEFFS', '0,0,0,0,0')
        out = intrinsics()
        out.width, out.height = self._width, self._height
        out.fx, out.fy, out.ppx, out.ppy = fx, fy, ppx, ppy
        out.model = distortion[os.environ.get('FAKE_RS_DISTORTION', 'inverse_brown_conrady')]
        out.coeffs = [float(c) for c in coeffs.split(',')]
        return out


class video_frame:
    """One colour frame."""

    def __init__(self, profile, pixels, number, stamp_ms, domain):
        self._profile = profile
        self._pixels = pixels
        self._number = number
        self._stamp_ms = stamp_ms
        self._domain = domain

    def __bool__(self):
        return self._pixels is not None

    def get_data(self):
        return self._pixels

    def get_width(self):
        return int(self._pixels.shape[1])

    def get_height(self):
        return int(self._pixels.shape[0])

    def get_stride_in_bytes(self):
        return int(self._pixels.shape[1] * 3)

    def get_bytes_per_pixel(self):
        return 3

    def get_frame_number(self):
        return self._number

    def get_timestamp(self):
        return self._stamp_ms

    def get_frame_timestamp_domain(self):
        return self._domain

    def get_profile(self):
        return self._profile


class composite_frame:
    """A frame set: here only the colour frame."""

    def __init__(self, color):
        self._color = color

    def __bool__(self):
        return True

    def size(self):
        return 1

    def get_color_frame(self):
        return self._color


class config:
    """Stream and device requests for a pipeline."""

    def __init__(self):
        self.serial = None
        self.streams = {}

    def enable_device(self, serial):
        self.serial = serial

    def enable_stream(self, stream_type, *args):
        if len(args) == 5:          # (stream, index, width, height, format, framerate)
            args = args[1:]
        width, height, fmt, fps = args
        self.streams[stream_type] = (width, height, fmt, fps)

    def disable_all_streams(self):
        self.streams.clear()


class pipeline_profile:
    """The device and streams a started pipeline uses."""

    def __init__(self, dev, streams):
        self._device = dev
        self._streams = streams

    def get_device(self):
        return self._device

    def get_streams(self):
        return list(self._streams.values())

    def get_stream(self, stream_type, stream_index=-1):
        if stream_type not in self._streams:
            raise RuntimeError('Profile does not contain the requested stream')
        return self._streams[stream_type]


class pipeline:
    """Streams the configured colour stream, paced at its frame rate."""

    def __init__(self, ctx=None):
        self._profile = None
        self._next = None

    def start(self, cfg=None):
        if self._profile is not None:
            raise RuntimeError('start() cannot be called before stop()')
        connected = _connected()
        if not connected:
            raise RuntimeError('No device connected')
        serial = cfg.serial if cfg is not None and cfg.serial else connected[0]
        if serial not in connected:
            raise RuntimeError("Couldn't resolve requests")
        width, height, fmt, fps = (cfg.streams if cfg is not None else {}).get(
            stream.color, (640, 480, format.rgb8, 30))
        if fmt not in (format.rgb8, format.bgr8):
            raise RuntimeError("Couldn't resolve requests")
        self._serial = serial
        self._profile = pipeline_profile(
            device(serial), {stream.color: video_stream_profile(stream.color, width, height,
                                                                fmt, fps)})
        self._next = time.monotonic()
        return self._profile

    def stop(self):
        if self._profile is None:
            raise RuntimeError('stop() cannot be called before start()')
        self._profile = None

    def get_active_profile(self):
        return self._profile

    def wait_for_frames(self, timeout_ms=5000):
        if self._profile is None:
            raise RuntimeError('wait_for_frames cannot be called before start()')
        prof = self._profile.get_stream(stream.color)
        now = time.monotonic()
        if self._next > now:
            time.sleep(self._next - now)
        self._next = max(self._next + 1.0 / prof.fps(), time.monotonic() - 1.0 / prof.fps())
        if self._serial not in _connected():
            time.sleep(timeout_ms / 1000.0)
            raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
        number = _next_frame_number()
        size = os.environ.get('FAKE_RS_FRAME_SIZE')
        width, height = ((int(v) for v in size.lower().split('x')) if size
                         else (prof.width(), prof.height()))
        pixels = synthetic_frame(width, height, number, prof.format())
        offset = float(os.environ.get('FAKE_RS_STAMP_OFFSET', '0'))
        stamp_ms = (time.time() - offset) * 1000.0
        domain = timestamp_domain[os.environ.get('FAKE_RS_TIMESTAMP_DOMAIN', 'global_time')]
        return composite_frame(video_frame(prof, pixels, number, stamp_ms, domain))

    def try_wait_for_frames(self, timeout_ms=5000):
        try:
            return True, self.wait_for_frames(timeout_ms)
        except RuntimeError:
            return False, composite_frame(None)
