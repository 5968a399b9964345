"""vial_recorder: record the cell's topics into a rosbag2 bag (MCAP storage) through rosbags.

What ``ros2 bag record -s mcap`` would do, for the topics of the interface contract (DESIGN
section 4), with no rosbag2 install: ros2 bag is not served as a wheel, ``rosbags`` is. Every
topic is subscribed to raw (the CDR bytes as they arrive, no deserialisation) and written with
its message definition as ``ros2 bag record`` embeds it (``bagio.interface_msgdef``: the
installed .msg files of the type and of every type it uses), so that ``ros2 bag info``,
Foxglove and ``rosbags``' AnyReader, given none of our types, read the bag. Timestamps are
the receive time on the system clock, as ``ros2 bag record`` stores them: a campaign brings
one system up per fingertip kind and each starts its simulated clock at zero again, so
simulated time would not be monotonic in a campaign's bag; the messages' own header stamps
keep the simulated time.

Raw images (the wrist camera, both DIGITs, the detector's debug image) are recorded only with
``record_images`` true: at 0.9 MB a camera frame they would outgrow everything else.

``/vial_recorder/status`` (std_srvs/Trigger) answers ``success`` once every publisher in the
graph of a recorded topic is matched (a tool waits for it before the work it records starts)
and the message counts so far. ``/vial_recorder/trial_results`` (std_msgs/UInt32, reliable,
transient local) is the number of trial results written to the bag and put on disk so far: a
tool that keeps its own list of finished trials (``vial_campaign``'s results.jsonl) waits for
it before it counts a trial as finished, so that its list never holds a trial the bag lacks.

Parameters: ``output`` (the bag directory; it must not exist), ``record_images`` (false),
``topics`` (names to record instead of the default set; each must be one of ``TOPIC_TYPES``),
``expect`` (recorded topics that must have a matched publisher before the status says ready).

Closing: Ctrl-C (SIGINT) and SIGTERM end the spin and the bag is closed (its summary and
``metadata.yaml`` written). Started by ``vial_campaign`` with a parent-death signal, the
recorder also closes its bag when the campaign runner is killed, even by SIGKILL. A recorder
itself killed outright leaves no MCAP summary and no ``metadata.yaml`` (rosbags writes them at
close): after every trial result the pending chunk is written to disk (``bagio.checkpoint``),
and ``bagio.recover_bag`` (``vial_evaluate --recover``) rebuilds a readable bag holding
everything up to the last finished trial.
"""

import os
import threading
import time

from rclpy.node import Node
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy

from geometry_msgs.msg import PoseStamped, WrenchStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import UInt32
from std_srvs.srv import Trigger
from vial_msgs.msg import ContactEvent, RackDetection, SceneTruth, TactileContact, TrialResult

from rosbags.rosbag2 import StoragePlugin, Writer

from vial_common.node_main import run_node
from vial_common.threaded_clock import take_clock_in_a_thread
from vial_insertion import bagio

# Topic -> (ROS type name, Python class, reliable?). Reliable for the sparse topics whose every
# message counts (a trial's result, a contact, a detection); best effort (which matches the
# reliable publishers too) for the streams, so a slow recorder never holds a publisher back.
TOPIC_TYPES = {
    '/clock': ('rosgraph_msgs/msg/Clock', Clock, False),
    '/joint_states': ('sensor_msgs/msg/JointState', JointState, False),
    '/ur5/tcp_pose': ('geometry_msgs/msg/PoseStamped', PoseStamped, False),
    '/ur5/wrench': ('geometry_msgs/msg/WrenchStamped', WrenchStamped, False),
    '/camera/color/camera_info': ('sensor_msgs/msg/CameraInfo', CameraInfo, False),
    # Reliable as the bridge publishes it: best effort loses about half of the 0.9 MB frames.
    '/camera/color/image_raw': ('sensor_msgs/msg/Image', Image, True),
    '/digit/left/image_raw': ('sensor_msgs/msg/Image', Image, False),
    '/digit/right/image_raw': ('sensor_msgs/msg/Image', Image, False),
    '/tactile/contact': ('vial_msgs/msg/TactileContact', TactileContact, True),
    '/digit_tracker/contact': ('vial_msgs/msg/ContactEvent', ContactEvent, True),
    '/force_monitor/contact': ('vial_msgs/msg/ContactEvent', ContactEvent, True),
    '/rack_detector/detection': ('vial_msgs/msg/RackDetection', RackDetection, True),
    '/rack_detector/debug_image': ('sensor_msgs/msg/Image', Image, True),
    bagio.TRIAL_RESULT_TOPIC: (bagio.TRIAL_RESULT_TYPE, TrialResult, True),
    '/sim/truth': ('vial_msgs/msg/SceneTruth', SceneTruth, True),
}
IMAGE_TOPICS = ('/camera/color/image_raw', '/digit/left/image_raw', '/digit/right/image_raw',
                '/rack_detector/debug_image')
DEFAULT_TOPICS = tuple(t for t in TOPIC_TYPES if t not in IMAGE_TOPICS)


class Recorder(Node):
    """Subscribes to the chosen topics and writes what arrives to one MCAP bag."""

    def __init__(self):
        """Open the bag named by ``output`` and subscribe; ValueError on a bad parameter."""
        super().__init__('vial_recorder')
        take_clock_in_a_thread(self)    # /clock without an executor round a message
        self.declare_parameter('output', '')
        self.declare_parameter('record_images', False)
        self.declare_parameter('topics', [''])
        self.declare_parameter('expect', [''])
        output = str(self.get_parameter('output').value)
        if not output:
            raise ValueError('parameter output (the bag directory to write) is not set')
        if os.path.exists(output):
            raise ValueError(f'output {output} exists: a bag is never overwritten')
        topics = [t for t in self.get_parameter('topics').value if t]
        if not topics:
            topics = list(DEFAULT_TOPICS)
            if self.get_parameter('record_images').value:
                topics += list(IMAGE_TOPICS)
        unknown = sorted(set(topics) - set(TOPIC_TYPES))
        if unknown:
            raise ValueError(f'unknown topic(s) {unknown}: the recorder knows {list(TOPIC_TYPES)}')
        self._lock = threading.Lock()
        self._counts = dict.fromkeys(topics, 0)
        self._expect = [t for t in self.get_parameter('expect').value if t]
        unknown = sorted(set(self._expect) - set(topics))
        if unknown:
            raise ValueError(f'expect names topic(s) not recorded: {unknown}')
        self._subscriptions_by_topic = {}
        self._writer = Writer(output, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self.path = output
        try:
            self._subscribe(topics)
        except BaseException:
            # A Ctrl-C (or an error) while starting: the bag exists, so close it readable.
            self._writer.close()
            self._writer = None
            raise
        self.get_logger().info(f'recording {len(topics)} topics to {output} (MCAP)')

    def _subscribe(self, topics):
        for topic in topics:
            name, cls, reliable = TOPIC_TYPES[topic]
            qos = QoSProfile(depth=100, reliability=QoSReliabilityPolicy.RELIABLE if reliable
                             else QoSReliabilityPolicy.BEST_EFFORT)
            if topic == '/sim/truth':
                # Latched by the bridge: a late recorder still gets the scene of the moment.
                qos.durability = QoSDurabilityPolicy.TRANSIENT_LOCAL
            connection = bagio.add_connection(self._writer, topic, name)
            self._subscriptions_by_topic[topic] = self.create_subscription(
                cls, topic, lambda data, c=connection, t=topic: self._write(c, t, data), qos,
                raw=True)
        self.create_service(Trigger, '~/status', self._on_status)
        latched = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                             durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
        self._recorded_trials = self.create_publisher(UInt32, '~/trial_results', latched)
        self._recorded_trials.publish(UInt32(data=0))

    def unmatched(self):
        """Topics not ready to record: a publisher in the graph not matched yet, or an
        ``expect`` topic with no matched publisher (the graph as this node knows it may
        still lack it: discovery takes a moment on a loaded host)."""
        subs = self._subscriptions_by_topic
        return [topic for topic, sub in subs.items()
                if sub.get_publisher_count() < self.count_publishers(topic) or
                (topic in self._expect and sub.get_publisher_count() == 0)]

    def _on_status(self, request, response):
        # success: every publisher in the graph is matched, so nothing published from now on
        # is missed (a tool waits for this before it starts the work it records).
        missing = self.unmatched()
        with self._lock:
            total = sum(self._counts.values())
        response.success = not missing
        response.message = (f'recording to {self.path}: {total} messages; ' +
                            (f'not yet matched: {", ".join(missing)}' if missing
                             else 'every publisher matched'))
        return response

    def _write(self, connection, topic, data):
        with self._lock:
            if self._writer is None:
                return
            self._writer.write(connection, time.time_ns(), data)
            self._counts[topic] += 1
            if topic == bagio.TRIAL_RESULT_TOPIC:
                # A trial is complete: put it on disk now (bagio.checkpoint), so that even a
                # recorder killed outright leaves every finished trial recoverable.
                bagio.checkpoint(self._writer)
                self._recorded_trials.publish(UInt32(data=self._counts[topic]))

    def close(self):
        """Close the bag (idempotent): its summary and metadata.yaml are written."""
        with self._lock:
            if self._writer is None:
                return
            self._writer.close()
            self._writer = None
        total = sum(self._counts.values())
        self.get_logger().info(f'bag {self.path} closed: {total} messages')


def main(args=None):
    """Run the recorder until Ctrl-C or SIGTERM, then close the bag."""
    # Signals only set a flag (run_node's flag_signals): a KeyboardInterrupt raised in the
    # middle of a write or of the close, by a parent-death SIGINT after a Ctrl-C, left a bag
    # with no summary and no metadata.yaml (seen in a fresh clone under load, 55985bb).
    run_node(Recorder, 'vial_recorder', (ValueError, bagio.BagError), num_threads=1,
             close=lambda node: node.close(), args=args, flag_signals=True)


if __name__ == '__main__':
    main()
