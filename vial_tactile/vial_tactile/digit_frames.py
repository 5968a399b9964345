"""What digit_driver does to a real DIGIT's frames and settings, without ROS or the library.

The facts about the DIGIT come from the source of ``digit-interface`` 0.2.1 (the package on
the index, ``digit_interface/digit.py`` and ``digit_handler.py``):

- ``DigitDefaults.STREAMS``: QVGA is 320 x 240 at 60 (default) or 30 fps, VGA 640 x 480 at
  30 (default) or 15 fps; ``Digit.set_resolution`` sets ``CAP_PROP_FRAME_WIDTH`` /
  ``CAP_PROP_FRAME_HEIGHT`` of an OpenCV ``VideoCapture`` to those, ``set_fps`` its
  ``CAP_PROP_FPS``.
- ``LIGHTING_MIN`` / ``LIGHTING_MAX`` = 0 / 15: ``set_intensity_rgb`` refuses other values
  with a ValueError.
- ``Digit.get_frame(transpose=False)`` returns what ``VideoCapture.read()`` gave (OpenCV:
  BGR, rows x columns = the capture's height x width, so 240 x 320 in QVGA) after
  ``cv2.transpose`` and ``cv2.flip(frame, 0)``: out[i, j] = raw[j, W - 1 - i], a rotation of
  the sensor image by 90 degrees counter-clockwise, 320 rows x 240 columns in QVGA.
  ``get_frame(transpose=True)`` skips both ("direct output from the image sensor").
- ``Digit.get_frame`` raises a plain ``Exception`` when ``read()`` fails (an unplugged
  sensor), and ``Digit(serial)`` raises one when no connected DIGIT has that serial.

The simulated cell publishes each DIGIT as rgb8, 320 wide x 240 high (DESIGN.md section 4;
ur5_driver_sim ``digit_render``: image x across the pad, y along it, pointing down). Of the
library's two outputs only the sensor's own (``transpose=True``) has that shape: the default,
rotated one is 240 wide x 320 high and would have to be rotated back or resampled. So the
driver asks for the raw sensor frame and changes only the channel order (BGR -> RGB), with an
optional 180 degree turn (``rotate_180``) for a sensor mounted the other way up on its
finger; both keep the 320 x 240 shape. Which physical axis of the pad the 320 columns show
depends on how the DIGIT sits on the finger: check it on the cell (the hardware test saves a
frame) before trusting the tracker's deviation and slip signs.
"""

import numpy as np

# digit_interface 0.2.1 DigitDefaults.STREAMS: name -> (width, height, supported fps).
STREAMS = {
    'QVGA': (320, 240, (60, 30)),
    'VGA': (640, 480, (30, 15)),
}
# digit_interface 0.2.1 DigitDefaults.LIGHTING_MIN / LIGHTING_MAX.
INTENSITY_MIN = 0
INTENSITY_MAX = 15
SIDES = ('left', 'right')
ENCODING = 'rgb8'
# The contract's DIGIT frame (DESIGN.md section 4); another resolution is allowed but then
# the tracker must be told the size (its image_width / image_height).
CONTRACT_SIZE = (320, 240)

# Shown when the library cannot be imported. --no-deps: digit-interface declares the GUI
# build opencv-python, whose cv2 overwrites our opencv-python-headless (REAL_CELL.md).
INSTALL_HINT = ('pip install --no-deps digit-interface==0.2.1 && pip install pyudev '
                '(without --no-deps its opencv-python would overwrite the stack\'s '
                'opencv-python-headless)')


class FrameError(ValueError):
    """A frame that cannot be published (wrong shape or type); the reason in words."""


def topic(side):
    """The simulated cell's topic of a DIGIT: ``/digit/<side>/image_raw``."""
    return f'/digit/{side}/image_raw'


def frame_id(side):
    """The simulated cell's frame id of a DIGIT: ``digit_<side>``."""
    return f'digit_{side}'


def check_settings(side, resolution, rate, intensity, reconnect_period):
    """Return the (width, height) a configuration streams, or raise ValueError naming it."""
    if side not in SIDES:
        raise ValueError(f"parameter side must be one of {', '.join(SIDES)}, got {side!r} "
                         '(it names the topic /digit/<side>/image_raw)')
    if resolution not in STREAMS:
        raise ValueError(f"parameter resolution must be one of {', '.join(STREAMS)}, got "
                         f'{resolution!r}')
    width, height, rates = STREAMS[resolution]
    if not any(abs(float(rate) - r) < 1e-9 for r in rates):
        raise ValueError(f"parameter rate must be one of {', '.join(map(str, rates))} Hz at "
                         f'{resolution} (the DIGIT\'s frame rates), got {rate:g}')
    if isinstance(intensity, bool) or not INTENSITY_MIN <= intensity <= INTENSITY_MAX:
        raise ValueError(f'parameter intensity must be an integer {INTENSITY_MIN}..'
                         f'{INTENSITY_MAX} (LED level), got {intensity!r}')
    if not 0.0 < reconnect_period <= 3600.0:
        raise ValueError(f'parameter reconnect_period must be in (0, 3600] s, got '
                         f'{reconnect_period:g}')
    return width, height


def choose_serial(wanted, connected):
    """The serial to open, or raise LookupError saying what is connected and what to do.

    ``wanted`` '' means the only DIGIT connected; ``connected`` lists the serials found.
    """
    found = ', '.join(connected) if connected else 'none'
    if wanted:
        if wanted in connected:
            return wanted
        raise LookupError(f'DIGIT {wanted} is not connected (connected DIGITs: {found}): '
                          'plug it in, or set the parameter serial to one of those')
    if len(connected) == 1:
        return connected[0]
    if not connected:
        raise LookupError('no DIGIT is connected: plug one in (USB) and check that it shows '
                          'up as a video4linux device with ID_MODEL DIGIT')
    raise LookupError(f'serial is empty but {len(connected)} DIGITs are connected ({found}): '
                      'set the parameter serial to the one this node drives')


def to_sim_layout(raw_bgr, width, height, rotate_180=False):
    """The rgb8 array the simulated cell would publish, from a raw DIGIT sensor frame.

    Args:
        raw_bgr: ``Digit.get_frame(transpose=True)``: rows x columns x 3, uint8, BGR, as
            ``cv2.VideoCapture.read`` returns it.
        width, height: the size the stream was set to [px].
        rotate_180: turn the image by 180 degrees (a sensor mounted the other way up).

    Returns:
        A C-contiguous ``height x width x 3`` uint8 array, RGB.

    Raises:
        FrameError: not a ``height x width`` 3-channel uint8 image.

    """
    if not isinstance(raw_bgr, np.ndarray):
        raise FrameError(f'frame is a {type(raw_bgr).__name__}, not an image array')
    if raw_bgr.dtype != np.uint8:
        raise FrameError(f'frame has pixels of type {raw_bgr.dtype}, expected uint8')
    if raw_bgr.ndim != 3 or raw_bgr.shape[2] != 3:
        raise FrameError(f'frame has shape {raw_bgr.shape}, expected {height} x {width} x 3')
    if raw_bgr.shape[:2] != (height, width):
        raise FrameError(f'frame is {raw_bgr.shape[1]} x {raw_bgr.shape[0]} px, expected '
                         f'{width} x {height} px')
    rgb = raw_bgr[:, :, ::-1]
    if rotate_180:
        rgb = rgb[::-1, ::-1]
    return np.ascontiguousarray(rgb)
