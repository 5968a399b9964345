"""ur5_bridge with DIGIT fingertips: both sensors' frames at 60 Hz of simulated time, lockstep."""

import threading
import time

import numpy as np
import pytest
import rclpy
from vial_common.executors import QueueAwareExecutor
from rclpy.qos import QoSProfile, QoSReliabilityPolicy

from sensor_msgs.msg import Image
from vial_msgs.msg import MonitorHeartbeat, SceneTruth
from vial_msgs.srv import Gripper

from ur5_driver_sim.cell_client import CellClient
from bridge_up import bridge_up
from ur5_driver_sim.scenario import load_scenario
from ur5_driver_sim.bridge_messages import seconds_of

pytestmark = pytest.mark.ros

TOPICS = ('/digit/left/image_raw', '/digit/right/image_raw')
RELIABLE = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)


def _rgb(msg):
    return np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.width, 3)


def test_rubber_fingertips_publish_no_digit_frames(nodes):
    # First in this module: the DIGIT bridge below is not up yet, so this one is alone.
    proc = nodes.start('ur5_driver_sim', 'ur5_bridge', '-r', '__node:=ur5_bridge_rubber',
                       params={'real_time_factor': 0.0, 'camera_rate': 1.0})
    client = CellClient('rubber_digit_test_client')
    try:
        client.wait_ready(timeout=60)
        received = []
        for topic in TOPICS:
            client.node.create_subscription(Image, topic, received.append, RELIABLE)
        t = client.sim_time()
        client.latest('tcp', newer_than=t + 0.5, timeout=30)
        assert received == []
        for topic in TOPICS:
            assert client.node.get_publishers_info_by_topic(topic) == [], topic
        published = [n for n, _ in
                     client.node.get_publisher_names_and_types_by_node('ur5_bridge_rubber', '/')]
        assert '/joint_states' in published
        assert not any(n.startswith('/digit') for n in published), published
    finally:
        client.close()
    assert proc.poll() is None, nodes.output(proc)


@pytest.fixture(scope='module')
def bridge(module_nodes):
    """One bridge with DIGIT fingertips, as fast as the host allows, camera slowed down."""
    params = {'real_time_factor': 0.0, 'camera_rate': 1.0, 'seed': 3,
              'scene.gripper.fingertips': 'digit'}
    with bridge_up(module_nodes, 'digit_bridge_test_client', params,
                   clean_log=True) as (client, proc):
        yield client, proc, module_nodes


@pytest.fixture
def cell(bridge):
    client, proc, procs = bridge
    response = client.reset(7)
    assert response.success, response.message
    yield client
    assert proc.poll() is None, 'the bridge died:\n' + procs.output(proc)


class DigitMonitor:
    """A lockstep monitor of both DIGIT topics, as digit_tracker is: it reads every frame
    reliably and acknowledges each with a heartbeat; ``hold`` stops the acknowledgements."""

    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('digit_lockstep_monitor', context=self.context)
        self.frames = {topic: [] for topic in TOPICS}
        self.hold = threading.Event()
        self.armed = False
        self._lock = threading.Lock()
        self._beat = self.node.create_publisher(MonitorHeartbeat, '/monitors/heartbeat', 100)
        for topic in TOPICS:
            self.node.create_subscription(
                Image, topic, lambda msg, t=topic: self._on(t, msg), RELIABLE)
        self._executor = QueueAwareExecutor(num_threads=2, context=self.context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._executor.spin, daemon=True)
        self._thread.start()

    def _heartbeat(self, topic, stamp, armed):
        msg = MonitorHeartbeat(monitor='digit_lockstep_monitor', topic=topic, armed=armed)
        msg.header.stamp = stamp
        self._beat.publish(msg)

    def _on(self, topic, msg):
        with self._lock:
            self.frames[topic].append(msg)
            if self.armed and not self.hold.is_set():
                self._heartbeat(topic, msg.header.stamp, True)

    def arm(self, timeout=20.0):
        """Arm on both topics once a frame of each has arrived (acknowledging it)."""
        deadline = time.monotonic() + timeout
        while not all(self.frames.values()):
            assert time.monotonic() < deadline, 'no DIGIT frames reached the monitor'
            time.sleep(0.01)
        with self._lock:
            self.armed = True
            for topic in TOPICS:
                self._heartbeat(topic, self.frames[topic][-1].header.stamp, True)

    def stamps(self, topic):
        with self._lock:
            return [seconds_of(m.header.stamp) for m in self.frames[topic]]

    def close(self):
        with self._lock:
            self.armed = False
            for topic in TOPICS:
                if self.frames[topic]:
                    self._heartbeat(topic, self.frames[topic][-1].header.stamp, False)
        time.sleep(0.2)
        self._executor.shutdown(timeout_sec=5)
        self._thread.join(timeout=5)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def test_digit_frames_stream_at_60_hz_and_hold_the_simulation(cell):
    monitor = DigitMonitor()
    try:
        monitor.arm()
        # Frames published before the bridge had the arming heartbeat may be dropped by a
        # reader that falls behind (keep-last); count from a moment when it surely had it.
        time.sleep(1.0)
        start = max(monitor.stamps(TOPICS[0])[-1], monitor.stamps(TOPICS[1])[-1])
        deadline = time.monotonic() + 60
        while min(monitor.stamps(t)[-1] for t in TOPICS) < start + 2.0:
            assert time.monotonic() < deadline, 'DIGIT frames stopped coming'
            time.sleep(0.01)
        # Held: the simulation may not pass an unacknowledged frame.
        monitor.hold.set()
        time.sleep(0.3)
        held = [monitor.stamps(t)[-1] for t in TOPICS]
        clock = cell.sim_time()
        time.sleep(0.5)
        assert cell.sim_time() == clock
        assert [monitor.stamps(t)[-1] for t in TOPICS] == held
        assert clock <= max(held) + 0.0081
    finally:
        monitor.close()
    window = (start, start + 2.0)
    seen = {}
    for topic in TOPICS:
        stamps = np.array([s for s in monitor.stamps(topic) if window[0] <= s < window[1]])
        seen[topic] = stamps
        # Every frame arrived (lockstep), 60 a simulated second: at the first 8 ms control tick
        # at or after each 1/60 s, so 16 or 24 ms apart.
        assert 119 <= len(stamps) <= 121, len(stamps)
        steps = np.round(np.diff(stamps) * 1000).astype(int)
        assert set(steps.tolist()) <= {16, 24}, sorted(set(steps.tolist()))
    np.testing.assert_array_equal(seen[TOPICS[0]], seen[TOPICS[1]])
    for topic, name in zip(TOPICS, ('left', 'right')):
        msg = monitor.frames[topic][-1]
        assert msg.header.frame_id == f'digit_{name}'
        assert (msg.width, msg.height, msg.encoding, msg.step) == (320, 240, 'rgb8', 960)
        assert len(msg.data) == 320 * 240 * 3
    # After the monitor disarmed, the simulation runs on.
    t = cell.sim_time()
    cell.latest('tcp', newer_than=t + 0.2, timeout=30)


def test_a_grasped_vial_shows_as_a_band_in_both_frames(cell):
    frames = {}
    subs = [cell.node.create_subscription(
        Image, topic, lambda m, t=topic: frames.__setitem__(t, m), RELIABLE)
        for topic in TOPICS]
    try:
        def fresh(after):
            deadline = time.monotonic() + 30
            while not all(t in frames and seconds_of(frames[t].header.stamp) > after
                          for t in TOPICS):
                assert time.monotonic() < deadline, 'no fresh DIGIT frames'
                time.sleep(0.01)
            return {t: _rgb(frames[t]).astype(float) for t in TOPICS}

        opened = fresh(cell.sim_time())
        scenario = load_scenario('reference')
        truth = cell.latest('truth', timeout=10)
        vial = truth.vial_pose.position
        grasp = cell.tcp_matrix()
        grasp[:3, 3] = (vial.x, vial.y, vial.z + scenario['vial']['height']
                        - scenario['vial']['nominal_grasp_depth'])
        above = grasp.copy()
        above[2, 3] += 0.06
        assert cell.gripper(Gripper.Request.COMMAND_OPEN).success
        assert cell.move(above, 0.25, 1.0).success
        assert cell.move(grasp, 0.05, 0.5).success
        closed = cell.gripper(Gripper.Request.COMMAND_CLOSE)
        assert closed.success and closed.object_detected, closed.message
        lifted = grasp.copy()
        lifted[2, 3] += 0.02
        assert cell.move(lifted, 0.05, 0.5).success
        t = cell.sim_time()
        assert cell.latest('truth', newer_than=t, timeout=10).vial_state == \
            SceneTruth.VIAL_IN_GRASP
        pressed = fresh(cell.sim_time())
        peaks = []
        for topic in TOPICS:
            change = np.abs(pressed[topic] - opened[topic]).mean(axis=(0, 2))
            # A bright band across the whole image height, far above the noise.
            assert change.max() > 40.0, (topic, change.max())
            band = change > 0.5 * change.max()
            assert 40 < band.sum() < 200, (topic, band.sum())
            rows = np.abs(pressed[topic] - opened[topic]).mean(axis=2)[:, band].mean(axis=1)
            assert rows.min() > 20.0, (topic, rows.min())
            peaks.append(np.average(np.arange(320), weights=np.where(band, change, 0.0)))
        # The two pads face each other: their images are mirrored about the centre column.
        assert abs((peaks[0] + peaks[1]) - 319.0) < 10.0, peaks
    finally:
        for sub in subs:
            cell.node.destroy_subscription(sub)


def test_an_advance_of_digit_frames_holds_on_the_tick_of_the_last(bridge):
    # /sim/advance digit_frames (the orchestrator's in-hand position reads a frame at a
    # time): held time runs until that many more frames of both DIGITs are out, and holds on
    # the tick of the last, whose frames every reader then has.
    client, proc, procs = bridge
    stamps = {topic: [] for topic in TOPICS}
    subs = [client.node.create_subscription(
        Image, topic, lambda m, t=topic: stamps[t].append(seconds_of(m.header.stamp)),
        QoSProfile(depth=50, reliability=QoSReliabilityPolicy.RELIABLE)) for topic in TOPICS]
    try:
        assert client.reset(7, hold=True).success
        time.sleep(0.5)                             # matched; held: no frame falls due
        start = seconds_of(client.scene().header.stamp)
        answer = client.advance(digit_frames=3)
        assert answer.success, answer.message
        held = seconds_of(answer.stamp)
        deadline = time.monotonic() + 10.0
        while min(len([s for s in v if s > start]) for v in stamps.values()) < 3:
            assert time.monotonic() < deadline, stamps
            time.sleep(0.01)
        time.sleep(0.3)
        for topic in TOPICS:
            after = [s for s in stamps[topic] if s > start]
            # Three frames, 16 or 24 ms apart, the last on the held tick; none after it.
            assert len(after) == 3 and after[-1] == pytest.approx(held, abs=1e-9), after
        assert seconds_of(client.scene().header.stamp) == pytest.approx(held, abs=1e-9)
    finally:
        for sub in subs:
            client.node.destroy_subscription(sub)
        assert client.hold(False).success
    assert proc.poll() is None, procs.output(proc)
