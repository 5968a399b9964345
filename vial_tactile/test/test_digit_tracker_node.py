"""digit_tracker as a running node: tracking, bad input, calibration, the tactile stop.

The test plays the simulated cell: it publishes ``/clock`` and both DIGIT streams, rendered
by ``ur5_driver_sim.digit_render`` from a 15 mm vial pressed 0.4 mm into the gel at a known
offset (the right sensor faces the left one, so it sees the offset mirrored). The node runs
with ``use_sim_time``: simulated time keeps running while a sensor is silent, as the bridge's
``/clock`` does, which is what the silence test needs.
"""

import array
import math
import os
import pathlib
import threading
import time

import numpy as np
import pytest
import yaml

from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.qos import QoSProfile

from builtin_interfaces.msg import Time
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image
from std_srvs.srv import SetBool, Trigger
from ur5_driver_sim.digit_render import DigitRenderer
from ur5_driver_sim.sim_clock import LockstepGate
from vial_msgs.msg import ContactEvent, MonitorHeartbeat, TactileContact
from vial_msgs.srv import CalibrateTactile

from vial_tactile.digit_tracker import PARAMETERS

pytestmark = pytest.mark.ros

SENSORS = ('left', 'right')
TOPICS = {s: f'/digit/{s}/image_raw' for s in SENSORS}
TICK = 0.005            # [s] simulated time per /clock message
FRAME_PERIOD = 1 / 30   # [s] simulated; the real DIGIT streams at 60 Hz, half is enough here
VIAL_RADIUS = 0.0075    # [m]
PRESS = 0.0004          # [m] gel indentation of a firm grasp
OK = TactileContact.STATUS_OK
HOLD_TIMEOUT = 6.0      # [s wall] longest the fake cell holds its clock for the node
CONFIG = pathlib.Path(__file__).resolve().parents[1] / 'config' / 'digit_tracker.yaml'


def _seconds(stamp):
    return stamp.sec + stamp.nanosec * 1e-9


def _stamp(seconds):
    sec = int(seconds)
    return Time(sec=sec, nanosec=int(round((seconds - sec) * 1e9)) % 1_000_000_000)


class FakeCell:
    """Simulated time and two DIGIT streams; ``set`` changes what each sensor shows.

    A sensor's scene is None (nothing touching), a vial offset in metres (pressed), a pair
    (offset, top row) for a vial whose top edge lies inside the image at that row (the band
    ends there), 'silent' (no frames), 'small' (a 100x100 frame) or 'bgr8' (the right size,
    wrong encoding). Time is held in lockstep with armed monitors by the bridge's own
    ``LockstepGate``, as ur5_bridge does, so the heartbeats are checked against the real
    gate. With ``hold`` set it also waits, after each frame, for the node's TactileContact
    of it: the node clock then never runs ahead of the node's work, so a loaded host (other
    test sessions share these 2 cores) cannot make a sensor look silent when it is not.
    """

    def __init__(self, node):
        self._clock = node.create_publisher(Clock, '/clock', 10)
        # Reliable, as ur5_bridge publishes the DIGIT frames.
        self._pubs = {s: node.create_publisher(Image, TOPICS[s], QoSProfile(depth=10))
                      for s in SENSORS}
        self._render = {s: DigitRenderer(seed=k + 11) for k, s in enumerate(SENSORS)}
        self._lock = threading.Lock()
        self._scene = {s: None for s in SENSORS}
        self._depth = {}
        self.t = 100.0
        self.last_sent = {s: None for s in SENSORS}
        self.gate = LockstepGate(timeout=2.0)
        self.lockstep_timeouts = 0
        self.hold = False
        self.hold_timeouts = 0
        self._answered = {s: -1.0 for s in SENSORS}
        self._sprint = None
        self._next_frame = self.t
        self._running = True
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def run_for(self, seconds, timeout=20.0):
        """Wait until ``seconds`` of simulated time have passed."""
        end = self.t + seconds
        deadline = time.monotonic() + timeout
        while self.t < end:
            if time.monotonic() > deadline:
                pytest.fail(f'simulated time did not advance {seconds} s in {timeout} s')
            time.sleep(0.005)

    def sprint(self, seconds, late, lag):
        """Run ``seconds`` of simulated time at once, as a free-running bridge does until an
        armed heartbeat reaches it: no wait for the monitors or the node, /clock ahead of the
        node's work. Every frame of sensor ``late`` reaches the node ``lag`` s of wall time
        after the sprint (one 230 kB stream behind the other). Return once all are sent."""
        done = threading.Event()
        with self._lock:
            self._sprint = (seconds, late, lag, done)
        assert done.wait(20.0), 'the sprint did not run'

    def _run_sprint(self, seconds, late, lag, done):
        end = self.t + seconds
        held = []
        while self.t < end - 1e-9:
            now, frames = self._tick()
            for sensor, msg in frames:
                if sensor == late:
                    held.append(msg)
                else:
                    self._pubs[sensor].publish(msg)
                    self.last_sent[sensor] = now
        time.sleep(lag)
        for msg in held:
            self._pubs[late].publish(msg)
            self.last_sent[late] = _seconds(msg.header.stamp)
        done.set()

    def _frames(self, now, scene):
        """The (sensor, Image) of each publishing sensor at ``now``, noted in the gate."""
        out = []
        for sensor in (s for s in SENSORS if scene[s] != 'silent'):
            encoding, frame = self._frame(sensor, scene[sensor])
            msg = Image(height=frame.shape[0], width=frame.shape[1],
                        encoding=encoding, step=frame.shape[1] * 3)
            msg.header.stamp = _stamp(now)
            msg.header.frame_id = f'digit_{sensor}'
            msg.data = array.array('B', frame.tobytes())
            with self._lock:
                self.gate.published(TOPICS[sensor], now)
            out.append((sensor, msg))
        return out

    def set(self, **scene):
        """Change the scenes; return the simulated time from which frames show them."""
        with self._lock:
            self._scene.update(scene)
            return self.t

    def _frame(self, sensor, scene):
        if scene == 'small':
            return 'rgb8', np.zeros((100, 100, 3), np.uint8)
        if scene is None or scene == 'bgr8':
            return ('bgr8' if scene else 'rgb8'), self._render[sensor].render()
        offset, top = scene if isinstance(scene, tuple) else (scene, 0)
        # The right pad faces the left one: the same offset appears mirrored on it.
        offset = offset if sensor == 'left' else -offset
        key = (sensor, offset, top)
        if key not in self._depth:
            depth = self._render[sensor].indentation_for_cylinder(
                offset, 0.0, PRESS, VIAL_RADIUS)
            depth[:top] = 0.0            # above the vial's top edge nothing presses the gel
            self._depth[key] = depth
        return 'rgb8', self._render[sensor].render(self._depth[key])

    def heartbeat(self, msg):
        """Feed a MonitorHeartbeat to the lockstep gate."""
        with self._lock:
            self.gate.heartbeat(msg.monitor, msg.topic, _seconds(msg.header.stamp), msg.armed)

    def contact(self, msg):
        """Note that the node answered a frame (for ``hold``)."""
        if msg.status != TactileContact.STATUS_SENSOR_SILENT:
            with self._lock:
                self._answered[msg.sensor] = _seconds(msg.header.stamp)

    def _wait_for_node(self, now, sent):
        # Well below the node's 10 s wall-silence limit of these tests, well above any pause a
        # loaded CI host gives it (2 s was once too short: the clock then ran on and the node
        # rightly reported a sensor silent).
        deadline = time.monotonic() + HOLD_TIMEOUT
        while self._running and self.hold:
            with self._lock:
                if all(self._answered[s] >= now - 1e-9 for s in sent):
                    return
            if time.monotonic() > deadline:
                self.hold_timeouts += 1
                return
            time.sleep(0.0005)

    def _wait_for_monitors(self):
        deadline = time.monotonic() + HOLD_TIMEOUT
        while self._running:
            with self._lock:
                if not self.gate.blocking():
                    return
            if time.monotonic() > deadline:
                self.lockstep_timeouts += 1
                return
            time.sleep(0.0005)

    def _run(self):
        while self._running:
            with self._lock:
                sprint, self._sprint = self._sprint, None
            if sprint is not None:
                self._run_sprint(*sprint)
                continue
            self._wait_for_monitors()
            now, frames = self._tick()
            for sensor, msg in frames:
                self._pubs[sensor].publish(msg)
                self.last_sent[sensor] = now
            self._wait_for_node(now, [sensor for sensor, _ in frames])
            time.sleep(TICK)

    def _tick(self):
        """Advance one tick and publish /clock; return (now, the frames due: (sensor, Image))."""
        with self._lock:
            self.t += TICK
            now, scene = self.t, dict(self._scene)
        self._clock.publish(Clock(clock=_stamp(now)))
        if now < self._next_frame:
            return now, []
        self._next_frame += FRAME_PERIOD
        return now, self._frames(now, scene)

    def close(self):
        """Stop the streams and the clock."""
        self._running = False
        self._thread.join(timeout=5)


class Recorder:
    """Collects messages of one topic with their arrival time."""

    def __init__(self, node, msg_type, topic, group, hook=None):
        self._lock = threading.Lock()
        self._hook = hook
        self.items = []
        node.create_subscription(msg_type, topic, self._on, QoSProfile(depth=500),
                                 callback_group=group)

    def _on(self, msg):
        if self._hook is not None:
            self._hook(msg)
        with self._lock:
            self.items.append((time.monotonic(), msg))

    def snapshot(self):
        """Return the (arrival time, message) pairs so far."""
        with self._lock:
            return list(self.items)

    def wait(self, pred, timeout=10.0, what='a message'):
        """Return the first message matching ``pred``, failing after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            items = self.snapshot()
            for _, msg in items[seen:]:
                if pred(msg):
                    return msg
            seen = len(items)
            time.sleep(0.01)
        pytest.fail(f'no {what} within {timeout} s (last: {items[-1][1] if items else None})')


class FakeStop:
    """A /ur5/stop server that answers after a short delay and counts the calls."""

    def __init__(self, node, group, delay=0.05):
        self.calls = []
        self._delay = delay
        node.create_service(Trigger, '/ur5/stop', self._on, callback_group=group)

    def _on(self, request, response):
        called = time.monotonic()
        time.sleep(self._delay)
        response.success = True
        response.message = 'stopped (fake)'
        self.calls.append((called, time.monotonic()))
        return response


class Harness:
    """The test's side of the graph: cell, recorders, service clients."""

    def __init__(self, ros_client):
        self.ros = ros_client
        node = ros_client.node
        group = ReentrantCallbackGroup()
        self.cell = FakeCell(node)
        self.held_from = math.inf
        self.contacts = Recorder(node, TactileContact, '/tactile/contact', group,
                                 hook=self.cell.contact)
        self.beats = Recorder(node, MonitorHeartbeat, '/monitors/heartbeat', group,
                              hook=self.cell.heartbeat)
        self.events = Recorder(node, ContactEvent, '/digit_tracker/contact', group)
        self.clients = {}
        for name, srv in (('capture_reference', Trigger), ('set_neutral', Trigger),
                          ('arm', SetBool), ('capture_calibration_sample', Trigger),
                          ('calibrate', CalibrateTactile)):
            self.clients[name] = node.create_client(srv, f'/digit_tracker/{name}',
                                                    callback_group=group)

    def start(self, nodes, tmp_path, **params):
        """Start digit_tracker; return once it answers frames of both sensors.

        The wall-clock silence limit is raised from its 1 s: on a loaded host this process (the
        cell: rendering, the executor, the test) can pause for over a second, and the node
        would rightly take that for a dead bridge. Silence is tested in simulated time.
        """
        values = {'use_sim_time': True, 'calibration_file': str(tmp_path / 'digit_cal.yaml'),
                  'wall_silence_timeout': 10.0, 'stop_timeout': 10.0}
        values.update(params)
        proc = nodes.start('vial_tactile', 'digit_tracker', params=values)
        for client in self.clients.values():
            self.ros.wait_for_service(client, timeout=30.0)
        since = self.cell.t
        for sensor in SENSORS:
            self.contact(sensor, since, timeout=30.0)
        self.cell.hold = True
        self.held_from = self.cell.t
        return proc

    def stop(self, nodes, proc):
        """Stop a digit_tracker started by ``start``."""
        self.cell.hold = False
        nodes.stop(proc)

    def call(self, name, request=None, **fields):
        """Call /digit_tracker/<name> and return the response."""
        client = self.clients[name]
        if request is None:
            request = client.srv_type.Request(**fields)
        return self.ros.call(client, request, timeout=20.0)

    def contact(self, sensor, since, pred=lambda m: True, timeout=10.0, what=None):
        """The first contact message of ``sensor`` stamped after ``since`` matching ``pred``."""
        return self.contacts.wait(
            lambda m: m.sensor == sensor and _seconds(m.header.stamp) > since + 1e-6
            and pred(m), timeout, what or f'{sensor} contact message')

    def settle(self, **scene):
        """Set the scene and wait until both sensors have shown it; return its start time."""
        since = self.cell.set(**scene)
        for sensor in SENSORS:
            self.contact(sensor, since, lambda m: m.status == OK)
        return since

    def wait_beats(self, start, armed, timeout=10.0):
        """Wait for heartbeats ``armed`` of both topics among those from index ``start``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            beats = [b for _, b in self.beats.snapshot()[start:]]
            if {b.topic for b in beats if b.armed == armed} == set(TOPICS.values()):
                return beats
            time.sleep(0.01)
        pytest.fail(f'no armed={armed} heartbeat for both topics within {timeout} s')

    def close(self):
        """Stop the simulated cell."""
        self.cell.close()


@pytest.fixture
def harness(ros_client):
    """The test's side of the graph, on the ``ros_client`` node."""
    h = Harness(ros_client)
    yield h
    h.close()


def test_config_file_matches_declared_defaults():
    """config/digit_tracker.yaml holds exactly the defaults the node declares."""
    data = yaml.safe_load(CONFIG.read_text())['digit_tracker']['ros__parameters']
    assert data == {name: spec[0] for name, spec in PARAMETERS.items()}


def test_tracking_bad_frames_and_calibration_survive_restart(nodes, harness, tmp_path):
    """Statuses, contact following the vial, bad frames, calibration, a restart loading it."""
    proc = harness.start(nodes, tmp_path)

    # Before any reference set: every frame says so.
    for sensor in SENSORS:
        msg = harness.contact(sensor, 0.0, lambda m: True)
        assert msg.status == TactileContact.STATUS_NO_REFERENCE, msg.message
        assert 'capture_reference' in msg.message and not msg.in_contact

    reply = harness.call('capture_reference')
    assert reply.success, reply.message
    since = harness.cell.t
    for sensor in SENSORS:
        msg = harness.contact(sensor, since)
        assert msg.status == OK and not msg.in_contact and msg.region_count == 0
        assert np.isnan(msg.position_normalized) and not msg.calibrated
        assert msg.header.frame_id == f'digit_{sensor}'

    # Bad frames are reported as such, and tracking goes on afterwards.
    for scene, words in (('small', '100x100'), ('bgr8', 'bgr8')):
        since = harness.cell.set(left=scene)
        msg = harness.contact('left', since)
        assert msg.status == TactileContact.STATUS_BAD_FRAME, msg.message
        assert words in msg.message
    harness.settle(left=None)

    # A vial pressed at known offsets: the contact follows it (mirrored on the right pad).
    offsets = [-0.004, -0.002, 0.0, 0.002, 0.004]
    positions = {s: [] for s in SENSORS}
    for offset in offsets:
        since = harness.cell.set(left=offset, right=offset)
        for sensor in SENSORS:
            msg = harness.contact(sensor, since, lambda m: m.in_contact)
            assert msg.status == OK and msg.region_count >= 1 and msg.area > 1000.0
            assert abs(msg.tilt) < 0.05 and not msg.neutral_set
            assert np.isnan(msg.deviation_normalized)
            positions[sensor].append(msg.position_normalized)
        reply = harness.call('capture_calibration_sample')
        assert reply.success, reply.message
    assert np.all(np.diff(positions['left']) > 0.05), positions
    assert np.all(np.diff(positions['right']) < -0.05), positions
    # 20 mm of gel over [0, 1]: the centre of the pad is 0.5.
    assert positions['left'][2] == pytest.approx(0.5, abs=0.01)

    reply = harness.call('calibrate', offsets=offsets[:4])
    assert not reply.success and '5 sample(s) recorded but 4 offset(s)' in reply.message
    reply = harness.call('calibrate', offsets=[0.0, 0.0, 0.0, 0.001, 0.001])
    assert not reply.success and 'distinct' in reply.message
    reply = harness.call('calibrate', offsets=offsets)
    assert reply.success, reply.message
    assert reply.r_squared >= 0.98
    # 20 mm of gel per unit of normalised position.
    assert reply.slope == pytest.approx(0.020, rel=0.1)
    assert len(reply.residuals) == 5 and max(map(abs, reply.residuals)) < 3e-4
    assert reply.file == str(tmp_path / 'digit_cal.yaml') and os.path.isfile(reply.file)
    saved = yaml.safe_load(pathlib.Path(reply.file).read_text())
    assert saved['sensor'] == 'left' and saved['sample_count'] == 5
    # In use at once: the vial still sits at +4 mm.
    msg = harness.contact('left', harness.cell.t, lambda m: m.in_contact)
    assert msg.calibrated and msg.position == pytest.approx(0.004, abs=3e-4)
    reply = harness.call('calibrate', offsets=offsets)
    assert not reply.success and 'no calibration samples' in reply.message

    # A restarted node loads the file (references are not kept: take them again).
    harness.stop(nodes, proc)
    since = harness.cell.set(left=None, right=None)
    proc = harness.start(nodes, tmp_path)
    msg = harness.contact('left', since)
    assert msg.status == TactileContact.STATUS_NO_REFERENCE and msg.calibrated
    deadline = time.monotonic() + 10
    while 'loaded calibration' not in nodes.output(proc) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert 'loaded calibration' in nodes.output(proc)
    reply = harness.call('capture_reference')
    assert reply.success, reply.message
    since = harness.cell.set(left=0.003)
    msg = harness.contact('left', since, lambda m: m.in_contact)
    assert msg.calibrated and msg.position == pytest.approx(0.003, abs=3e-4)
    assert harness.cell.hold_timeouts == 0


def test_malformed_calibration_file_stops_the_start(nodes, tmp_path):
    """A broken calibration file is a clear error at start, not a silent default."""
    path = tmp_path / 'digit_cal.yaml'
    path.write_text('format: vial_tactile/tactile_calibration\nversion: 1\nslope: [\n')
    proc = nodes.start('vial_tactile', 'digit_tracker',
                       params={'use_sim_time': True, 'calibration_file': str(path)})
    assert proc.wait(20) == 2
    out = nodes.output(proc)
    assert 'cannot start' in out and str(path) in out


def test_tactile_stop_heartbeats_and_silence(nodes, harness, tmp_path, ros_client):
    """Refusals, lockstep heartbeats, one stop on a deviation step, silence stops too."""
    group = ReentrantCallbackGroup()
    stop = FakeStop(ros_client.node, group)
    harness.start(nodes, tmp_path)
    reply = harness.call('capture_reference')
    assert reply.success, reply.message
    reply = harness.call('set_neutral')
    assert not reply.success and 'no sensor shows contact' in reply.message
    reply = harness.call('arm', data=True)
    assert not reply.success and 'neutral' in reply.message

    harness.settle(left=0.0, right=0.0)
    reply = harness.call('set_neutral')
    assert reply.success, reply.message
    since = harness.cell.t
    for sensor in SENSORS:
        msg = harness.contact(sensor, since, lambda m: m.in_contact)
        assert msg.neutral_set and abs(msg.deviation_normalized) < 0.01

    # Arm: an armed heartbeat per topic before the service answers, then one per frame.
    reply = harness.call('arm', data=True)
    assert reply.success, reply.message
    armed_at = harness.cell.t
    beats = harness.wait_beats(0, True)
    assert all(b.monitor == 'digit_tracker' for b in beats)
    harness.cell.run_for(0.3)
    acked = {(b.topic, _seconds(b.header.stamp)) for _, b in harness.beats.snapshot()
             if b.armed}
    frames = [m for _, m in harness.contacts.snapshot()
              if armed_at < _seconds(m.header.stamp) <= armed_at + 0.2]
    assert len(frames) >= 8
    for msg in frames:
        assert (TOPICS[msg.sensor], _seconds(msg.header.stamp)) in acked

    # A step of 1.5 mm (0.075 normalised, threshold 0.025): one stop, then the ack, disarm.
    step_at = harness.cell.set(left=0.0015, right=0.0015)
    trigger = harness.contacts.wait(
        lambda m: _seconds(m.header.stamp) > step_at and abs(m.deviation_normalized) > 0.025,
        what='a deviation past the threshold')
    harness.beats.wait(lambda b: not b.armed and b.topic == TOPICS['left'],
                       what='the disarm heartbeat')
    harness.cell.run_for(0.3)
    assert len(stop.calls) == 1
    answered = stop.calls[0][1]
    event = harness.events.wait(lambda e: True, what='the stop event')
    assert event.reason == ContactEvent.REASON_TACTILE_DEVIATION and event.stop_sent
    assert event.source == 'digit_tracker' and 'deviation_normalized' in event.message
    assert event.deviation_ratio > 0.025 and event.threshold_ratio == pytest.approx(0.025)
    assert _seconds(event.header.stamp) == _seconds(trigger.header.stamp)
    beats = harness.beats.snapshot()
    key = (TOPICS[trigger.sensor], _seconds(trigger.header.stamp))
    ack = [(t, b) for t, b in beats if (b.topic, _seconds(b.header.stamp)) == key and b.armed]
    assert ack and all(t > answered for t, _ in ack), 'heartbeat before the stop answered'
    disarm = [(t, b) for t, b in beats if not b.armed]
    assert {b.topic for _, b in disarm} == set(TOPICS.values())
    last_disarm = max(t for t, _ in disarm)
    assert not [b for t, b in beats if b.armed and t > last_disarm]

    # Back at neutral; arming refuses nothing now. Disarm by the service: armed=false again.
    harness.settle(left=0.0, right=0.0)
    reply = harness.call('arm', data=True)
    assert reply.success, reply.message
    count = len(harness.beats.snapshot())
    reply = harness.call('arm', data=False)
    assert reply.success and reply.message == 'disarmed'
    harness.wait_beats(count, False)

    # Armed, the right sensor falls silent while /clock runs on: SENSOR_SILENT within
    # 100 ms of simulated time, and the arm is stopped.
    reply = harness.call('arm', data=True)
    assert reply.success, reply.message
    count = len(harness.beats.snapshot())
    silent_from = harness.cell.set(right='silent')
    msg = harness.contacts.wait(
        lambda m: m.sensor == 'right' and m.status == TactileContact.STATUS_SENSOR_SILENT
        and _seconds(m.header.stamp) > silent_from, what='SENSOR_SILENT')
    last_frame = harness.cell.last_sent['right']
    assert last_frame <= silent_from + 1e-9
    gap = _seconds(msg.header.stamp) - last_frame
    # The node measures from the frame's arrival on its clock (a /clock tick or so after the
    # stamp) and reports before the timeout would pass at its next check.
    assert 0.08 <= gap <= 0.1 + 3 * TICK, gap
    assert 'right' in msg.message and not msg.in_contact
    deadline = time.monotonic() + 10
    while len(stop.calls) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(stop.calls) == 2, 'silence while armed did not stop the arm'
    event = harness.events.wait(lambda e: e.reason == ContactEvent.REASON_SENSOR_SILENT,
                                what='the silence stop event')
    assert event.stop_sent and 'right went silent' in event.message
    assert len(harness.events.snapshot()) == 2
    harness.wait_beats(count, False)
    # Once the cell held for the node's answers, no sensor was taken for silent but this
    # one, and every frame was acknowledged in time. (Before that, a node still starting on
    # a loaded host may lag the free-running test clock: a warning, unarmed.)
    assert [m for _, m in harness.contacts.snapshot()
            if m.status == TactileContact.STATUS_SENSOR_SILENT
            and _seconds(m.header.stamp) > harness.held_from
            and (m.sensor == 'left' or _seconds(m.header.stamp) < silent_from)] == []
    assert harness.cell.lockstep_timeouts == 0 and harness.cell.hold_timeouts == 0
    since = harness.cell.set(right=0.0)
    harness.contact('right', since, lambda m: m.status == OK and m.in_contact)


def test_both_sensors_silent_are_caught_by_the_clock_alone(
        nodes, harness, tmp_path, ros_client):
    """With no frame at all, only /clock goes on: the check in simulated time (run by the
    clock thread, no timer) reports both sensors within the timeout and stops the arm, the
    stop handed to the executor so that the clock does not wait for /ur5/stop."""
    stop = FakeStop(ros_client.node, ReentrantCallbackGroup())
    harness.start(nodes, tmp_path)
    # The check runs on the clock chosen at start: a change of clock is refused, saying why.
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    client = ros_client.node.create_client(SetParameters, '/digit_tracker/set_parameters')
    ros_client.wait_for_service(client)
    (answer,) = ros_client.call(client, SetParameters.Request(parameters=[Parameter(
        name='use_sim_time', value=ParameterValue(type=ParameterType.PARAMETER_BOOL,
                                                  bool_value=False))])).results
    assert not answer.successful and 'read at start' in answer.reason
    reply = harness.call('capture_reference')
    assert reply.success, reply.message
    harness.settle(left=0.0, right=0.0)
    reply = harness.call('set_neutral')
    assert reply.success, reply.message
    reply = harness.call('arm', data=True)
    assert reply.success, reply.message
    count = len(harness.beats.snapshot())
    silent_from = harness.cell.set(left='silent', right='silent')
    for sensor in SENSORS:
        msg = harness.contacts.wait(
            lambda m, s=sensor: m.sensor == s and m.status == TactileContact.STATUS_SENSOR_SILENT
            and _seconds(m.header.stamp) > silent_from, what=f'{sensor} SENSOR_SILENT')
        gap = _seconds(msg.header.stamp) - harness.cell.last_sent[sensor]
        # The node counts from the last frame's arrival on its own clock, which may lag the
        # frames' stamps by a tick or two under load (0.075 s seen in a fresh-clone run).
        assert 0.08 - 2 * TICK <= gap <= 0.1 + 3 * TICK, (sensor, gap)
    deadline = time.monotonic() + 10
    while not stop.calls and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(stop.calls) == 1, 'silence of both sensors while armed did not stop the arm'
    event = harness.events.wait(lambda e: e.reason == ContactEvent.REASON_SENSOR_SILENT,
                                what='the silence stop event')
    assert event.stop_sent and 'went silent' in event.message
    assert 'left' in event.message and 'right' in event.message
    harness.wait_beats(count, False)
    # The clock ran on while the stop was answered, and no second stop followed.
    harness.cell.run_for(0.3)
    assert len(stop.calls) == 1 and len(harness.events.snapshot()) == 1
    since = harness.cell.set(left=0.0, right=0.0)
    for sensor in SENSORS:
        harness.contact(sensor, since, lambda m: m.status == OK and m.in_contact)


def test_a_vial_sliding_along_its_axis_stops_on_the_slip(nodes, harness, tmp_path, ros_client):
    """The band's top end moves up 8 px while its place across stays: a slip stop."""
    stop = FakeStop(ros_client.node, ReentrantCallbackGroup())
    harness.start(nodes, tmp_path)
    assert harness.call('capture_reference').success
    harness.settle(left=(0.0, 60), right=(0.0, 60))
    reply = harness.call('set_neutral')
    assert reply.success, reply.message
    since = harness.cell.t
    for sensor in SENSORS:
        msg = harness.contact(sensor, since, lambda m: m.in_contact and m.neutral_set)
        # The band's end is found to a pixel or so under the sensor's noise.
        assert msg.slip_normalized == pytest.approx(0.0, abs=2.0 / 319.0)
        assert math.isnan(msg.slip)              # no calibration: no metres
    reply = harness.call('arm', data=True)
    assert reply.success and '|slip_normalized| > 0.01' in reply.message, reply.message
    step_at = harness.cell.set(left=(0.0, 52), right=(0.0, 52))
    # The first frame after the step that shows the slide; within 3 frames. Not simply the
    # first frame stamped after step_at: a frame of the tick that set() returned was rendered
    # from the old scene, and _stamp rounds the drifting float time up to the nanosecond, so
    # it reads back a hair after step_at (1999 of 2000 ticks do); that failed once in 4 runs.
    trigger = harness.contacts.wait(
        lambda m: _seconds(m.header.stamp) > step_at and m.in_contact
        and abs(m.slip_normalized) > 4.0 / 319.0, what='the slid frame')
    assert _seconds(trigger.header.stamp) - step_at <= 3 * FRAME_PERIOD + 1e-9
    assert trigger.slip_normalized == pytest.approx(-8.0 / 319.0, abs=2.0 / 319.0)
    assert abs(trigger.deviation_normalized) < 0.025    # the paper's deviation: no stop
    event = harness.events.wait(lambda e: True, what='the slip stop event')
    assert event.reason == ContactEvent.REASON_TACTILE_DEVIATION and event.stop_sent
    assert 'slip_normalized' in event.message and 'slid along its axis' in event.message
    assert event.deviation_ratio == pytest.approx(8.0 / 319.0, abs=2.0 / 319.0)
    assert event.threshold_ratio == pytest.approx(0.01)
    assert len(stop.calls) == 1
    # Still slid: arming again would stop the arm on its first frame, so it is refused.
    reply = harness.call('arm', data=True)
    assert not reply.success and 'has slipped since its neutral position' in reply.message, \
        reply.message


def test_arming_waits_for_a_late_sensor_and_refuses_a_silent_one(
        nodes, harness, tmp_path, ros_client):
    FakeStop(ros_client.node, ReentrantCallbackGroup())
    harness.start(nodes, tmp_path, service_timeout=3.0)
    assert harness.call('capture_reference').success
    harness.settle(left=0.0, right=0.0)
    assert harness.call('set_neutral').success
    # Silent for a moment (a frame late on a loaded host), back 0.5 s into the arm call.
    silent_from = harness.cell.set(right='silent')
    harness.contacts.wait(lambda m: m.sensor == 'right' and _seconds(m.header.stamp) >
                          silent_from and m.status == TactileContact.STATUS_SENSOR_SILENT,
                          what='SENSOR_SILENT')
    threading.Timer(0.5, lambda: harness.cell.set(right=0.0)).start()
    started = time.monotonic()
    reply = harness.call('arm', data=True)
    assert reply.success and reply.message.startswith('armed'), reply.message
    assert time.monotonic() - started >= 0.4
    assert harness.call('arm', data=False).success
    # Silent for good: refused once service_timeout has passed, naming the sensor.
    silent_from = harness.cell.set(right='silent')
    harness.contacts.wait(lambda m: m.sensor == 'right' and _seconds(m.header.stamp) >
                          silent_from and m.status == TactileContact.STATUS_SENSOR_SILENT,
                          what='SENSOR_SILENT')
    started = time.monotonic()
    reply = harness.call('arm', data=True)
    assert not reply.success and 'right is not publishing' in reply.message, reply.message
    assert time.monotonic() - started >= 2.9


def test_a_stream_behind_a_jumping_clock_is_not_silent(nodes, harness, tmp_path, ros_client):
    """Armed while the bridge runs free: /clock jumps 0.3 s ahead of the right stream, whose
    frames come 0.1 s of wall time later. A backlog, not silence: no SENSOR_SILENT, no stop.
    A sensor that stays silent is still reported, once its grace has passed.

    The grace is raised to 0.4 s here (0.05 s by default) so that a loaded host cannot stretch
    the sprint past it; with backlog_grace 0 the sprint is reported as silence (the campaign's
    sensor_silent trials), which is what this test guards against.
    """
    stop = FakeStop(ros_client.node, ReentrantCallbackGroup())
    harness.start(nodes, tmp_path, backlog_grace=0.4)
    assert harness.call('capture_reference').success
    harness.settle(left=0.0, right=0.0)
    assert harness.call('set_neutral').success
    reply = harness.call('arm', data=True)
    assert reply.success, reply.message
    sprint_from = harness.cell.t
    harness.cell.sprint(0.3, late='right', lag=0.1)
    # Every held right frame was answered as a frame, and the tracker keeps tracking.
    last = harness.cell.last_sent['right']
    harness.contact('right', last - 2e-6, lambda m: m.status == OK and m.in_contact,
                    what='the last held right frame')
    harness.settle(left=0.0, right=0.0)
    silent = [m for _, m in harness.contacts.snapshot()
              if m.status == TactileContact.STATUS_SENSOR_SILENT
              and _seconds(m.header.stamp) > sprint_from]
    assert silent == [], silent[0].message
    assert stop.calls == [] and harness.events.snapshot() == []
    # Truly silent: reported (and the arm stopped) once the grace has passed on the wall.
    silent_from = harness.cell.set(right='silent')
    started = time.monotonic()
    msg = harness.contacts.wait(
        lambda m: m.sensor == 'right' and m.status == TactileContact.STATUS_SENSOR_SILENT
        and _seconds(m.header.stamp) > silent_from, what='SENSOR_SILENT')
    assert time.monotonic() - started >= 0.3 and 'right' in msg.message
    event = harness.events.wait(lambda e: True, what='the silence stop event')
    assert event.reason == ContactEvent.REASON_SENSOR_SILENT and 'right went silent' in \
        event.message


def test_a_sample_waits_for_a_sensor_that_was_silent_a_moment(nodes, harness, tmp_path):
    """A calibration sample asked for while the sensor is reported silent (a starved tracker
    on a loaded host) is taken once its frames are back, within FRESH_FRAME_TIMEOUT."""
    harness.start(nodes, tmp_path)
    assert harness.call('capture_reference').success
    harness.settle(left=0.002, right=0.002)
    silent_from = harness.cell.set(left='silent')
    harness.contacts.wait(lambda m: m.sensor == 'left' and _seconds(m.header.stamp) >
                          silent_from and m.status == TactileContact.STATUS_SENSOR_SILENT,
                          what='SENSOR_SILENT')
    threading.Timer(0.3, lambda: harness.cell.set(left=0.002)).start()
    reply = harness.call('capture_calibration_sample')
    assert reply.success and 'sample 1: left' in reply.message, reply.message
    # Silent for good: refused, naming the missing contact.
    silent_from = harness.cell.set(left='silent')
    harness.contacts.wait(lambda m: m.sensor == 'left' and _seconds(m.header.stamp) >
                          silent_from and m.status == TactileContact.STATUS_SENSOR_SILENT,
                          what='SENSOR_SILENT')
    reply = harness.call('capture_calibration_sample')
    assert not reply.success and 'left shows no contact' in reply.message, reply.message


def _capture_beats(harness, start, topic):
    """(stamp, armed) of each heartbeat of ``topic`` from index ``start``."""
    return [(_seconds(b.header.stamp), b.armed) for _, b in harness.beats.snapshot()[start:]
            if b.topic == topic]


def test_a_capture_is_acknowledged_in_lockstep_and_released_on_its_last_frame(
        nodes, harness, tmp_path):
    # A held client (/sim/advance until_released_by) has time held on the frame that
    # completes a capture: each frame the capture reads is acknowledged, armed, and the
    # completing one answered by armed=false instead, for every topic it read.
    harness.start(nodes, tmp_path, service_timeout=1.0)
    frames = PARAMETERS['reference_frames'][0]
    for service, count in (('capture_reference', frames),
                           ('set_neutral', PARAMETERS['contact_frames'][0])):
        if service == 'set_neutral':
            harness.settle(left=0.0, right=0.0)
        start = len(harness.beats.snapshot())
        asked = harness.cell.t
        reply = harness.call(service)
        assert reply.success, reply.message
        deadline = time.monotonic() + 10.0
        while harness.cell.gate.is_armed('digit_tracker') and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not harness.cell.gate.is_armed('digit_tracker'), harness.cell.gate.armed
        completed_on = []
        for topic in TOPICS.values():
            beats = _capture_beats(harness, start, topic)
            assert [armed for _, armed in beats] == [True] * (len(beats) - 1) + [False], beats
            # The start's heartbeat names the newest frame processed then (this fake cell runs
            # free: it may be newer than the request); then one per frame up to the release,
            # which names the frame that completed the capture: not acknowledged on the topic
            # it came on (the other topic's frame of that tick may have been, when it came
            # first).
            acks = [t for t, _ in beats[1:-1]]
            released = beats[-1][0]
            # In order; a stamp may repeat: a capture waiting for frames sends its armed
            # heartbeat again every 0.1 s wall (the first may be lost to discovery).
            assert acks == sorted(acks)
            assert all(t >= beats[0][0] - 1e-6 for t in acks) and released >= max(acks)
            assert released > asked
            if released not in acks:
                completed_on.append(topic)
            # At least the capture's frames were read (the first acknowledged ones may be
            # frames queued from before the request, which a reference does not take).
            assert len(set(acks + [released])) >= count
        assert completed_on, 'every topic acknowledged the frame its capture completed on'
    assert harness.cell.lockstep_timeouts == 0
    # A capture that cannot complete (one sensor silent) releases its topics when it gives
    # up: a held client is not left waiting on it.
    harness.cell.set(right='silent')
    start = len(harness.beats.snapshot())
    reply = harness.call('capture_reference')
    assert not reply.success and 'not enough frames' in reply.message, reply.message
    # The release goes out before the answer, but on another topic: it may arrive after it
    # (seen once in a fresh clone's make test), as the captures above wait for it.
    deadline = time.monotonic() + 10.0
    while harness.cell.gate.is_armed('digit_tracker') and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not harness.cell.gate.is_armed('digit_tracker'), harness.cell.gate.armed
    for topic in TOPICS.values():
        beats = _capture_beats(harness, start, topic)
        assert beats and beats[-1][1] is False, (topic, beats)
    harness.cell.set(right=None)
