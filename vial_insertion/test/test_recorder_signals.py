"""vial_recorder closes its bag on every way it is told to stop, however many signals come.

A recorder started by ``vial_campaign`` gets a parent-death SIGINT when the runner dies, and a
Ctrl-C in a terminal reaches the whole process group: two signals a few milliseconds apart
are the normal case. Each must leave a closed bag (``metadata.yaml``, an MCAP summary) that a
reader with none of our types opens, and the recorder must exit 0.

These pass with the recorder's old signal handling too: the race that lost a bag (a
KeyboardInterrupt landing in the close) was seen only under load in the campaign test. The
mechanism itself, a second signal during a slow close, is tested deterministically in
``vial_common/test/test_node_main.py``, where rclpy's default handling fails it.
"""

import os
import signal
import threading
import time

import pytest

from tool_processes import independent_read

from builtin_interfaces.msg import Time

STARTED = 'recording'   # the recorder's log line once its bag is open and subscribed
PUBLISHED = 20          # /clock messages recorded before the signals


def wait_for(nodes, proc, text, timeout=30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in nodes.output(proc):
            return
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    pytest.fail(f'no {text!r} from the recorder:\n{nodes.output(proc)}')


@pytest.mark.parametrize('signals', [
    (signal.SIGINT,),
    (signal.SIGTERM,),
    (signal.SIGINT, signal.SIGINT, signal.SIGTERM),      # Ctrl-C, parent death, a manager
], ids=['sigint', 'sigterm', 'three-at-once'])
def test_the_recorder_closes_its_bag_on_signals(nodes, ros_client, tmp_path, signals,
                                                busy_core):
    from rclpy.qos import QoSProfile, QoSReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from std_srvs.srv import Trigger
    bag = tmp_path / 'bag'
    proc = nodes.start('vial_insertion', 'vial_recorder',
                       params={'output': str(bag), 'expect': "['/clock']"})
    wait_for(nodes, proc, STARTED)
    publisher = ros_client.node.create_publisher(
        Clock, '/clock', QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE))
    status = ros_client.node.create_client(Trigger, '/vial_recorder/status')
    ros_client.wait_for_service(status)
    deadline = time.monotonic() + 20.0
    while not ros_client.call(status, Trigger.Request()).success:
        assert time.monotonic() < deadline, 'the recorder never matched the /clock publisher'
        time.sleep(0.1)
    for i in range(PUBLISHED):
        publisher.publish(Clock(clock=Time(sec=i)))
    while f'recording to {bag}: {PUBLISHED} messages' not in \
            ros_client.call(status, Trigger.Request()).message:
        assert time.monotonic() < deadline, 'the recorder did not get every message'
        time.sleep(0.05)
    # The signals land while messages keep coming (a campaign's recorder is never idle).
    streaming = threading.Event()

    def stream():
        i = PUBLISHED
        while not streaming.is_set():
            publisher.publish(Clock(clock=Time(sec=i)))
            i += 1
            time.sleep(0.001)
    streamer = threading.Thread(target=stream)
    streamer.start()
    try:
        time.sleep(0.2)
        for signum in signals:
            os.kill(proc.pid, signum)
            time.sleep(0.002)
        returncode = proc.wait(15.0)
    finally:
        streaming.set()
        streamer.join()
    assert returncode == 0, nodes.output(proc)
    out = nodes.output(proc)
    assert 'closed' in out, out
    assert 'Traceback' not in out and 'KeyboardInterrupt' not in out, out
    assert (bag / 'metadata.yaml').is_file()
    counts = independent_read(bag)
    assert counts['/clock'] >= PUBLISHED, counts
    assert sum(counts.values()) == counts['/clock'], counts
