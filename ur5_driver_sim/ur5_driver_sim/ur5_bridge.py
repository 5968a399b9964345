"""ur5_bridge: the UR5 arm, its 2F-85 gripper and its wrist camera as ROS 2 interfaces.

Backend ``mujoco`` (the default) runs the simulated cell of ``cell.Cell``: it publishes
``/clock``, the arm's state, its force estimate, the wrist camera, the two DIGIT fingertips'
images when the scenario fits them (``/digit/left/image_raw``, ``/digit/right/image_raw``) and
``/sim/truth``, and serves
``/ur5/move_linear``, ``/ur5/stop``, ``/ur5/gripper``, ``/sim/reset``, ``/sim/scene`` (the
scene now, after every reset answered before the call), ``/camera/trigger`` (with
``camera_trigger`` true, the camera renders only the frames asked for), ``/sim/hold`` and
``/sim/advance`` (a client holds simulated time between its commands: ``sim_clock.TimeHold``).
The simulation runs in a thread of its own, one control period (8 ms, the UR's 125 Hz) per
iteration, paced to ``real_time_factor``, held in lockstep with armed monitors and, while a
client holds it, between that client's commands (see ``sim_clock``).
"""

import json
import math
import threading
import time
import traceback

import numpy as np
import rclpy
from rclpy.action import ActionServer, CancelResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.qos import QoSDurabilityPolicy, QoSProfile
from rclpy.qos import QoSReliabilityPolicy

from geometry_msgs.msg import Point, PoseStamped, Vector3, WrenchStamped
from rcl_interfaces.msg import ParameterDescriptor
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Header
from std_srvs.srv import SetBool, Trigger
from vial_msgs.action import MoveLinear
from vial_msgs.msg import MonitorHeartbeat, SceneTruth
from vial_msgs.srv import AdvanceTime, GetScene, Gripper, ResetScene
from vial_common.node_main import fail, run_node
from vial_common.polled import ThreadedSubscription

from ur5_driver_sim import arm_controller
from ur5_driver_sim.bridge_messages import camera_info_msg, GRIPPER_STROKE
from ur5_driver_sim.bridge_messages import accept_one_move, CommandSlot, image_msg, matrix_of
from ur5_driver_sim.bridge_messages import pose_msg, seconds_of, serve_gripper, stamp_of
from ur5_driver_sim.cell import Cell
from ur5_driver_sim.cell_model import DIGIT_SENSORS
from ur5_driver_sim.contact_log import GuardedContactLog
from ur5_driver_sim.scenario import load_scenario, ScenarioError
from ur5_driver_sim.sim_clock import Advance, LockstepGate, Pacer, TimeHold
from ur5_driver_sim.wrench_model import WrenchEstimate

VIAL_STATES = {
    'at_pickup': SceneTruth.VIAL_AT_PICKUP,
    'in_grasp': SceneTruth.VIAL_IN_GRASP,
    'in_slot': SceneTruth.VIAL_IN_SLOT,
    'partial': SceneTruth.VIAL_PARTIAL,
    'on_rack': SceneTruth.VIAL_ON_RACK,
    'fallen': SceneTruth.VIAL_FALLEN,
}


# [s wall] A lockstep hold this long is logged (the monitor, its newest acknowledgement).
LOCKSTEP_REPORT = 0.5
# [s wall] Longest /sim/advance when its request names no timeout.
ADVANCE_TIMEOUT = 60.0


class Ur5Bridge(Node):
    """The UR5 bridge node (mujoco backend)."""

    def __init__(self):
        super().__init__('ur5_bridge', automatically_declare_parameters_from_overrides=False)
        self._own_clock()
        self._declare_parameters()
        self._check_parameters()

        overrides = self._scene_overrides_from_cli()
        self.scenario = load_scenario(self.get_parameter('scenario').value, overrides)
        self._lock = threading.RLock()      # guards the cell and the controller
        self._time_base = 0.0               # /clock keeps running across resets
        self._pacer = Pacer(self.get_parameter('real_time_factor').value)
        self._gate = LockstepGate(timeout=self.get_parameter('lockstep_timeout').value)
        # Set by every heartbeat: the simulation thread sleeps on it while held, instead of
        # polling. Polling every 0.2 ms kept this thread contending for the GIL with the
        # executor thread that delivers the very heartbeat it waits for; with a camera and
        # the other nodes on two cores that made each sample's round trip 0.3-0.8 s.
        self._heartbeat_seen = threading.Event()
        # Set by the simulation thread on the tick a running move ends or the fingers come
        # to rest, so that the move's result and the gripper's answer leave at once rather
        # than at the next look of a 20 ms (5 ms) poll: at real-time factor 0 the simulation
        # ran on for that poll's wall time, and the trial's runtime grew with the host's speed.
        self._move_over = threading.Event()
        self._watch_move = False
        self._fingers_still = threading.Event()
        self._watch_fingers = False
        # Simulated time held between a client's commands (/sim/hold, /sim/advance); the
        # simulation thread sleeps on _unheld while held.
        self._hold = TimeHold(timeout=self.get_parameter('hold_timeout').value)
        self._unheld = threading.Event()
        self._held_published = None     # simulated time of the hold whose state went out
        self._running = True
        # Each guarded move's contact onset, stop and rest, when a file is named for them.
        self._contact_path = self.get_parameter('contact_log').value
        self._contact_log = None
        if self._contact_path:
            try:
                open(self._contact_path, 'a').close()
            except OSError as e:
                raise RuntimeError(f'contact_log: cannot write {self._contact_path!r}: {e}')
            self._contact_log = GuardedContactLog()
        # The cell renders with an EGL context, which is bound to the thread that made it:
        # the simulation thread builds the cell and is the only one that steps or renders it.
        self.cell = None
        self._start_error = None
        started = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(started,), name='sim',
                                        daemon=True)
        self._thread.start()
        started.wait()
        if self._start_error is not None:
            raise RuntimeError(f'cannot build the simulated cell: {self._start_error}')
        self._make_interfaces()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._ready.set()
        self.get_logger().info(
            f"mujoco backend up: scenario '{self.get_parameter('scenario').value}', "
            f'real_time_factor {self._pacer.real_time_factor:g}, camera '
            f'{self._camera_rate:g} Hz, '
            + (f'DIGIT fingertips {self._digit_rate:g} Hz, ' if self.cell.has_digits else '')
            + f'control period {1000 * self.cell.control_dt:g} ms')

    # Set-up ----------------------------------------------------------------------------

    def _own_clock(self):
        """Under ``use_sim_time`` the node clock follows the simulation it steps, set by the
        simulation thread every tick (``_set_node_clock``), instead of through a /clock
        subscription to itself: 125 messages a simulated second, each about 0.5 ms of this
        process's Python and GIL. ``use_sim_time`` keeps its meaning (false: system time).
        This replaces the TimeSource's subscription behaviour (rclpy 7.1 internals:
        ``Node._time_source``, its ``_clock_sub`` and ``_subscribe_to_clock_topic``)."""
        source = self._time_source
        if not hasattr(source, '_clock_sub') or not hasattr(source, '_subscribe_to_clock_topic'):
            raise RuntimeError('this rclpy has no TimeSource._clock_sub: the bridge sets its '
                               'own clock through rclpy 7.1 (Jazzy) internals')
        if source._clock_sub is not None:
            self.destroy_subscription(source._clock_sub)
            source._clock_sub = None
        source._subscribe_to_clock_topic = lambda: None
        self._clock_source = source

    def _declare_parameters(self):
        def declare(name, default, description):
            try:
                self.declare_parameter(name, default,
                                       ParameterDescriptor(description=description))
            except ParameterException as e:     # a value of the wrong type: a start error
                detail = e.args[0] if e.args else str(e)
                raise RuntimeError(f'parameter {name} refused: {detail}') from None

        declare('backend', 'mujoco', "'mujoco' (simulated cell) or 'urscript' (real UR5)")
        declare('scenario', 'reference', 'scenario name in config/scenarios or a YAML path')
        declare('seed', 0, 'seed of the scene at start (later scenes come from /sim/reset)')
        declare('real_time_factor', 1.0, 'simulated s per wall s; 0 = as fast as possible')
        declare('publish_clock', True, 'publish /clock (every node runs with use_sim_time)')
        declare('clock_rate', 125.0, '/clock rate [Hz of simulated time]; 125 = every control '
                'tick (each message costs every use_sim_time node about 0.5 ms of CPU)')
        declare('camera_rate', 5.0, 'wrist camera frame rate [Hz of simulated time]; 0 = off; '
                'the image is rendered only while subscribed, camera_info always')
        declare('camera_trigger', False, 'true: render only the due frame after each '
                '/camera/trigger request (a software-triggered camera), not every due frame')
        declare('truth_rate', 25.0, '/sim/truth rate [Hz of simulated time]')
        declare('digit_rate', 60.0, 'DIGIT frame rate [Hz of simulated time] of each sensor, '
                'when the scenario fits DIGIT fingertips; 0 = off')
        declare('lockstep', True, 'hold simulated time until armed monitors have caught up')
        declare('lockstep_timeout', 2.0, 'an armed monitor silent this long [s wall] stops '
                'the arm and is dropped')
        declare('guard_wait', 3.0, 'a guarded move waits this long [s wall] for an armed '
                'monitor before it is refused')
        declare('hold_timeout', 30.0, 'time held by /sim/hold with no command for this long '
                '[s wall] runs free again (its client is gone)')
        declare('max_tool_speed', 1.0, 'tool speed limit [m/s] (UR5 spec 1 m/s)')
        declare('max_tool_acceleration', 2.5, 'tool acceleration limit [m/s^2]')
        declare('stop_deceleration', 2.0, 'deceleration of /ur5/stop and cancel [m/s^2]')
        declare('protective_force', 150.0, 'protective stop above this TCP force [N] '
                '(UR5 CB3 default safety limit)')
        self.declare_parameter('contact_log', '', ParameterDescriptor(
            description="file to append, a JSON line a guarded move, its contact onset, stop "
                        "and rest (simulated and wall time); '' = off", read_only=True))
        # Per-parameter scenario overrides: -p scene.target_rack.rows:=3
        for name, value in self._scene_overrides_from_cli().items():
            self.declare_parameter(
                'scene.' + name, value,
                ParameterDescriptor(description='scenario override', dynamic_typing=True))

    # (name, lower bound, lower bound allowed, upper bound): what each numeric parameter accepts.
    _PARAMETER_RANGES = (
        ('real_time_factor', 0.0, True, None),
        ('camera_rate', 0.0, True, None),
        ('clock_rate', 0.0, False, None),
        ('truth_rate', 0.0, False, None),
        ('digit_rate', 0.0, True, None),
        ('lockstep_timeout', 0.0, False, None),
        ('guard_wait', 0.0, True, None),
        ('hold_timeout', 0.0, False, None),
        ('max_tool_speed', 0.0, False, 1.0),
        ('max_tool_acceleration', 0.0, False, None),
        ('stop_deceleration', 0.0, False, None),
        ('protective_force', 0.0, False, None),
    )

    def _check_parameters(self):
        """Refuse, naming it, a numeric parameter that is not a finite number in its range."""
        for name, low, low_ok, high in self._PARAMETER_RANGES:
            reason = self.parameter_error(name, self.get_parameter(name).value, low, low_ok,
                                          high)
            if reason is not None:
                raise RuntimeError(reason)

    @staticmethod
    def parameter_error(name, value, low, low_ok, high):
        """Why ``value`` is not acceptable for parameter ``name``, or None."""
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value):
            return f'parameter {name} must be a finite number, got {value!r}'
        if value < low or (value == low and not low_ok) or (high is not None and value > high):
            bound = ('>= ' if low_ok else '> ') + f'{low:g}'
            upper = f' and <= {high:g}' if high is not None else ''
            return f'parameter {name} must be {bound}{upper}, got {value:g}'
        return None

    def _scene_overrides_from_cli(self):
        """Scenario overrides given as ``-p scene.<dotted key>:=value`` on the command line."""
        out = {}
        for name, param in self._parameter_overrides.items():
            if name.startswith('scene.'):
                out[name[len('scene.'):]] = param.value
        return out

    def _make_interfaces(self):
        reliable = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                             durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
        self._pub_clock = self.create_publisher(Clock, '/clock', reliable)
        self._pub_joints = self.create_publisher(JointState, '/joint_states', reliable)
        # The streams a lockstep monitor may watch are published reliably: a monitor that
        # subscribes reliably then never misses the sample the simulation waits for, and
        # best-effort subscribers (qos_profile_sensor_data) are still compatible.
        monitored = QoSProfile(depth=20, reliability=QoSReliabilityPolicy.RELIABLE)
        self._pub_tcp = self.create_publisher(PoseStamped, '/ur5/tcp_pose', monitored)
        self._pub_wrench = self.create_publisher(WrenchStamped, '/ur5/wrench', monitored)
        # Camera frames (0.9 MB) are published reliably too: best effort loses about half of
        # them on this middleware at 5 Hz, and a reliable subscriber (the rack detector) must
        # be sure to get the frame after a move; qos_profile_sensor_data readers still match.
        frames = QoSProfile(depth=2, reliability=QoSReliabilityPolicy.RELIABLE)
        self._pub_image = self.create_publisher(Image, '/camera/color/image_raw', frames)
        self._pub_info = self.create_publisher(CameraInfo, '/camera/color/camera_info', frames)
        self._pub_truth = self.create_publisher(SceneTruth, '/sim/truth', latched)
        # DIGIT frames (230 kB, 60 Hz each) reliably, like the camera: a lockstep tracker must
        # get every frame the simulation waits for, and best-effort readers still match.
        self._pub_digits = {}
        if self.cell.has_digits:
            digits = QoSProfile(depth=5, reliability=QoSReliabilityPolicy.RELIABLE)
            for name in DIGIT_SENSORS:
                self._pub_digits[name] = self.create_publisher(
                    Image, f'/digit/{name}/image_raw', digits)

        services = MutuallyExclusiveCallbackGroup()
        waiting = ReentrantCallbackGroup()
        # Heartbeats by a thread of their own (vial_common.polled), not the executor: in
        # lockstep the simulation waits for one per armed sample, and the executor's round
        # per message was part of every wait.
        self._heartbeats = ThreadedSubscription(
            self, MonitorHeartbeat, '/monitors/heartbeat', self._on_heartbeat, depth=100,
            on_error=lambda e: fail(self, f'reading heartbeats: {e!r}'))
        self.create_service(Trigger, '/ur5/stop', self._on_stop, callback_group=services)
        self.create_service(Gripper, '/ur5/gripper', self._on_gripper, callback_group=waiting)
        self.create_service(ResetScene, '/sim/reset', self._on_reset, callback_group=waiting)
        self.create_service(GetScene, '/sim/scene', self._on_scene, callback_group=waiting)
        self.create_service(SetBool, '/sim/hold', self._on_hold, callback_group=services)
        self.create_service(AdvanceTime, '/sim/advance', self._on_advance,
                            callback_group=waiting)
        self._move_server = ActionServer(
            self, MoveLinear, '/ur5/move_linear', execute_callback=self._execute_move,
            goal_callback=self._on_move_goal, cancel_callback=lambda _: CancelResponse.ACCEPT,
            callback_group=waiting)
        self._camera_rate = float(self.get_parameter('camera_rate').value)
        self._next_camera = 0.0
        # A bool: rclpy refuses another type at start (a start error, _declare_parameters)
        # and at run time (before _on_set_parameters is asked).
        self._camera_trigger = self.get_parameter('camera_trigger').value
        self._camera_requested = False      # a /camera/trigger waits for its frame
        self.create_service(Trigger, '/camera/trigger', self._on_camera_trigger,
                            callback_group=services)
        self._digit_rate = float(self.get_parameter('digit_rate').value)
        if not self._digit_rate >= 0.0:
            raise RuntimeError(f'digit_rate must be >= 0 Hz, got {self._digit_rate}')
        self._next_digit = 0.0
        self._next_truth = 0.0
        self._clock_rate = float(self.get_parameter('clock_rate').value)
        self._next_clock = 0.0
        self._move_slot = CommandSlot()
        self._gripper_slot = CommandSlot()

    def _reset_locked(self, seed):
        with self._lock:
            self._truth_template = None     # the next /sim/truth is built from the new scene
            # The cell restarts its own clock at a reset; /clock must not jump back.
            self._time_base += self.cell.time
            truth = self.cell.reset(seed)
            errors = self.scenario['errors']
            self._wrench_estimate = WrenchEstimate(self.scenario['wrench'],
                                                   np.random.default_rng(seed + 7919))
            self._arm = arm_controller.ArmController(
                self.cell, arm_controller.tool_transform(self.cell),
                limits=self._limits(), rng=np.random.default_rng(seed + 104729),
                repeatability=errors['repeatability'])
            return truth

    def _limits(self):
        g = self.get_parameter
        return arm_controller.Limits(
            max_tool_speed=g('max_tool_speed').value,
            max_tool_acceleration=g('max_tool_acceleration').value,
            max_joint_speed=math.radians(self.scenario['robot']['max_joint_speed_deg']),
            stop_deceleration=g('stop_deceleration').value,
            protective_force=g('protective_force').value)

    def _on_set_parameters(self, params):
        from rcl_interfaces.msg import SetParametersResult
        ranges = {r[0]: r for r in self._PARAMETER_RANGES}
        for p in params:
            if p.name in ranges:
                reason = self.parameter_error(*((p.name, p.value) + ranges[p.name][1:]))
                if reason is not None:
                    return SetParametersResult(successful=False, reason=reason)
        for p in params:
            if p.name == 'real_time_factor':
                self._pacer.set_factor(p.value)
            elif p.name == 'clock_rate':
                self._clock_rate = float(p.value)
            elif p.name == 'camera_rate':
                self._camera_rate = float(p.value)
            elif p.name == 'camera_trigger':
                with self._lock:
                    self._camera_trigger = p.value
            elif p.name == 'digit_rate':
                self._digit_rate = float(p.value)
            elif p.name == 'hold_timeout':
                with self._lock:
                    self._hold.timeout = float(p.value)
        return SetParametersResult(successful=True)

    # The simulation loop ---------------------------------------------------------------

    def _run(self, started):
        self._ready = threading.Event()
        try:
            self.cell = Cell(self.scenario, render=True)
            self._reset_locked(int(self.get_parameter('seed').value))
        except Exception as e:  # noqa: B902 - reported to the constructor, which refuses
            self._start_error = e
            started.set()
            return
        started.set()
        self._ready.wait()
        try:
            while self._running and rclpy.ok(context=self.context):
                self._wait_for_monitors()
                if self._wait_while_held():
                    continue        # a monitor may have armed meanwhile: look again first
                with self._lock:
                    # An advance met here ends before the step: one that waits for a monitor
                    # to disarm holds on the tick of the sample that monitor decided on.
                    self._check_advance()
                    if self._hold.held:
                        continue
                    self._arm.before_step()
                    self.cell.control_step()
                    self._publish_state()
                    self._arm.after_step(self._true_force, self._sensed_force)
                    if self._contact_log is not None:
                        self._log_contact()
                    self._wake_waiters()
                self._pacer.wait(self.now())
        except Exception as e:  # noqa: B902 - a dead sim thread must say why, loudly
            if not self._running or not rclpy.ok(context=self.context):
                return  # Ctrl-C shut the context down under a publish: a normal exit
            self.get_logger().fatal(f'simulation thread died: {e!r}\n'
                                    f'{traceback.format_exc()}')
            # Without its simulation the bridge answers nothing: it exits (status 1) so that
            # vial_system and a campaign see it gone, rather than moves that never end.
            fail(self, f'simulation thread died: {e!r}')

    def _wake_waiters(self):
        """Wake a move or gripper call whose motion ended in this tick (the lock held); a
        held client's time holds here."""
        if self._watch_move and not self._arm.busy:
            self._watch_move = False
            self._hold.ended()
            self._move_over.set()
        if self._watch_fingers and not self.cell.gripper_state()['moving']:
            self._watch_fingers = False
            self._hold.ended()
            self._fingers_still.set()

    def _check_advance(self):
        """End the running /sim/advance if it is met now (the lock held)."""
        advance = self._hold.advance
        if advance is not None:
            self._hold.check_advance(self.now(), self._gate.releases(advance.monitor))

    def _wait_while_held(self):
        """Sleep while a client holds simulated time: publish the state of the hold's tick
        once (its truth and clock, whatever their rates), render a frame asked for by
        /camera/trigger at the held time, and drop a hold whose client has gone silent.
        Return whether it held."""
        held = False
        while self._running:
            with self._lock:
                if not self._hold.held:
                    break
                held = True
                self._unheld.clear()
                now = self.now()
                if self._held_published != now:
                    self._held_published = now
                    self._publish_held_state(now)
                if self._camera_requested and self._camera_rate > 0:
                    # Streaming or triggered: no frame falls due while held, so the one asked
                    # for is rendered now (a streaming camera's readers ask too).
                    self._publish_camera(stamp_of(now))
                    # With the arm state of its tick again: a reader whose subscription
                    # matched after the hold's one publish would have no pose for the frame
                    # (seen: a DIGIT graph's first trial right after start on a loaded host,
                    # "detection_failed: no /ur5/tcp_pose received").
                    self._publish_arm_state(stamp_of(now))
                    self._camera_requested = False      # rendered, or nobody to see it
                if self._hold.expired():
                    self.get_logger().warning(
                        f'/sim/hold: held {self._hold.timeout:g} s of wall time with no '
                        'command; running free again (is its client gone?)')
                    break
            self._unheld.wait(0.01)
        if held:
            self._pacer.reanchor()      # a paced run does not sprint to make up the hold
        return held

    def _publish_held_state(self, now):
        """The clock, arm state and truth of the held tick (the lock held), whatever their
        rates: a client reads them next, and after a held reset no tick of the new scene has
        published them yet. Nothing here draws noise (the force estimate's waits a tick)."""
        stamp = stamp_of(now)
        if self._clock_source.ros_time_is_active:
            self._clock_source.clock_callback(Clock(clock=stamp))
        if self.get_parameter('publish_clock').value:
            self._pub_clock.publish(Clock(clock=stamp))
        self._publish_arm_state(stamp)
        self._pub_truth.publish(self._periodic_truth(stamp))

    def _command_started(self):
        """A move or gripper command starts (the lock held): time runs while it does."""
        self._hold.started()
        self._unheld.set()

    def _stop_arm(self, code, message):
        """Stop the running move (the lock held); the contact log notes when it landed."""
        stopped = self._arm.stop(code, message)
        if stopped and self._contact_log is not None:
            self._contact_log.stop(self.now(), time.time(), message)
        return stopped

    def _log_contact(self):
        now, wall = self.now(), time.time()
        if self._arm.stopped_by is not None:
            # A stop from within the tick (the protective stop); the others noted themselves.
            self._contact_log.stop(now, wall, self._arm.stopped_by)
        self._contact_log.tick(now, wall, float(np.linalg.norm(self._true_force)),
                               self.cell.tcp_pose()[:3, 3], moving=self._arm.commanding)
        finished = self._contact_log.take()
        if not finished:
            return
        try:
            with open(self._contact_path, 'a') as f:
                for record in finished:
                    f.write(json.dumps(record) + '\n')
        except OSError as e:
            # A diagnostic must not stop the simulation (its thread would die with it).
            self.get_logger().error(f'contact_log: cannot write {self._contact_path!r} ({e}): '
                                    'no more contact records')
            self._contact_log = None

    def now(self):
        """Simulated time of the cell [s], monotonic across resets (what /clock says)."""
        return self._time_base + self.cell.time

    def _wait_for_monitors(self):
        if not self.get_parameter('lockstep').value:
            return
        since = time.monotonic()
        reported = False
        while self._running:
            # Cleared before the check: a heartbeat arriving after it sets the event again.
            self._heartbeat_seen.clear()
            if not self._gate.blocking():
                break
            if not reported and time.monotonic() - since > LOCKSTEP_REPORT:
                reported = True
                self.get_logger().warning(
                    f'lockstep: simulated time held {LOCKSTEP_REPORT:g} s for '
                    f'{self._gate.describe_blocking()}')
            for monitor, topic in self._gate.expire():
                self.get_logger().error(
                    f"monitor '{monitor}' armed on {topic} went silent for more than "
                    f'{self._gate.timeout:g} s: stopping the arm and dropping it')
                with self._lock:
                    self._stop_arm(arm_controller.ERROR_NO_MONITOR,
                                   f"monitor '{monitor}' went silent while armed")
            self._heartbeat_seen.wait(0.01)

    def _clock_due(self, t):
        """Whether this tick publishes /clock: every tick at clock_rate >= the control rate,
        else the first tick at or after each due time (like the DIGIT frames)."""
        if self._clock_rate * self.cell.control_dt >= 1.0 - 1e-9:
            return True
        if t + 1e-9 < self._next_clock:
            return False
        period = 1.0 / self._clock_rate
        self._next_clock += period
        if self._next_clock <= t + 1e-9:
            self._next_clock = t + period       # start, reset or a rate change: no burst
        return True

    def _publish_state(self):
        t = self.now()
        stamp = stamp_of(t)
        if self._clock_source.ros_time_is_active:
            self._clock_source.clock_callback(Clock(clock=stamp))
        if self.get_parameter('publish_clock').value and self._clock_due(t):
            self._pub_clock.publish(Clock(clock=stamp))

        q = self._publish_arm_state(stamp)
        force, torque = self.cell.external_wrench()
        self._true_force = force
        f_est, t_est = self._wrench_estimate.estimate(force, torque, q)
        self._sensed_force = f_est          # what the controller's force mode acts on
        wrench = WrenchStamped()
        wrench.header.stamp = stamp
        wrench.header.frame_id = 'base_link'
        wrench.wrench.force = Vector3(x=float(f_est[0]), y=float(f_est[1]), z=float(f_est[2]))
        wrench.wrench.torque = Vector3(x=float(t_est[0]), y=float(t_est[1]), z=float(t_est[2]))
        self._pub_wrench.publish(wrench)
        self._gate.published('/ur5/wrench', t)
        self._gate.published('/ur5/tcp_pose', t)

        if self._camera_rate > 0 and t + 1e-9 >= self._next_camera:
            self._next_camera = t + 1.0 / self._camera_rate
            self._publish_camera(stamp)
        if self._pub_digits and self._digit_rate > 0 and t + 1e-9 >= self._next_digit:
            # A frame every 1 / digit_rate on average: 60 Hz does not divide the 125 Hz
            # control ticks, so frames come at the first tick at or after each due time
            # (16 or 24 ms apart, 60 a simulated second), each rendered from the state of the
            # tick it is stamped with.
            period = 1.0 / self._digit_rate
            self._next_digit += period
            if self._next_digit <= t + 1e-9:
                self._next_digit = t + period   # start, reset or a rate change: no burst
            self._publish_digits(stamp, t)
            if self._hold.advance is not None:
                self._hold.advance.frames_left -= 1
        if t + 1e-9 >= self._next_truth:
            self._next_truth = t + 1.0 / self.get_parameter('truth_rate').value
            self._pub_truth.publish(self._periodic_truth(stamp))

    def _publish_arm_state(self, stamp):
        """/joint_states and /ur5/tcp_pose of now (the lock held); return the joint angles."""
        q = self.cell.joint_positions()
        qd = self.cell.joint_velocities()
        gripper = self.cell.gripper_state()
        joints = JointState()
        joints.header.stamp = stamp
        joints.name = list(self.cell.joint_names) + ['finger_width']
        joints.position = [float(v) for v in q] + [float(gripper['width'])]
        joints.velocity = [float(v) for v in qd] + [0.0]
        self._pub_joints.publish(joints)

        tcp = PoseStamped()
        tcp.header.stamp = stamp
        tcp.header.frame_id = 'base_link'
        tcp.pose = pose_msg(self.cell.tcp_pose())
        self._pub_tcp.publish(tcp)
        return q

    def _publish_camera(self, stamp):
        # Rendered only for a subscriber (a render is ~38 ms of CPU: a cell run without the
        # rack detector renders nothing), as simulators' lazy sensors do, and with
        # camera_trigger only for a frame asked for (the detector needs a few frames a trial,
        # and at 5 Hz the renders took 15 % of the simulation thread's time in a force trial);
        # the camera_info of every due frame is published either way (a small message).
        k = self.cell.camera_intrinsics()
        header = Header(stamp=stamp, frame_id='camera_color_optical_frame')
        wanted = not self._camera_trigger or self._camera_requested
        if wanted and self._pub_image.get_subscription_count() > 0:
            self._camera_requested = False
            self._pub_image.publish(image_msg(self.cell.render_camera(), stamp, header.frame_id))
        self._pub_info.publish(camera_info_msg(k, header, k['width'], k['height']))

    def _publish_digits(self, stamp, t):
        for name, rgb in self.cell.render_digits().items():
            image = image_msg(rgb, stamp, f'digit_{name}')
            publisher = self._pub_digits[name]
            publisher.publish(image)
            # An armed tracker holds the simulation until it has acknowledged this frame.
            self._gate.published(publisher.topic_name, t)

    def _periodic_truth(self, stamp):
        """The /sim/truth of now (the lock held), reusing the scene's fixed fields.

        The rack, its slots and occupancy, the hand-eye error's mount and the seed change
        only at a reset, which drops the message (``_reset_locked``, under the same lock);
        the slot centres alone were most of the cost of a message built afresh at 25 Hz.
        Publishing converts the message at once, so one object serves every publish.
        """
        truth = self.cell.truth()
        msg = self._truth_template
        if msg is None or msg.seed != int(truth['seed']):
            msg = self._truth_template = self._truth_msg(truth, stamp)
            return msg
        msg.header.stamp = stamp
        self._fill_dynamic_truth(msg, truth)
        return msg

    def _truth_msg(self, truth, stamp):
        msg = SceneTruth()
        msg.header.stamp = stamp
        msg.header.frame_id = 'base_link'
        msg.seed = int(truth['seed'])
        msg.rack_pose = pose_msg(truth['rack_pose'])
        msg.rows, msg.columns = int(truth['rows']), int(truth['columns'])
        msg.pitch = float(truth['pitch'])
        msg.slot_diameter = float(truth['slot_diameter'])
        msg.rack_height = float(truth['rack_height'])
        msg.slot_centres = [Point(x=float(c[0]), y=float(c[1]), z=float(c[2]))
                            for c in truth['slot_centres']]
        msg.slot_occupied = [bool(o) for o in truth['slot_occupied']]
        msg.camera_mount = pose_msg(truth['camera_mount'])
        msg.rack_height_error = float(truth['rack_height_error'])
        self._fill_dynamic_truth(msg, truth)
        return msg

    @staticmethod
    def _fill_dynamic_truth(msg, truth):
        """The fields of a SceneTruth that change within a scene."""
        msg.vial_state = VIAL_STATES[truth['vial_state']]
        msg.vial_slot = int(truth['vial_slot'])
        msg.vial_pose = pose_msg(truth['vial_pose'])
        msg.vial_grasp_offset = float(truth['vial_grasp_offset'])
        msg.vial_tilt = float(truth['vial_tilt'])
        msg.contact_force = float(truth['contact_force'])
        msg.peak_contact_force = float(truth['peak_contact_force'])
        msg.camera_pose = pose_msg(truth['camera_pose'])
        e = truth['hand_eye_error']
        msg.hand_eye_error = Vector3(x=float(e[0]), y=float(e[1]), z=float(e[2]))

    # Monitors --------------------------------------------------------------------------

    def _on_heartbeat(self, msg):
        self._gate.heartbeat(msg.monitor, msg.topic, seconds_of(msg.header.stamp), msg.armed)
        self._heartbeat_seen.set()

    # /ur5/move_linear ------------------------------------------------------------------

    def _on_move_goal(self, goal):
        return accept_one_move(self._move_slot, self.get_logger())

    def _execute_move(self, handle):
        goal = handle.request
        result = MoveLinear.Result()
        try:
            try:
                target = matrix_of(goal.target)
                if goal.guarded and self.get_parameter('lockstep').value:
                    # A monitor's arming heartbeat and this goal travel on different channels:
                    # give the heartbeat a moment to arrive before refusing.
                    deadline = time.monotonic() + self.get_parameter('guard_wait').value
                    while not self._gate.armed and time.monotonic() < deadline:
                        time.sleep(0.005)
                    if not self._gate.armed:
                        raise arm_controller.MoveRejected(
                            arm_controller.ERROR_NO_MONITOR,
                            'guarded move refused: no monitor is armed')
                with self._lock:
                    self._arm.start(target, goal.speed, goal.acceleration,
                                    force_mode_force=float(goal.force_mode_force))
                    self._move_over.clear()
                    if not self._watch_move:
                        self._command_started()
                    self._watch_move = True
                    if goal.guarded and self._contact_log is not None:
                        self._contact_log.begin(self.now(), time.time())
            except (ValueError, arm_controller.MoveRejected) as e:
                code = getattr(e, 'code', arm_controller.ERROR_UNREACHABLE)
                result.error_code = code
                result.message = f'move refused: {e}'
                with self._lock:
                    result.final_pose = pose_msg(self.cell.tcp_pose())
                self.get_logger().warn(result.message)
                handle.abort()
                return result
            canceled = False
            feedback = MoveLinear.Feedback()
            while True:
                with self._lock:
                    if not self._arm.busy:
                        outcome = self._arm.outcome
                        break
                    if handle.is_cancel_requested and not canceled:
                        canceled = True
                        self._stop_arm(arm_controller.ERROR_CANCELED, 'move canceled')
                    feedback.current_pose = pose_msg(self.cell.tcp_pose())
                    feedback.progress = self._arm.progress()
                    feedback.speed = self._arm.commanded_speed()
                handle.publish_feedback(feedback)
                self._move_over.wait(0.02)      # feedback at 50 Hz, the end at once
            result.error_code = outcome.code
            result.success = outcome.success
            result.message = outcome.message
            result.final_pose = pose_msg(outcome.final_pose)
            if outcome.code == arm_controller.ERROR_CANCELED:
                handle.canceled()
            elif outcome.success or outcome.code == arm_controller.ERROR_STOPPED:
                # A requested stop is an expected end of a guarded move, not a failure.
                handle.succeed()
            else:
                self.get_logger().warn(f'move ended: {outcome.message}')
                handle.abort()
            return result
        finally:
            self._move_slot.release()

    # /ur5/stop -------------------------------------------------------------------------

    def _on_stop(self, request, response):
        with self._lock:
            stopped = self._stop_arm(arm_controller.ERROR_STOPPED, 'stopped by /ur5/stop')
            t = self.now()
        response.success = True
        response.message = (f'decelerating to rest at t={t:.3f} s' if stopped
                            else 'arm already at rest')
        return response

    # /camera/trigger -------------------------------------------------------------------

    def _on_camera_trigger(self, request, response):
        with self._lock:
            due = self._next_camera
            streaming = not self._camera_trigger
            held = self._hold.held
            if held:
                due = self.now()
            self._camera_requested = True
            self._unheld.set()          # held: the simulation thread renders it at once
        response.success = self._camera_rate > 0
        if not response.success:
            response.message = 'the camera is off (camera_rate 0): no frame will come'
        elif held:
            # Before "streaming": no frame falls due while time is held, so either camera
            # renders the one asked for at the held time.
            response.message = f'time is held: a frame at t={due:.3f} s will be rendered'
        elif streaming:
            response.message = 'streaming (camera_trigger false): every due frame is rendered'
        else:
            response.message = f'the frame due at t={due:.3f} s will be rendered'
        return response

    # /sim/hold and /sim/advance ----------------------------------------------------------

    def _on_hold(self, request, response):
        with self._lock:
            self._hold.enable(request.data)
            held, t = self._hold.held, self.now()
            self._unheld.set()
        response.success = True
        if not request.data:
            response.message = f'time runs free (t={t:.3f} s)'
        elif held:
            response.message = f'time held at t={t:.3f} s between commands'
        else:
            response.message = (f'time held between commands from the end of the running one '
                                f'(t={t:.3f} s)')
        self.get_logger().info(f'/sim/hold: {response.message}')
        return response

    def _on_advance(self, request, response):
        reason = self._advance_refusal(request)
        if reason is None and request.until_released_by:
            # The monitor's arming heartbeat and this call travel on different channels
            # (as for a guarded move): give it guard_wait to arrive. Time is held meanwhile,
            # so no sample it is to decide on is published before it watches.
            deadline = time.monotonic() + self.get_parameter('guard_wait').value
            while not self._gate.is_armed(request.until_released_by) and \
                    time.monotonic() < deadline:
                time.sleep(0.002)
            if not self._gate.is_armed(request.until_released_by):
                reason = (f"monitor '{request.until_released_by}' did not arm within "
                          f"{self.get_parameter('guard_wait').value:g} s")
        if reason is None:
            with self._lock:
                start = self.now()
                advance = Advance(start, seconds=request.seconds,
                                  digit_frames=request.digit_frames,
                                  monitor=request.until_released_by,
                                  releases=self._gate.releases(request.until_released_by))
                if not self._hold.begin_advance(advance):
                    reason = 'another /sim/advance is running'
                self._unheld.set()
        if reason is not None:
            response.success = False
            response.message = f'advance refused: {reason}'
            with self._lock:
                response.stamp = stamp_of(self.now())
            self.get_logger().warning(response.message)
            return response
        timeout = request.timeout if request.timeout > 0 else ADVANCE_TIMEOUT
        if not advance.done.wait(timeout):
            with self._lock:
                if self._hold.advance is advance:
                    self._hold.abandon_advance()
            if not advance.done.is_set():
                response.success = False
                with self._lock:
                    t = self.now()
                response.stamp = stamp_of(t)
                response.message = (f'advance from t={start:.3f} s not met within {timeout:g} s '
                                    f'of wall time (now t={t:.3f} s): given up')
                self.get_logger().warning(response.message)
                return response
        response.success = True
        response.stamp = stamp_of(advance.stamp)
        response.message = (f'advanced {advance.stamp - start:.3f} s, from t={start:.3f} s to '
                            f't={advance.stamp:.3f} s' + (', held there' if self._hold.enabled
                                                          else ''))
        return response

    def _advance_refusal(self, request):
        values = (request.seconds, request.timeout)
        if not all(math.isfinite(v) and v >= 0.0 for v in values):
            return (f'seconds and timeout must be finite and >= 0, got {request.seconds!r} and '
                    f'{request.timeout!r}')
        if request.seconds == 0.0 and request.digit_frames == 0 and \
                not request.until_released_by:
            return 'no condition: set seconds, digit_frames or until_released_by'
        if request.digit_frames > 0 and not (self._pub_digits and self._digit_rate > 0):
            return f'digit_frames {request.digit_frames}: this cell publishes no DIGIT frames'
        return None

    # /ur5/gripper ----------------------------------------------------------------------

    def _on_gripper(self, request, response):
        g = self.scenario['gripper']
        return serve_gripper(request, response, self._gripper_slot, self._move_fingers,
                             self.get_logger(), (g['speed_default'], g['force_default']))

    def _move_fingers(self, width, speed, force, response):
        with self._lock:
            self.cell.command_gripper(width, speed, force)
            deadline = self.cell.time + GRIPPER_STROKE[1] / speed + 1.0
            self._fingers_still.clear()
            if not self._watch_fingers:
                self._command_started()
            self._watch_fingers = True
        while True:
            with self._lock:
                state = self.cell.gripper_state()
                now = self.cell.time
                if now > deadline and self._watch_fingers:
                    self._watch_fingers = False     # not at rest in time: held here too
                    self._hold.ended()
            if not state['moving'] or now > deadline:
                break
            self._fingers_still.wait(0.005)
        response.width = float(state['width'])
        response.object_detected = bool(state['object_detected'])
        response.success = not state['moving']
        response.message = 'done' if response.success else 'gripper did not settle in time'

    # /sim/reset ------------------------------------------------------------------------

    def _on_reset(self, request, response):
        with self._lock:
            advancing = self._hold.advance is not None
        if self._move_slot.busy or self._gripper_slot.busy or advancing:
            response.success = False
            response.message = 'reset refused: a move, gripper command or /sim/advance is running'
            self.get_logger().warn(response.message)
            return response
        with self._lock:        # one section: no tick between the reset and the hold
            truth = self._reset_locked(int(request.seed))
            # The new scene starts one tick on: no sample of it shares a stamp with the old
            # scene's last (a held reset publishes the new state before any tick).
            self._time_base += self.cell.control_dt
            if request.hold or self._hold.enabled:
                # Held from the new scene's first tick when asked; else it runs free until a
                # client holds it again.
                self._hold.enable(request.hold)
                self._unheld.set()
                self.get_logger().info('/sim/hold: ' + ('time held from the new scene\'s start'
                                                        if request.hold else
                                                        'released by the reset'))
            stamp = stamp_of(self.now())
            self._next_camera = self.now()
            self._next_digit = self.now()
            self._next_truth = self.now()
            self._next_clock = self.now()
        response.truth = self._truth_msg(truth, stamp)
        response.success = True
        response.message = f'scene reset with seed {request.seed}'
        self.get_logger().info(response.message)
        return response

    def _on_scene(self, request, response):
        with self._lock:
            response.truth = self._truth_msg(self.cell.truth(), stamp_of(self.now()))
        return response

    # Shutdown --------------------------------------------------------------------------

    def shutdown(self):
        """Stop the simulation thread."""
        self._running = False
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)


BACKENDS = ('mujoco', 'urscript')


def chosen_backend():
    """The ``backend`` parameter this process was started with (read by a probe node)."""
    probe = rclpy.create_node('ur5_bridge', start_parameter_services=False,
                              enable_rosout=False)
    try:
        return probe.declare_parameter('backend', 'mujoco').value
    finally:
        probe.destroy_node()


def make_bridge():
    """The bridge node of the chosen backend; refuses an unknown one, naming both."""
    backend = chosen_backend()
    if backend == 'mujoco':
        return Ur5Bridge()
    if backend == 'urscript':
        from ur5_driver_sim.urscript_bridge import UrscriptBridge
        return UrscriptBridge()
    raise RuntimeError(f"unknown backend '{backend}': choose one of {', '.join(BACKENDS)}")


def main(args=None):
    """Run the bridge until Ctrl-C."""
    # Threads: a running move's execute loop, a waiting gripper or reset call, the stop
    # service and heartbeats must all be served at once.
    run_node(make_bridge, 'ur5_bridge', (ScenarioError, RuntimeError),
             num_threads=8, close=lambda node: node.shutdown(), args=args)


if __name__ == '__main__':
    main()
