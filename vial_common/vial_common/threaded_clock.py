"""/clock read by a thread of the node's own, not through the executor.

Under ``use_sim_time`` rclpy's TimeSource subscribes to /clock with a callback that the
node's executor runs: at the bridge's 125 Hz every message cost each node about 0.5-0.8 ms
of Python (``bench/clock_cost.py``: 6.6-9.6 % of a core for nothing but the clock), and
five or six nodes of the graph paid it. ``take_clock_in_a_thread(node)`` makes the node's
TimeSource take /clock with a ``vial_common.polled.ThreadedSubscription`` instead: the
same topic, QoS (best effort, depth 1) and ``clock_callback``, so the node clock, its
timers and ``use_sim_time`` changes at run time behave as before; only the thread differs.

``on_clock_tick(node, callback, period)`` has the clock thread call ``callback()`` at the
first /clock message of each ``period`` of simulated time, once it is applied: a periodic
check in simulated time without a timer. An rcl timer on the ROS clock wakes the node's
executor whenever /clock moves it on (rcl's time-jump callback triggers the timer's guard
condition), so a 100 Hz silence check of ``digit_tracker`` cost its executor a round at
every one of the 125 /clock messages a simulated second, about 14 % of a core
(``bench/tracker_cpu.py``, docs/benchmarks.md "Speed: checks that wake no executor").
``PeriodSchedule`` is that schedule alone, without ROS.

This swaps the class of the node's TimeSource for a subclass (rclpy 7.1 internals:
``Node._time_source``, ``TimeSource._clock_sub``, ``_subscribe_to_clock_topic``); another
rclpy is refused with a RuntimeError naming what is missing.
"""

import math

from rclpy.qos import QoSReliabilityPolicy
from rclpy.time_source import CLOCK_TOPIC, TimeSource
from rosgraph_msgs.msg import Clock

from vial_common.node_main import fail
from vial_common.polled import ThreadedSubscription


class PeriodSchedule:
    """When a check every ``period`` of a clock read in steps is due: at the first reading in
    each whole period (``floor(t / period)`` moved on), as an rcl timer of that period fires
    on a clock that jumps; at once after the clock went back (a restarted simulation)."""

    def __init__(self, period):
        """``period`` [s]: a finite number > 0; ValueError otherwise."""
        if isinstance(period, bool) or not isinstance(period, (int, float)) or \
                not math.isfinite(period) or period <= 0.0:
            raise ValueError(f'period must be a finite number of seconds > 0, got {period!r}')
        self._period_ns = max(1, int(round(period * 1e9)))
        self._next_ns = None

    def due(self, now_ns):
        """Whether the check is due at clock reading ``now_ns`` [ns]; True starts the next
        period."""
        if self._next_ns is not None and \
                self._next_ns - self._period_ns <= now_ns < self._next_ns:
            return False
        self._next_ns = (now_ns // self._period_ns + 1) * self._period_ns
        return True


class _ThreadedTimeSource(TimeSource):
    """rclpy's TimeSource, its /clock taken by a ThreadedSubscription."""

    def _subscribe_to_clock_topic(self):
        if self._clock_sub is None:
            node = self._get_node()
            if node is not None:
                # A node whose clock stopped cannot work in simulated time: it stops, saying
                # why (vial_common.node_main.fail), rather than running on a frozen clock.
                self._clock_sub = ThreadedSubscription(
                    node, Clock, CLOCK_TOPIC, self._on_clock, depth=1,
                    reliability=QoSReliabilityPolicy.BEST_EFFORT,
                    on_error=lambda e: fail(node, f'reading /clock: {e!r}'))

    def _on_clock(self, msg):
        self.clock_callback(msg)
        if self._tick_callbacks:
            now_ns = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec
            for schedule, callback in self._tick_callbacks:
                if schedule.due(now_ns):
                    callback()

    def _drop_clock_subscription(self):
        if self._clock_sub is not None:
            self._clock_sub.destroy()
            self._clock_sub = None

    @property
    def ros_time_is_active(self):
        return self._ros_time_is_active

    @ros_time_is_active.setter
    def ros_time_is_active(self, enabled):
        if self._ros_time_is_active == enabled:
            return
        self._ros_time_is_active = enabled
        for clock in self._associated_clocks:
            clock._set_ros_time_is_active(enabled)
        if enabled:
            self._subscribe_to_clock_topic()
        else:
            self._drop_clock_subscription()

    def detach_node(self):
        self._drop_clock_subscription()
        self._node_weak_ref = None


def take_clock_in_a_thread(node):
    """Have ``node``'s TimeSource read /clock in a thread of its own (see the module doc).

    Call it in the node's constructor; with ``use_sim_time`` false nothing subscribes until
    it is set true.
    """
    source = getattr(node, '_time_source', None)
    if not isinstance(source, TimeSource) or not all(
            hasattr(source, name) for name in ('_clock_sub', '_subscribe_to_clock_topic',
                                               '_ros_time_is_active', '_get_node')):
        raise RuntimeError('this rclpy has no Node._time_source with _clock_sub: the clock '
                           'thread relies on rclpy 7.1 (Jazzy) internals')
    if type(source) is _ThreadedTimeSource:
        return
    if source._clock_sub is not None:
        node.destroy_subscription(source._clock_sub)
        source._clock_sub = None
    source.__class__ = _ThreadedTimeSource
    source._tick_callbacks = []
    if source.ros_time_is_active:
        source._subscribe_to_clock_topic()


def on_clock_tick(node, callback, period):
    """Have ``node``'s clock thread call ``callback()`` at the first /clock message of each
    ``period`` [s] of simulated time (``PeriodSchedule``), after the message is applied.

    ``take_clock_in_a_thread(node)`` must have run. The callback runs on the clock thread
    (outside every callback group: what it shares needs a lock) while simulated time is
    active; it must be quick, as the next /clock waits for it (hand slow work to the
    executor, e.g. through a guard condition). An exception it raises stops the node as a
    failed /clock read does.

    Raises:
        RuntimeError: when the node's /clock is not taken by a thread (call
            ``take_clock_in_a_thread`` first).
        ValueError: when ``period`` is not a finite number > 0.

    """
    source = getattr(node, '_time_source', None)
    if type(source) is not _ThreadedTimeSource:
        raise RuntimeError('on_clock_tick needs the clock thread: call '
                           'take_clock_in_a_thread(node) first')
    source._tick_callbacks.append((PeriodSchedule(period), callback))
