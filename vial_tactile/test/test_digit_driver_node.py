"""digit_driver as a running node, against the fake ``digit_interface`` (test/fake_devices).

The installed executable runs with the fake library first on its PYTHONPATH; the fake's
environment variables choose the connected serials and inject the faults (its docstring).
The fake's raw frame has red = the column, green = the row and blue = the frame index, so a
published frame shows whether the driver kept the orientation and turned BGR into RGB.
"""

import os
import pathlib
import threading
import time

import numpy as np
import pytest
from rclpy.qos import QoSProfile, QoSReliabilityPolicy

from sensor_msgs.msg import Image
from std_srvs.srv import Trigger
from vial_msgs.msg import TactileContact

pytestmark = pytest.mark.ros

FAKES = pathlib.Path(__file__).resolve().parent / 'fake_devices'
RELIABLE = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
W, H = 320, 240
RED = np.round(np.arange(W) * 255.0 / (W - 1)).astype(np.uint8)     # by column
GREEN = np.round(np.arange(H) * 255.0 / (H - 1)).astype(np.uint8)   # by row


@pytest.fixture
def fake_env(monkeypatch):
    """Put the fake library first on the node processes' PYTHONPATH; returns monkeypatch."""
    monkeypatch.setenv('PYTHONPATH', os.pathsep.join(
        [str(FAKES)] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]))
    for name in list(os.environ):
        if name.startswith('FAKE_DIGIT_'):
            monkeypatch.delenv(name)
    return monkeypatch


class Frames:
    """Records the frames of one topic: (arrival, message), the newest few kept whole."""

    def __init__(self, node, topic):
        self._lock = threading.Lock()
        self.arrivals = []
        self.last = []
        node.create_subscription(Image, topic, self._on, RELIABLE)

    def _on(self, msg):
        with self._lock:
            self.arrivals.append(time.monotonic())
            self.last = (self.last + [msg])[-5:]

    def count(self):
        with self._lock:
            return len(self.arrivals)

    def wait(self, count, timeout=15.0):
        """Wait until ``count`` frames have arrived in all; return the newest."""
        deadline = time.monotonic() + timeout
        while self.count() < count:
            if time.monotonic() > deadline:
                pytest.fail(f'{self.count()} of {count} frames within {timeout} s')
            time.sleep(0.01)
        with self._lock:
            return self.last[-1]


def wait_for_log(nodes, proc, text, timeout=15.0):
    """Wait until the node's output holds ``text``; return the output."""
    deadline = time.monotonic() + timeout
    while True:
        out = nodes.output(proc)
        if text in out:
            return out
        if proc.poll() is not None or time.monotonic() > deadline:
            pytest.fail(f'no {text!r} in the log of digit_driver (rc {proc.poll()}):\n{out}')
        time.sleep(0.05)


def check_frame(msg, side, rotated=False):
    """The frame is the simulated cell's layout and shows the fake's frame the right way."""
    assert (msg.encoding, msg.width, msg.height, msg.step) == ('rgb8', W, H, W * 3)
    assert msg.header.frame_id == f'digit_{side}' and not msg.is_bigendian
    rgb = np.frombuffer(bytes(msg.data), np.uint8).reshape(H, W, 3)
    if rotated:
        rgb = rgb[::-1, ::-1]
    np.testing.assert_array_equal(rgb[:, :, 0], np.broadcast_to(RED[None, :], (H, W)))
    np.testing.assert_array_equal(rgb[:, :, 1], np.broadcast_to(GREEN[:, None], (H, W)))
    assert np.all(rgb[:, :, 2] == rgb[0, 0, 2])         # the frame index, one per frame
    # Stamped on the system clock at capture.
    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    assert abs(stamp - time.time()) < 5.0


def test_frames_arrive_as_the_simulated_cell_publishes_them(nodes, ros_client, fake_env):
    fake_env.setenv('FAKE_DIGIT_SERIALS', 'D20001,D20002')
    left = Frames(ros_client.node, '/digit/left/image_raw')
    right = Frames(ros_client.node, '/digit/right/image_raw')
    procs = [nodes.start('vial_tactile', 'digit_driver',
                         params={'side': 'left', 'serial': 'D20001'}),
             nodes.start('vial_tactile', 'digit_driver', '-r', '__node:=digit_driver_right',
                         params={'side': 'right', 'serial': 'D20002', 'rotate_180': True,
                                 'rate': 30.0})]
    check_frame(left.wait(10), 'left')
    check_frame(right.wait(10), 'right', rotated=True)
    # Reliable, as the bridge publishes the DIGIT frames.
    infos = ros_client.node.get_publishers_info_by_topic('/digit/left/image_raw')
    assert [i.qos_profile.reliability for i in infos] == [QoSReliabilityPolicy.RELIABLE]
    # 60 Hz and 30 Hz (the fake paces the frames as the sensor does); loose on a loaded host.
    n_left, n_right, started = left.count(), right.count(), time.monotonic()
    time.sleep(1.5)
    span = time.monotonic() - started
    rate_left, rate_right = (left.count() - n_left) / span, (right.count() - n_right) / span
    assert 30 <= rate_left <= 70 and 12 <= rate_right <= 36, (rate_left, rate_right)
    assert rate_left > 1.4 * rate_right, (rate_left, rate_right)
    stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in left.last]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    for proc in procs:
        assert proc.poll() is None
        assert 'DIGIT D2000' in wait_for_log(nodes, proc, 'open (/dev/video')


def test_the_tracker_takes_the_driver_frames(nodes, ros_client, fake_env):
    """digit_tracker accepts the real driver's frames: no BAD_FRAME, a reference, then OK."""
    contacts = []
    ros_client.node.create_subscription(TactileContact, '/tactile/contact', contacts.append,
                                        QoSProfile(depth=100))
    capture = ros_client.node.create_client(Trigger, '/digit_tracker/capture_reference')
    nodes.start('vial_tactile', 'digit_driver', params={'side': 'left'})
    nodes.start('vial_tactile', 'digit_tracker', params={'sensors': '[left]'})
    ros_client.wait_for_service(capture)
    deadline = time.monotonic() + 15
    while not any(c.status == TactileContact.STATUS_NO_REFERENCE for c in contacts[:]):
        assert time.monotonic() < deadline, 'no frame answered by the tracker'
        time.sleep(0.02)
    reply = ros_client.call(capture, Trigger.Request())
    assert reply.success, reply.message
    count = len(contacts)
    deadline = time.monotonic() + 10
    while not any(c.status == TactileContact.STATUS_OK for c in contacts[count:]):
        assert time.monotonic() < deadline, 'no tracked frame after the reference'
        time.sleep(0.02)
    assert not [c for c in contacts[:] if c.status == TactileContact.STATUS_BAD_FRAME]


def test_a_missing_serial_keeps_the_node_up_until_the_sensor_appears(
        nodes, ros_client, fake_env, tmp_path):
    plugged = tmp_path / 'serials'
    plugged.write_text('D20002,D20003')
    fake_env.setenv('FAKE_DIGIT_SERIALS_FILE', str(plugged))
    frames = Frames(ros_client.node, '/digit/left/image_raw')
    proc = nodes.start('vial_tactile', 'digit_driver',
                       params={'side': 'left', 'serial': 'D20001', 'reconnect_period': 0.3})
    # Ambiguous: two connected and no serial set.
    other = nodes.start('vial_tactile', 'digit_driver', '-r', '__node:=digit_driver_right',
                        params={'side': 'right'})
    out = wait_for_log(nodes, proc, 'DIGIT D20001 is not connected (connected DIGITs: D20002, '
                       'D20003): plug it in, or set the parameter serial to one of those; '
                       'retrying every 0.3 s')
    assert '[ERROR]' in out
    wait_for_log(nodes, other, 'serial is empty but 2 DIGITs are connected (D20002, D20003): '
                 'set the parameter serial')
    time.sleep(1.0)
    assert proc.poll() is None and other.poll() is None and frames.count() == 0
    # Logged once, not at every retry (the error has not changed).
    assert nodes.output(proc).count('DIGIT D20001 is not connected') == 1
    plugged.write_text('D20002,D20003,D20001')
    check_frame(frames.wait(5, timeout=10), 'left')
    wait_for_log(nodes, proc, 'DIGIT D20001 open')


def test_an_unplugged_sensor_goes_silent_and_streams_again_when_back(
        nodes, ros_client, fake_env, tmp_path):
    plugged = tmp_path / 'serials'
    plugged.write_text('D20001')
    fake_env.setenv('FAKE_DIGIT_SERIALS_FILE', str(plugged))
    frames = Frames(ros_client.node, '/digit/left/image_raw')
    proc = nodes.start('vial_tactile', 'digit_driver',
                       params={'side': 'left', 'serial': 'D20001', 'reconnect_period': 0.3})
    frames.wait(10)
    plugged.write_text('')
    out = wait_for_log(nodes, proc, 'DIGIT D20001 lost: Unable to grab frame from D20001')
    assert '/digit/left/image_raw stopped, reopening every 0.3 s' in out
    # While unplugged it is not found, and says so, and nothing is published.
    wait_for_log(nodes, proc, 'DIGIT D20001 is not connected (connected DIGITs: none)')
    before = frames.count()
    time.sleep(1.0)
    assert frames.count() == before, 'frames were published while unplugged'
    plugged.write_text('D20001')
    check_frame(frames.wait(before + 10, timeout=10), 'left')
    assert nodes.output(proc).count('DIGIT D20001 open') == 2
    assert proc.poll() is None


def test_frames_of_the_wrong_size_are_dropped(nodes, ros_client, fake_env):
    fake_env.setenv('FAKE_DIGIT_FRAME_SIZE', '100x100')
    frames = Frames(ros_client.node, '/digit/left/image_raw')
    proc = nodes.start('vial_tactile', 'digit_driver', params={'side': 'left'})
    wait_for_log(nodes, proc, 'DIGIT D20001: frame dropped, not published (frame is 100 x 100 '
                 'px, expected 320 x 240 px)')
    time.sleep(1.0)
    assert frames.count() == 0 and proc.poll() is None
    # At most a line per 5 s although 60 frames a second are dropped.
    assert nodes.output(proc).count('frame dropped') == 1


def test_a_missing_library_or_bad_parameter_is_fatal_with_exit_2(nodes, fake_env, tmp_path):
    # The library "not installed", whatever this machine has: a stand-in that fails to import.
    (tmp_path / 'digit_interface.py').write_text(
        "raise ModuleNotFoundError(\"No module named 'digit_interface'\", "
        "name='digit_interface')\n")
    fake_env.setenv('PYTHONPATH', os.pathsep.join(
        [str(tmp_path)] + [p for p in os.environ['PYTHONPATH'].split(os.pathsep)
                           if p != str(FAKES)]))
    missing = nodes.start('vial_tactile', 'digit_driver', params={'side': 'left'})
    no_side = nodes.start('vial_tactile', 'digit_driver')
    bad_rate = nodes.start('vial_tactile', 'digit_driver', params={'side': 'left',
                                                                   'rate': 45.0})
    # An integer for a double (YAML reads 60 as one), refused by rclpy: named, with the fix.
    int_rate = nodes.start('vial_tactile', 'digit_driver', params={'side': 'left', 'rate': 60})
    for proc in (missing, no_side, bad_rate, int_rate):
        assert proc.wait(20) == 2
    out = nodes.output(missing)
    assert ('[FATAL]' in out and 'cannot start: digit_interface is not installed: pip install '
            '--no-deps digit-interface==0.2.1 && pip install pyudev' in out), out
    assert 'Traceback' not in out
    assert "cannot start: parameter side must be one of left, right, got ''" in \
        nodes.output(no_side)
    assert 'cannot start: parameter rate must be one of 60, 30 Hz at QVGA' in \
        nodes.output(bad_rate)
    assert "cannot start: parameter rate refused: Trying to set parameter 'rate' to '60' of " \
        "type 'INTEGER', expecting type 'DOUBLE' (write a double, e.g. 60.0)" in \
        nodes.output(int_rate)
