r"""digit_driver with a real DIGIT: opt-in, like the UR driver's integration tests.

Run with a DIGIT plugged in and digit-interface installed (README, "The real cell's sensor
drivers"):

    VIAL_HARDWARE_TESTS=1 VIAL_DIGIT_SERIAL=D20001 \
        pytest vial_tactile/test/test_digit_driver_hardware.py -s

It checks the stream against the simulated cell's (rgb8 320 x 240, frame_id, 60 Hz, fresh
system-clock stamps, a live image) and saves one frame to out/hardware/digit_<serial>.png:
look at it with a vial pressed on the gel to check the orientation (DESIGN's convention,
ur5_driver_sim digit_render: columns across the pad, rows along it, down), and set
rotate_180 if it is upside down.
"""

import os
import pathlib
import threading
import time

import cv2
import numpy as np
import pytest
from rclpy.qos import QoSProfile, QoSReliabilityPolicy

from sensor_msgs.msg import Image

SERIAL = os.environ.get('VIAL_DIGIT_SERIAL', '')
OUT = pathlib.Path(__file__).resolve().parents[2] / 'out' / 'hardware'

pytestmark = [
    pytest.mark.hardware, pytest.mark.ros,
    pytest.mark.skipif(os.environ.get('VIAL_HARDWARE_TESTS') != '1' or not SERIAL,
                       reason='needs a real DIGIT: set VIAL_HARDWARE_TESTS=1 and '
                       'VIAL_DIGIT_SERIAL=<its serial>'),
]


def test_a_real_digit_streams_as_the_simulated_cell(nodes, ros_client):
    frames = []
    lock = threading.Lock()

    def on_frame(msg):
        with lock:
            frames.append((time.time(), msg))

    ros_client.node.create_subscription(
        Image, '/digit/left/image_raw', on_frame,
        QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE))
    proc = nodes.start('vial_tactile', 'digit_driver', params={'side': 'left', 'serial': SERIAL})
    deadline = time.monotonic() + 20
    while len(frames) < 30:
        assert proc.poll() is None, nodes.output(proc)
        assert time.monotonic() < deadline, 'no frames in 20 s:\n' + nodes.output(proc)
        time.sleep(0.05)
    with lock:
        n, t0 = len(frames), time.monotonic()
    time.sleep(2.0)
    with lock:
        rate = (len(frames) - n) / (time.monotonic() - t0)
        arrival, msg = frames[-1]
    assert 45.0 <= rate <= 65.0, f'{rate:.1f} Hz, expected 60'
    assert (msg.encoding, msg.width, msg.height, msg.step) == ('rgb8', 320, 240, 960)
    assert msg.header.frame_id == 'digit_left'
    age = arrival - (msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
    assert -0.01 <= age <= 0.2, f'frame {age:.3f} s old at arrival'
    rgb = np.frombuffer(bytes(msg.data), np.uint8).reshape(240, 320, 3)
    assert rgb.std() > 2.0, 'a flat image: are the LEDs on?'
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f'digit_{SERIAL}.png'
    cv2.imwrite(str(path), rgb[:, :, ::-1])
    print(f'\nsaved a frame of DIGIT {SERIAL} to {path} ({rate:.1f} Hz)')
