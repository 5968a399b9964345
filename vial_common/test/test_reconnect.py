"""read_with_reconnect and ErrorRepeat: the device drivers' capture loop (no ROS)."""

import threading

from vial_common.reconnect import ErrorRepeat, read_with_reconnect


class FakeDevice:
    """Counts opens and releases; a read raises while ``plugged`` is false."""

    def __init__(self, missing_attempts=0):
        self.missing_attempts = missing_attempts
        self.plugged = True
        self.opened = 0
        self.released = 0
        self.lost = []
        self.reads = 0

    def connect(self):
        if self.missing_attempts > 0:
            self.missing_attempts -= 1
            return None
        self.opened += 1
        self.plugged = True
        return self

    def read(self, device):
        if not device.plugged:
            raise RuntimeError('unplugged')
        self.reads += 1
        return self.reads

    def release(self, device):
        self.released += 1

    def on_lost(self, device, error):
        self.lost.append(str(error))


def test_reads_after_a_missing_device_appears_and_reopens_a_lost_one():
    stop = threading.Event()
    dev = FakeDevice(missing_attempts=3)
    items = []
    for device, item in read_with_reconnect(stop, 0.001, dev.connect, dev.read, dev.release,
                                            dev.on_lost):
        assert device is dev
        items.append(item)
        if item == 2:
            dev.plugged = False          # the next read raises: lost, released, reopened
        if item == 4:
            stop.set()
    assert items == [1, 2, 3, 4]
    assert dev.lost == ['unplugged']
    assert (dev.opened, dev.released) == (2, 2)   # the lost one, and the open one at the end


def test_the_open_device_is_released_when_the_caller_stops_iterating():
    dev = FakeDevice()
    loop = read_with_reconnect(threading.Event(), 0.001, dev.connect, dev.read, dev.release,
                               dev.on_lost)
    assert next(loop) == (dev, 1)
    loop.close()
    assert (dev.opened, dev.released, dev.lost) == (1, 1, [])


def test_a_read_that_fails_during_the_shutdown_is_no_loss():
    stop = threading.Event()
    dev = FakeDevice()

    def read(device):
        stop.set()
        raise RuntimeError('closed under the read')
    assert list(read_with_reconnect(stop, 0.001, dev.connect, read, dev.release,
                                    dev.on_lost)) == []
    assert (dev.opened, dev.released, dev.lost) == (1, 1, [])


def test_a_stop_ends_the_wait_for_a_missing_device():
    stop = threading.Event()
    attempts = []

    def connect():
        attempts.append(1)
        stop.set()
        return None
    # A period of an hour: the loop ends at the stop, not after the period.
    assert list(read_with_reconnect(stop, 3600.0, connect, None, None, None)) == []
    assert attempts == [1]


def test_an_error_is_repeated_when_it_changes_or_after_the_period():
    now = [100.0]
    errors = ErrorRepeat(30.0, clock=lambda: now[0])
    assert errors.due('not connected')
    now[0] += 29.0
    assert not errors.due('not connected')
    assert errors.due('cannot open')              # changed: at once
    assert not errors.due('cannot open')
    now[0] += 30.0
    assert errors.due('cannot open')              # unchanged for the period
    errors.clear()                                # the device opened
    assert errors.due('cannot open')
