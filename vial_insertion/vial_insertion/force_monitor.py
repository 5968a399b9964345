"""force_monitor: the paper's one-second-FIFO force stop, wired to ROS 2.

``compare`` picks the stop rule (``force_logic``): ``fifo_mean``, the paper's (default);
``sample`` or ``cusum``, beyond the paper (``cusum``: Page's cumulative sum per axis of the
deviation, issue 13's gentle contact; its event's ``threshold_ratio`` is NaN, there being no
ratio rule, and its message names the sum that tripped).

Every ``/ur5/wrench`` sample (stamped in simulated time under ``use_sim_time``) goes into
``force_logic.ForceMonitorLogic``. ``/force_monitor/arm`` (SetBool) zeroes on the FIFO taken at
rest and arms, or disarms; ``/force_monitor/zero`` (Trigger) zeroes only. While armed, an event
(a contact, a NaN or inf sample, a silent sensor) calls ``/ur5/stop`` and waits for its answer,
then publishes a ``vial_msgs/ContactEvent`` on ``/force_monitor/contact``, and only then
acknowledges the sample on ``/monitors/heartbeat``.

That order is the lockstep of the README: the mujoco bridge does not step past a wrench sample
until every armed monitor has acknowledged it, so a stop decided on a sample reaches the arm
before the next physics step, whatever the host's speed. Hence every armed sample gets a
heartbeat (``armed = true``, the sample's stamp), and a disarm (by the service or after an
event) one with ``armed = false``.

Decisions documented here:

- The monitor fires once: after an event it is disarmed and its FIFO restarted (as on every
  disarm), so samples of the contact can never become the next static value; the next guarded
  move zeroes on a fresh second of samples taken after the stop.
- ``stop_sent`` is true only when ``/ur5/stop`` answered with success. When it did not (not
  available, no answer within ``stop_timeout``, refused), the event is still published with
  ``stop_sent = false`` and the heartbeat for the sample is WITHHELD: the bridge then keeps
  the simulation held and, after its ``lockstep_timeout``, stops the arm itself. Publishing
  the acknowledgement would let the arm run on through a contact nobody stopped.
- Silence is checked by a wall-clock timer (a ROS-time timer would stop with ``/clock``,
  which a dead bridge also stops) against two limits: ``silence_timeout`` of sample time (the
  node clock, ``/clock`` in simulation), and ``wall_silence_timeout`` of wall time since the
  last sample arrived. Arming is refused on a stream that is already silent by either. The
  sample-time limit only counts once no sample has come for ``BACKLOG_GRACE`` of wall time.
- Before the check judges, it takes and processes every sample already waiting in the
  subscription's queue (the samples' own thread, ``vial_common.polled.ThreadedSubscription``,
  hands them over holding the node's lock, which the check holds too: the two never race and
  the stream's order is kept). After this process was starved (a loaded host), the timer may
  run before the samples that piled up meanwhile are handed over; a
  sample that reached the process is not silence, and without this the check would count the
  backlog (the clock runs ahead of it, up to ``silence_timeout`` right after arming a monitor
  that lagged a free-running bridge) as a silent sensor and stop the arm.
- Zeroing and arming wait (up to ``CATCH_UP_TIMEOUT``) until the newest sample processed is
  within ``CAUGHT_UP_FRACTION`` of ``silence_timeout`` of the node clock, and refuse
  otherwise: a monitor that fell behind a free-running bridge would zero on a stale second,
  and then count its backlog as silence. The limit is below the timeout so that arming at the
  edge leaves room: the clock runs on to the next sample (in lockstep) while the rest of the
  backlog is worked off, and one step more must not pass for silence. Sample stamps must
  therefore be on the node's clock (the bridge's ``/clock`` in simulation, the host clock for
  a driver on the same host).
- A NaN or inf sample while disarmed stops nothing (no guarded move runs) but is logged and
  kept out of the FIFO, so a stream of them can never be zeroed on.
- A sample stamped before the previous one while disarmed means the sample clock restarted (a
  new simulation): the FIFO starts afresh. While armed it is an 'invalid' event.
"""

import math
import threading
import time

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy

from geometry_msgs.msg import Vector3, WrenchStamped
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from std_srvs.srv import SetBool, Trigger
from vial_msgs.msg import ContactEvent, MonitorHeartbeat
from vial_common.node_main import fail, run_node
from vial_common.polled import ThreadedSubscription
from vial_common.threaded_clock import take_clock_in_a_thread

from vial_insertion.force_logic import COMPARE_MODES, ForceEvent, ForceMonitorLogic
from vial_insertion.force_logic import RefusedError

WRENCH_TOPIC = '/ur5/wrench'

# Silence check period [s wall]: 2.5 samples at 125 Hz, a quarter of the 0.1 s timeout, so a
# silent sensor is caught within 0.12 s of its last sample.
SILENCE_CHECK_PERIOD = 0.02

# Reliable, as the bridge publishes the streams a lockstep monitor watches: armed, the bridge
# waits for the acknowledgement of every sample, so a dropped one would hold the simulation
# until the lockstep timeout. The queue is deep because, disarmed, the bridge is not held back
# and publishes as fast as it simulates (real_time_factor 0), and every sample dropped while
# the monitor is busy (a service call, a GIL pause) is a hole in the FIFO that zeroing then
# refuses. 4 s at 125 Hz rides out any such pause.
WRENCH_QOS = QoSProfile(depth=500, reliability=QoSReliabilityPolicy.RELIABLE,
                        durability=QoSDurabilityPolicy.VOLATILE)

# [s wall] A sample taken from the queue this recently means the stream is flowing, whatever
# /clock says: the clock subscription keeps only the newest stamp and so runs ahead of a
# backlog of queued samples (say, right after arming a monitor that fell behind a free-running
# bridge), which would otherwise pass for 0.1 s of silence. Past it, the check first takes
# what waits in the queue (_take_pending), so a longer pause of this process (a loaded host)
# is not taken for silence either.
BACKLOG_GRACE = 0.05

# [s wall] How long zeroing or arming waits for the monitor to work off a backlog of samples.
CATCH_UP_TIMEOUT = 1.0

# [1] Zeroing and arming need the newest processed sample within this fraction of
# silence_timeout of the node clock (0.05 s by default: 6 samples at 125 Hz of room before the
# sample-time silence limit, where a lockstep bridge advances the clock by one at a time).
CAUGHT_UP_FRACTION = 0.5

REASONS = {
    'contact': ContactEvent.REASON_FORCE_DEVIATION,
    'invalid': ContactEvent.REASON_SENSOR_INVALID,
    'silent': ContactEvent.REASON_SENSOR_SILENT,
}

# name: (default, description, (lowest, highest) or None). Defaults as in
# config/force_monitor.yaml. The ranges admit 0 where the logic's own check gives the clearer
# message ("must be > 0"); they refuse NaN and negative values at declaration.
PARAMETERS = {
    'buffer_seconds': (1.0, 'FIFO length [s of sample time]; the paper uses one second',
                       (0.0, 10.0)),
    'ratio': (0.2, 'deviation |mean - static| / |static| that is a contact [1]; the paper '
              'uses 0.2', (0.0, 10.0)),
    'compare': ('fifo_mean', f'what is compared with the static value: one of '
                f'{", ".join(COMPARE_MODES)} (fifo_mean is the paper)', None),
    'silence_timeout': (0.1, 'longest gap between wrench samples [s of sample time] before '
                        'the sensor counts as silent', (0.0, 10.0)),
    # 3 s: above the bridge's 2 s lockstep_timeout, for which another armed monitor (the
    # tactile tracker in force_tactile) may legitimately hold simulated time, and with it this
    # stream; a dead bridge is still caught, and it does not move the arm.
    'wall_silence_timeout': (3.0, 'longest gap between wrench samples [s wall]; catches a '
                             'dead bridge, which also stops /clock', (0.0, 60.0)),
    'min_static_norm': (5.0, 'smallest |static| [N] that arming accepts; below it a relative '
                        'rule sinks into the noise (not used by compare=cusum)', (0.0, 1000.0)),
    'cusum_drift': (0.5, "compare=cusum: allowance per sample [noise std]: half the step it "
                    'finds fastest', (0.0, 100.0)),
    'cusum_limit': (18.0, 'compare=cusum: decision limit [noise std]', (0.0, 1000.0)),
    'cusum_sigma_floor': (3.6, 'compare=cusum: least per-axis noise [N] the sums scale by '
                          "(the CB3's 3.6 N)", (0.0, 1000.0)),
    'cusum_sigma_max': (10.0, 'compare=cusum: arming is refused while the noise at rest '
                        "exceeds this [N] on an axis (the CB3's 10 N force precision)",
                        (0.0, 1000.0)),
    'stop_timeout': (1.0, 'longest wait for /ur5/stop to be available and to answer [s wall]',
                     (0.0, 10.0)),
}


def _seconds(stamp):
    """Return a builtin_interfaces/Time as seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def _vector(v):
    """Return a geometry_msgs/Vector3 of a 3-tuple; NaN for a missing one."""
    if v is None:
        v = (math.nan, math.nan, math.nan)
    return Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _deviation_ratio(mean, static):
    """Return ``|mean - static| / |static|``; NaN where either is missing or zero."""
    if mean is None or static is None:
        return math.nan
    norm = math.sqrt(sum(s * s for s in static))
    if norm == 0.0:
        return math.nan
    return math.sqrt(sum((m - s) ** 2 for m, s in zip(mean, static))) / norm


class ForceMonitor(Node):
    """Stops the arm when its force estimate deviates from the static value (the paper)."""

    def __init__(self):
        """Declare and check the parameters, then create the interfaces.

        Raises:
            ValueError: on a parameter of the wrong type, out of range or otherwise invalid,
                naming the parameter.

        """
        super().__init__('force_monitor')
        take_clock_in_a_thread(self)    # /clock without an executor round a message
        self._declare_parameters()
        get = self.get_parameter
        for name in ('wall_silence_timeout', 'stop_timeout'):
            if not get(name).value > 0.0:
                raise ValueError(f'{name} must be > 0 s, got {get(name).value!r}')
        self._wall_silence_timeout = float(get('wall_silence_timeout').value)
        self._stop_timeout = float(get('stop_timeout').value)
        self._logic = self._new_logic()

        self._last_stamp = None     # header stamp of the newest wrench sample
        self._last_wall = None      # time.monotonic() when it arrived
        self._frame_id = ''
        # Guards the logic and the fields above. Held through a whole reaction (stop, report,
        # acknowledge, restart the FIFO), so that an arm request can never zero on the
        # samples of the contact that is being reported.
        self._lock = threading.Lock()

        # One group per concern: the silence check (which may wait for the stop); the
        # services (which may wait for the samples to catch up); the /ur5/stop client, whose
        # answer an executor thread takes while the sample thread or the check waits.
        sensing = MutuallyExclusiveCallbackGroup()
        commands = MutuallyExclusiveCallbackGroup()
        stopping = MutuallyExclusiveCallbackGroup()
        reliable = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
        self._pub_contact = self.create_publisher(ContactEvent, '/force_monitor/contact',
                                                  reliable)
        # Depth as the bridge's subscription: a burst of acknowledgements must not drop one.
        self._pub_heartbeat = self.create_publisher(
            MonitorHeartbeat, '/monitors/heartbeat',
            QoSProfile(depth=100, reliability=QoSReliabilityPolicy.RELIABLE))
        self._stop = self.create_client(Trigger, '/ur5/stop', callback_group=stopping)
        # Read by a thread of its own (vial_common.polled), not the executor: in lockstep
        # the bridge waits for the acknowledgement of every armed sample, and the executor's
        # round per message was most of this node's CPU and of that wait. The thread holds
        # the node's lock while it hands samples over (the silence check takes them too).
        self._sub = ThreadedSubscription(
            self, WrenchStamped, WRENCH_TOPIC, self._take_sample, depth=WRENCH_QOS.depth,
            reliability=WRENCH_QOS.reliability, durability=WRENCH_QOS.durability,
            lock=self._lock, on_error=lambda e: fail(self, f'reading the wrench: {e!r}'))
        self.create_service(SetBool, '/force_monitor/arm', self._on_arm,
                            callback_group=commands)
        self.create_service(Trigger, '/force_monitor/zero', self._on_zero,
                            callback_group=commands)
        # The silence check acts only while armed, so its timer runs only then (reset by the
        # arming, cancelled by the first check that finds the monitor disarmed): at 50 Hz
        # an executor round each, it cost the node about 3 % of a core through the stretches
        # of a trial in which nothing was armed (py-spy, docs/benchmarks.md).
        self._silence_timer = self.create_timer(
            SILENCE_CHECK_PERIOD, self._check_silence, callback_group=sensing,
            clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._silence_timer.cancel()
        logic = self._logic
        self.get_logger().info(
            f'watching {self._sub.topic_name}: {logic.buffer_seconds:g} s FIFO, '
            f'stop on {logic.stop_rule()}, silence after '
            f'{logic.silence_timeout:g} s of sample time or {self._wall_silence_timeout:g} s '
            'of wall time')

    # Set-up ----------------------------------------------------------------------------

    def _declare_parameters(self):
        for name, (default, description, bounds) in PARAMETERS.items():
            descriptor = ParameterDescriptor(description=description, read_only=True)
            if bounds is not None:
                descriptor.floating_point_range = [
                    FloatingPointRange(from_value=bounds[0], to_value=bounds[1], step=0.0)]
            try:
                self.declare_parameter(name, default, descriptor)
            except ParameterException as e:
                detail = e.args[0] if e.args else str(e)
                if isinstance(e, InvalidParameterTypeException) and isinstance(default, float):
                    detail += f' (write a double, e.g. {default!r})'
                raise ValueError(f'parameter {name} refused: {detail}') from None

    def _new_logic(self):
        """Return a ForceMonitorLogic from the parameters (ValueError names a bad one)."""
        get = self.get_parameter
        return ForceMonitorLogic(
            buffer_seconds=get('buffer_seconds').value, ratio=get('ratio').value,
            silence_timeout=get('silence_timeout').value,
            min_static_norm=get('min_static_norm').value, compare=get('compare').value,
            cusum_drift=get('cusum_drift').value, cusum_limit=get('cusum_limit').value,
            cusum_sigma_floor=get('cusum_sigma_floor').value,
            cusum_sigma_max=get('cusum_sigma_max').value)

    # Wrench samples --------------------------------------------------------------------

    def _take_sample(self, msg):
        self._last_wall = time.monotonic()
        self._last_stamp = msg.header.stamp
        self._frame_id = msg.header.frame_id
        t = _seconds(msg.header.stamp)
        f = msg.wrench.force
        logic = self._logic
        if (not logic.armed and logic.last_sample_time is not None
                and t < logic.last_sample_time):
            self.get_logger().warn(
                f'wrench time went back from {logic.last_sample_time:.3f} s to {t:.3f} s while '
                'disarmed (simulation restarted?): FIFO restarted')
            logic = self._logic = self._new_logic()
        was_armed = logic.armed
        event = logic.add_sample(t, (f.x, f.y, f.z))
        if not was_armed:
            if event is not None:
                # Nothing to stop while disarmed; the sample is kept out of the FIFO.
                self.get_logger().warn(f'wrench sample ignored while disarmed: {event.detail}',
                                       throttle_duration_sec=1.0)
            return
        if event is not None:
            self._react(event, msg.header.stamp)
            return
        self._heartbeat(msg.header.stamp, armed=True)

    def _check_silence(self):
        with self._lock:
            self._check_silence_locked()

    def _check_silence_locked(self):
        if not self._logic.armed:
            self._silence_timer.cancel()    # the next arming resets it
            return
        waited = time.monotonic() - self._last_wall
        if waited > BACKLOG_GRACE:
            # Late by the wall clock: first work off what already arrived (module docstring).
            self._take_pending()
            if not self._logic.armed:     # one of them was an event, already answered
                return
            waited = time.monotonic() - self._last_wall
        logic = self._logic
        if waited > self._wall_silence_timeout:
            mean = logic.fifo_mean()
            event = ForceEvent(
                reason='silent', time=self._now(), static=logic.static, mean=mean,
                ratio=_deviation_ratio(mean, logic.static), peak=logic.peak,
                detail=f'no wrench sample for {waited:.3f} s of wall time (timeout '
                       f'{self._wall_silence_timeout:.3f} s; the newest is stamped '
                       f'{_seconds(self._last_stamp):.3f} s)')
            logic.disarm()
        elif waited > BACKLOG_GRACE:
            event = logic.check_silence(self._now())
        else:
            event = None
        if event is not None:
            self._react(event, self.get_clock().now().to_msg())

    def _take_pending(self):
        """Process the samples waiting in the subscription's queue, up to its depth.

        Called from the silence check under the lock, which the subscription's thread also
        holds while it hands samples over: the order of the stream is kept. After an event
        (the monitor is then disarmed) the rest are taken as samples of a disarmed monitor.
        """
        for msg in self._sub.take():
            self._take_sample(msg)

    # Events ----------------------------------------------------------------------------

    def _react(self, event, stamp):
        """Stop the arm, wait for the answer, report the event, then acknowledge."""
        stop_sent, stop_note = self._call_stop()
        logic = self._logic
        mean = logic.fifo_mean()
        msg = ContactEvent()
        msg.header.stamp = stamp
        msg.header.frame_id = self._frame_id
        msg.reason = REASONS[event.reason]
        msg.source = self.get_name()
        msg.message = f'{event.detail}; /ur5/stop: {stop_note}'
        msg.static_force = _vector(logic.static)
        msg.force = _vector(mean)
        # For a contact, the ratio that tripped (of the sample under compare='sample'); for a
        # fault, that of the FIFO mean, so the field still tells how loaded the vial was.
        msg.deviation_ratio = float(event.ratio if event.reason == 'contact'
                                    else _deviation_ratio(mean, logic.static))
        msg.threshold_ratio = math.nan if logic.compare == 'cusum' else logic.ratio
        msg.peak_force = float(event.peak)
        msg.stop_sent = stop_sent
        self._pub_contact.publish(msg)
        log = self.get_logger().warn if stop_sent else self.get_logger().error
        log(f'{event.reason} event at t={event.time:.3f} s: {msg.message}')
        logic.reset()
        if not stop_sent:
            self.get_logger().error(
                'stop not confirmed: withholding the heartbeat so that the bridge holds the '
                'simulation and its lockstep watchdog stops the arm')
            return
        # The acknowledgement of the triggering sample goes out only now, after the stop was
        # answered: this is what makes the stop land at the same simulated time on any host.
        ack = self._last_stamp if event.reason == 'silent' else stamp
        if event.reason != 'silent':
            self._heartbeat(ack, armed=True)
        self._heartbeat(ack, armed=False)

    def _call_stop(self):
        """Call /ur5/stop and wait for its answer; return (confirmed, note)."""
        if not self._stop.service_is_ready() and not self._stop.wait_for_service(
                timeout_sec=self._stop_timeout):
            return False, f'not available within {self._stop_timeout:g} s'
        answered = threading.Event()
        future = self._stop.call_async(Trigger.Request())
        future.add_done_callback(lambda _: answered.set())
        if not answered.wait(self._stop_timeout):
            self._stop.remove_pending_request(future)
            return False, f'no answer within {self._stop_timeout:g} s'
        response = future.result()
        if response is None:
            return False, 'the call failed'
        return bool(response.success), response.message or ('done' if response.success
                                                            else 'refused')

    def _heartbeat(self, stamp, armed):
        msg = MonitorHeartbeat()
        msg.header.stamp = stamp if stamp is not None else self.get_clock().now().to_msg()
        msg.header.frame_id = self._frame_id
        msg.monitor = self.get_name()
        msg.topic = self._sub.topic_name
        msg.armed = armed
        self._pub_heartbeat.publish(msg)

    # Services --------------------------------------------------------------------------

    def _on_arm(self, request, response):
        if not request.data:
            with self._lock:
                was_armed = self._logic.armed
                self._logic.disarm()
                self._logic.reset()
                self._heartbeat(self._last_stamp, armed=False)
            response.success = True
            response.message = 'disarmed' if was_armed else 'was not armed'
            self.get_logger().info(f'{response.message}: FIFO restarted')
            return response

        def zero_and_arm():
            estimate = self._logic.zero()
            self._logic.arm()
            self._silence_timer.reset()
            # Tell the bridge at once: it accepts a guarded move only while a monitor is armed.
            self._heartbeat(self._last_stamp, armed=True)
            return estimate

        try:
            estimate = self._when_caught_up('arm', zero_and_arm)
        except RefusedError as e:
            return self._refuse(response, 'arming', e.reason)
        logic = self._logic
        response.success = True
        response.message = f'armed: {self._describe(estimate)}; stop on {logic.stop_rule()}'
        self.get_logger().info(response.message)
        return response

    def _on_zero(self, request, response):
        try:
            estimate = self._when_caught_up('zero', self._logic.zero)
        except RefusedError as e:
            return self._refuse(response, 'zeroing', e.reason)
        response.success = True
        response.message = f'zeroed: {self._describe(estimate)}'
        self.get_logger().info(response.message)
        return response

    def _refuse(self, response, what, reason):
        response.success = False
        response.message = reason
        self.get_logger().warn(f'{what} refused: {reason}')
        return response

    # Helpers ---------------------------------------------------------------------------

    def _now(self):
        """Return the node clock in seconds (simulated time under use_sim_time)."""
        return self.get_clock().now().nanoseconds * 1e-9

    def _when_caught_up(self, what, action):
        """Return ``action()``, run under the lock once the samples have caught up.

        Raises:
            RefusedError: when no sample came, the stream went silent, the FIFO did not catch
                up within ``CATCH_UP_TIMEOUT``, or ``action`` refuses.

        """
        deadline = time.monotonic() + CATCH_UP_TIMEOUT
        limit = CAUGHT_UP_FRACTION * self._logic.silence_timeout
        while True:
            with self._lock:
                # What has arrived first, in order (the subscription's thread takes the same
                # lock): in a held simulation every sample up to the clock is in by now, and
                # the zero is then taken on the same samples on any host.
                self._take_pending()
                if self._last_wall is None:
                    raise RefusedError(
                        f'cannot {what}: no wrench sample received on {self._sub.topic_name}')
                waited = time.monotonic() - self._last_wall
                if waited > self._wall_silence_timeout:
                    raise RefusedError(
                        f'cannot {what}: no wrench sample for {waited:.3f} s of wall time '
                        f'(timeout {self._wall_silence_timeout:.3f} s)')
                last = self._logic.last_sample_time
                if last is None:
                    raise RefusedError(f'cannot {what}: no valid wrench sample received yet')
                behind = self._now() - last
                if behind <= limit:
                    return action()
            if time.monotonic() > deadline:
                raise RefusedError(
                    f'cannot {what}: the newest wrench sample is {behind:.3f} s older than '
                    f'the clock (limit {limit:.3f} s) after '
                    f'{CATCH_UP_TIMEOUT:g} s of waiting: the sensor is silent, or this host '
                    'cannot keep up with it')
            time.sleep(0.002)

    @staticmethod
    def _describe(estimate):
        v, s = estimate.value, estimate.std
        return (f'static ({v[0]:.2f}, {v[1]:.2f}, {v[2]:.2f}) N, |static| {estimate.norm:.2f} '
                f'N, sample std ({s[0]:.2f}, {s[1]:.2f}, {s[2]:.2f}) N over {estimate.samples} '
                f'samples in {estimate.span:.3f} s')


def main(args=None):
    """Run the force monitor until Ctrl-C."""
    # One thread per callback group: samples (which may be waiting for /ur5/stop), the
    # services, the stop answer, and /clock in the node's default group.
    run_node(ForceMonitor, 'force_monitor', ValueError, num_threads=4, args=args)


if __name__ == '__main__':
    main()
