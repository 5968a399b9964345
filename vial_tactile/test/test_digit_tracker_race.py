"""The tracker's capture heartbeats when its two sensors' frames cross, in one process.

Each DIGIT's frames arrive on a thread of their own (``vial_common.polled``), and a frame
decides its lockstep heartbeat under the tracker's lock but publishes it after. Here the
interleaving that the node tests cannot force is forced: the right sensor's frame decides an
armed heartbeat (the capture still needs the left's), and before it publishes, the left
sensor's frame completes the capture and releases both topics. The late armed heartbeat must
not follow the release: it would arm the bridge's gate again on a tracker that acknowledges
nothing more, and the bridge would hold simulated time until it dropped the tracker (seen
under load: a trial ended in an error before its pick).
"""

import time

import pytest
import rclpy

from sensor_msgs.msg import Image

from vial_tactile.digit_tracker import DigitTracker, ENCODING


@pytest.fixture
def tracker(tmp_path):
    # rclpy's default context (every other test's node has a context of its own): the node
    # is built as the executable builds it, and its frame callback called here directly.
    rclpy.init(args=['--ros-args', '-p',
                     f'calibration_file:={tmp_path / "no_calibration.yaml"}'])
    node = None
    try:
        node = DigitTracker()
        yield node
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.shutdown()


def _frame(node, sensor, seconds):
    width, height = node._p['image_width'], node._p['image_height']
    msg = Image(width=width, height=height, encoding=ENCODING, step=3 * width)
    msg.data = bytes(3 * width * height)
    msg.header.stamp.sec = int(seconds)
    msg.header.stamp.nanosec = int((seconds % 1.0) * 1e9)
    msg.header.frame_id = f'digit_{sensor}'
    return msg


def test_a_late_armed_capture_heartbeat_never_follows_the_release(tracker):
    sent = []
    tracker._pub_heartbeat.publish = lambda msg: sent.append((msg.topic, msg.armed))
    left, right = tracker._sensors['left'], tracker._sensors['right']
    with tracker._lock:
        job, reason = tracker._start_job('reference', ['left', 'right'], 2)
    assert reason is None
    t = time.time() + 10.0          # after the request (a reference takes no older frame)
    tracker._on_frame(left, _frame(tracker, 'left', t))
    tracker._on_frame(right, _frame(tracker, 'right', t))
    tracker._on_frame(right, _frame(tracker, 'right', t + 0.0167))   # right has its two

    crossing = {'done': False}
    publish_contact = tracker._pub_contact.publish

    def contact_then_left(msg):
        publish_contact(msg)
        # The right frame below has decided its armed heartbeat and released the lock: the
        # left one, on its own thread, completes the capture now.
        if msg.sensor == 'right' and not crossing['done']:
            crossing['done'] = True
            tracker._on_frame(left, _frame(tracker, 'left', t + 0.0167))

    tracker._pub_contact.publish = contact_then_left
    # A third right frame: the job still reads right (the left's second is missing) when it
    # decides; the left's completes the job before it publishes.
    tracker._on_frame(right, _frame(tracker, 'right', t + 0.0333))
    assert crossing['done'] and job.done.is_set()
    release = sent.index((right.topic, False))
    assert (left.topic, False) in sent[release - 1:release + 2]
    # Nothing armed after the release.
    assert not any(armed for _, armed in sent[release:]), sent
