"""The fake DigitHandler: the connected DIGITs come from the environment (see __init__)."""

import os

from . import _state


class DigitHandler:
    """Finds fake DIGITs as the real one finds them through udev."""

    @staticmethod
    def list_digits():
        """Return one dict per connected DIGIT (the real udev fields)."""
        out = []
        for index, serial in enumerate(_state.connected_serials()):
            out.append({
                'dev_name': f'/dev/video{2 * index}',
                'manufacturer': 'FAKE',
                'model': 'DIGIT',
                'revision': os.environ.get('FAKE_DIGIT_REVISION', '200'),
                'serial': serial,
            })
        return out

    @staticmethod
    def find_digit(serial):
        """Return the dict of the DIGIT with this serial, or None."""
        for digit in DigitHandler.list_digits():
            if digit['serial'] == serial:
                return digit
        return None
