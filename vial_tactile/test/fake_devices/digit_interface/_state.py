"""The fake's process-wide state: which serials are plugged in, frames read, the unplug."""

import os
import threading
import time

_lock = threading.Lock()
_frames_read = 0
_unplugged_at = None     # time.monotonic() of the unplug, while unplugged
_unplug_done = False


def _listed():
    path = os.environ.get('FAKE_DIGIT_SERIALS_FILE')
    if path:
        try:
            with open(path) as f:
                text = f.read()
        except OSError:
            return []
    else:
        text = os.environ.get('FAKE_DIGIT_SERIALS', 'D20001')
    return [s.strip() for s in text.replace('\n', ',').split(',') if s.strip()]


def unplugged():
    """True while the fake sensor is unplugged (FAKE_DIGIT_UNPLUG_AFTER)."""
    global _unplugged_at
    with _lock:
        if _unplugged_at is None:
            return False
        replug = os.environ.get('FAKE_DIGIT_REPLUG_AFTER')
        if replug and time.monotonic() - _unplugged_at >= float(replug):
            _unplugged_at = None
            return False
        return True


def connected_serials():
    """The serials a udev query would find now."""
    return [] if unplugged() else _listed()


def next_frame_index():
    """Count a frame read; return its index, or None when the sensor is unplugged now."""
    global _frames_read, _unplugged_at, _unplug_done
    limit = os.environ.get('FAKE_DIGIT_UNPLUG_AFTER')
    if unplugged():
        return None
    with _lock:
        if limit and not _unplug_done and _frames_read >= int(limit):
            _unplug_done = True
            _unplugged_at = time.monotonic()
            return None
        index = _frames_read
        _frames_read += 1
        return index
