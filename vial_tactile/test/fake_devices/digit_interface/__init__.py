"""A fake ``digit_interface`` (0.2.1) for the tests: no USB, synthetic frames.

It implements the part of the real package's API that ``digit_driver`` uses, with the same
names and behaviour (read from the package's source, ``digit_interface/digit.py`` and
``digit_handler.py``): ``Digit(serial)`` raises when no DIGIT has the serial, ``connect``,
``set_resolution(Digit.STREAMS[...])``, ``set_fps``, ``set_intensity`` (ValueError outside
0..15), ``get_frame(transpose=False)`` (a BGR frame, turned to portrait unless ``transpose``)
raising when the sensor is gone, ``disconnect``, and ``DigitHandler.list_digits()`` /
``find_digit(serial)`` returning the udev fields as dicts.

Put its folder (``vial_tactile/test/fake_devices``) first on PYTHONPATH. Configured by the
environment of the process:

``FAKE_DIGIT_SERIALS``
    comma-separated serials that are "connected" (default ``D20001``).
``FAKE_DIGIT_SERIALS_FILE``
    if set, the serials are read from this file (comma or newline separated) at every
    ``list_digits`` and ``get_frame`` call instead, so that a test can plug a sensor in and
    out; no file = none. A sensor unplugged while streaming: ``get_frame`` raises as the real
    one does when ``read()`` fails.
``FAKE_DIGIT_FRAME_SIZE``
    ``WxH``: every frame has this size, whatever the resolution (a misbehaving device).
``FAKE_DIGIT_REVISION``
    the firmware revision reported (default 200).

The raw frame (what ``read()`` gives, ``get_frame(transpose=True)``), rows x columns = the
stream's height x width, BGR: at row r, column c, red = round(255 c / (W - 1)), green =
round(255 r / (H - 1)), blue = the frame's index in the process modulo 256.
"""

from .digit import Digit, DigitDefaults
from .digit_handler import DigitHandler

__version__ = '0.2.1'  # the version whose API this fake follows

__all__ = ['__version__', 'Digit', 'DigitDefaults', 'DigitHandler']
