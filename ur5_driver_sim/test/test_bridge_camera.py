"""The mujoco bridge renders the wrist camera only for a subscriber, and with ``camera_trigger``
only the frame asked for (unit tests, no graph; the trigger service in the graph:
test_bridge.py)."""

import types

import numpy as np

from builtin_interfaces.msg import Time
from ur5_driver_sim.ur5_bridge import Ur5Bridge

K = dict(width=640, height=480, fx=600.0, fy=600.0, cx=320.0, cy=240.0)


class FakePublisher:
    def __init__(self, subscribers=0):
        self.subscribers = subscribers
        self.sent = []

    def get_subscription_count(self):
        return self.subscribers

    def publish(self, msg):
        self.sent.append(msg)


class FakeCell:
    def __init__(self):
        self.renders = 0

    def camera_intrinsics(self):
        return dict(K)

    def render_camera(self):
        self.renders += 1
        return np.zeros((K['height'], K['width'], 3), np.uint8)


def bridge_with(subscribers, trigger=False):
    return types.SimpleNamespace(cell=FakeCell(), _pub_image=FakePublisher(subscribers),
                                 _pub_info=FakePublisher(), _camera_trigger=trigger,
                                 _camera_requested=False)


def test_no_subscriber_no_render_but_camera_info():
    fake = bridge_with(0)
    Ur5Bridge._publish_camera(fake, Time(sec=3, nanosec=200))
    assert fake.cell.renders == 0 and fake._pub_image.sent == []
    (info,) = fake._pub_info.sent
    assert (info.width, info.height) == (640, 480)
    assert info.header.stamp == Time(sec=3, nanosec=200)
    assert info.header.frame_id == 'camera_color_optical_frame'


def test_a_subscriber_gets_the_frame_and_its_camera_info_with_one_stamp():
    fake = bridge_with(1)
    Ur5Bridge._publish_camera(fake, Time(sec=4, nanosec=0))
    assert fake.cell.renders == 1
    (image,), (info,) = fake._pub_image.sent, fake._pub_info.sent
    assert image.header.stamp == info.header.stamp == Time(sec=4, nanosec=0)
    assert image.header.frame_id == info.header.frame_id
    assert (image.width, image.height) == (info.width, info.height) == (640, 480)


def test_a_triggered_camera_renders_one_due_frame_per_request():
    fake = bridge_with(1, trigger=True)
    for sec in (1, 2):
        Ur5Bridge._publish_camera(fake, Time(sec=sec))
    assert fake.cell.renders == 0 and fake._pub_image.sent == []
    assert len(fake._pub_info.sent) == 2            # camera_info of every due frame
    fake._camera_requested = True                   # what /camera/trigger sets
    for sec in (3, 4):
        Ur5Bridge._publish_camera(fake, Time(sec=sec))
    (image,) = fake._pub_image.sent                 # the first due frame after the request
    assert fake.cell.renders == 1 and image.header.stamp == Time(sec=3)
    assert not fake._camera_requested


def test_a_request_without_a_subscriber_waits_for_one():
    fake = bridge_with(0, trigger=True)
    fake._camera_requested = True
    Ur5Bridge._publish_camera(fake, Time(sec=1))
    assert fake.cell.renders == 0 and fake._camera_requested
    fake._pub_image.subscribers = 1
    Ur5Bridge._publish_camera(fake, Time(sec=2))
    assert fake.cell.renders == 1 and not fake._camera_requested
