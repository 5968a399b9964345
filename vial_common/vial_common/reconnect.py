"""The capture loop of the real cell's device drivers: read, and reopen a lost device.

A driver (digit_driver, realsense_camera) reads its device in a thread of its own. It opens
the device, reads until a read raises (an unplugged device), releases it, and tries to open it
again every ``period`` seconds until it is back; it never gives up (a sensor that reconnects
cannot move the arm). ``read_with_reconnect`` is that loop; ``ErrorRepeat`` keeps a device
that stays missing from logging the same error at every attempt.

No rclpy: the driver passes its own callables, which do the logging.
"""

import time


class ErrorRepeat:
    """Which connection errors to log: one that changed, or the same one after ``repeat`` s."""

    def __init__(self, repeat, clock=time.monotonic):
        """Repeat an unchanged error after ``repeat`` seconds of ``clock``."""
        self._repeat = repeat
        self._clock = clock
        self._last = None
        self._at = 0.0

    def due(self, text):
        """True when ``text`` is to be logged now (it then counts as logged)."""
        now = self._clock()
        if text != self._last or now - self._at >= self._repeat:
            self._last, self._at = text, now
            return True
        return False

    def clear(self):
        """Forget the last error (the device is open): the next one is logged at once."""
        self._last = None


def read_with_reconnect(stop, period, connect, read, release, lost):
    """Yield ``(device, read(device))`` for every read, reopening the device when one fails.

    Args:
        stop: a threading.Event; the loop ends once it is set (within a read or a period).
        period: [s] the wait after a failed attempt to open, and after a failed read.
        connect: ``connect()`` returns the open device, or None (having logged why).
        read: ``read(device)`` returns the next item; an exception means the device is lost.
        release: ``release(device)`` closes the device; it must not raise.
        lost: ``lost(device, error)`` reports a failed read, before the device is released
            (not called when ``stop`` was set meanwhile: a shutdown, not a loss).

    The device still open when the loop ends, or when the caller stops iterating, is released.
    """
    device = None
    try:
        while not stop.is_set():
            if device is None:
                device = connect()
                if device is None:
                    stop.wait(period)
                continue
            try:
                item = read(device)
            except Exception as e:  # the libraries raise plain Exception or RuntimeError
                if stop.is_set():
                    break
                lost(device, e)
                release(device)
                device = None
                stop.wait(period)
                continue
            yield device, item
    finally:
        if device is not None:
            release(device)
