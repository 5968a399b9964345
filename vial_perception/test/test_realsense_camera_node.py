"""realsense_camera as a running node, against the fake ``pyrealsense2`` (test/fake_devices).

The installed executable runs with the fake module first on its PYTHONPATH; the fake's
environment variables choose the connected serials, the intrinsics and the faults (its
docstring). The fake's rgb8 frame has red = the column, green = the row and blue = the frame
number, so a published image shows whether the driver kept the orientation and colours.
"""

import os
import pathlib
import threading
import time

import numpy as np
import pytest
from rclpy.qos import QoSProfile, QoSReliabilityPolicy

from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import CameraInfo, Image
from vial_msgs.srv import DetectRack

pytestmark = pytest.mark.ros

FAKES = pathlib.Path(__file__).resolve().parent / 'fake_devices'
RELIABLE = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
W, H = 640, 480
RED = np.round(np.arange(W) * 255.0 / (W - 1)).astype(np.uint8)     # by column
GREEN = np.round(np.arange(H) * 255.0 / (H - 1)).astype(np.uint8)   # by row
SERIAL = '123456789012'


@pytest.fixture
def fake_env(monkeypatch):
    """Put the fake library first on the node processes' PYTHONPATH; returns monkeypatch."""
    monkeypatch.setenv('PYTHONPATH', os.pathsep.join(
        [str(FAKES)] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]))
    for name in list(os.environ):
        if name.startswith('FAKE_RS_'):
            monkeypatch.delenv(name)
    return monkeypatch


class Recorder:
    """Records the messages of one topic: (arrival, message), the newest few kept whole."""

    def __init__(self, node, msg_type, topic):
        self._lock = threading.Lock()
        self.arrivals = []
        self.last = []
        node.create_subscription(msg_type, topic, self._on, RELIABLE)

    def _on(self, msg):
        with self._lock:
            self.arrivals.append(time.monotonic())
            self.last = (self.last + [msg])[-10:]

    def count(self):
        with self._lock:
            return len(self.arrivals)

    def wait(self, count, timeout=15.0):
        """Wait until ``count`` messages have arrived in all; return the newest."""
        deadline = time.monotonic() + timeout
        while self.count() < count:
            if time.monotonic() > deadline:
                pytest.fail(f'{self.count()} of {count} messages within {timeout} s')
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
            pytest.fail(f'no {text!r} in the log (rc {proc.poll()}):\n{out}')
        time.sleep(0.05)


def check_image(msg):
    """The image is the simulated cell's layout and shows the fake's frame the right way."""
    assert (msg.encoding, msg.width, msg.height, msg.step) == ('rgb8', W, H, W * 3)
    assert msg.header.frame_id == 'camera_color_optical_frame' and not msg.is_bigendian
    rgb = np.frombuffer(bytes(msg.data), np.uint8).reshape(H, W, 3)
    np.testing.assert_array_equal(rgb[:, :, 0], np.broadcast_to(RED[None, :], (H, W)))
    np.testing.assert_array_equal(rgb[:, :, 1], np.broadcast_to(GREEN[:, None], (H, W)))
    assert np.all(rgb[:, :, 2] == rgb[0, 0, 2])
    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    assert abs(stamp - time.time()) < 5.0


def test_images_and_camera_info_as_the_simulated_cell_publishes_them(
        nodes, ros_client, fake_env):
    fake_env.setenv('FAKE_RS_SERIALS', f'{SERIAL},999999999999')
    fake_env.setenv('FAKE_RS_INTRINSICS', '612.5,613.5,318.25,244.75')
    fake_env.setenv('FAKE_RS_COEFFS', '0.125,-0.25,0.001,-0.002,0.0625')
    images = Recorder(ros_client.node, Image, '/camera/color/image_raw')
    infos = Recorder(ros_client.node, CameraInfo, '/camera/color/camera_info')
    # An all-digit serial arrives as an integer parameter: accepted.
    proc = nodes.start('vial_perception', 'realsense_camera', params={'serial': SERIAL})
    check_image(images.wait(2))
    infos.wait(2)
    started, n = time.monotonic(), images.count()
    time.sleep(2.0)
    rate = (images.count() - n) / (time.monotonic() - started)
    assert 3.0 <= rate <= 6.5, rate                   # 5 Hz of the 30 Hz stream
    image = images.last[-1]
    info = next(i for i in reversed(infos.last) if i.header == image.header)
    assert (info.width, info.height) == (W, H)
    assert info.distortion_model == 'plumb_bob'
    assert list(info.d) == [0.125, -0.25, 0.001, -0.002, 0.0625]
    assert list(info.k) == [612.5, 0.0, 318.25, 0.0, 613.5, 244.75, 0.0, 0.0, 1.0]
    assert list(info.r) == [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    assert list(info.p) == [612.5, 0.0, 318.25, 0.0, 0.0, 613.5, 244.75, 0.0,
                            0.0, 0.0, 1.0, 0.0]
    for topic in ('/camera/color/image_raw', '/camera/color/camera_info'):
        qos = [i.qos_profile.reliability
               for i in ros_client.node.get_publishers_info_by_topic(topic)]
        assert qos == [QoSReliabilityPolicy.RELIABLE], topic
    out = wait_for_log(nodes, proc, f'RealSense {SERIAL} (Intel RealSense D415) streaming')
    assert 'frames stamped with the device timestamp' in out
    assert proc.poll() is None


def test_images_carry_the_device_stamp_on_the_system_clock_else_the_arrival(
        nodes, ros_client, fake_env):
    """The fake stamps its frames 0.4 s before they are handed over: that stamp is
    published when its domain is the system clock's, the arrival when it is the camera's."""
    ages = []
    ros_client.node.create_subscription(
        Image, '/camera/color/image_raw',
        lambda m: ages.append(time.time() - (m.header.stamp.sec + m.header.stamp.nanosec * 1e-9)),
        RELIABLE)
    fake_env.setenv('FAKE_RS_STAMP_OFFSET', '0.4')
    # Ages at arrival: the device stamp's are 0.4 s and more, the arrival's near 0 (the
    # median: the first images of a new connection may come late on a loaded host).
    for domain, source, low, high in (('global_time', 'device timestamp', 0.39, 0.6),
                                      ('hardware_clock', 'arrival time', -0.01, 0.2)):
        fake_env.setenv('FAKE_RS_TIMESTAMP_DOMAIN', domain)
        ages.clear()
        proc = nodes.start('vial_perception', 'realsense_camera')
        deadline = time.monotonic() + 15
        while len(ages) < 8:
            assert time.monotonic() < deadline, f'no images ({domain}):\n{nodes.output(proc)}'
            time.sleep(0.02)
        got = ages[:]
        assert min(got) >= low and low <= float(np.median(got)) <= high, (domain, got)
        assert f'frames stamped with the {source}' in nodes.output(proc)
        nodes.stop(proc)


def test_the_rack_detector_takes_the_driver_images(nodes, ros_client, fake_env):
    """rack_detector finds nothing wrong with the driver's image and camera_info: its answer
    is about the (synthetic) content, not the format."""
    pub_pose = ros_client.node.create_publisher(
        PoseStamped, '/ur5/tcp_pose', QoSProfile(depth=100,
                                                 reliability=QoSReliabilityPolicy.RELIABLE))
    running = True

    def poses():
        while running:
            msg = PoseStamped()
            msg.header.stamp = ros_client.node.get_clock().now().to_msg()
            msg.header.frame_id = 'base_link'
            msg.pose.position.x, msg.pose.position.z = 0.4, 0.4
            msg.pose.orientation.x, msg.pose.orientation.w = 1.0, 0.0     # looking down
            pub_pose.publish(msg)
            time.sleep(0.01)

    thread = threading.Thread(target=poses, daemon=True)
    thread.start()
    try:
        detect = ros_client.node.create_client(DetectRack, '/rack_detector/detect')
        nodes.start('vial_perception', 'realsense_camera')
        nodes.start('vial_perception', 'rack_detector', params={'companion_timeout': 5.0})
        ros_client.wait_for_service(detect, timeout=60)
        time.sleep(0.5)
        reply = ros_client.call(detect, DetectRack.Request(), timeout=30)
    finally:
        running = False
        thread.join(timeout=5)
    # The detector decoded the image against its camera_info and ran its Hough stage on it.
    assert not reply.success and reply.message.startswith('no rack in view'), reply.message
    message = reply.message.lower()
    for word in ('encoding', 'camera_info', 'no image', ' px', 'tcp_pose', 'step'):
        assert word not in message, reply.message
    assert reply.detection.header.frame_id == 'base_link'


def test_a_missing_camera_keeps_the_node_up_until_it_appears(
        nodes, ros_client, fake_env, tmp_path):
    plugged = tmp_path / 'serials'
    plugged.write_text('111111111111,222222222222')
    fake_env.setenv('FAKE_RS_SERIALS_FILE', str(plugged))
    images = Recorder(ros_client.node, Image, '/camera/color/image_raw')
    proc = nodes.start('vial_perception', 'realsense_camera',
                       params={'serial': f"'{SERIAL}'", 'reconnect_period': 0.3})
    other = nodes.start('vial_perception', 'realsense_camera', '-r', '__node:=other_camera')
    out = wait_for_log(nodes, proc, f'RealSense {SERIAL} is not connected (connected '
                       'RealSense devices: 111111111111 (Intel RealSense D415), 222222222222 '
                       '(Intel RealSense D415)): plug it in, or set the parameter serial to '
                       'one of those; retrying every 0.3 s')
    assert '[ERROR]' in out
    wait_for_log(nodes, other, 'serial is empty but 2 RealSense devices are connected')
    time.sleep(1.0)
    assert proc.poll() is None and other.poll() is None and images.count() == 0
    assert nodes.output(proc).count('is not connected') == 1    # unchanged: not repeated
    plugged.write_text(f'111111111111,222222222222,{SERIAL}')
    check_image(images.wait(2, timeout=10))
    wait_for_log(nodes, proc, f'RealSense {SERIAL} (Intel RealSense D415) streaming')


def test_an_unplugged_camera_goes_silent_and_streams_again_when_back(
        nodes, ros_client, fake_env, tmp_path):
    plugged = tmp_path / 'serials'
    plugged.write_text(SERIAL)
    fake_env.setenv('FAKE_RS_SERIALS_FILE', str(plugged))
    images = Recorder(ros_client.node, Image, '/camera/color/image_raw')
    proc = nodes.start('vial_perception', 'realsense_camera',
                       params={'publish_rate': 0.0, 'frame_timeout': 0.3,
                               'reconnect_period': 0.3})
    images.wait(10)
    plugged.write_text('')
    out = wait_for_log(nodes, proc, f"RealSense {SERIAL} lost: Frame didn't arrive within 300")
    assert '/camera/color/image_raw stopped, restarting every 0.3 s' in out
    wait_for_log(nodes, proc, 'no RealSense device is connected')
    before = images.count()
    time.sleep(1.0)
    assert images.count() == before, 'images were published while unplugged'
    plugged.write_text(SERIAL)
    check_image(images.wait(before + 10, timeout=10))
    assert nodes.output(proc).count(f'RealSense {SERIAL} (Intel RealSense D415) streaming') \
        == 2
    assert proc.poll() is None


def test_frames_of_the_wrong_size_are_dropped(nodes, ros_client, fake_env):
    fake_env.setenv('FAKE_RS_FRAME_SIZE', '320x240')
    images = Recorder(ros_client.node, Image, '/camera/color/image_raw')
    infos = Recorder(ros_client.node, CameraInfo, '/camera/color/camera_info')
    proc = nodes.start('vial_perception', 'realsense_camera')
    wait_for_log(nodes, proc, f'RealSense {SERIAL}: frame dropped, not published (frame is '
                 '320 x 240 px, expected 640 x 480 px)')
    time.sleep(1.0)
    assert images.count() == 0 and infos.count() == 0 and proc.poll() is None
    assert nodes.output(proc).count('frame dropped') == 1


def test_a_missing_library_or_bad_parameter_is_fatal_with_exit_2(nodes, fake_env, tmp_path):
    # The library "not installed", whatever this machine has: a stand-in that fails to import.
    (tmp_path / 'pyrealsense2.py').write_text(
        "raise ModuleNotFoundError(\"No module named 'pyrealsense2'\", name='pyrealsense2')\n")
    fake_env.setenv('PYTHONPATH', os.pathsep.join(
        [str(tmp_path)] + [p for p in os.environ['PYTHONPATH'].split(os.pathsep)
                           if p != str(FAKES)]))
    missing = nodes.start('vial_perception', 'realsense_camera')
    bad_rate = nodes.start('vial_perception', 'realsense_camera', params={'fps': 0})
    bad_serial = nodes.start('vial_perception', 'realsense_camera', params={'serial': 1.5})
    for proc in (missing, bad_rate, bad_serial):
        assert proc.wait(20) == 2
    out = nodes.output(missing)
    assert ('[FATAL]' in out and 'cannot start: pyrealsense2 is not installed: pip install '
            'pyrealsense2==2.59.1.11053' in out), out
    assert 'Traceback' not in out
    assert 'cannot start:' in nodes.output(bad_rate) and 'fps' in nodes.output(bad_rate)
    assert 'cannot start: parameter serial must be a string, got 1.5' in \
        nodes.output(bad_serial)
