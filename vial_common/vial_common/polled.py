"""A subscription read when the node needs it, not a callback per message.

Why: in rclpy every message delivered to a callback costs the receiving process about 0.5-0.8
ms of Python (the executor rebuilds its wait set, takes the message, hands a task to a worker
thread: a 125 Hz /clock alone is 6.6-9.6 % of a core in ``bench/clock_cost.py``; py-spy on a
force trial, ``bench/profile_summary.py``, 2026-12-18). The
orchestrator needs the TCP pose and the joint state only when a step of the workflow asks "the
sample no older than now", and the rack detector needs the TCP poses only when it detects,
yet both paid for every 125 Hz sample. With the polled reads their CPU per simulated second
in force trials went from 0.24 to 0.12 s and from 0.17 to 0.09 s (``bench/trial_cpu.py``,
docs/benchmarks.md "Speed").

A ``PolledSubscription`` is a real subscription of the node (``ros2 node info`` lists it;
remapping applies; the middleware receives and acknowledges every sample as before) that is
not registered with the node's executor: nothing wakes on it. The middleware keeps the newest
``depth`` samples (KEEP_LAST); ``take`` deserialises what arrived since the last call.
This relies on rclpy's subscription handle (``take_message``, what rclpy's own executor
calls), created the way ``Node.create_subscription`` creates it (rclpy 7.1, Jazzy).

A ``ThreadedSubscription`` is a polled subscription with a thread of its own that sleeps in
an rcl wait set holding it alone and hands each message to a callback: for a stream that
must be read as it comes (the /clock of a ``use_sim_time`` node, the wrench a force monitor
acknowledges sample by sample) without the executor's round per message. Measured by
``bench/clock_cost.py``: the 125 Hz /clock cost a node 6.6-9.6 % of a core through rclpy's
executors, and this thread takes it for less (docs/benchmarks.md, "Speed: streams read by
a thread of their own").
"""

import logging

import threading

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile
from rclpy.qos import QoSReliabilityPolicy
from rclpy.type_support import check_is_valid_msg_type


class PolledSubscription:
    """The newest ``depth`` messages of a topic, taken on demand (see the module doc)."""

    def __init__(self, node, msg_type, topic, depth=1,
                 reliability=QoSReliabilityPolicy.RELIABLE,
                 durability=QoSDurabilityPolicy.VOLATILE):
        check_is_valid_msg_type(msg_type)
        if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
            # KEEP_LAST with depth 0 is the middleware's default depth, not "none kept".
            raise ValueError(f'a polled subscription keeps at least one sample: depth '
                             f'{depth!r}')
        self.msg_type = msg_type
        self.topic = topic
        self.qos = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=depth,
                              reliability=reliability, durability=durability)
        with node.handle:
            self._handle = _rclpy.Subscription(node.handle, msg_type, topic,
                                               self.qos.get_c_qos_profile())
        self._lock = threading.Lock()

    def _live(self):
        if self._handle is None:
            raise RuntimeError(f'the polled subscription to {self.topic} was destroyed')
        return self._handle

    @property
    def topic_name(self):
        """The topic's resolved name (after remapping); RuntimeError once destroyed."""
        handle = self._live()
        with handle:
            return handle.get_topic_name()

    def get_publisher_count(self):
        """Publishers matched with this subscription now; RuntimeError once destroyed."""
        handle = self._live()
        with handle:
            return handle.get_publisher_count()

    def take(self):
        """Every message received since the last call, oldest first (at most ``depth``);
        nothing once destroyed."""
        taken = []
        with self._lock:
            if self._handle is None:
                return taken
            with self._handle:
                while True:
                    msg_info = self._handle.take_message(self.msg_type, False)
                    if msg_info is None:
                        return taken
                    taken.append(msg_info[0])

    def destroy(self):
        """Destroy the subscription (idempotent)."""
        with self._lock:
            if self._handle is not None:
                self._handle.destroy_when_not_in_use()
                self._handle = None


# [s] A threaded subscription's wait ends this often with nothing to take, to see whether
# it was closed or the context shut down (a guard condition wakes it at once on close).
WAIT_SLICE = 0.5
# The node attribute listing its threaded subscriptions (see ``destroy_threaded``).
THREADED_ATTRIBUTE = '_vial_threaded_subscriptions'


def destroy_threaded(node):
    """Stop and destroy every ThreadedSubscription made on ``node`` (idempotent)."""
    for subscription in node.__dict__.pop(THREADED_ATTRIBUTE, []):
        subscription.destroy()


class ThreadedSubscription(PolledSubscription):
    """A subscription whose messages a thread of its own takes and hands to ``callback``.

    The callback runs in that thread, one message at a time, oldest first, outside every
    callback group of the node: state it shares with the node's callbacks needs a lock.
    Given ``lock``, the thread holds it while it takes messages and hands them over, so
    that a node callback holding it may take pending messages itself (``take``) with the
    order of the stream kept.
    A callback that raises (or a wait that fails while the reader is open) is logged with
    the topic and ``on_error(exception)`` is called (default: none), and the thread ends
    (quietly when the context was shut down meanwhile: that is the node's shutdown): a
    node that cannot go on reading its stream should say so (``vial_common.node_main.fail``),
    not read on half-broken.
    With ``autostart`` false nothing is handed over before ``start()`` (a node whose
    callback needs the rest of its constructor calls it last).
    """

    def __init__(self, node, msg_type, topic, callback, depth=10,
                 reliability=QoSReliabilityPolicy.RELIABLE,
                 durability=QoSDurabilityPolicy.VOLATILE, on_error=None, lock=None,
                 autostart=True):
        super().__init__(node, msg_type, topic, depth=depth, reliability=reliability,
                         durability=durability)
        self._callback = callback
        self._callback_lock = lock if lock is not None else threading.Lock()
        self._on_error = on_error
        self._context = node.context
        self._logger = node.get_logger()
        with self._context.handle:
            self._wake = _rclpy.GuardCondition(self._context.handle)
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True,
                                        name=f'threaded {topic}')
        # vial_common.node_main.run_node stops the node's readers at its shutdown, before the
        # node and the context go (a thread left in an rcl wait at exit is a crash risk).
        node.__dict__.setdefault(THREADED_ATTRIBUTE, []).append(self)
        if autostart:
            self.start()

    def start(self):
        """Start handing messages over (once; those that arrived before are kept, up to
        ``depth``)."""
        if not self._thread.is_alive() and not self._closed.is_set():
            self._thread.start()

    def _wait(self, wait_set):
        """Block in the wait set until a message, the guard or the slice; False once the
        subscription or the context is gone."""
        with self._lock:
            handle = self._handle
        if handle is None or self._closed.is_set() or not self._context.ok():
            return False
        try:
            with handle, self._wake, self._context.handle:
                wait_set.clear_entities()
                wait_set.add_subscription(handle)
                wait_set.add_guard_condition(self._wake)
                wait_set.wait(int(WAIT_SLICE * 1e9))
        except Exception as e:  # noqa: B902 - expected when closed or shut down, else reported
            if not self._closed.is_set() and self._context.ok():
                self._report(e)
            return False
        return True

    def _report(self, e):
        """Say the reader stops on ``e`` (logged, then ``on_error``)."""
        self._logger.error(f'reading {self.topic}: {e!r}; this reader stops')
        logging.getLogger(__name__).error('reader of %s stops', self.topic, exc_info=e)
        if self._on_error is not None:
            self._on_error(e)

    def _run(self):
        with self._context.handle:
            wait_set = _rclpy.WaitSet(1, 1, 0, 0, 0, 0, self._context.handle)
        while self._wait(wait_set):
            with self._callback_lock:
                if not self._deliver():
                    return

    def _deliver(self):
        """Hand what arrived to the callback; False when the reader must stop."""
        for msg in self.take():
            if self._closed.is_set():
                return False
            try:
                self._callback(msg)
            except Exception as e:  # noqa: B902 - reported, then the reader stops
                # Unless the context went meanwhile: a Ctrl-C shuts it down from rclpy's
                # signal handler while a message is handed over, and the callback's publish
                # then fails ("publisher's context is invalid"). That is the shutdown, not a
                # broken stream (digit_tracker exited 1 so after a clean SIGINT, seen in a
                # fresh-clone make test; the next graph on the domain still saw it).
                if not self._closed.is_set() and self._context.ok():
                    self._report(e)
                return False
        return True

    def destroy(self):
        """Stop the thread (it finishes the callback it is in) and destroy the subscription."""
        self._closed.set()
        try:
            with self._wake:
                self._wake.trigger_guard_condition()
        except Exception:  # noqa: B902 - already destroyed with the context
            pass
        if self._thread.ident is not None and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
        super().destroy()
