"""The fake Digit: the real class's methods and errors, synthetic frames (see __init__)."""

import logging
import os
import time

import numpy as np

from . import _state
from .digit_handler import DigitHandler

logger = logging.getLogger(__name__)


class DigitDefaults:
    """The real package's stream table and LED range."""

    STREAMS = {
        'VGA': {'resolution': {'width': 640, 'height': 480},
                'fps': {'30fps': 30, '15fps': 15}},
        'QVGA': {'resolution': {'width': 320, 'height': 240},
                 'fps': {'60fps': 60, '30fps': 30}},
    }
    LIGHTING_MIN = 0
    LIGHTING_MAX = 15


def synthetic_raw_frame(width, height, index):
    """The BGR sensor frame number ``index``: red across, green down, blue the index."""
    cols = np.round(np.arange(width) * 255.0 / (width - 1)).astype(np.uint8)
    rows = np.round(np.arange(height) * 255.0 / (height - 1)).astype(np.uint8)
    frame = np.empty((height, width, 3), np.uint8)
    frame[:, :, 0] = index % 256
    frame[:, :, 1] = rows[:, None]
    frame[:, :, 2] = cols[None, :]
    return frame


class Digit(DigitDefaults):
    """One fake DIGIT."""

    def __init__(self, serial=None, name=None):
        self.serial = serial
        self.name = name
        self.dev_name = ''
        self.manufacturer = ''
        self.model = ''
        self.revision = ''
        self.resolution = {}
        self.fps = 0
        self.intensity = 0
        self._open = False
        self._next_frame = None
        if serial is not None:
            self.populate(serial)

    def populate(self, serial):
        """Fill the udev fields of the DIGIT with this serial; raise when none has it."""
        digit = DigitHandler.find_digit(serial)
        if digit is None:
            raise Exception(f'Cannot find DIGIT with serial {self.serial}')
        self.dev_name = digit['dev_name']
        self.manufacturer = digit['manufacturer']
        self.model = digit['model']
        self.revision = int(digit['revision'])
        self.serial = digit['serial']

    def connect(self):
        """Open the stream with the real defaults: QVGA, 60 fps, LEDs at 15."""
        if self.serial not in _state.connected_serials():
            raise Exception(f'Error opening video stream: {self.dev_name}')
        self._open = True
        self.set_resolution(self.STREAMS['QVGA'])
        self.set_fps(self.STREAMS['QVGA']['fps']['60fps'])
        self.set_intensity(15)

    def set_resolution(self, resolution):
        """Set the stream size from a Digit.STREAMS entry."""
        self.resolution = resolution['resolution']

    def set_fps(self, fps):
        """Set the stream's frame rate [Hz]."""
        self.fps = fps

    def set_intensity(self, intensity):
        """Set all LEDs to 0..15; return the value set (the real one packs R, G, B)."""
        if self.revision < 200:
            intensity = int(intensity / 17)
        return self.set_intensity_rgb(intensity, intensity, intensity)

    def set_intensity_rgb(self, intensity_r, intensity_g, intensity_b):
        """Set each LED colour to 0..15; ValueError otherwise, as the real one."""
        if not all(x in range(0, 16) for x in (intensity_r, intensity_g, intensity_b)):
            raise ValueError('RGB values must be between 0 and 15.')
        self.intensity = (intensity_r << 8) | (intensity_g << 4) | intensity_b
        return self.intensity

    def get_frame(self, transpose=False):
        """The next frame, paced at the frame rate; raises when the sensor is gone."""
        if not self._open:
            raise Exception(f'Unable to grab frame from {self.serial} - {self.dev_name}!')
        period = 1.0 / float(self.fps or 60)
        now = time.monotonic()
        if self._next_frame is None:
            self._next_frame = now
        if self._next_frame > now:
            time.sleep(self._next_frame - now)
        self._next_frame = max(self._next_frame + period, time.monotonic() - period)
        if self.serial not in _state.connected_serials():
            logger.error(f'Cannot retrieve frame data from {self.serial}, is DIGIT device open?')
            raise Exception(f'Unable to grab frame from {self.serial} - {self.dev_name}!')
        index = _state.next_frame_index()
        size = os.environ.get('FAKE_DIGIT_FRAME_SIZE')
        if size:
            width, height = (int(v) for v in size.lower().split('x'))
        else:
            width, height = self.resolution['width'], self.resolution['height']
        frame = synthetic_raw_frame(width, height, index)
        if not transpose:
            # As the real one: cv2.transpose, then cv2.flip(frame, 0).
            frame = np.ascontiguousarray(frame.transpose(1, 0, 2)[::-1])
        return frame

    def disconnect(self):
        """Release the stream."""
        self._open = False

    def info(self):
        """A one-paragraph description, as the real one."""
        return (f'Name: {self.name} {self.dev_name}\n\t- Model: {self.model}'
                f'\n\t- Revision: {self.revision}\n\t- Connected?: {self._open}')

    def __repr__(self):
        return f'Digit(serial={self.serial}, name={self.name})'
