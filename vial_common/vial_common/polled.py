"""A subscription read when the node needs it, not a callback per message.

Why: in rclpy every message delivered to a callback costs the receiving process about 0.3-0.5
ms of Python (the executor rebuilds its wait set, takes the message, hands a task to a worker
thread; measured in bench/clock_cost.py and with py-spy on a force trial, 2026-12-18). The
orchestrator needs the TCP pose and the joint state only when a step of the workflow asks "the
sample no older than now", and the rack detector needs the TCP poses only when it detects,
yet both paid for every 125 Hz sample: about 0.3 s of CPU per simulated second between them.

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
        self.msg_type = msg_type
        self.topic = topic
        self.qos = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=depth,
                              reliability=reliability, durability=durability)
        with node.handle:
            self._handle = _rclpy.Subscription(node.handle, msg_type, topic,
                                               self.qos.get_c_qos_profile())
        self._lock = threading.Lock()

    @property
    def topic_name(self):
        """The topic's resolved name (after remapping)."""
        with self._handle:
            return self._handle.get_topic_name()

    def get_publisher_count(self):
        """Publishers matched with this subscription now."""
        with self._handle:
            return self._handle.get_publisher_count()

    def take(self):
        """Every message received since the last call, oldest first (at most ``depth``)."""
        taken = []
        if self._handle is None:
            return taken
        with self._lock, self._handle:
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
