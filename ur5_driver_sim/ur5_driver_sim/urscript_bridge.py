"""ur5_bridge, backend ``urscript``: a real UR5 (CB3 or e-Series) through ``ur-rtde``.

The same interface as the mujoco backend (DESIGN.md section 4) less ``/sim/*`` and ``/clock``:
``/joint_states`` (with ``finger_width``), ``/ur5/tcp_pose``, ``/ur5/wrench`` (the controller's
``actual_TCP_force``: on a CB3 its joint-current estimate, the paper's signal) at the
controller's rate, stamped with the system clock; ``/ur5/move_linear``, ``/ur5/stop`` and
``/ur5/gripper``. Nodes run on the system clock: there is no lockstep.

How a move runs:

- unguarded: ``moveL`` (asynchronous) to the goal; the controller plans it; cancel or
  ``/ur5/stop`` is ``stopL``.
- force mode (``force_mode_force`` > 0, straight down): at rest, the mean of the force reading
  over ``force_mode.ForceModeSettings.zero_time`` (its static offset: a CB3's estimate is
  several newtons off, and ``zeroFtSensor`` zeroes on one sample, 3.6 N of noise), then
  ``forceMode`` in the base frame, x, y and z compliant, its wrench set so that the true
  contact pushes back with the force and nothing sideways (the offset carried in the
  setpoint), at up to the goal's speed;
  the bridge ends it from the samples (``ur_safety.ForceModeWatch``: the goal height, at rest
  against the force, pushed aside, out of time) with ``forceModeStop`` (the script's
  ``end_force_mode`` and ``stopl(10)``). A leg that follows one that reached its goal (within
  5 s, no other move between) keeps that zero, as the controller does.
- guarded: a ``speedL`` towards the goal, re-commanded on every RTDE cycle from the planned
  path (``ur_safety.GuardedTracker``); the monitors stop it through ``/ur5/stop``, which is
  ``speedStop`` (the uploaded control script's ``stopL`` does not end a speed move). On a
  CB3, ``moveUntilContact`` and ``toolContact`` do nothing, so contact detection stays the
  monitors'.

What replaces the lockstep (``ur_safety``): the bridge stops the arm when an armed monitor's
heartbeat is older than ``heartbeat_timeout``, when RTDE data stops for ``rtde_timeout``, and
the controller's own RTDE watchdog (``setWatchdog``, kicked every cycle) stops the program
when the bridge itself stops talking for 1 / ``controller_watchdog_rate`` s. The latencies of
``/ur5/stop`` and of a silent monitor are measured against the controller stand-in
(``bench/stop_latency.py``, docs/benchmarks.md).

Safety, whatever a client asks: the workspace box, the tool speed and acceleration caps and
the force cap (``ur_safety.SafetyLimits``); nothing moves before the controller reports normal
mode, a running control program and an active gripper, and the TCP the controller reports
agrees with ``tcp_offset``. A protective stop, an emergency stop or a lost connection aborts
the running goal with the reason; the bridge reconnects when the controller comes back and
never resumes a move by itself.
"""

import math
import socket
import threading
import time

import numpy as np
import rclpy
from rclpy.action import ActionServer, CancelResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import QoSProfile, QoSReliabilityPolicy

from geometry_msgs.msg import PoseStamped, Vector3, WrenchStamped
from rcl_interfaces.msg import ParameterDescriptor
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from vial_msgs.action import MoveLinear
from vial_msgs.msg import MonitorHeartbeat
from vial_msgs.srv import Gripper

from ur5_driver_sim import kinematics
from ur5_driver_sim import robotiq_urcap
from ur5_driver_sim import ur_safety
from ur5_driver_sim.bridge_messages import GRIPPER_FORCE, GRIPPER_SPEED
from ur5_driver_sim.bridge_messages import accept_one_move, CommandSlot, serve_gripper
from ur5_driver_sim.bridge_messages import matrix_of, pose_msg
from ur5_driver_sim.force_mode import ForceModeSettings
from vial_common.transforms import pose_from_ur_vector, rotation_angle_between
from vial_common.transforms import ur_vector_from_pose

RECEIVE_VARIABLES = ['timestamp', 'actual_q', 'actual_qd', 'actual_TCP_pose',
                     'actual_TCP_speed', 'actual_TCP_force', 'robot_mode', 'safety_mode',
                     'runtime_state', 'robot_status_bits', 'safety_status_bits']
RTDE_PORT = 30004
# RTDE enumerations (Universal Robots, RTDE guide).
ROBOT_MODES = {-1: 'NO_CONTROLLER', 0: 'DISCONNECTED', 1: 'CONFIRM_SAFETY', 2: 'BOOTING',
               3: 'POWER_OFF', 4: 'POWER_ON', 5: 'IDLE', 6: 'BACKDRIVE', 7: 'RUNNING',
               8: 'UPDATING_FIRMWARE'}
SAFETY_MODES = {1: 'NORMAL', 2: 'REDUCED', 3: 'PROTECTIVE_STOP', 4: 'RECOVERY',
                5: 'SAFEGUARD_STOP', 6: 'SYSTEM_EMERGENCY_STOP', 7: 'ROBOT_EMERGENCY_STOP',
                8: 'VIOLATION', 9: 'FAULT', 10: 'VALIDATE_JOINT_ID', 11: 'UNDEFINED',
                12: 'AUTOMATIC_MODE_SAFEGUARD_STOP', 13: 'SYSTEM_THREE_POSITION_ENABLING_STOP'}
ROBOT_MODE_RUNNING = 7
SAFETY_OK = (1, 2)            # normal and reduced mode let the arm move
RUNTIME_PLAYING = 2
JOINT_NAMES = kinematics.JOINT_NAMES
AT_REST_SPEED = 0.001              # [m/s] a stop has ended below this tool speed
FORCE_MODE_TYPE = 2                # force_mode type 2: the force frame is the task frame
FORCE_MODE_ROTATION_LIMIT = 0.05   # [rad] deviation allowed about the non-compliant axes
FORCE_ZERO_AGE = 5.0               # [s] a force-mode leg this soon after one keeps its zero
GOAL_TOLERANCE = 0.0005            # [m] a moveL has reached its goal within this
# [s] RTDE data this old refuses a new goal: the arm's pose is not known. Longer than
# rtde_timeout (which stops a running move): a loaded host may delay a sample at rest.
STALE_AT_REST = 1.0
COMMAND_WAIT = 5.0   # [s] the reconnection waits this long for a pending command to return
CLOSE_WAIT = 2.0     # [s] the shutdown waits this long for the controller to let it go


def positive_number(value):
    """True for a finite number above 0 (not a bool)."""
    return (not isinstance(value, bool) and isinstance(value, (int, float))
            and math.isfinite(value) and value > 0)


class RobotState:
    """One RTDE sample, converted; ValueError when the controller sent a non-finite pose."""

    __slots__ = ('timestamp', 'q', 'qd', 'tcp', 'speed', 'force', 'torque', 'robot_mode',
                 'safety_mode', 'runtime_state', 'received')

    def __init__(self, receive, received):
        self.timestamp = receive.getTimestamp()
        self.q = np.array(receive.getActualQ())
        self.qd = np.array(receive.getActualQd())
        self.tcp = pose_from_ur_vector(receive.getActualTCPPose())
        twist = receive.getActualTCPSpeed()
        self.speed = float(np.linalg.norm(twist[:3]))
        wrench = receive.getActualTCPForce()
        self.force, self.torque = np.array(wrench[:3]), np.array(wrench[3:])
        self.robot_mode = int(receive.getRobotMode())
        self.safety_mode = int(receive.getSafetyMode())
        self.runtime_state = int(receive.getRuntimeState())
        self.received = received


class ActiveMove:
    """The move in progress and how it ended."""

    def __init__(self, guarded, target, tracker=None, start=None, force=None):
        self.guarded = guarded
        self.force = force         # a ur_safety.ForceModeWatch for a force-mode descent
        self.residual = np.zeros(3)    # [N] the force reading's mean at rest (its offset)
        self.force_args = None     # forceMode's arguments, sent again every cycle
        self.start = start
        self.target = target
        self.tracker = tracker
        self.started = time.monotonic()
        self.stopping = False
        self.end = None            # (code, message) once decided
        self.stop_code = None      # the code a requested stop ends with


class UrscriptBridge(Node):
    """The UR5 bridge node, urscript backend."""

    def __init__(self):
        super().__init__('ur5_bridge', automatically_declare_parameters_from_overrides=False)
        self._declare_parameters()
        g = self.get_parameter
        self._ip = str(g('robot_ip').value)
        if not self._ip:
            raise RuntimeError('robot_ip is empty: set it to the controller\'s address, e.g. '
                               '-p robot_ip:=192.168.56.101 (README, "Real robot")')
        try:
            self._limits = ur_safety.SafetyLimits(
                workspace_min=tuple(g('workspace_min').value),
                workspace_max=tuple(g('workspace_max').value),
                workspace_margin=g('workspace_margin').value,
                max_tool_speed=g('max_tool_speed').value,
                max_tool_acceleration=g('max_tool_acceleration').value,
                force_limit=g('force_limit').value)
            self._calibration = robotiq_urcap.GripperCalibration(
                position_open=int(g('gripper.position_open').value),
                width_open=float(g('gripper.width_open').value),
                position_closed=int(g('gripper.position_closed').value),
                width_closed=float(g('gripper.width_closed').value))
        except ValueError as e:
            raise RuntimeError(f'bad safety or gripper parameter: {e}') from None
        tcp = list(g('tcp_offset').value)
        if len(tcp) != 6 or not all(math.isfinite(v) for v in tcp):
            raise RuntimeError('tcp_offset needs 6 finite values [x, y, z, rx, ry, rz] '
                               '(m, rad): the TCP set on the pendant')
        self._tool = pose_from_ur_vector(tcp)
        for name in ('rtde_timeout', 'heartbeat_timeout', 'controller_watchdog_rate',
                     'stop_deceleration', 'reconnect_period', 'guard_wait', 'guarded_gain',
                     'tcp_tolerance'):
            if not positive_number(g(name).value):
                raise RuntimeError(f'parameter {name} must be a positive number, got '
                                   f'{g(name).value!r}')
        frequency = g('rtde_frequency').value
        if not (frequency == -1.0 or positive_number(frequency)):
            raise RuntimeError(f'parameter rtde_frequency must be -1 (the controller\'s rate) '
                               f'or a positive rate in Hz, got {frequency!r}')
        cog = list(g('payload_cog').value)
        if len(cog) != 3 or not all(math.isfinite(v) for v in cog):
            raise RuntimeError('payload_cog needs 3 finite values [x, y, z] (m, in tool0)')
        if not math.isfinite(g('payload_mass').value):
            raise RuntimeError('payload_mass must be finite (< 0 keeps the pendant\'s)')
        for name, (low, high), unit in (('gripper.speed_default', GRIPPER_SPEED, 'm/s'),
                                        ('gripper.force_default', GRIPPER_FORCE, 'N')):
            value = g(name).value
            if not (positive_number(value) and low <= value <= high):
                raise RuntimeError(f'parameter {name} must be within the 2F-85 range '
                                   f'{low:g}-{high:g} {unit}, got {value!r}')

        self._lock = threading.RLock()          # state, the active move, the connection
        self._command_lock = threading.Lock()   # one ur-rtde control call at a time
        self._receive = None
        self._control = None
        self._gripper = None
        self._state = None
        self._last_timestamp = None
        self._connected = False
        self._gripper_active = False
        self._gripper_slot = CommandSlot()
        self._finger_width = float('nan')
        self._tcp_mismatch = None
        self._move = None
        self._kept_force_zero = None    # (offset read, wall time) of the last force-mode leg
        self._move_slot = CommandSlot()     # one move goal at a time
        self._watchdog = ur_safety.MonitorWatchdog()
        self._running = True
        self._reported = {}
        self._link_lost = False     # the receive link went down and is not back yet
        self._wake_connection = threading.Event()
        self._was_playing = False

        reliable = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
        monitored = QoSProfile(depth=20, reliability=QoSReliabilityPolicy.RELIABLE)
        self._pub_joints = self.create_publisher(JointState, '/joint_states', reliable)
        self._pub_tcp = self.create_publisher(PoseStamped, '/ur5/tcp_pose', monitored)
        self._pub_wrench = self.create_publisher(WrenchStamped, '/ur5/wrench', monitored)
        services = MutuallyExclusiveCallbackGroup()
        waiting = ReentrantCallbackGroup()
        self.create_subscription(MonitorHeartbeat, '/monitors/heartbeat', self._on_heartbeat,
                                 QoSProfile(depth=100), callback_group=services)
        self.create_service(Trigger, '/ur5/stop', self._on_stop, callback_group=waiting)
        self.create_service(Gripper, '/ur5/gripper', self._on_gripper, callback_group=waiting)
        self._move_server = ActionServer(
            self, MoveLinear, '/ur5/move_linear', execute_callback=self._execute_move,
            goal_callback=self._on_move_goal, cancel_callback=lambda _: CancelResponse.ACCEPT,
            callback_group=waiting)
        self._connection_thread = threading.Thread(target=self._keep_connected,
                                                   name='connection', daemon=True)
        self._state_thread = threading.Thread(target=self._state_loop, name='rtde',
                                              daemon=True)
        self._connection_thread.start()
        self._state_thread.start()
        self.get_logger().info(
            f'urscript backend up: controller {self._ip}, workspace '
            f'{self._limits.workspace_min}-{self._limits.workspace_max} m, tool speed <= '
            f'{self._limits.max_tool_speed:g} m/s, acceleration <= '
            f'{self._limits.max_tool_acceleration:g} m/s^2, force <= '
            f'{self._limits.force_limit:g} N')

    # Parameters ------------------------------------------------------------------------

    def _declare_parameters(self):
        def declare(name, default, description):
            # Read-only: every value is checked once, here at start; a live change would
            # bypass the check (and a limit must not move under a running goal).
            self.declare_parameter(name, default, ParameterDescriptor(
                description=description, read_only=True))

        declare('backend', 'urscript', "'urscript' (this backend)")
        declare('robot_ip', '', "the UR controller's address")
        declare('rtde_frequency', -1.0, 'RTDE rate [Hz]; -1 = the controller default '
                '(125 CB3, 500 e-Series)')
        declare('tcp_offset', [0.0, 0.0, 0.15, 0.0, 0.0, 0.0],
                'tool0 -> TCP as set on the pendant [x, y, z, rx, ry, rz] (m, rad)')
        declare('tcp_tolerance', 0.002, 'the controller\'s TCP pose and FK(q, tcp_offset) '
                'must agree within this [m] before anything moves')
        declare('payload_mass', -1.0, 'setPayload mass [kg] at connection; < 0 = keep the '
                'pendant\'s')
        declare('payload_cog', [0.0, 0.0, 0.0], 'setPayload centre of gravity [m] in tool0')
        declare('workspace_min', [-0.70, -0.55, 0.005], 'TCP workspace box minimum, '
                'base_link [m]')
        declare('workspace_max', [-0.05, 0.25, 0.60], 'TCP workspace box maximum [m]')
        declare('workspace_margin', 0.005, 'overshoot allowed while moving [m]')
        declare('max_tool_speed', 0.25, 'tool speed cap [m/s]')
        declare('max_tool_acceleration', 1.2, 'tool acceleration cap [m/s^2]')
        declare('force_limit', 140.0, 'stop when /ur5/wrench force exceeds this [N]')
        declare('stop_deceleration', 2.0, 'deceleration of /ur5/stop and cancel [m/s^2]')
        declare('rtde_timeout', 0.1, 'RTDE silent this long [s] while moving: stop, abort')
        declare('heartbeat_timeout', 0.2, 'an armed monitor silent this long [s] during a '
                'guarded move: stop')
        declare('controller_watchdog_rate', 2.0, 'the controller stops the program when the '
                'bridge sends less often than this [Hz] (setWatchdog)')
        declare('guard_wait', 3.0, 'a guarded move waits this long [s] for an armed monitor')
        declare('guarded_gain', 5.0, 'position correction of a guarded speedL [1/s]')
        declare('reconnect_period', 1.0, 'retry the controller this often when it is gone [s]')
        declare('gripper.port', robotiq_urcap.URCAP_PORT, 'the Robotiq URCap socket')
        declare('gripper.activate', True, 'activate the gripper at connection (its fingers '
                'open and close once)')
        declare('gripper.position_open', 0, 'POS register at the open stroke')
        declare('gripper.width_open', 0.085, 'opening at position_open [m] (calibrated)')
        declare('gripper.position_closed', 255, 'POS register at width_closed')
        declare('gripper.width_closed', 0.0, 'opening at position_closed [m] (calibrated)')
        declare('gripper.speed_default', 0.05, 'finger speed when a request says 0 [m/s]')
        declare('gripper.force_default', 60.0, 'grip force when a request says 0 [N]')

    # Connection ------------------------------------------------------------------------

    def _report(self, key, message, level='error'):
        """Log ``message`` once until it changes (a retry loop must not flood the log)."""
        if self._reported.get(key) != message:
            self._reported[key] = message
            # One call site per severity: rclpy refuses a call site whose severity changes.
            logger = self.get_logger()
            if level == 'info':
                logger.info(message)
            elif level == 'warning':
                logger.warning(message)
            else:
                logger.error(message)

    def _reachable(self, port):
        try:
            with socket.create_connection((self._ip, port), timeout=1.0):
                return True
        except OSError as e:
            return e

    def _keep_connected(self):
        while self._running:
            try:
                self._connect_step()
            except Exception as e:  # noqa: B902 - the loop must survive any library error
                self._report('connect', f'controller connection failed: {e!r}')
            # Woken at once when the control program stops while the arm is idle.
            self._wake_connection.wait(self.get_parameter('reconnect_period').value)
            self._wake_connection.clear()

    def _connect_step(self):
        import rtde_control
        import rtde_receive
        if self._receive is None or not self._receive.isConnected():
            reachable = self._reachable(RTDE_PORT)
            if reachable is not True:
                self._report('connect', f'robot unreachable at {self._ip}:{RTDE_PORT} '
                             f'({reachable}): check the network cable, the robot_ip parameter '
                             'and that the controller is booted; retrying every '
                             f"{self.get_parameter('reconnect_period').value:g} s")
                return
            if self._receive is not None and not self._link_lost:
                # The link went down (idle, or the silence a move already reported): the
                # reconnection is logged anew, and the gripper's socket, which went down with
                # it unnoticed until its next request, is opened again.
                self._link_lost = True
                self._reported.clear()
                self._gripper_active = False
                if self._gripper is not None:
                    self._gripper.close()
                try:
                    self._receive.disconnect()   # its own reconnect thread must not linger
                except RuntimeError:
                    pass
            self._receive = rtde_receive.RTDEReceiveInterface(
                self._ip, float(self.get_parameter('rtde_frequency').value), RECEIVE_VARIABLES)
            self._link_lost = False
            self._report('connect', f'RTDE receive connected to {self._ip}', 'info')
        with self._lock:
            state = self._state
        if state is None:
            return
        if state.safety_mode not in SAFETY_OK or state.robot_mode != ROBOT_MODE_RUNNING:
            self._report('mode', self._mode_reason(state), 'warning')
            return
        if self._control is None or not self._control.isConnected() \
                or state.runtime_state != RUNTIME_PLAYING:
            if self._move is not None:
                return      # never (re)upload under a goal; it ends first
            if not self._command_lock.acquire(timeout=COMMAND_WAIT):
                self._report('control', 'a command to the controller has not returned in '
                             f'{COMMAND_WAIT:g} s: the control script is not restarted yet')
                return
            try:
                if self._control is None:
                    self._control = rtde_control.RTDEControlInterface(
                        self._ip, float(self.get_parameter('rtde_frequency').value))
                elif not self._control.isConnected():
                    self._control.reconnect()
                else:
                    self._control.reuploadScript()
                self._control.setWatchdog(
                    float(self.get_parameter('controller_watchdog_rate').value))
                mass = float(self.get_parameter('payload_mass').value)
                if mass >= 0.0:
                    self._control.setPayload(mass, list(self.get_parameter('payload_cog').value))
            finally:
                self._command_lock.release()
            self._report('control', 'control script running on the controller (RTDE '
                         'watchdog set); no move is resumed', 'info')
        if self._gripper is None or not self._gripper.connected or not self._gripper_active:
            self._connect_gripper()

    def _connect_gripper(self):
        g = self.get_parameter
        try:
            if self._gripper is None or not self._gripper.connected:
                self._gripper = robotiq_urcap.RobotiqUrcapClient(
                    self._ip, int(g('gripper.port').value), calibration=self._calibration)
                self._gripper.connect()
            if not self._gripper.is_active():
                if not g('gripper.activate').value:
                    self._report('gripper', 'gripper not active and gripper.activate is '
                                 'false: activate it on the pendant')
                    return
                self._gripper.activate(timeout=5.0)
            self._gripper_active = True
            self._finger_width = self._calibration.position_to_width(
                self._gripper.get('POS'))
            self._report('gripper', 'gripper active', 'info')
        except robotiq_urcap.GripperError as e:
            self._gripper_active = False
            self._report('gripper', f'gripper not ready: {e}')

    def _mode_reason(self, state):
        if state.safety_mode not in SAFETY_OK:
            name = SAFETY_MODES.get(state.safety_mode, str(state.safety_mode))
            hint = {3: 'find the cause, then unlock the protective stop on the pendant',
                    6: 'release the emergency stop, then power the arm on',
                    7: 'release the emergency stop, then power the arm on',
                    5: 'close the safeguard (door, light curtain)'}.get(
                        state.safety_mode, 'clear it on the pendant')
            return f'controller in safety mode {name}: {hint}; no move resumes by itself'
        return (f"robot mode {ROBOT_MODES.get(state.robot_mode, state.robot_mode)}, not "
                'RUNNING: power the arm on and release the brakes on the pendant')

    def _not_ready(self):
        """Why the arm may not move now, or None."""
        with self._lock:
            state = self._state
        if self._receive is None or state is None or not self._connected:
            return f'not connected to the controller at {self._ip}'
        age = time.monotonic() - state.received
        if age > STALE_AT_REST:
            return f'no RTDE data from the controller at {self._ip} for {age:.2f} s'
        if state.safety_mode not in SAFETY_OK or state.robot_mode != ROBOT_MODE_RUNNING:
            return self._mode_reason(state)
        if self._control is None or state.runtime_state != RUNTIME_PLAYING:
            return 'the control script is not running on the controller (the bridge ' \
                   'uploads it when the controller is in normal mode)'
        if not self._gripper_active:
            return 'the gripper is not active (see the log for why)'
        if self._tcp_mismatch is not None:
            return self._tcp_mismatch
        return None

    # The RTDE loop ---------------------------------------------------------------------

    def _state_loop(self):
        """Read every RTDE sample, publish it, and enforce the limits on it."""
        last_kick = 0.0
        while self._running:
            receive = self._receive
            now = time.monotonic()
            if receive is None:
                time.sleep(0.01)
                continue
            fresh = False
            try:
                if receive.isConnected():
                    timestamp = receive.getTimestamp()
                    if timestamp != self._last_timestamp:
                        self._last_timestamp = timestamp
                        state = RobotState(receive, now)
                        with self._lock:
                            self._state = state
                            self._connected = True
                        fresh = True
            except (RuntimeError, ValueError) as e:
                # A sample that cannot be read or holds NaN is no sample: a move stops on
                # the silence that follows (rtde_timeout).
                self._report('rtde', f'RTDE sample refused: {e}')
            try:
                if fresh:
                    self._notice_program_stop(self._state)
                    self._publish(self._state)
                    self._check_tcp(self._state)
                    self._supervise(self._state, now)
                else:
                    self._check_silence(now)
            except Exception as e:  # noqa: B902 - this loop guards the arm: it must go on
                if not self._running or not rclpy.ok(context=self.context):
                    return      # Ctrl-C shut the context down under a publish: a normal end
                self._report('rtde', f'RTDE loop error: {e!r}')
                move = self._move
                if move is not None and move.end is None:
                    self._try_stop(move)
                    self._end(move, ur_safety.ERROR_SAFETY, f'move aborted: {e!r}')
            move = self._move
            guarded = move is not None and (move.guarded or move.force is not None) \
                and not move.stopping
            if self._control is not None and now - last_kick > 0.02 and not guarded:
                # The controller's watchdog wants input_int_register_0 refreshed; a running
                # guarded move refreshes it with each speedL, a force-mode one with each
                # forceMode (a kick between would overwrite the realtime command's register
                # before the script's loop read it).
                if self._command_lock.acquire(blocking=False):
                    try:
                        if self._control.isConnected():
                            self._control.kickWatchdog()
                    except RuntimeError:
                        pass
                    finally:
                        self._command_lock.release()
                last_kick = now
            time.sleep(0.001)

    def _notice_program_stop(self, s):
        """The control program stopped with no move running: say so, and restart it now."""
        playing = s.runtime_state == RUNTIME_PLAYING
        if self._was_playing and not playing and self._move is None:
            self.get_logger().warning(
                'the control program stopped on the controller while the arm was at rest '
                '(its RTDE watchdog: this process was not scheduled for 1 / '
                'controller_watchdog_rate s; or the pendant): uploading it again; no move '
                'resumes')
            self._reported.pop('control', None)
            self._wake_connection.set()
        self._was_playing = playing

    def _publish(self, s):
        stamp = self.get_clock().now().to_msg()
        joints = JointState()
        joints.header.stamp = stamp
        joints.name = list(JOINT_NAMES) + ['finger_width']
        joints.position = [float(v) for v in s.q] + [float(self._finger_width)]
        joints.velocity = [float(v) for v in s.qd] + [0.0]
        self._pub_joints.publish(joints)
        tcp = PoseStamped()
        tcp.header.stamp = stamp
        tcp.header.frame_id = 'base_link'
        tcp.pose = pose_msg(s.tcp)
        self._pub_tcp.publish(tcp)
        wrench = WrenchStamped()
        wrench.header.stamp = stamp
        wrench.header.frame_id = 'base_link'
        wrench.wrench.force = Vector3(x=float(s.force[0]), y=float(s.force[1]),
                                      z=float(s.force[2]))
        wrench.wrench.torque = Vector3(x=float(s.torque[0]), y=float(s.torque[1]),
                                       z=float(s.torque[2]))
        self._pub_wrench.publish(wrench)

    def _check_tcp(self, s):
        fk = kinematics.forward(s.q, tool=self._tool)
        error = float(np.linalg.norm(fk[:3, 3] - s.tcp[:3, 3]))
        angle = rotation_angle_between(fk[:3, :3], s.tcp[:3, :3])
        tolerance = float(self.get_parameter('tcp_tolerance').value)
        if error > tolerance or angle > math.radians(1.0):
            if self._tcp_mismatch is None:    # logged once, not at every sample
                self.get_logger().error(
                    f'the controller\'s TCP is {1000 * error:.1f} mm / '
                    f'{math.degrees(angle):.1f} deg from FK(q, tcp_offset): moves are refused')
            self._tcp_mismatch = (
                f'the controller\'s TCP is {1000 * error:.1f} mm / {math.degrees(angle):.1f} '
                'deg from FK(q, tcp_offset): set the same TCP on the pendant and in '
                'tcp_offset')
        elif self._tcp_mismatch is not None:
            self._tcp_mismatch = None
            self.get_logger().info('the controller\'s TCP agrees with tcp_offset again')

    def _supervise(self, s, now):
        move = self._move
        if move is None or move.end is not None:
            return
        if s.safety_mode not in SAFETY_OK or s.robot_mode != ROBOT_MODE_RUNNING:
            self._end(move, ur_safety.ERROR_SAFETY, f'move aborted: {self._mode_reason(s)}')
            return
        if s.runtime_state != RUNTIME_PLAYING:
            self._end(move, ur_safety.ERROR_SAFETY, 'move aborted: the control program '
                      'stopped on the controller (its watchdog, or the pendant)')
            return
        violation = ur_safety.state_violation(s.tcp[:3, 3], s.force, self._limits)
        if violation is not None and not move.stopping:
            self._halt(move, ur_safety.ERROR_SAFETY, f'stopped by the bridge: {violation}',
                       deceleration=10.0)
            return
        if move.stopping:
            if s.speed < AT_REST_SPEED and move.stop_code is not None \
                    and not self._command_lock.locked():
                self._end(move, *move.stop_code)
            return
        if move.force is not None:
            ended = move.force.update(s.tcp, s.force - move.residual, now)
            w = move.force
            if ended == 'reached':
                self._halt(move, ur_safety.ERROR_NONE, 'goal height reached in force mode '
                           f'({1000 * w.lateral:.2f} mm of sideways give)')
            elif ended == 'at_rest':
                self._halt(move, ur_safety.ERROR_STOPPED, f'force mode: at rest against '
                           f'{w.last_force:.1f} N (set {w.force:g} N) '
                           f'{1000 * (s.tcp[2, 3] - w.goal_z):.2f} mm above the goal, '
                           f'{1000 * w.lateral:.2f} mm of sideways give')
            elif ended == 'drifted':
                self._halt(move, ur_safety.ERROR_TRACKING, f'force mode: pushed '
                           f'{1000 * w.lateral:.2f} mm sideways, beyond '
                           f'{1000 * w.settings.lateral_limit:g} mm')
            elif ended == 'timeout':
                self._halt(move, ur_safety.ERROR_TRACKING, 'force mode: neither at the goal '
                           f'nor at rest after {w.budget:.1f} s')
            elif self._command_lock.acquire(blocking=False):
                # Re-sent every RTDE cycle, as ur-rtde's own force-mode loop does: a realtime
                # command is read by the script's loop from a register any later command
                # overwrites.
                try:
                    if not move.stopping:
                        self._control.forceMode(*move.force_args)
                except RuntimeError as e:
                    self._end(move, ur_safety.ERROR_SAFETY, f'forceMode failed: {e}')
                finally:
                    self._command_lock.release()
            return
        if move.guarded:
            silent = self._watchdog.silent(now, self.get_parameter('heartbeat_timeout').value)
            if silent or not self._watchdog.armed:
                who = (', '.join(f"'{m}' on {t} for {age:.3f} s" for m, t, age in silent)
                       or 'every monitor disarmed')
                self._halt(move, ur_safety.ERROR_NO_MONITOR,
                           f'stopped by the bridge: armed monitor silent ({who})')
                return
            t = now - move.started
            if move.tracker.arrived(t, s.tcp):
                self._halt(move, ur_safety.ERROR_NONE, 'goal reached')
                return
            twist = move.tracker.twist(t, s.tcp)
            if self._command_lock.acquire(blocking=False):
                try:
                    if not move.stopping:
                        self._control.speedL(list(twist), self._limits.max_tool_acceleration,
                                             0.0)
                except RuntimeError as e:
                    self._end(move, ur_safety.ERROR_SAFETY, f'speedL failed: {e}')
                finally:
                    self._command_lock.release()
        else:
            progress = self._control.getAsyncOperationProgress()
            error = float(np.linalg.norm(s.tcp[:3, 3] - move.target[:3, 3]))
            if progress < 0 and s.speed < AT_REST_SPEED:
                if error < GOAL_TOLERANCE:
                    self._end(move, ur_safety.ERROR_NONE, 'goal reached')
                elif now - move.started > 0.5:
                    self._end(move, ur_safety.ERROR_TRACKING,
                              f'moveL ended {1000 * error:.1f} mm from its goal')

    def _check_silence(self, now):
        move = self._move
        state = self._state
        if move is None or move.end is not None or state is None:
            return
        timeout = float(self.get_parameter('rtde_timeout').value)
        if now - state.received > timeout:
            with self._lock:
                self._connected = False
            message = (f'move aborted: no RTDE data from the controller for '
                       f'{now - state.received:.3f} s (connection lost or lagging); the '
                       'controller\'s watchdog stops the program if the bridge cannot')
            self._end(move, ur_safety.ERROR_SAFETY, message)
            # A stop may still reach a lagging controller; on a dead link it would block until
            # ur-rtde gives up, so it is tried beside the loop, never in it.
            threading.Thread(target=self._try_stop, args=(move,), daemon=True).start()

    # Stopping --------------------------------------------------------------------------

    def _send_stop(self, move, deceleration):
        with self._command_lock:
            move.stopping = True
            if move.force is not None:
                self._control.forceModeStop()       # end_force_mode() and stopl(10)
            elif move.guarded:
                self._control.speedStop(deceleration)
            else:
                self._control.stopL(deceleration, True)

    def _try_stop(self, move):
        """A stop for a controller that may not answer: only over a link ur-rtde still holds.

        On a dead link a stop command waits inside ur-rtde, holding the command lock, and the
        reconnection behind it would wait too (seen against the stand-in); the controller's
        own RTDE watchdog stops the program there instead.
        """
        if self._control is None or not self._control.isConnected():
            return
        try:
            self._send_stop(move, 10.0)
        except RuntimeError:
            pass

    def _halt(self, move, code, message, deceleration=None):
        """Stop the arm; the move ends with ``code`` once it is at rest."""
        if move.stopping:
            return False
        move.stop_code = (code, message)
        if code not in (ur_safety.ERROR_NONE, ur_safety.ERROR_STOPPED):
            self.get_logger().warning(message)
        try:
            self._send_stop(move, deceleration or self.get_parameter('stop_deceleration').value)
        except RuntimeError as e:
            self._end(move, ur_safety.ERROR_SAFETY, f'{message}; the stop command failed: {e}')
        return True

    def _end(self, move, code, message):
        if move.end is None:
            move.end = (code, message)

    # Interfaces ------------------------------------------------------------------------

    def _on_heartbeat(self, msg):
        self._watchdog.heartbeat(msg.monitor, msg.topic, msg.armed, time.monotonic())

    def _on_move_goal(self, goal):
        return accept_one_move(self._move_slot, self.get_logger())

    def _execute_move(self, handle):
        goal = handle.request
        result = MoveLinear.Result()
        try:
            move = None
            try:
                reason = self._not_ready()
                if reason is not None:
                    raise ur_safety.MoveRefused(ur_safety.ERROR_SAFETY, reason)
                target = matrix_of(goal.target)
                with self._lock:
                    start = self._state.tcp
                ur_safety.check_move(start, target, goal.speed, goal.acceleration,
                                     self._limits)
                if goal.force_mode_force != 0.0:
                    if goal.guarded:
                        raise ur_safety.MoveRefused(
                            ur_safety.ERROR_UNREACHABLE, 'a force-mode move is not guarded '
                            'here: the controller ends it, no monitor')
                    move = self._start_force_mode(start, target, goal)
                elif goal.guarded:
                    deadline = time.monotonic() + self.get_parameter('guard_wait').value
                    while not self._watchdog.armed and time.monotonic() < deadline:
                        time.sleep(0.005)
                    if not self._watchdog.armed:
                        raise ur_safety.MoveRefused(ur_safety.ERROR_NO_MONITOR,
                                                    'guarded move refused: no monitor is armed')
                    tracker = ur_safety.GuardedTracker(
                        start, target, goal.speed, goal.acceleration,
                        gain=self.get_parameter('guarded_gain').value)
                    move = ActiveMove(True, target, tracker)
                    self._move = move
                else:
                    move = ActiveMove(False, target, start=start)
                    with self._command_lock:
                        self._move = move
                        if not self._control.moveL(list(ur_vector_from_pose(target)),
                                                   goal.speed, goal.acceleration, True):
                            raise ur_safety.MoveRefused(ur_safety.ERROR_SAFETY,
                                                        'the controller refused the moveL')
            except (ValueError, RuntimeError, ur_safety.MoveRefused) as e:
                if move is not None and self._move is move:
                    self._move = None
                result.error_code = getattr(e, 'code', ur_safety.ERROR_UNREACHABLE)
                result.message = f'move refused: {e}'
                if self._state is not None:
                    result.final_pose = pose_msg(self._state.tcp)
                self.get_logger().warn(result.message)
                handle.abort()
                return result
            feedback = MoveLinear.Feedback()
            while move.end is None:
                if handle.is_cancel_requested and not move.stopping:
                    self._halt(move, ur_safety.ERROR_CANCELED, 'move canceled')
                state = self._state
                feedback.current_pose = pose_msg(state.tcp)
                feedback.speed = state.speed
                feedback.progress = (move.tracker.move.progress(time.monotonic() - move.started)
                                     if move.guarded else ur_safety.path_fraction(
                                         move.start, move.target, state.tcp))
                feedback.progress = min(1.0, max(0.0, feedback.progress))
                handle.publish_feedback(feedback)
                time.sleep(0.02)
            code, message = move.end
            self._move = None
            if move.force is not None and code == ur_safety.ERROR_NONE:
                self._kept_force_zero = (move.residual, time.monotonic())
            else:
                self._kept_force_zero = None
            result.error_code = code
            result.success = code == ur_safety.ERROR_NONE
            result.message = message
            result.final_pose = pose_msg(self._state.tcp)
            if code == ur_safety.ERROR_CANCELED:
                handle.canceled()
            elif code in (ur_safety.ERROR_NONE, ur_safety.ERROR_STOPPED):
                handle.succeed()
            else:
                self.get_logger().warn(f'move ended: {message}')
                handle.abort()
            return result
        finally:
            self._move_slot.release()

    def _start_force_mode(self, start, target, goal):
        """Zero (unless kept), then start the controller's force mode; return the move."""
        settings = ForceModeSettings()
        force = float(goal.force_mode_force)
        ur_safety.check_force_mode(start, target, force, settings)
        kept = self._kept_force_zero
        residual = None
        if kept is not None and time.monotonic() - kept[1] <= FORCE_ZERO_AGE:
            residual = kept[0]
        else:
            deadline = time.monotonic() + 2.0
            while self._state.speed >= AT_REST_SPEED:
                if time.monotonic() > deadline:
                    raise ur_safety.MoveRefused(ur_safety.ERROR_TRACKING, 'force mode: the '
                                                'arm did not come to rest to zero the sensor')
                time.sleep(0.008)
            samples, seen, end = [], None, time.monotonic() + settings.zero_time
            while time.monotonic() < end or len(samples) < 5:
                state = self._state
                if state is not seen:
                    seen = state
                    samples.append(state.force)
                time.sleep(0.002)
            residual = np.mean(samples, axis=0)
            self.get_logger().info(
                f'force mode: the force reading at rest ({residual[0]:+.2f}, '
                f'{residual[1]:+.2f}, {residual[2]:+.2f}) N over {len(samples)} samples')
        move = ActiveMove(False, target, start=start, force=ur_safety.ForceModeWatch(
            start, target[2, 3], force, goal.speed, time.monotonic(), settings))
        move.residual = np.asarray(residual, dtype=float)
        # The wrench the robot applies to its environment: down with the set force; the
        # residual is what the controller's reading says with nothing touching, so the
        # setpoint carries it for the true force to be the set one.
        wrench = [-move.residual[0], -move.residual[1], -(force + move.residual[2]),
                  0.0, 0.0, 0.0]
        limits = [goal.speed] * 3 + [FORCE_MODE_ROTATION_LIMIT] * 3
        move.force_args = ([0.0] * 6, [1, 1, 1, 0, 0, 0], wrench, FORCE_MODE_TYPE, limits)
        with self._command_lock:
            self._move = move
            if not self._control.forceMode(*move.force_args):
                self._move = None
                raise ur_safety.MoveRefused(ur_safety.ERROR_SAFETY,
                                            'the controller refused the forceMode')
        return move

    def _on_stop(self, request, response):
        move = self._move
        if move is None or move.end is not None:
            response.success = True
            response.message = 'arm already at rest'
            return response
        stopped = self._halt(move, ur_safety.ERROR_STOPPED, 'stopped by /ur5/stop')
        response.success = True
        response.message = ('decelerating to rest' if stopped else 'already stopping')
        return response

    def _on_gripper(self, request, response):
        g = self.get_parameter
        return serve_gripper(
            request, response, self._gripper_slot, self._move_fingers, self.get_logger(),
            (g('gripper.speed_default').value, g('gripper.force_default').value),
            not_ready=None if self._gripper_active else
            'the gripper is not active (see the log for why)',
            # Open and close go to the calibrated ends: a gripper whose fingers open 84 mm,
            # calibrated so, must still open.
            stroke=(self._calibration.width_closed, self._calibration.width_open))

    def _move_fingers(self, width, speed, force, response):
        try:
            done = self._gripper.move(width, speed, force)
        except (robotiq_urcap.GripperError, ValueError) as e:
            self._gripper_active = self._gripper.connected and self._gripper_active
            response.success = False
            response.message = f'gripper command failed: {e}'
            self.get_logger().error(response.message)
            return
        self._finger_width = done.width
        response.width = float(done.width)
        response.object_detected = bool(done.object_detected)
        response.success = True
        response.message = 'done'

    # Shutdown --------------------------------------------------------------------------

    def shutdown(self):
        """Stop the arm if it moves, end the threads, the control script and the links.

        Bounded: with the controller gone, ur-rtde's stopScript and disconnect wait for it
        (10 s, then the test harness's SIGKILL, was seen), so they run in a thread that the
        exit waits for at most CLOSE_WAIT; the controller's RTDE watchdog stops the program
        of a bridge that has left.
        """
        self._running = False
        self._wake_connection.set()
        move = self._move
        if move is not None and move.end is None:
            self._try_stop(move)
        for thread in (self._state_thread, self._connection_thread):
            thread.join(timeout=3.0)
        closer = threading.Thread(target=self._close_links, name='close', daemon=True)
        closer.start()
        closer.join(CLOSE_WAIT)
        if closer.is_alive():
            self.get_logger().warning(
                f'the controller did not answer the shutdown within {CLOSE_WAIT:g} s; its '
                'RTDE watchdog stops the program')

    def _close_links(self):
        if self._gripper is not None:
            self._gripper.close()
        try:
            if self._control is not None and self._control.isConnected() and \
                    self._command_lock.acquire(timeout=COMMAND_WAIT):
                try:
                    self._control.stopScript()
                    self._control.disconnect()
                finally:
                    self._command_lock.release()
            if self._receive is not None:
                self._receive.disconnect()
        except RuntimeError:
            pass
