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
"""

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
