"""digit_tracker: the DIGIT contact pipeline as a ROS 2 node, and the tactile stop.

Wires ``pipeline.ContactTracker`` (one per sensor) and ``calibration.fit`` to ROS; every
algorithm lives in those modules.

Topics
    subscribes ``/digit/<sensor>/image_raw`` (sensor_msgs/Image, rgb8, ``image_width`` x
    ``image_height``, sensor-data QoS) for each name in ``sensors``;
    publishes ``/tactile/contact`` (vial_msgs/TactileContact, reliable): one message per
    frame per sensor, stamped with the frame's stamp, and one ``STATUS_SENSOR_SILENT``
    message per ``silence_timeout`` while a sensor that has published stays silent;
    publishes ``/monitors/heartbeat`` (vial_msgs/MonitorHeartbeat, reliable) while armed.

Values that do not exist for a frame are NaN: ``position_normalized`` and ``tilt`` without
contact, ``deviation*`` without contact or neutral position, ``slip*`` also when no end of
the neutral contact lay inside the image, ``position``, ``deviation`` and ``slip`` (metres)
also without a calibration for that sensor (``calibrated`` false). ``area`` and
``region_count`` are 0 without contact.

Services (``~`` = ``/digit_tracker``)
    ``~/capture_reference`` (std_srvs/Trigger): the next ``reference_frames`` frames of every
    sensor, stamped after the node clock of the request, become its reference set R
    (gripper open, nothing touching the gel); answers once they are in. Clears the neutral
    positions.
    ``~/set_neutral`` (std_srvs/Trigger): the neutral position of each sensor in contact is
    the mean position of its next ``contact_frames`` frames in contact; refused when no
    sensor shows contact. Sensors not in contact get no neutral and are not watched.
    ``~/arm`` (std_srvs/SetBool): arm (true) or disarm (false) the tactile stop.
    ``~/capture_calibration_sample`` (std_srvs/Trigger): records the position of the
    ``calibration_sensor`` (mean of its next ``contact_frames`` frames in contact) as one
    sample of the tactile-physical calibration.
    ``~/clear_calibration_samples`` (std_srvs/Trigger): forgets the recorded samples.
    ``~/calibrate`` (vial_msgs/CalibrateTactile): fits the recorded samples against the
    request's ``offsets`` (the known offsets, in the order the samples were recorded; empty:
    ``calibration_offsets``), writes ``calibration_file`` and uses the fit from then on.
    A successful fit clears the samples; a refused one keeps them.

The tactile stop
    While armed, each frame of a sensor that has a neutral position is checked: the arm is
    stopped (``/ur5/stop``) when ``|deviation_normalized| > deviation_threshold``, or, for a
    calibrated sensor and ``deviation_threshold_m`` > 0, when ``|deviation| >
    deviation_threshold_m``, or (beyond the paper) when ``|slip_normalized| > slip_threshold``
    (any test stops). It is also stopped when such a sensor loses
    contact (``stop_on_contact_loss``), when any sensor sends a bad frame, or when any sensor
    goes silent: a stop loop that cannot see must not let the descent go on. The stop
    disarms the node. Each stop is published on ``~/contact`` (vial_msgs/ContactEvent,
    reliable) once ``/ur5/stop`` has answered: reason REASON_TACTILE_DEVIATION (a deviation or
    a lost contact), REASON_SENSOR_INVALID (a bad frame) or REASON_SENSOR_SILENT, with
    ``stop_sent`` saying whether the stop was confirmed; ``deviation_ratio`` is the
    ``|deviation_normalized|`` (or, for a slip stop, ``|slip_normalized|``) of the stopping
    frame and ``threshold_ratio`` the threshold it passed.
    The orchestrator reads it to tell a contact from a sensor fault.

Lockstep (README, "Lockstep")
    While armed, every processed frame of every sensor is acknowledged by a heartbeat
    (monitor = node name, topic = the frame's topic, stamp = the frame's stamp, armed true),
    published after the ``/ur5/stop`` call that frame decided on has been answered. Arming
    publishes one armed heartbeat per topic with the stamp of its newest processed frame,
    before the service answers, so a guarded move started after ``~/arm`` returns finds the
    monitor armed. Disarming (by the service or after a stop) publishes armed=false for every
    topic. A stop that is not confirmed (no ``/ur5/stop`` server, no answer within
    ``stop_timeout``, or success false) is deliberately not followed by any heartbeat: the
    bridge then holds simulated time and, after its ``lockstep_timeout``, stops the arm
    itself and drops this monitor, the only stop left when ours failed. For the same reason
    the node sends no disarm when it shuts down while armed.
    A capture (``~/capture_reference``, ``~/set_neutral``, ``~/capture_calibration_sample``)
    is acknowledged the same way, frame by frame for the sensors it reads, from its start:
    no frame it needs is lost to a slow tracker, and the frame that completes it is not
    acknowledged but answered by armed=false for its topics. A client that holds simulated
    time (``/sim/advance`` with ``until_released_by`` = this node) then has it held on the
    tick of that frame, whatever the host's speed.

Silence
    A sensor that has published at least one frame is silent when no frame arrived for
    ``silence_timeout`` seconds of the node clock (simulated time with ``use_sim_time``,
    where ``/clock`` keeps running while a sensor is silent). It is checked on every frame
    of the other sensors and every tenth of the timeout (with ``use_sim_time`` by the clock
    thread at the first ``/clock`` of each tenth, not by a timer: a node-clock timer woke
    the executor at every ``/clock`` message; so ``use_sim_time`` is read at start and a
    change is refused), and declared silent at
    the second consecutive check that finds it within two timer periods of the timeout: the
    report comes at most ``silence_timeout`` after the last frame, and frames that arrived
    during a stall of this process but still wait to be handed over are not taken for
    silence. A frame of another sensor declares it at once when the frames' own stamps show
    the gap too (the frame being processed is stamped that much after the silent sensor's
    newest one): a frame still waiting to be handed over carries an older stamp, so the stamps
    cannot mistake a stall of this process for silence. While armed in lockstep, simulated
    time cannot pass a frame before this node has acknowledged it, so that check on the
    other sensors' frames catches a silent sensor at the same simulated time on any host,
    however late the timer runs on a loaded one (at 30 Hz the second late frame would come
    only after the timeout). Stamps on another clock than the node's never declare silence
    alone: the gap on the node clock is required as well. A wall-clock check
    (``wall_silence_timeout``) covers a ``/clock`` that stops too. Arming restarts the count
    (both the node clock's and the stamps'): frames published before the arming are not
    gated and may still be in flight, one 230 kB stream behind the other (measured: 80 ms
    on the loaded 2-core host, a trial stopped 13 ms after arming on a "silent" sensor whose
    frames came 1 ms later); armed, a silent sensor is reported within ``silence_timeout`` of
    the later of its last frame and the arming. Arming itself waits up to ``service_timeout``
    for a sensor that is late just then. Nor is a sensor silent while its last frame arrived
    less than ``backlog_grace`` of wall time ago: the node clock follows the newest
    ``/clock`` message, and a node that was behind a free-running bridge when it was armed
    sees the clock jump ahead of a stream whose frames are still on the way (measured: 0.32 s
    of node clock within 28 ms of wall time after an arming, the lagging stream's frame 9 ms
    later). Without ``/clock`` running faster than twice real time, the grace delays no
    report past ``silence_timeout`` of 0.1 s.
"""

import os
import re
import threading
import time

import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.qos import QoSProfile, QoSReliabilityPolicy

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from sensor_msgs.msg import Image
from std_srvs.srv import SetBool, Trigger
from vial_msgs.msg import ContactEvent, MonitorHeartbeat, TactileContact
from vial_msgs.srv import CalibrateTactile
from vial_common.node_main import fail, run_node
from vial_common.polled import ThreadedSubscription
from vial_common.threaded_clock import on_clock_tick, take_clock_in_a_thread

from vial_tactile import calibration
from vial_tactile.pipeline import (ContactTracker, FrameError, NoReferenceError,
                                   TrackerParams)

NAN = float('nan')
# [s wall] ~/set_neutral and ~/capture_calibration_sample first wait this long for a frame of
# each sensor taken after the request.
FRESH_FRAME_TIMEOUT = 1.0
# [s wall] A capture waiting for frames sends its armed heartbeats again this often.
JOB_HEARTBEAT_PERIOD = 0.1
ENCODING = 'rgb8'

# Sensor names become topic names: /digit/<name>/image_raw.
_SENSOR_NAME = re.compile(r'^[A-Za-z][A-Za-z0-9_]*$')

# name: (default, description with unit, (low, high) closed range or None). The defaults are
# those of config/digit_tracker.yaml (a test checks that both agree).
PARAMETERS = {
    'sensors': (
        ['left', 'right'],
        'DIGIT sensors to track; each is read from /digit/<name>/image_raw', None),
    'image_width': (320, 'expected frame width [px]; other sizes are bad frames', (2, 4096)),
    'image_height': (240, 'expected frame height [px]', (1, 4096)),
    'reference_frames': (
        5, 'frames per sensor in the reference set R (the paper averages the difference '
        'from each) [frames]', (1, 100)),
    'threshold': (
        0.5, "the paper's t on the min-max normalised difference image [1]", (0.0, 1.0)),
    'min_area': (
        50.0, 'contact regions with a smaller polygon area are dropped [px^2]', (0.0, 1.0e6)),
    'min_peak_delta': (
        30.0, 'a frame whose peak difference from R is below this shows no contact '
        '[grey levels]', (0.0, 255.0)),
    'contact_frames': (
        3, 'frames in contact averaged for a neutral position or a calibration sample '
        '[frames]', (1, 100)),
    'deviation_threshold': (
        0.025, 'armed: stop when |deviation_normalized| of a sensor exceeds this '
        '[1, normalised sensor width] (0.025 is 0.5 mm on the 20 mm gel; the contact '
        "centroid's frame-to-frame jitter is about 0.002)", (1.0e-6, 1.0)),
    # 0.01: 3.2 px, so the end of the band has moved 4 px (0.25 mm); at rest it keeps its
    # row (measured: bench/tactile_rim_latency.py; a pixel is 1/16 mm of the 20 mm gel).
    'slip_threshold': (
        0.01, "armed: stop when |slip_normalized| of a sensor exceeds this [1, as "
        "deviation_threshold]: the vial sliding along its axis in the grasp (beyond the "
        "paper); 0 = off", (0.0, 1.0)),
    'deviation_threshold_m': (
        0.0, 'armed and calibrated: also stop when |deviation| exceeds this [m]; 0 = off',
        (0.0, 0.05)),
    'stop_on_contact_loss': (
        True, 'armed: stop when a sensor with a neutral position loses contact', None),
    'silence_timeout': (
        0.1, 'a sensor without a frame for this long is silent [s of node clock]',
        (0.001, 10.0)),
    # 50 ms, as the force monitor's BACKLOG_GRACE: the node clock (the newest /clock) can run
    # ahead of frames still in flight. Measured in the reference campaign: armed while this
    # node was behind a free-running bridge, the clock jumped 0.32 s within 28 ms of wall time
    # and the lagging stream's next frame came 9 ms later; 4 of 60 tactile trials ended as
    # sensor_silent so. 50 ms of wall is at most 100 ms of simulated time while the cell runs
    # at up to 2x real time (1.3-1.6 measured with both DIGITs, docs/benchmarks.md).
    'backlog_grace': (
        0.05, 'a sensor whose last frame arrived this recently [s wall] is not silent, '
        'whatever the node clock says; 0 = off', (0.0, 1.0)),
    # 3 s: above the bridge's 2 s lockstep_timeout, for which another armed monitor (the
    # force monitor in force_tactile) may legitimately hold simulated time and the frames.
    'wall_silence_timeout': (
        3.0, 'the same in wall time, for a /clock that stops too [s wall]; 0 = off',
        (0.0, 60.0)),
    'service_timeout': (
        5.0, 'longest wait of a service for the frames it needs [s wall]', (0.01, 300.0)),
    'stop_timeout': (
        2.0, 'longest wait for /ur5/stop to answer [s wall]', (0.01, 60.0)),
    'calibration_file': (
        '~/.ros/vial_tactile/digit_calibration.yaml',
        'tactile-physical calibration YAML: loaded at start when it exists, written by '
        '~/calibrate', None),
    'calibration_sensor': (
        'left', 'the sensor ~/capture_calibration_sample records and ~/calibrate fits', None),
    'calibration_offsets': (
        [-0.004, -0.002, 0.0, 0.002, 0.004],
        'known offsets ~/calibrate uses when its request has none [m]', None),
}


class StartupError(RuntimeError):
    """A parameter or calibration file the node cannot start with."""


class _Sensor:
    """The tracking and bookkeeping state of one DIGIT."""

    def __init__(self, name, params):
        self.name = name
        self.tracker = ContactTracker(params)
        self.calibration = None
        self.topic = f'/digit/{name}/image_raw'      # replaced by the resolved name
        self.seen = False
        self.last_stamp = None
        # Arming: the stamp from which another sensor's frames may show this one silent (its
        # frames published before arming can still be on their way then, behind the other's).
        self.watched_from = None
        self.last_frame_id = ''
        self.rx_time = None       # node clock at the newest frame (None: clock not started)
        self.rx_wall = None       # time.monotonic() at the newest frame
        self.silent = False
        self.silent_reported = None
        self.overdue = False      # the previous silence check already found it late

    @property
    def in_contact(self):
        last = self.tracker.last_result
        return not self.silent and last is not None and last.in_contact


class _Job:
    """Frames a service waits for: reference frames, a neutral position or a sample."""

    def __init__(self, kind, sensors, count, since_ns):
        self.kind = kind              # 'reference', 'neutral' or 'sample'
        self.count = count
        self.items = {name: [] for name in sensors}
        self.since_ns = since_ns      # a reference takes only frames stamped after this
        self.acknowledging = set()    # sensor names whose frames it acknowledges (lockstep)
        self.done = threading.Event()
        self.cancelled = False

    def progress(self):
        return ', '.join(f'{n} {len(v)}/{self.count}' for n, v in self.items.items())


def _descriptor(description, bounds):
    descriptor = ParameterDescriptor(description=description, read_only=True)
    if bounds is not None:
        low, high = bounds
        if isinstance(low, int):
            descriptor.integer_range = [IntegerRange(from_value=low, to_value=high, step=1)]
        else:
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=low, to_value=high, step=0.0)]
    return descriptor


class DigitTracker(Node):
    """The DIGIT contact tracker and tactile stop node."""

    def __init__(self):
        super().__init__('digit_tracker')
        take_clock_in_a_thread(self)    # /clock without an executor round a message
        for name, (default, description, bounds) in PARAMETERS.items():
            self.declare_parameter(name, default, _descriptor(description, bounds))
        p = {name: self.get_parameter(name).value for name in PARAMETERS}
        self._p = p
        try:
            params = TrackerParams(threshold=p['threshold'], min_area=p['min_area'],
                                   min_peak_delta=p['min_peak_delta'])
        except ValueError as e:
            raise StartupError(str(e)) from None
        names = list(p['sensors'])
        if not names or len(set(names)) != len(names) or \
                not all(_SENSOR_NAME.match(n) for n in names):
            raise StartupError(
                f'sensors must be distinct names of letters, digits and _, got {names}')
        if p['calibration_sensor'] not in names:
            raise StartupError(
                f"calibration_sensor '{p['calibration_sensor']}' is not one of sensors {names}")
        self._sensors = {n: _Sensor(n, params) for n in names}
        self._calibration_path = os.path.expanduser(p['calibration_file'])
        self._load_calibration()

        # One lock for all tracking state: frames, timers and services touch it.
        self._lock = threading.Lock()
        self._armed = False
        self._arm_epoch = 0
        self._stopping = False
        self._job = None
        self._samples = []

        # Each sensor's frames in a thread of their own (below): in one shared exclusive
        # callback group the executor served the subscription created first whenever both
        # had frames waiting, so a backlog on one sensor starved the other, which then looked
        # silent. The lock orders what they share. Services wait for frames, so they run
        # beside them (reentrant); the stop's answer must be handled while a frame waits.
        checks = MutuallyExclusiveCallbackGroup()
        services = ReentrantCallbackGroup()
        self._stop_client = self.create_client(
            Trigger, '/ur5/stop', callback_group=MutuallyExclusiveCallbackGroup())
        reliable = QoSProfile(depth=100)
        self._pub_contact = self.create_publisher(TactileContact, '/tactile/contact', reliable)
        self._pub_event = self.create_publisher(ContactEvent, '~/contact', reliable)
        self._pub_heartbeat = self.create_publisher(
            MonitorHeartbeat, '/monitors/heartbeat', reliable)
        self._subs = []
        for sensor in self._sensors.values():
            # Reliable, as ur5_bridge publishes the DIGITs: armed in lockstep, the bridge
            # waits for every frame, and a best-effort reader that lost one held it. Each
            # sensor's frames are read by a thread of its own (vial_common.polled), not the
            # executor's round per 60 Hz frame.
            sub = ThreadedSubscription(
                self, Image, sensor.topic, lambda msg, s=sensor: self._on_frame(s, msg),
                depth=10, reliability=QoSReliabilityPolicy.RELIABLE,
                on_error=lambda e, s=sensor: fail(self, f'reading {s.topic}: {e!r}'),
                autostart=False)    # started once the node is whole (end of __init__)
            # The heartbeat names the topic the bridge publishes, remapping included.
            sensor.topic = sub.topic_name
            self._subs.append(sub)
        self._check_period = max(p['silence_timeout'] / 10.0, 0.001)
        self._use_sim_time = bool(self.get_parameter('use_sim_time').value)
        if self._use_sim_time:
            # In simulated time the check rides on the clock thread, at the first /clock of
            # each check period, as the node-clock timer fired: that timer woke the executor
            # at every /clock message (an rcl timer on the ROS clock is re-examined at each
            # time jump), about 14 % of a core for nothing (bench/tracker_cpu.py). A stop it
            # decides is handed to the executor, so the clock never waits for /ur5/stop.
            self._silence_stop = None
            self._silence_stop_request = self.create_guard_condition(
                self._on_silence_stop, callback_group=checks)
            on_clock_tick(self, self._on_clock_tick, self._check_period)
            self.add_on_set_parameters_callback(self._refuse_clock_change)
        else:
            self.create_timer(self._check_period, self._on_silence_check,
                              callback_group=checks)
        if p['wall_silence_timeout'] > 0.0:
            self.create_timer(min(p['wall_silence_timeout'] / 4.0, 0.25),
                              self._on_silence_check_wall, callback_group=checks,
                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.create_service(Trigger, '~/capture_reference', self._on_capture_reference,
                            callback_group=services)
        self.create_service(Trigger, '~/set_neutral', self._on_set_neutral,
                            callback_group=services)
        self.create_service(SetBool, '~/arm', self._on_arm, callback_group=services)
        self.create_service(Trigger, '~/capture_calibration_sample', self._on_capture_sample,
                            callback_group=services)
        self.create_service(Trigger, '~/clear_calibration_samples', self._on_clear_samples,
                            callback_group=services)
        self.create_service(CalibrateTactile, '~/calibrate', self._on_calibrate,
                            callback_group=services)
        self.get_logger().info(
            f"tracking {', '.join(s.topic for s in self._sensors.values())}; "
            f"deviation_threshold {p['deviation_threshold']:g}, silence_timeout "
            f"{p['silence_timeout']:g} s; call ~/capture_reference with the gripper open")
        for sub in self._subs:
            sub.start()

    def close(self):
        """Release any service still waiting for frames (at shutdown)."""
        with self._lock:
            if self._job is not None:
                self._job.cancelled = True
                self._job.done.set()

    # Set-up ----------------------------------------------------------------------------

    def _load_calibration(self):
        path = self._calibration_path
        if not path or not os.path.exists(path):
            self.get_logger().info(
                f'no calibration file at {path!r}: positions are normalised only until '
                '~/calibrate runs')
            return
        try:
            cal = calibration.Calibration.load(path)
        except calibration.CalibrationError as e:
            raise StartupError(f'{e} (fix or delete it, or set calibration_file)') from None
        target = cal.sensor or self._p['calibration_sensor']
        if target not in self._sensors:
            raise StartupError(
                f"calibration file {path} is for sensor '{target}', which is not one of "
                f'sensors {list(self._sensors)}')
        self._sensors[target].calibration = cal
        self.get_logger().info(
            f"loaded calibration of '{target}' from {path}: slope {cal.slope:.6g} m, "
            f'intercept {cal.intercept:.6g} m, R^2 {cal.r_squared:.4f} ({cal.date})')

    # Frames ----------------------------------------------------------------------------

    def _decode(self, msg):
        """Return (frame, None) for a usable frame, else (None, the reason)."""
        width, height = self._p['image_width'], self._p['image_height']
        if msg.encoding != ENCODING:
            return None, f"encoding '{msg.encoding}', expected '{ENCODING}'"
        if msg.width != width or msg.height != height:
            return None, f'size {msg.width}x{msg.height}, expected {width}x{height}'
        row = width * 3
        if msg.step < row or len(msg.data) < msg.step * height:
            return None, (f'step {msg.step} and {len(msg.data)} bytes of data do not hold '
                          f'{height} rows of {row} bytes')
        # A view on the message's buffer: no copy on the hot path (the tracker copies what it
        # keeps as references).
        rows = np.frombuffer(msg.data, dtype=np.uint8, count=msg.step * height)
        frame = rows.reshape(height, msg.step)[:, :row].reshape(height, width, 3)
        if msg.step != row:
            frame = np.ascontiguousarray(frame)
        return frame, None

    def _on_frame(self, sensor, msg):
        now = self.get_clock().now()
        frame, error = self._decode(msg)
        contact = TactileContact(header=msg.header, sensor=sensor.name)
        stop_reason = None
        stop_code = ContactEvent.REASON_TACTILE_DEVIATION
        stop_value, stop_limit = NAN, self._p['deviation_threshold']
        with self._lock:
            self._mark_received(sensor, now, msg.header)
            if error is not None:
                self._fill_empty(contact, sensor, TactileContact.STATUS_BAD_FRAME,
                                 f'frame refused: {error}')
                self.get_logger().warning(f'{sensor.topic}: frame refused: {error}',
                                          throttle_duration_sec=2.0)
                if self._armed:
                    stop_reason = f'{sensor.name} sent a bad frame ({error})'
                    stop_code = ContactEvent.REASON_SENSOR_INVALID
            else:
                try:
                    result = sensor.tracker.process(frame)
                except NoReferenceError:
                    self._fill_empty(contact, sensor, TactileContact.STATUS_NO_REFERENCE,
                                     'no reference set: call ~/capture_reference with the '
                                     'gripper open and nothing touching')
                    self.get_logger().warning(
                        f'{sensor.topic}: no reference set yet, frames are not tracked',
                        throttle_duration_sec=5.0)
                    result = None
                except FrameError as e:
                    self._fill_empty(contact, sensor, TactileContact.STATUS_BAD_FRAME,
                                     f'frame refused: {e}')
                    self.get_logger().warning(f'{sensor.topic}: frame refused: {e}',
                                              throttle_duration_sec=2.0)
                    result = None
                    if self._armed:
                        stop_reason = f'{sensor.name} sent a bad frame ({e})'
                        stop_code = ContactEvent.REASON_SENSOR_INVALID
                if result is not None:
                    self._fill_result(contact, sensor, result)
                    if self._armed:
                        why = self._stop_reason(sensor, result, contact)
                        if why is not None:
                            stop_reason, stop_value, stop_limit = why
                            stop_code = ContactEvent.REASON_TACTILE_DEVIATION
                self._feed_job(sensor, frame, result, msg.header.stamp)
            job_heartbeats = self._job_heartbeats(sensor, msg.header.stamp)
            epoch = self._arm_epoch
            acknowledge = self._armed
            # The other sensors' silence is checked on this frame too: in lockstep simulated
            # time cannot pass this frame before it is acknowledged, so a silent sensor is
            # caught at the same simulated time whatever the host's load, timer or not.
            silence = self._report_silence(self._overdue(now, msg.header.stamp), now)
            if silence is not None:
                if stop_reason is None:
                    stop_reason, stop_code = silence, ContactEvent.REASON_SENSOR_SILENT
                else:
                    stop_reason = f'{stop_reason}; {silence}'
            if stop_reason is not None:
                # Disarmed at once, so that no later frame decides a second stop while this
                # one is being answered; ~/arm refuses while _stopping.
                self._armed = False
                self._stopping = True
        self._pub_contact.publish(contact)
        # After the contact: a client held on this frame reads it next.
        if job_heartbeats:
            with self._lock:
                for topic, armed in job_heartbeats:
                    # Not an armed one once the job no longer reads this topic: the other
                    # sensor's frame, on its own thread, may have completed it (and released
                    # every topic) since this frame decided, and a late armed heartbeat would
                    # arm the bridge's gate again, holding simulated time on a tracker that
                    # acknowledges nothing (seen under load: the bridge dropped it 2 s later).
                    if armed and not self._job_reads(topic):
                        continue
                    self._heartbeat(topic, msg.header.stamp, armed)
        if stop_reason is not None:
            self._stop_and_disarm(stop_reason, sensor, msg.header.stamp, stop_code,
                                  stop_value, stop_limit)
        elif acknowledge:
            with self._lock:
                # Not if ~/arm disarmed (or re-armed) while this frame was processed: a late
                # armed heartbeat would arm the bridge's gate again.
                if self._armed and self._arm_epoch == epoch:
                    self._heartbeat(sensor.topic, msg.header.stamp, True)

    def _mark_received(self, sensor, now, header):
        if sensor.silent:
            self.get_logger().info(f'{sensor.topic}: frames again after silence')
        sensor.seen = True
        sensor.silent = False
        sensor.overdue = False
        # With use_sim_time and no /clock yet the node clock reads 0; the silence check
        # starts counting from its first tick with a running clock instead.
        sensor.rx_time = now if now.nanoseconds > 0 else None
        sensor.rx_wall = time.monotonic()
        sensor.last_stamp = header.stamp
        sensor.last_frame_id = header.frame_id

    def _fill_empty(self, contact, sensor, status, message):
        contact.status = status
        contact.message = message
        contact.in_contact = False
        contact.position_normalized = NAN
        contact.position = NAN
        contact.calibrated = sensor.calibration is not None
        contact.neutral_set = sensor.tracker.neutral is not None
        contact.deviation_normalized = NAN
        contact.deviation = NAN
        contact.slip_normalized = NAN
        contact.slip = NAN
        contact.area = 0.0
        contact.region_count = 0
        contact.tilt = NAN

    def _fill_result(self, contact, sensor, result):
        self._fill_empty(contact, sensor, TactileContact.STATUS_OK, '')
        if not result.in_contact:
            contact.message = (
                f'no contact (peak difference {result.peak_delta:.1f} grey levels)')
            return
        cal = sensor.calibration
        contact.message = f'contact, {result.region_count} region(s)'
        contact.in_contact = True
        contact.position_normalized = result.position_normalized
        contact.area = result.area
        contact.region_count = result.region_count
        contact.tilt = result.tilt
        if cal is not None:
            contact.position = cal.to_physical(result.position_normalized)
        if result.deviation is not None:
            contact.deviation_normalized = result.deviation
            if cal is not None:
                # The mapping is linear: a deviation maps through the slope alone.
                contact.deviation = cal.slope * result.deviation
        if result.slip is not None:
            contact.slip_normalized = result.slip
            if cal is not None:
                # Square pixels: the slope across the sensor holds along it too.
                contact.slip = cal.slope * result.slip

    def _stop_reason(self, sensor, result, contact):
        """Why this frame stops the arm, or None (called while armed, under the lock).

        A reason is (text, the value that passed its threshold, that threshold): the
        ContactEvent's deviation_ratio and threshold_ratio.
        """
        neutral = sensor.tracker.neutral
        if neutral is None:
            return None
        limit = self._p['deviation_threshold']
        if not result.in_contact:
            if self._p['stop_on_contact_loss']:
                return (f'{sensor.name} lost contact (neutral position {neutral:.4f})', NAN,
                        limit)
            return None
        if abs(result.deviation) > limit:
            return (f'{sensor.name} deviation_normalized {result.deviation:+.4f} beyond '
                    f'+-{limit:g}', result.deviation, limit)
        limit_m = self._p['deviation_threshold_m']
        if limit_m > 0.0 and sensor.calibration is not None and \
                abs(contact.deviation) > limit_m:
            return (f'{sensor.name} deviation {contact.deviation:+.5f} m beyond +-{limit_m:g} m',
                    result.deviation, limit)
        slip_limit = self._p['slip_threshold']
        if slip_limit > 0.0 and result.slip is not None and abs(result.slip) > slip_limit:
            return (f'{sensor.name} slip_normalized {result.slip:+.4f} beyond +-{slip_limit:g} '
                    '(the vial slid along its axis in the grasp)', result.slip, slip_limit)
        return None

    def _feed_job(self, sensor, frame, result, stamp):
        job = self._job
        if job is None or job.done.is_set() or sensor.name not in job.items:
            return
        items = job.items[sensor.name]
        if job.kind == 'reference':
            if stamp.sec * 1_000_000_000 + stamp.nanosec <= job.since_ns:
                return      # queued before the request (a tracker behind its stream)
            if len(items) < job.count:
                items.append(frame)
            if all(len(v) >= job.count for v in job.items.values()):
                # Set here, under the lock, so that the next frame already uses them.
                for name, frames in job.items.items():
                    self._sensors[name].tracker.set_references(frames)
                job.done.set()
        elif job.kind == 'neutral':
            if all(self._sensors[n].tracker.neutral is not None for n in job.items):
                job.done.set()
        elif job.kind == 'sample':
            if result is not None and result.in_contact:
                items.append(result.position_normalized)
            if len(items) >= job.count:
                job.done.set()

    # The stop and the heartbeats -------------------------------------------------------

    def _heartbeat(self, topic, stamp, armed):
        msg = MonitorHeartbeat(monitor=self.get_name(), topic=topic, armed=armed)
        msg.header.stamp = stamp
        self._pub_heartbeat.publish(msg)

    def _publish_disarm(self):
        now = self.get_clock().now().to_msg()
        for sensor in self._sensors.values():
            stamp = sensor.last_stamp if sensor.last_stamp is not None else now
            self._heartbeat(sensor.topic, stamp, False)

    def _call_stop(self, reason):
        """Call /ur5/stop and wait for its answer; True when it confirmed the stop."""
        log = self.get_logger()
        log.warning(f'tactile stop: {reason}: calling /ur5/stop')
        if not self._stop_client.service_is_ready():
            log.error('/ur5/stop is not available: the arm was NOT stopped by this node')
            return False
        answered = threading.Event()
        future = self._stop_client.call_async(Trigger.Request())
        # The answer is handled in the client's own callback group while this one waits.
        future.add_done_callback(lambda _: answered.set())
        if not answered.wait(self._p['stop_timeout']):
            self._stop_client.remove_pending_request(future)
            log.error(f"/ur5/stop did not answer within {self._p['stop_timeout']:g} s")
            return False
        response = future.result()
        if response is None or not response.success:
            log.error(f'/ur5/stop refused: {getattr(response, "message", "no response")}')
            return False
        log.info(f'/ur5/stop answered: {response.message}')
        return True

    def _publish_event(self, code, reason, confirmed, stamp, deviation, threshold):
        msg = ContactEvent(reason=code, source=self.get_name(), stop_sent=confirmed,
                           threshold_ratio=float(threshold),
                           deviation_ratio=abs(float(deviation)), peak_force=0.0)
        msg.header.stamp = stamp if stamp is not None else self.get_clock().now().to_msg()
        msg.header.frame_id = ''
        msg.message = reason + ('' if confirmed else '; the stop was NOT confirmed')
        self._pub_event.publish(msg)

    def _stop_and_disarm(self, reason, sensor=None, stamp=None,
                         code=ContactEvent.REASON_SENSOR_SILENT, deviation=NAN, threshold=None):
        confirmed = self._call_stop(reason)
        # Before the heartbeats below: the bridge's move result and this event race to the
        # orchestrator anyway, but the event then at least leaves before simulated time moves.
        self._publish_event(code, reason, confirmed, stamp, deviation,
                            self._p['deviation_threshold'] if threshold is None else threshold)
        with self._lock:
            self._stopping = False
            self._arm_epoch += 1
            # This node was busy, not the sensors: frames waiting in the queue must not be
            # taken for silence.
            self._restart_silence_clocks()
            if confirmed:
                if sensor is not None:
                    self._heartbeat(sensor.topic, stamp, True)
                self._publish_disarm()
                self.get_logger().info('tactile stop disarmed after the stop')
            else:
                self.get_logger().error(
                    'stop not confirmed: no heartbeat follows, so that the bridge stops the '
                    'arm when its lockstep_timeout passes')

    # Silence ---------------------------------------------------------------------------

    def _restart_silence_clocks(self):
        now = self.get_clock().now()
        for sensor in self._sensors.values():
            if sensor.seen and not sensor.silent:
                sensor.rx_time = now if now.nanoseconds > 0 else None
                sensor.rx_wall = time.monotonic()
                sensor.overdue = False

    def _on_silence_check(self):
        now = self.get_clock().now()
        with self._lock:
            reason = self._report_silence(self._overdue(now), now)
        if reason is not None:
            self._stop_and_disarm(reason)

    def _on_clock_tick(self):
        """The silence check in simulated time, on the clock thread (see __init__)."""
        now = self.get_clock().now()
        with self._lock:
            reason = self._report_silence(self._overdue(now), now)
            if reason is not None:
                self._silence_stop = reason
        if reason is not None:
            self._silence_stop_request.trigger()

    def _on_silence_stop(self):
        """Stop for the silence the clock thread saw (in the executor: it waits for /ur5/stop)."""
        with self._lock:
            reason, self._silence_stop = self._silence_stop, None
        if reason is not None:
            self._stop_and_disarm(reason)

    def _refuse_clock_change(self, params):
        from rcl_interfaces.msg import SetParametersResult
        for param in params:
            if param.name == 'use_sim_time' and bool(param.value) != self._use_sim_time:
                return SetParametersResult(
                    successful=False, reason='use_sim_time is read at start (the silence '
                    'check runs on the clock it chose): restart the tracker to change it')
        return SetParametersResult(successful=True)

    def _overdue(self, now, stamp=None):
        """Return (sensor, gap text) of the sensors to report silent now (under the lock).

        ``stamp``: the header stamp of the frame being processed, when a frame calls (see
        "Silence" in the module docstring); None from the timer.
        """
        silent = []
        if now.nanoseconds == 0 or self._stopping:
            # While a stop is answered its frame's callback is blocked, and that sensor's
            # frames wait behind it: no silence to see (the clocks restart afterwards).
            return silent
        timeout = self._p['silence_timeout']
        for sensor in self._sensors.values():
            if not sensor.seen:
                continue
            if sensor.rx_time is None or now < sensor.rx_time:
                # The clock started (or jumped back) after the last frame: count anew.
                sensor.rx_time = now
                continue
            gap = (now - sensor.rx_time).nanoseconds * 1e-9
            if not sensor.silent and \
                    time.monotonic() - sensor.rx_wall < self._p['backlog_grace']:
                # Frames flowing by the wall clock: a gap on the node clock is a backlog
                # (module docstring, "Silence"), not silence; the count goes on meanwhile.
                continue
            if sensor.silent:
                last = sensor.silent_reported
                if last is not None and now >= last and \
                        (now - last).nanoseconds * 1e-9 < timeout:
                    continue
            elif gap + 2.0 * self._check_period < timeout - 1e-9:
                sensor.overdue = False
                continue
            elif not sensor.overdue and not self._stamps_show_gap(stamp, sensor, timeout):
                # Late at one check only: after a stall of this process, a check can run
                # before frames that arrived meanwhile and still wait to be handed over, so
                # wait for one more (the report still comes before the timeout has passed),
                # unless this check is a frame whose stamp shows the gap as well.
                sensor.overdue = True
                continue
            silent.append((sensor, f'{gap:.3f} s of node clock'))
        return silent

    def _stamps_show_gap(self, stamp, sensor, timeout):
        """Return True when a frame stamped ``stamp`` is late enough after ``sensor``'s newest."""
        if stamp is None or sensor.last_stamp is None:
            return False

        def ns(t):
            return t.sec * 1_000_000_000 + t.nanosec
        newest = ns(sensor.last_stamp)
        if sensor.watched_from is not None:
            newest = max(newest, ns(sensor.watched_from))
        return (ns(stamp) - newest) * 1e-9 + 2.0 * self._check_period >= timeout - 1e-9

    def _on_silence_check_wall(self):
        wall = time.monotonic()
        silent = []
        with self._lock:
            for sensor in self._sensors.values():
                if sensor.seen and not sensor.silent and not self._stopping and \
                        wall - sensor.rx_wall >= self._p['wall_silence_timeout']:
                    silent.append((sensor, f'{wall - sensor.rx_wall:.3f} s of wall time'))
            reason = self._report_silence(silent, self.get_clock().now())
        if reason is not None:
            self._stop_and_disarm(reason)

    def _report_silence(self, silent, now):
        """Publish SENSOR_SILENT for each (sensor, gap); return a stop reason when armed.

        Called under the lock; the caller stops the arm after releasing it (``_stopping``
        keeps any other callback from deciding a second stop meanwhile).
        """
        for sensor, gap in silent:
            first = not sensor.silent
            sensor.silent = True
            sensor.silent_reported = now
            contact = TactileContact(sensor=sensor.name)
            contact.header.stamp = now.to_msg()
            contact.header.frame_id = sensor.last_frame_id
            self._fill_empty(contact, sensor, TactileContact.STATUS_SENSOR_SILENT,
                             f'no frame on {sensor.topic} for {gap}')
            self._pub_contact.publish(contact)
            if first:
                # An error only while it matters: unarmed it may be a paused sensor. (Two
                # calls: rclpy refuses one call site logging at two severities.)
                text = f'{sensor.topic} went silent: no frame for {gap}'
                if self._armed:
                    self.get_logger().error(text)
                else:
                    self.get_logger().warning(text)
        if not silent or not self._armed:
            return None
        self._armed = False
        self._stopping = True
        return f"{', '.join(s.name for s, _ in silent)} went silent"

    # Services --------------------------------------------------------------------------

    def _start_job(self, kind, sensors, count):
        """Start a job under the lock, or return the reason it cannot start.

        Its sensors are acknowledged in lockstep from now (the module docstring): one armed
        heartbeat each, stamped with its newest processed frame, before the service waits.
        """
        if self._job is not None:
            return None, f'busy: a {self._job.kind} capture is running'
        job = _Job(kind, sensors, count, self.get_clock().now().nanoseconds)
        self._job = job
        job.acknowledging.update(sensors)
        self._job_heartbeat(job, True)
        return job, None

    def _job_heartbeat(self, job, armed):
        """One heartbeat per topic the job acknowledges (under the lock), stamped with the
        newest frame processed (the node clock before any)."""
        now = self.get_clock().now().to_msg()
        for name in sorted(job.acknowledging):
            sensor = self._sensors[name]
            self._heartbeat(sensor.topic,
                            sensor.last_stamp if sensor.last_stamp is not None else now, armed)

    def _job_reads(self, topic):
        """Whether the running job still acknowledges ``topic`` (under the lock)."""
        job = self._job
        return job is not None and not job.done.is_set() and any(
            self._sensors[name].topic == topic for name in job.acknowledging)

    def _job_heartbeats(self, sensor, stamp):
        """The heartbeats this frame owes the running job (under the lock): an armed one for
        a frame it still needs, armed=false for every topic it read once it is complete."""
        job = self._job
        if job is None or sensor.name not in job.acknowledging:
            return []
        if not job.done.is_set():
            return [(sensor.topic, True)]
        released = [(self._sensors[n].topic, False) for n in sorted(job.acknowledging)]
        job.acknowledging.clear()
        return released

    def _finish_job(self, job):
        """Wait for a job's frames; return True when they came (job detached either way).

        While it waits, its armed heartbeats are sent again every JOB_HEARTBEAT_PERIOD: a
        client holding time lets no frame come until the bridge has one, and the first may
        be lost to a heartbeat subscription not yet matched (a trial right after start-up).
        """
        deadline = time.monotonic() + self._p['service_timeout']
        while not job.done.wait(min(JOB_HEARTBEAT_PERIOD,
                                    max(0.0, deadline - time.monotonic()))):
            if time.monotonic() >= deadline:
                break
            with self._lock:
                self._job_heartbeat(job, True)      # none once released
        with self._lock:
            self._job = None
            # Not completed by a frame (timed out): its topics are released here.
            self._job_heartbeat(job, False)
            job.acknowledging.clear()
            return job.done.is_set() and not job.cancelled

    def _on_capture_reference(self, request, response):
        with self._lock:
            reason = None
            if self._armed or self._stopping:
                reason = 'the tactile stop is armed: disarm first'
            else:
                job, reason = self._start_job('reference', list(self._sensors),
                                              self._p['reference_frames'])
        if reason is not None:
            return self._refuse(response, 'capture_reference', reason)
        if not self._finish_job(job):
            return self._refuse(
                response, 'capture_reference',
                f"not enough frames in {self._p['service_timeout']:g} s ({job.progress()}); "
                'references unchanged')
        response.success = True
        response.message = (f"reference set R: {self._p['reference_frames']} frames of "
                            f"{', '.join(self._sensors)}; neutral positions cleared")
        self.get_logger().info(response.message)
        return response

    def _frames_since(self, now, timeout):
        """Wait until every sensor has a processed frame stamped at or after ``now``.

        A request right after the gripper closed must be judged on frames of the closed grasp,
        not on the ones still queued from before it. False after ``timeout`` [s wall].
        """
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                if all(s.last_stamp is not None and
                       s.last_stamp.sec * 1_000_000_000 + s.last_stamp.nanosec >= now.nanoseconds
                       for s in self._sensors.values()):
                    return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.002)

    def _on_set_neutral(self, request, response):
        self._frames_since(self.get_clock().now(), FRESH_FRAME_TIMEOUT)
        with self._lock:
            reason = None
            if self._armed or self._stopping:
                reason = 'the tactile stop is armed: disarm first'
            elif not all(s.tracker.has_references for s in self._sensors.values()):
                reason = 'no reference set: call ~/capture_reference first'
            else:
                touching = [n for n, s in self._sensors.items() if s.in_contact]
                if not touching:
                    reason = 'no sensor shows contact: grasp the vial first'
                else:
                    job, reason = self._start_job('neutral', touching,
                                                  self._p['contact_frames'])
                if reason is None:
                    for sensor in self._sensors.values():
                        sensor.tracker.clear_neutral()
                    for name in touching:
                        self._sensors[name].tracker.set_neutral(self._p['contact_frames'])
        if reason is not None:
            return self._refuse(response, 'set_neutral', reason)
        if not self._finish_job(job):
            with self._lock:
                for name in touching:
                    self._sensors[name].tracker.clear_neutral()
            return self._refuse(
                response, 'set_neutral',
                f"contact lost: fewer than {self._p['contact_frames']} frames in contact in "
                f"{self._p['service_timeout']:g} s; no neutral position set")
        with self._lock:
            values = ', '.join(f'{n} {self._sensors[n].tracker.neutral:.4f}' for n in touching)
        response.success = True
        response.message = f'neutral position: {values}'
        self.get_logger().info(response.message)
        return response

    def _arm_refusal(self):
        if self._stopping:
            return 'a tactile stop is being answered'
        for sensor in self._sensors.values():
            if not sensor.tracker.has_references:
                return f'{sensor.name} has no reference set: call ~/capture_reference'
            if not sensor.seen or sensor.silent:
                return f'{sensor.name} is not publishing'
        watched = [s for s in self._sensors.values() if s.tracker.neutral is not None]
        if not watched:
            return 'no neutral position: grasp the vial and call ~/set_neutral'
        if self._job is not None:
            return f'busy: a {self._job.kind} capture is running'
        for sensor in watched:
            last = sensor.tracker.last_result
            deviation = None if last is None else last.deviation
            if deviation is None or abs(deviation) > self._p['deviation_threshold']:
                return (f'{sensor.name} is not at its neutral position now (deviation '
                        f'{deviation}): call ~/set_neutral again')
            slip = last.slip
            limit = self._p['slip_threshold']
            if limit > 0.0 and slip is not None and abs(slip) > limit:
                # Armed now, the first frame would stop the arm before it moved.
                return (f'{sensor.name} has slipped since its neutral position (slip '
                        f'{slip:+.4f}): call ~/set_neutral again')
        return None

    def _on_arm(self, request, response):
        if request.data and not self._stop_client.wait_for_service(timeout_sec=1.0):
            return self._refuse(response, 'arm',
                                '/ur5/stop is not available: nothing to stop the arm with')
        with self._lock:
            if not request.data:
                was = self._armed
                self._armed = False
                self._arm_epoch += 1
                self._publish_disarm()
                response.success = True
                response.message = 'disarmed' if was else 'was not armed'
                self.get_logger().info(f'tactile stop {response.message}')
                return response
            if self._armed:
                response.success = True
                response.message = 'already armed'
                return response
        # A sensor that has published but is late just now (a frame a little behind /clock on
        # a loaded host) gets up to service_timeout to send one: refused at once, a trial
        # would end on transport jitter. Unarmed, nothing waits for it meanwhile.
        deadline = time.monotonic() + self._p['service_timeout']
        while True:
            with self._lock:
                reason = self._arm_refusal()
                if reason is None:
                    self._armed = True
                    self._arm_epoch += 1
                    # Silence counts from now: frames published before the arming may still
                    # be in flight (one 230 kB stream can lag the other by 100 ms on a loaded
                    # host), and once armed the bridge steps no further until they are in.
                    self._restart_silence_clocks()
                    now = self.get_clock().now().to_msg()
                    for sensor in self._sensors.values():
                        sensor.watched_from = now
                        self._heartbeat(sensor.topic, sensor.last_stamp, True)
                    watched = [n for n, s in self._sensors.items()
                               if s.tracker.neutral is not None]
                    break
                late = any(s.seen and s.silent for s in self._sensors.values())
            if not late or time.monotonic() > deadline:
                return self._refuse(response, 'arm', reason)
            time.sleep(0.005)
        limit_m = self._p['deviation_threshold_m']
        response.success = True
        response.message = (
            f"armed: stop when |deviation_normalized| > {self._p['deviation_threshold']:g}"
            + (f' or |deviation| > {limit_m:g} m (calibrated)' if limit_m > 0.0 else '')
            + (f" or |slip_normalized| > {self._p['slip_threshold']:g}"
               if self._p['slip_threshold'] > 0.0 else '')
            + f" on {', '.join(watched)}")
        self.get_logger().info(response.message)
        return response

    def _on_capture_sample(self, request, response):
        name = self._p['calibration_sensor']
        sensor = self._sensors[name]
        # As ~/set_neutral: judged on a frame taken after the request. A tracker starved on a
        # loaded host may just have reported the sensor silent (unarmed, a warning), which
        # would otherwise refuse the sample as "no contact" (seen in CI: the 7th sample).
        self._frames_since(self.get_clock().now(), FRESH_FRAME_TIMEOUT)
        with self._lock:
            reason = None
            if not sensor.tracker.has_references:
                reason = f'{name} has no reference set: call ~/capture_reference first'
            elif not sensor.in_contact:
                reason = f'{name} shows no contact: grasp the calibration vial first'
            else:
                job, reason = self._start_job('sample', [name], self._p['contact_frames'])
        if reason is not None:
            return self._refuse(response, 'capture_calibration_sample', reason)
        if not self._finish_job(job):
            return self._refuse(
                response, 'capture_calibration_sample',
                f"contact lost: fewer than {self._p['contact_frames']} frames in contact in "
                f"{self._p['service_timeout']:g} s; nothing recorded")
        position = float(np.mean(job.items[name]))
        with self._lock:
            self._samples.append(position)
            count = len(self._samples)
        response.success = True
        response.message = f'sample {count}: {name} at normalised position {position:.4f}'
        self.get_logger().info(response.message)
        return response

    def _on_clear_samples(self, request, response):
        with self._lock:
            count = len(self._samples)
            self._samples.clear()
        response.success = True
        response.message = f'{count} calibration sample(s) cleared'
        return response

    def _on_calibrate(self, request, response):
        offsets = [float(v) for v in request.offsets] or \
            [float(v) for v in self._p['calibration_offsets']]
        name = self._p['calibration_sensor']
        with self._lock:
            positions = list(self._samples)
        if not positions:
            return self._refuse(response, 'calibrate',
                                'no calibration samples: call ~/capture_calibration_sample '
                                'at each known offset first')
        if len(offsets) != len(positions):
            return self._refuse(
                response, 'calibrate',
                f'{len(positions)} sample(s) recorded but {len(offsets)} offset(s) given: '
                'one offset per sample, in the order recorded')
        try:
            cal = calibration.fit(positions, offsets, sensor=name)
        except calibration.CalibrationError as e:
            return self._refuse(response, 'calibrate', str(e))
        path = self._calibration_path
        if not path:
            return self._refuse(response, 'calibrate', 'calibration_file is empty')
        try:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            # Written beside and renamed, so that a crash never leaves a half-written file
            # that would stop the next start.
            cal.save(path + '.tmp')
            os.replace(path + '.tmp', path)
        except OSError as e:
            return self._refuse(response, 'calibrate', f'cannot write {path}: {e}')
        with self._lock:
            self._sensors[name].calibration = cal
            self._samples.clear()
        response.success = True
        response.file = path
        response.message = (f'{name}: {cal.samples} samples, R^2 {cal.r_squared:.4f}; '
                            f'written to {path}')
        response.slope = cal.slope
        response.intercept = cal.intercept
        response.r_squared = cal.r_squared
        response.residuals = [float(v) for v in cal.residuals]
        self.get_logger().info(
            f'calibration {response.message}: slope {cal.slope:.6g} m, intercept '
            f'{cal.intercept:.6g} m')
        return response

    def _refuse(self, response, service, reason):
        response.success = False
        response.message = reason
        self.get_logger().warning(f'~/{service} refused: {reason}')
        return response


def main(args=None):
    """Run the tracker until Ctrl-C."""
    run_node(DigitTracker, 'digit_tracker', (StartupError, ParameterException),
             num_threads=6, close=lambda node: node.close(), args=args)


if __name__ == '__main__':
    main()
