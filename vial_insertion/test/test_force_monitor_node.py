"""force_monitor on a real ROS graph, with the test standing in for the mujoco bridge.

Time: the monitor runs with ``use_sim_time:=true``, as in the cell, and the test publishes
``/clock`` itself, as the bridge does: ``/clock``, then a ``/ur5/wrench`` sample, at 125 Hz of
simulated time (a static offset of (4, -3, 12) N plus 3.6 N of Gaussian noise per axis). While
the monitor is armed the test keeps the lockstep of the README: it publishes the next sample
only once the monitor has acknowledged the previous one on ``/monitors/heartbeat``. Simulated
time therefore does not depend on the host's speed, the sim-time silence check reads the same
kind of clock as in the cell, and the armed phases run as fast as the round trip allows.
Disarmed (no acknowledgements), samples are paced at DISARMED_PACE of wall time so that the
monitor's queue is not overrun.

The fake ``/ur5/stop`` answers after STOP_DELAY: a monitor that did not wait for the answer
would acknowledge the triggering sample before it, which the ordering checks catch.
"""

import math
import os
import re
import threading
import time

from ament_index_python.packages import get_package_share_directory
import numpy as np
import pytest
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.qos import QoSProfile
import yaml

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Vector3, WrenchStamped
from rosgraph_msgs.msg import Clock
from std_srvs.srv import SetBool, Trigger
from vial_msgs.msg import ContactEvent, MonitorHeartbeat

pytestmark = pytest.mark.ros

RATE = 125                          # [Hz] the CB3's force estimate
PERIOD_NS = 1_000_000_000 // RATE   # 8 ms, exact in nanoseconds
STATIC = np.array([4.0, -3.0, 12.0])  # [N] static offset; |STATIC| = 13 N
STATIC_NORM = 13.0
NOISE = 3.6                         # [N] per axis
STEP = np.array([0.0, 0.0, 15.0])   # [N] the vial pressing on the rim
STOP_DELAY = 0.2                    # [s wall] the fake arm takes this long to answer a stop
DISARMED_PACE = 0.002               # [s wall] between samples while nobody acknowledges them
ACK_TIMEOUT = 5.0                   # [s wall] longest wait for one acknowledgement
HOLD_GRACE = 0.5                    # [s wall] an acknowledgement this late after the event: none
CONFIG = os.path.join(get_package_share_directory('vial_insertion'), 'config',
                      'force_monitor.yaml')


def ns_of(stamp):
    """Return a builtin_interfaces/Time in integer nanoseconds."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def vec(v):
    """Return a geometry_msgs/Vector3 as a numpy array."""
    return np.array([v.x, v.y, v.z])


class FakeBridge:
    """Plays the bridge: publishes /clock and /ur5/wrench, serves /ur5/stop, keeps lockstep."""

    def __init__(self, ros_client, stop_server=True):
        """Create the test side of every interface the monitor talks to."""
        self._client = ros_client
        node = ros_client.node
        self._cond = threading.Condition()
        self.log = []           # (kind, payload) in the order the callbacks saw them
        self.heartbeats = []
        self.contacts = []
        self.stop_calls = 0
        self.sent = []          # stamps [ns] of every wrench sample published
        self.index = RATE       # sample k is stamped k * 8 ms: the first at 1 s
        self._acked = -1        # newest stamp [ns] acknowledged with armed = true
        self._disarms = 0       # heartbeats with armed = false seen
        self._disarms_at_arm = 0
        self._lockstep = False
        self._rng = np.random.default_rng(20240607)
        # Reentrant: the stop callback sleeps, heartbeats must still come in meanwhile.
        group = ReentrantCallbackGroup()
        self._subs = [
            node.create_subscription(MonitorHeartbeat, '/monitors/heartbeat',
                                     self._on_heartbeat, QoSProfile(depth=1000),
                                     callback_group=group),
            node.create_subscription(ContactEvent, '/force_monitor/contact', self._on_contact,
                                     QoSProfile(depth=10), callback_group=group),
        ]
        if stop_server:
            node.create_service(Trigger, '/ur5/stop', self._on_stop, callback_group=group)
        self._pub_clock = node.create_publisher(Clock, '/clock', QoSProfile(depth=10))
        # Reliable, as ur5_bridge publishes it.
        self._pub_wrench = node.create_publisher(WrenchStamped, '/ur5/wrench', 50)
        self._arm = node.create_client(SetBool, '/force_monitor/arm', callback_group=group)
        self._zero = node.create_client(Trigger, '/force_monitor/zero', callback_group=group)

    def wait_ready(self, timeout=30.0):
        """Wait until the monitor's services and every topic between us are matched."""
        self._client.wait_for_service(self._arm, timeout)
        self._client.wait_for_service(self._zero, timeout)
        deadline = time.monotonic() + timeout
        while not (self._pub_wrench.get_subscription_count() > 0
                   and self._pub_clock.get_subscription_count() > 0
                   and all(sub.get_publisher_count() > 0 for sub in self._subs)):
            if time.monotonic() > deadline:
                pytest.fail(f'force_monitor topics not matched after {timeout} s')
            time.sleep(0.01)

    # Callbacks -------------------------------------------------------------------------

    def _on_stop(self, request, response):
        with self._cond:
            self.stop_calls += 1
            self.log.append(('stop called', None))
        time.sleep(STOP_DELAY)
        with self._cond:
            # Logged before the answer leaves: any heartbeat sent after the monitor got the
            # answer is logged after this entry.
            self.log.append(('stop answered', None))
        response.success = True
        response.message = 'fake arm stopped'
        return response

    def _on_heartbeat(self, msg):
        with self._cond:
            self.log.append(('heartbeat', msg))
            self.heartbeats.append(msg)
            if msg.armed:
                self._acked = max(self._acked, ns_of(msg.header.stamp))
            else:
                self._disarms += 1
            self._cond.notify_all()

    def _on_contact(self, msg):
        with self._cond:
            self.log.append(('contact', msg))
            self.contacts.append(msg)
            self._cond.notify_all()

    # Driving the monitor ---------------------------------------------------------------

    def publish(self, force):
        """Publish /clock and one wrench sample at the next 8 ms tick; return its stamp."""
        ns = self.index * PERIOD_NS
        stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        self._pub_clock.publish(Clock(clock=stamp))
        msg = WrenchStamped()
        msg.header.stamp = stamp
        msg.header.frame_id = 'base_link'
        msg.wrench.force = Vector3(x=float(force[0]), y=float(force[1]), z=float(force[2]))
        self._pub_wrench.publish(msg)
        self.sent.append(ns)
        self.index += 1
        return ns

    def feed(self, seconds, offset=STATIC, force=None, hold_ok=False):
        """Publish ``seconds`` of samples, in lockstep while armed.

        With ``hold_ok``, returns False as soon as a ContactEvent came and the sample was
        still not acknowledged HOLD_GRACE later (the monitor withheld the heartbeat); True
        otherwise.
        """
        for _ in range(int(round(seconds * RATE))):
            sample = force if force is not None else offset + self._rng.normal(0.0, NOISE, 3)
            ns = self.publish(sample)
            if not self._lockstep:
                time.sleep(DISARMED_PACE)
                continue
            contact = (lambda: bool(self.contacts)) if hold_ok else (lambda: False)
            if not self._wait_ack(ns, ACK_TIMEOUT, contact):
                pytest.fail(f'no heartbeat for the sample at {ns / 1e9:.3f} s within '
                            f'{ACK_TIMEOUT} s')
            if hold_ok and self.contacts and not self._wait_ack(ns, HOLD_GRACE):
                return False
        return True

    def _wait_ack(self, ns, timeout, until=lambda: False):
        """Wait for the acknowledgement of ``ns``, a disarm or ``until()``; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while (self._acked < ns and self._disarms == self._disarms_at_arm
                   and not until()):
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    return False
                self._cond.wait(remaining)
            if self._disarms != self._disarms_at_arm:
                self._lockstep = False   # the monitor let go: the bridge would run freely
            return True

    def run_clock(self, seconds, until):
        """Advance /clock by ``seconds`` without wrench samples, stopping once ``until()``.

        Paced at real time, so the monitor's wall-clock check lags by as much simulated time
        as it would in the cell at real_time_factor 1.
        """
        for _ in range(int(round(seconds * RATE))):
            ns = self.index * PERIOD_NS
            self._pub_clock.publish(
                Clock(clock=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)))
            self.index += 1
            time.sleep(PERIOD_NS / 1e9)
            with self._cond:
                if until():
                    return

    def arm(self, data=True):
        """Call /force_monitor/arm; on success with data, start keeping lockstep."""
        response = self._client.call(self._arm, SetBool.Request(data=data), timeout=10.0)
        with self._cond:
            if data and response.success:
                self._lockstep = True
                self._disarms_at_arm = self._disarms
            elif not data:
                self._lockstep = False
        return response

    def zero(self):
        """Call /force_monitor/zero."""
        return self._client.call(self._zero, Trigger.Request(), timeout=10.0)

    def once_fifo_full(self, call):
        """Return ``call()``, retried while the monitor has not yet taken in a full FIFO.

        Samples can be missing from the FIFO on a loaded host (sent before the monitor's reader
        had matched our writer, or dropped from our keep-last writer's 50 while the monitor
        lagged behind), so the refusal's own numbers say what is missing.
        """
        for _ in range(10):
            response = call()
            short = re.search(r'FIFO spans ([\d.]+) s of the ([\d.]+) s', response.message)
            if response.success or short is None:
                return response
            self.feed(max(1.0 / RATE, float(short.group(2)) - float(short.group(1)) + 0.05))
        return response

    def armed_after(self, seconds=1.2):
        """Feed ``seconds`` at rest, arm, and return the arm response (asserted success)."""
        self.feed(seconds)
        response = self.once_fifo_full(self.arm)
        assert response.success, response.message
        return response

    def wait_for(self, predicate, timeout, what):
        """Wait until ``predicate()`` (called under the lock) holds; fail after ``timeout``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate():
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    pytest.fail(f'{what} not seen within {timeout} s')
                self._cond.wait(remaining)

    def wait_contact(self, timeout=5.0):
        """Return the first ContactEvent, waiting for it."""
        self.wait_for(lambda: self.contacts, timeout, 'a ContactEvent')
        return self.contacts[0]

    def wait_disarmed(self, timeout=5.0):
        """Return the first heartbeat with armed = false, waiting for it."""
        self.wait_for(lambda: any(not hb.armed for hb in self.heartbeats), timeout,
                      'a heartbeat with armed = false')
        return next(hb for hb in self.heartbeats if not hb.armed)

    def position(self, kind, predicate=lambda payload: True):
        """Return the index in the log of the first ``kind`` entry matching ``predicate``."""
        with self._cond:
            for i, (k, payload) in enumerate(self.log):
                if k == kind and predicate(payload):
                    return i
        return None


@pytest.fixture
def start_monitor(nodes, ros_client):
    """Start force_monitor from the installed defaults plus overrides; return a FakeBridge."""
    started = []

    def start(stop_server=True, **params):
        # A generous wall-clock timeout by default, so a loaded host pausing the test between
        # two samples is not taken for a dead bridge, nor is a reliable sample lost on the way
        # and resent (in lockstep nothing follows it to show the gap, so Fast DDS resends it
        # at the writer's next heartbeat: up to 3 s, within ACK_TIMEOUT). The wall-silence
        # test sets its own. The stop timeout likewise: the fake /ur5/stop answers in 0.2 s,
        # but on a loaded CI host the round trip took over the default 1 s once, and the event
        # then (rightly) said stop_sent = false. The unconfirmed-stop test sets its own.
        values = {'use_sim_time': 'true', 'wall_silence_timeout': 10.0, 'stop_timeout': 10.0,
                  **params}
        args = ['--params-file', CONFIG]
        for key, value in values.items():
            args += ['-p', f'{key}:={value}']
        proc = nodes.start('vial_insertion', 'force_monitor', *args)
        started.append(proc)
        bridge = FakeBridge(ros_client, stop_server)
        try:
            bridge.wait_ready()
        except BaseException:
            print(nodes.output(proc))
            raise
        return bridge

    yield start
    for proc in started:
        print(nodes.output(proc))   # pytest shows it when the test failed
        assert proc.poll() is None, 'force_monitor died during the test'


def _assert_acknowledged_after_stop(bridge, stamp_ns):
    """Assert that no heartbeat acknowledged ``stamp_ns`` before /ur5/stop answered."""
    answered = bridge.position('stop answered')
    assert answered is not None, 'the stop was never answered'
    first_ack = bridge.position(
        'heartbeat', lambda hb: ns_of(hb.header.stamp) >= stamp_ns)
    assert first_ack is not None, 'the triggering sample was never acknowledged'
    assert first_ack > answered, 'the triggering sample was acknowledged before the stop answer'


def test_arming_waits_for_a_second_of_samples(start_monitor):
    bridge = start_monitor()
    bridge.feed(0.5)
    # Disarmed the samples are not acknowledged: on a loaded host the first may not have been
    # taken yet. Ask until the refusal is about the FIFO's span, not about no sample at all.
    deadline = time.monotonic() + 10.0
    while 'no wrench sample received' in bridge.zero().message:
        assert time.monotonic() < deadline, 'the monitor never received a sample'
        time.sleep(0.05)
    refused = bridge.arm(True)
    assert not refused.success
    assert re.search(r'FIFO spans 0\.\d+ s of the 1\.000 s needed', refused.message), \
        refused.message
    zero = bridge.zero()
    assert not zero.success and 'FIFO spans' in zero.message, zero.message

    bridge.feed(0.7)
    zero = bridge.once_fifo_full(bridge.zero)
    assert zero.success, zero.message
    norm = float(re.search(r'\|static\| ([\d.]+) N', zero.message).group(1))
    assert abs(norm - STATIC_NORM) < 1.0, zero.message
    assert bridge.heartbeats == [], 'zeroing alone must not arm'

    armed = bridge.once_fifo_full(bridge.arm)
    assert armed.success, armed.message
    # Arming is announced at once, so the bridge accepts a guarded move straight away.
    bridge.wait_for(lambda: bridge.heartbeats, 5.0, 'the heartbeat of arming')
    first = bridge.heartbeats[0]
    assert first.armed and first.monitor == 'force_monitor' and first.topic == '/ur5/wrench'
    assert ns_of(first.header.stamp) in bridge.sent

    bridge.feed(0.1)
    disarmed = bridge.arm(False)
    assert disarmed.success, disarmed.message
    last = bridge.wait_disarmed()
    assert ns_of(last.header.stamp) == bridge.sent[-1]
    assert bridge.stop_calls == 0 and bridge.contacts == []
    # A disarm restarts the FIFO: the next guarded move needs a fresh second at rest.
    again = bridge.arm(True)
    assert not again.success and 'FIFO spans' in again.message, again.message


def test_noise_never_stops_and_a_step_stops_once(start_monitor):
    bridge = start_monitor()
    bridge.armed_after()
    first_armed = bridge.index
    bridge.feed(3.0)
    assert bridge.stop_calls == 0, 'stopped on 3 s of noise alone'
    assert bridge.contacts == []
    # Every armed sample was acknowledged with its own stamp, in order.
    acked = [ns_of(hb.header.stamp) for hb in bridge.heartbeats if hb.armed]
    noise = [k * PERIOD_NS for k in range(first_armed, bridge.index)]
    assert acked[-len(noise):] == noise
    assert acked[0] < noise[0] and acked[0] in bridge.sent   # the heartbeat of arming

    step_start = bridge.index
    bridge.feed(0.5, offset=STATIC + STEP)
    contact = bridge.wait_contact()
    time.sleep(0.1)
    assert bridge.stop_calls == 1 and len(bridge.contacts) == 1
    assert contact.reason == ContactEvent.REASON_FORCE_DEVIATION, contact.message
    assert contact.source == 'force_monitor' and contact.header.frame_id == 'base_link'
    assert contact.stop_sent
    trigger = ns_of(contact.header.stamp)
    step_samples = trigger // PERIOD_NS - step_start + 1
    # The FIFO mean crosses 0.2 * 13 = 2.6 N on about the 22nd step sample (15 N / 125 per
    # sample), give or take the noise of both one-second means (0.46 N, 4 samples).
    assert 8 <= step_samples <= 40, f'stopped after {step_samples} step samples'
    static, force = vec(contact.static_force), vec(contact.force)
    assert np.all(np.abs(static - STATIC) < 1.2), static
    assert contact.threshold_ratio == pytest.approx(0.2)
    assert 0.2 < contact.deviation_ratio < 0.35
    assert contact.deviation_ratio == pytest.approx(
        np.linalg.norm(force - static) / np.linalg.norm(static), rel=1e-9)
    assert 1.5 < force[2] - static[2] < 4.5, (force, static)  # the mean about 2.6 N up on z
    assert 10.0 < contact.peak_force < 35.0

    _assert_acknowledged_after_stop(bridge, trigger)
    armed_acks = [ns_of(hb.header.stamp) for hb in bridge.heartbeats if hb.armed]
    assert armed_acks[-1] == trigger, 'the triggering sample was not acknowledged'
    last = bridge.wait_disarmed()
    assert ns_of(last.header.stamp) == trigger and not bridge.heartbeats[-1].armed


def test_cusum_rule_stops_a_step_within_a_few_samples(start_monitor):
    # compare=cusum (beyond the paper): the 15 N step adds 15 / 3.6 - 0.5 = 3.7 sigma a sample
    # to the +z sum, past its 18 sigma limit on about the 5th step sample (Siegmund: 5.1),
    # where the paper's FIFO mean above needs about 22. The noise alone never stops it.
    bridge = start_monitor(compare='cusum')
    armed = bridge.armed_after()
    assert 'stop on CUSUM of each axis of the deviation beyond 18 sigma' in armed.message, \
        armed.message
    bridge.feed(3.0)
    assert bridge.stop_calls == 0 and bridge.contacts == [], 'stopped on 3 s of noise alone'
    step_start = bridge.index
    bridge.feed(0.5, offset=STATIC + STEP)
    contact = bridge.wait_contact()
    time.sleep(0.1)
    assert bridge.stop_calls == 1 and len(bridge.contacts) == 1
    assert contact.reason == ContactEvent.REASON_FORCE_DEVIATION and contact.stop_sent
    assert 'CUSUM +z reached' in contact.message, contact.message
    assert math.isnan(contact.threshold_ratio)
    step_samples = ns_of(contact.header.stamp) // PERIOD_NS - step_start + 1
    assert 2 <= step_samples <= 10, f'stopped after {step_samples} step samples'
    _assert_acknowledged_after_stop(bridge, ns_of(contact.header.stamp))


def test_nan_sample_stops_as_invalid(start_monitor):
    bridge = start_monitor()
    bridge.armed_after()
    bridge.feed(0.2)
    bridge.feed(1.0 / RATE, force=(math.nan, -3.0, 12.0))
    contact = bridge.wait_contact()
    assert contact.reason == ContactEvent.REASON_SENSOR_INVALID, contact.message
    assert contact.stop_sent and bridge.stop_calls == 1
    assert 'non-finite' in contact.message
    assert np.all(np.isfinite(vec(contact.force)))   # the NaN never entered the FIFO
    assert np.all(np.abs(vec(contact.static_force) - STATIC) < 1.2)
    trigger = ns_of(contact.header.stamp)
    assert trigger == bridge.sent[-1]
    _assert_acknowledged_after_stop(bridge, trigger)
    assert ns_of(bridge.wait_disarmed().header.stamp) == trigger


def test_silence_in_simulated_time_stops_as_silent(start_monitor):
    # The wall-clock limit far away, so that only /clock running on without samples trips.
    bridge = start_monitor(wall_silence_timeout=10.0)
    bridge.armed_after()
    bridge.feed(0.2)
    last = bridge.sent[-1]
    bridge.run_clock(2.0, until=lambda: bridge.contacts)
    contact = bridge.wait_contact()
    assert contact.reason == ContactEvent.REASON_SENSOR_SILENT, contact.message
    assert 'no wrench sample for' in contact.message and 'wall' not in contact.message
    assert contact.stop_sent and bridge.stop_calls == 1
    # Stamped at the check: past the 0.1 s timeout, by the check period and the backlog
    # grace (20 ms + 50 ms of wall, here as much of simulated time) and the host's delays.
    silent_for = (ns_of(contact.header.stamp) - last) / 1e9
    assert 0.1 < silent_for < 1.0, silent_for
    assert ns_of(bridge.wait_disarmed().header.stamp) == last
    assert bridge.position('heartbeat', lambda hb: not hb.armed) > bridge.position(
        'stop answered')


def test_dead_bridge_stops_as_silent_in_wall_time(start_monitor):
    bridge = start_monitor(wall_silence_timeout=1.0)
    # Armed once and disarmed first, as before each descent of a trial: the silence check's
    # timer, stopped while disarmed, must run again from the next arming.
    bridge.armed_after()
    assert bridge.arm(False).success
    bridge.feed(0.3)
    bridge.armed_after()
    # Nothing is published any more, /clock neither: the bridge died right after arming.
    last_sent = time.monotonic()
    contact = bridge.wait_contact()
    waited = time.monotonic() - last_sent
    assert contact.reason == ContactEvent.REASON_SENSOR_SILENT, contact.message
    assert 'wall time' in contact.message
    # Not before the timeout (the monitor saw the last sample after it was sent), and not
    # much after it: the check runs every 20 ms, the fake stop answers in 0.2 s.
    assert 1.0 <= waited < 4.0, waited
    assert contact.stop_sent and bridge.stop_calls == 1
    assert not bridge.wait_disarmed().armed


def test_unconfirmed_stop_withholds_the_heartbeat(start_monitor):
    bridge = start_monitor(stop_server=False, stop_timeout=0.3)
    bridge.armed_after()
    assert not bridge.feed(0.5, offset=STATIC + STEP, hold_ok=True), \
        'the monitor acknowledged every sample although the stop never went through'
    contact = bridge.wait_contact()
    assert contact.reason == ContactEvent.REASON_FORCE_DEVIATION
    assert not contact.stop_sent and 'not available' in contact.message
    trigger = ns_of(contact.header.stamp)
    # The bridge must keep holding (and its watchdog stop the arm): no acknowledgement.
    assert all(ns_of(hb.header.stamp) < trigger for hb in bridge.heartbeats)
    assert all(hb.armed for hb in bridge.heartbeats)


def test_bad_parameters_are_refused_at_start(nodes):
    bad = {'ratio': '-0.5', 'compare': 'median', 'buffer_seconds': '0.0',
           'silence_timeout': '1'}
    procs = {name: nodes.start('vial_insertion', 'force_monitor', '--params-file', CONFIG,
                               '-p', f'{name}:={value}')
             for name, value in bad.items()}
    for name, proc in procs.items():
        try:
            proc.wait(timeout=30)
        except Exception:
            pytest.fail(f'force_monitor kept running with a bad {name}')
        output = nodes.output(proc)
        assert proc.returncode == 2, output
        assert 'cannot start' in output and name in output, output


def test_config_holds_every_declared_default():
    from vial_insertion.force_monitor import PARAMETERS
    with open(CONFIG) as f:
        config = yaml.safe_load(f)['force_monitor']['ros__parameters']
    assert config == {name: spec[0] for name, spec in PARAMETERS.items()}
