"""The fake's process-wide state: which serials are plugged in, and the frames read."""

import os
import threading

_lock = threading.Lock()
_frames_read = 0


def connected_serials():
    """The serials a udev query would find now."""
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


def next_frame_index():
    """Count a frame read; return its index."""
    global _frames_read
    with _lock:
        index = _frames_read
        _frames_read += 1
        return index
