r"""realsense_camera with a real RealSense (the D415): opt-in, like the UR driver's tests.

Run with the camera plugged in and pyrealsense2 installed (README, "The real cell's sensor
drivers"):

    VIAL_HARDWARE_TESTS=1 VIAL_REALSENSE_SERIAL=<serial> \
        pytest vial_perception/test/test_realsense_camera_hardware.py -s

It checks the stream against the simulated cell's (rgb8 640 x 480, camera_info of the same
size and stamp from the device's intrinsics, frame_id, 5 Hz, fresh system-clock stamps) and
saves one image to out/hardware/realsense_<serial>.png.
"""

import os
import pathlib
import threading
import time

import cv2
import numpy as np
import pytest
from rclpy.qos import QoSProfile, QoSReliabilityPolicy

from sensor_msgs.msg import CameraInfo, Image

SERIAL = os.environ.get('VIAL_REALSENSE_SERIAL', '')
OUT = pathlib.Path(__file__).resolve().parents[2] / 'out' / 'hardware'

pytestmark = [
    pytest.mark.hardware, pytest.mark.ros,
    pytest.mark.skipif(os.environ.get('VIAL_HARDWARE_TESTS') != '1' or not SERIAL,
                       reason='needs a real RealSense: set VIAL_HARDWARE_TESTS=1 and '
                       'VIAL_REALSENSE_SERIAL=<its serial>'),
]


def test_a_real_realsense_streams_as_the_simulated_cell(nodes, ros_client):
    got = {'image': [], 'info': []}
    lock = threading.Lock()
    qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
    for key, msg_type, topic in (('image', Image, '/camera/color/image_raw'),
                                 ('info', CameraInfo, '/camera/color/camera_info')):
        def on_msg(msg, key=key):
            with lock:
                got[key].append((time.time(), msg))
        ros_client.node.create_subscription(msg_type, topic, on_msg, qos)
    # Quoted: an all-digit serial stays a string.
    proc = nodes.start('vial_perception', 'realsense_camera', params={'serial': f"'{SERIAL}'"})
    deadline = time.monotonic() + 30
    while len(got['image']) < 3:
        assert proc.poll() is None, nodes.output(proc)
        assert time.monotonic() < deadline, 'no images in 30 s:\n' + nodes.output(proc)
        time.sleep(0.05)
    with lock:
        n, t0 = len(got['image']), time.monotonic()
    time.sleep(3.0)
    with lock:
        rate = (len(got['image']) - n) / (time.monotonic() - t0)
        arrival, image = got['image'][-1]
        infos = [m for _, m in got['info']]
    assert 4.0 <= rate <= 6.0, f'{rate:.1f} Hz, expected 5'
    assert (image.encoding, image.width, image.height, image.step) == ('rgb8', 640, 480, 1920)
    assert image.header.frame_id == 'camera_color_optical_frame'
    age = arrival - (image.header.stamp.sec + image.header.stamp.nanosec * 1e-9)
    assert -0.01 <= age <= 0.3, f'image {age:.3f} s old at arrival'
    info = next(m for m in reversed(infos) if m.header == image.header)
    assert (info.width, info.height) == (640, 480)
    fx, fy, cx, cy = info.k[0], info.k[4], info.k[2], info.k[5]
    # A D415 colour camera at 640 x 480: about 615 px focal length, centre near the middle.
    assert 500 < fx < 700 and 500 < fy < 700 and 280 < cx < 360 and 200 < cy < 280, info.k
    assert info.distortion_model == 'plumb_bob' and len(info.d) == 5
    rgb = np.frombuffer(bytes(image.data), np.uint8).reshape(480, 640, 3)
    assert rgb.std() > 2.0, 'a flat image: is the lens covered?'
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f'realsense_{SERIAL}.png'
    cv2.imwrite(str(path), rgb[:, :, ::-1])
    print(f'\nsaved an image of RealSense {SERIAL} to {path} ({rate:.1f} Hz, fx {fx:.1f})')
