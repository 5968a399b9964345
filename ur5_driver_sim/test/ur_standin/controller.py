"""A UR5 (CB3) controller stand-in: ``ur-rtde``'s control script executed on the MuJoCo cell.

What a real controller does with the program ``RTDEControlInterface`` uploads, this class does
tick by tick at 125 Hz: it reads the command id and arguments from the input registers,
executes the command on the simulated cell, and writes ready/done and results to the output
registers, exactly as the script's main loop does (``rtde_control`` of ``ur-rtde`` 1.6.5,
captured by ``test_ur_standin.py``: the ids, the register layout and which commands are
"realtime" below are that script's). Commands executed (every other id is recorded in
``unsupported`` and answered done without effect, so a test can fail on it):

========  ===================  ==========================================================
id        command              on the cell
========  ===================  ==========================================================
3         moveL                linear move (sync or async), the sim's trapezoidal planner
6         forceMode (realtime) force_mode in the base frame, x, y, z compliant: the mujoco
                               backend's law (``force_mode.ForceModeDescent``, not ending by
                               itself) balancing this controller's reading against the wrench
                               (its gain as for an 8 N set force), until forceModeStop
7         forceModeStop        end_force_mode() and stopl(10): the arm holds where it is
10        speedL (realtime)    tool twist in base, reached with the given acceleration
15        speedStop            the speed thread ends; decelerate at the given rate
33        stopL                kills an async move (not a speed move: the script doesn't)
34        stopJ                as stopL
8         zeroFtSensor         the wrench offset is taken away from the reading
17        setPayload           recorded (the cell's payload is its model's)
35        setWatchdog          the program stops when input_int_register_0 is not
                               refreshed at the given minimum frequency (rtde_set_watchdog)
47        isSteady             output_int_register_1 = 1 when the arm is at rest
255       stopScript           the program ends
========  ===================  ==========================================================

The safety system, as a CB3's: a protective stop when the true contact force exceeds
``protective_force`` (the arm halts, the program pauses, RTDE reports safety mode 3 and the
protective-stop bit until ``unlock protective stop`` on the dashboard, at least 5 s later;
the program must then be started again); emergency stop on request (safety mode 7, robot
power off until released). A test harness can also drop every connection, take the
controller off the network for a while, or lag the RTDE stream (:meth:`offline`,
:meth:`set_lag`), and reads what it commanded (:attr:`commands`) to check every move stayed
inside the client's limits.

Time: the controller's clock is the cell's simulated time, stepped at 125 Hz of wall time
(real time, as a real controller; slower when the host cannot keep up). Camera frames (the
wrist RealSense's stand-in) are rendered in a thread of their own, from a copy of the cell's
state taken at the frame's tick, with a renderer of that thread (about 65 ms a frame here:
inline, it would stall the 125 Hz loop, and RTDE with it). ``on_camera(rgb, intrinsics,
wall_time)`` gets the wall time of that tick, the frame's exposure.
"""

import collections
import math
import os
import threading
import time

import mujoco
import numpy as np

from ur5_driver_sim import arm_controller, kinematics
from ur5_driver_sim.contact_log import GuardedContactLog
from ur5_driver_sim.force_mode import ForceModeDescent, ForceModeSettings
from ur5_driver_sim.cell import Cell
from ur5_driver_sim.scenario import load_scenario
from ur5_driver_sim.wrench_model import WrenchEstimate
from vial_common.transforms import matrix_from_rotation_vector, pose_from_ur_vector
from vial_common.transforms import ur_vector_from_pose

from ur_standin.ports import DashboardServer, ScriptServer
from ur_standin.rtde import RtdeServer

# Command ids of the uploaded script (see the module docstring).
CMD_MOVEL = 3
CMD_FORCE_MODE = 6
CMD_FORCE_MODE_STOP = 7
CMD_ZERO_FT = 8
CMD_SPEEDL = 10
CMD_SPEED_STOP = 15
CMD_SET_PAYLOAD = 17
CMD_STOPL = 33
CMD_STOPJ = 34
CMD_SET_WATCHDOG = 35
CMD_IS_STEADY = 47
CMD_STOP_SCRIPT = 255
IMPLEMENTED = {CMD_MOVEL: 'moveL', CMD_FORCE_MODE: 'forceMode',
               CMD_FORCE_MODE_STOP: 'forceModeStop', CMD_ZERO_FT: 'zeroFtSensor',
               CMD_SPEEDL: 'speedL',
               CMD_SPEED_STOP: 'speedStop', CMD_SET_PAYLOAD: 'setPayload', CMD_STOPL: 'stopL',
               CMD_STOPJ: 'stopJ', CMD_SET_WATCHDOG: 'setWatchdog', CMD_IS_STEADY: 'isSteady',
               CMD_STOP_SCRIPT: 'stopScript'}
# The script's main loop processes these at once and signals ready, without a done/clear.
REALTIME_COMMANDS = frozenset({24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})

# RTDE enumerations (UR's RTDE guide).
ROBOT_MODE_POWER_OFF = 3
ROBOT_MODE_RUNNING = 7
SAFETY_MODE_NORMAL = 1
SAFETY_MODE_PROTECTIVE_STOP = 3
SAFETY_MODE_ROBOT_EMERGENCY_STOP = 7
RUNTIME_STOPPED = 1
RUNTIME_PLAYING = 2
RUNTIME_PAUSED = 4
ROBOT_MODE_NAMES = {3: 'POWER_OFF', 5: 'IDLE', 7: 'RUNNING'}
SAFETY_MODE_NAMES = {1: 'NORMAL', 3: 'PROTECTIVE_STOP', 7: 'ROBOT_EMERGENCY_STOP'}
# safety_status_bits: 0 normal, 2 protective stopped, 6 robot emergency stopped, 7 emergency
# stopped; robot_status_bits: 0 power on, 1 program running.
SAFETY_BIT_NORMAL = 1 << 0
SAFETY_BIT_PROTECTIVE = 1 << 2
SAFETY_BIT_ROBOT_ESTOP = 1 << 6
SAFETY_BIT_ESTOP = 1 << 7
ROBOT_BIT_POWER_ON = 1 << 0
ROBOT_BIT_PROGRAM_RUNNING = 1 << 1

PROTECTIVE_UNLOCK_DELAY = 5.0   # [s] a CB3 refuses to unlock sooner ("5s after occurrence")
CONTROL_PERIOD = 0.008          # [s] CB3: 125 Hz
STEADY_SPEED = 1e-3             # [m/s] and [rad/s]: isSteady's threshold here
CONTACT_FORCE = 1.0             # [N] true external force that counts as a contact begun
LAW_FORCE = 8.0                 # [N] force mode's reference force: its gain is limit / 8 N


class SpeedMotion:
    """speedl(xd, a): the TCP twist ramps toward ``xd`` at ``a``; the pose integrates it."""

    def __init__(self, pose, q):
        self.pose = np.array(pose, dtype=float)
        self.q = np.array(q, dtype=float)
        self.twist = np.zeros(6)
        self.target = np.zeros(6)
        self.acceleration = 0.5
        self.stopping = False

    def command(self, xd, acceleration):
        self.target = np.asarray(xd, dtype=float)
        self.acceleration = float(acceleration)

    def stop(self, deceleration):
        self.target = np.zeros(6)
        self.acceleration = float(deceleration)
        self.stopping = True

    def step(self, dt, tool):
        """Advance one tick; return the joint targets, or None when IK fails."""
        delta = self.target - self.twist
        lin = float(np.linalg.norm(delta[:3]))
        limit = self.acceleration * dt
        if lin > limit:
            delta[:3] *= limit / lin
        rot = float(np.linalg.norm(delta[3:]))
        if rot > 4.0 * limit:        # URScript's default aRot is 4x the linear value here
            delta[3:] *= 4.0 * limit / rot
        self.twist = self.twist + delta
        self.pose[:3, 3] += self.twist[:3] * dt
        self.pose[:3, :3] = matrix_from_rotation_vector(self.twist[3:] * dt) @ self.pose[:3, :3]
        q = kinematics.inverse_nearest(self.pose, self.q, tool=tool)
        if q is not None:
            self.q = q
        return q

    @property
    def at_rest(self):
        return self.stopping and not np.any(self.twist)


class ControllerStandin:
    """The controller: RTDE, dashboard and script ports on ``host``, the cell behind them."""

    def __init__(self, host, scenario='reference', seed=0, overrides=None,
                 version=(3, 15, 8, 106339), protective_force=150.0, render_camera=False,
                 camera_rate=5.0, on_camera=None, log=None):
        self.host = host
        self.scenario = load_scenario(scenario, overrides or {})
        self.seed = int(seed)
        self.version = tuple(version)
        self.protective_force = float(protective_force)
        self._render_camera = bool(render_camera)
        self._camera_rate = float(camera_rate)
        self._on_camera = on_camera
        self._log = log or (lambda message: None)
        self._lock = threading.RLock()
        self._registers = {}                 # the newest value of every input register
        self._register_stamp = {}            # wall time each input register was last written
        self._out_int = [0, 0, 0]
        self._out_double = [0.0] * 6
        self.commands = []                   # (controller time, name, arguments dict)
        self.unsupported = []
        self.programs = []                   # every URScript program received
        self.runtime_state = RUNTIME_STOPPED
        self.robot_mode = ROBOT_MODE_RUNNING
        self.safety_mode = SAFETY_MODE_NORMAL
        self._protective_since = None
        self._estop = False
        self._executing = False
        self._pending_done = None            # a blocking command's completion test
        self._watchdog_period = None
        self._speed = None
        self._force = None          # a running force mode: (ForceModeDescent, its arguments,
        # what is added to the reading for the law: see _force_mode_command)
        self._async_move = False
        self._async_writes = 0
        self._async_op = 0
        self._ft_zero = np.zeros(6)
        self._payload = None
        self._lag = 0.0
        self._lagged = collections.deque()
        self._offline_until = 0.0
        self._running = False
        self._ready = threading.Event()
        self._start_error = None
        self._next_camera = 0.0
        self.rtde = RtdeServer(host, self._rtde_state, self._on_inputs, version=self.version,
                               log=self._log)
        self.dashboard = DashboardServer(host, self)
        self.script = ScriptServer(host, self._on_program)
        self._thread = None
        self._render_thread = None
        self._state = None
        self.peak_force = 0.0
        self.first_contact = None     # reset by the harness's "contact" request
        # Each guarded (speedL) move's contact onset, stop and rest, read by "contacts".
        self.contact_log = GuardedContactLog()

    # Life ------------------------------------------------------------------------------

    def start(self, timeout=60.0):
        """Build the cell in the control thread, then open the ports."""
        self._running = True
        self._thread = threading.Thread(target=self._run, name='controller', daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError('controller stand-in did not start in time')
        if self._start_error is not None:
            raise RuntimeError(f'controller stand-in cannot build the cell: '
                               f'{self._start_error}')
        for server in (self.rtde, self.dashboard, self.script):
            server.start()
        return self

    def stop(self):
        self._running = False
        for server in (self.rtde, self.dashboard, self.script):
            server.stop()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._render_thread is not None:
            # Before the caller destroys what on_camera publishes with (a publish on a
            # destroyed node raised InvalidHandle at shutdown).
            self._render_thread.join(timeout=5.0)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def contact_records(self):
        """Each guarded move's contact onset, stop and rest since the last call (and forget)."""
        with self._lock:
            return self.contact_log.take()

    # Faults a test injects -------------------------------------------------------------

    def protective_stop(self, reason='requested'):
        with self._lock:
            if self.safety_mode != SAFETY_MODE_PROTECTIVE_STOP:
                self._log(f'protective stop: {reason}')
                self.contact_log.stop(self.cell.time, time.time(), f'protective stop: {reason}')
                self.safety_mode = SAFETY_MODE_PROTECTIVE_STOP
                self._protective_since = time.monotonic()
                self._halt_motion()
                if self.runtime_state == RUNTIME_PLAYING:
                    self.runtime_state = RUNTIME_PAUSED
                self.rtde.send_message(f'Protective stop: {reason}')

    def emergency_stop(self):
        with self._lock:
            self._estop = True
            self.safety_mode = SAFETY_MODE_ROBOT_EMERGENCY_STOP
            self.robot_mode = ROBOT_MODE_POWER_OFF
            self._halt_motion()
            self.runtime_state = RUNTIME_STOPPED

    def release_emergency_stop(self):
        """The e-stop button pulled out and the arm powered on again (no program running)."""
        with self._lock:
            self._estop = False
            self.safety_mode = SAFETY_MODE_NORMAL
            self.robot_mode = ROBOT_MODE_RUNNING

    def unlock_protective_stop(self):
        with self._lock:
            if self.safety_mode != SAFETY_MODE_PROTECTIVE_STOP:
                return True
            if time.monotonic() - self._protective_since < PROTECTIVE_UNLOCK_DELAY:
                return False
            self.safety_mode = SAFETY_MODE_NORMAL
            # A paused program stays paused on a CB3; here it is stopped, so that the client
            # uploads its script again (it never resumes by itself).
            self.runtime_state = RUNTIME_STOPPED
            return True

    def stop_program(self):
        with self._lock:
            self._halt_motion()
            self.runtime_state = RUNTIME_STOPPED

    def offline(self, seconds):
        """Drop every connection and refuse new ones for ``seconds`` (a pulled cable)."""
        with self._lock:
            self._offline_until = time.monotonic() + float(seconds)
        for server in (self.rtde, self.dashboard, self.script):
            server.stop()

        def back():
            time.sleep(float(seconds))
            if self._running:
                for server in (self.rtde, self.dashboard, self.script):
                    server.start()
        threading.Thread(target=back, daemon=True).start()

    def set_lag(self, seconds):
        """Delay every RTDE data package by ``seconds``."""
        self._lag = max(0.0, float(seconds))

    # The dashboard's view --------------------------------------------------------------

    def robot_mode_name(self):
        return ROBOT_MODE_NAMES.get(self.robot_mode, str(self.robot_mode))

    def safety_mode_name(self):
        return SAFETY_MODE_NAMES.get(self.safety_mode, str(self.safety_mode))

    def program_running(self):
        return self.runtime_state == RUNTIME_PLAYING

    # Queries for a test ----------------------------------------------------------------

    def truth(self):
        """The cell's truth now (see ``Cell.truth``), with the controller's time."""
        with self._lock:
            truth = dict(self.cell.truth())
            truth['peak_contact_force_since_start'] = self.peak_force
            return truth

    def motion_active(self):
        with self._lock:
            return self._speed is not None or self._force is not None or self._arm.busy

    # Inputs ----------------------------------------------------------------------------

    def _on_program(self, text):
        with self._lock:
            self.programs.append(text)
            if not text.startswith('def rtde_control'):
                self._log('script port: a program that is not rtde_control, ignored')
                return
            if self._estop or self.safety_mode != SAFETY_MODE_NORMAL:
                self._log('script port: program refused, the robot is not in normal mode')
                return
            self.runtime_state = RUNTIME_PLAYING
            self._executing = False
            self._pending_done = None
            self._watchdog_period = None
            self._out_int = [1, 0, 0]
            self._async_progress(-1)

    def _on_inputs(self, values):
        now = time.monotonic()
        with self._lock:
            self._registers.update(values)
            for name in values:
                self._register_stamp[name] = now

    def _int(self, k):
        return int(self._registers.get(f'input_int_register_{k}', 0))

    def _double(self, k):
        return float(self._registers.get(f'input_double_register_{k}', 0.0))

    def _vector(self, first):
        return np.array([self._double(first + i) for i in range(6)])

    # The control loop ------------------------------------------------------------------

    def _run(self):
        try:
            self.cell = Cell(self.scenario, render=False)
            self.cell.reset(self.seed)
            self._tool = arm_controller.tool_transform(self.cell)
            self._wrench = WrenchEstimate(self.scenario['wrench'],
                                          np.random.default_rng(self.seed + 7919))
            self._arm = arm_controller.ArmController(
                self.cell, self._tool,
                limits=arm_controller.Limits(protective_force=math.inf),
                rng=np.random.default_rng(self.seed + 104729),
                repeatability=self.scenario['errors']['repeatability'])
            self._snapshot()
        except Exception as e:  # noqa: B902 - reported to start()
            self._start_error = e
            self._ready.set()
            return
        self._ready.set()
        if self._render_camera:
            self._frame_data = mujoco.MjData(self.cell.model)
            self._frame_due = threading.Event()
            self._render_thread = threading.Thread(target=self._render_loop, name='camera',
                                                   daemon=True)
            self._render_thread.start()
        next_tick = time.monotonic()
        while self._running:
            with self._lock:
                self._script_tick()
                self._motion_before_step()
                self.cell.control_step()
                self._motion_after_step()
                self._safety_tick()
                self._snapshot()
            self._publish()
            if self._render_camera and time.monotonic() >= self._next_camera \
                    and not self._frame_due.is_set():
                self._next_camera = time.monotonic() + 1.0 / self._camera_rate
                with self._lock:
                    mujoco.mj_copyData(self._frame_data, self.cell.model, self.cell.data)
                self._frame_time = time.time()     # the frame shows the cell at this instant
                self._frame_due.set()
            next_tick += CONTROL_PERIOD
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_tick = time.monotonic()   # behind: no burst of catch-up ticks

    def _render_loop(self):
        """Render each frame copied by the control loop and hand it to ``on_camera``."""
        from ur5_driver_sim import cell_model
        # The camera is worth less than the 125 Hz loop: this thread, and the renderer's
        # worker threads it starts (Mesa's llvmpipe inherits the nice value), yield to it.
        # Seen on the loaded 2-core host: RTDE silent for 0.7 s while a frame rendered.
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
        k = self.cell.camera_intrinsics()
        renderer = mujoco.Renderer(self.cell.model, k['height'], k['width'])
        option = mujoco.MjvOption()
        option.geomgroup[:] = (1, 1, 1, 1, 0, 0)     # as Cell.render_camera: groups 0-3
        option.sitegroup[:] = (0, 0, 0, 0, 0, 0)
        try:
            while self._running:
                if not self._frame_due.wait(0.2):
                    continue
                renderer.update_scene(self._frame_data, camera=cell_model.CAMERA,
                                      scene_option=option)
                rgb = renderer.render()
                self._frame_due.clear()
                if self._on_camera is not None:
                    self._on_camera(rgb, k, self._frame_time)
        finally:
            renderer.close()

    # The script's main loop, one sync() per tick.
    def _script_tick(self):
        if self.runtime_state != RUNTIME_PLAYING:
            return
        if self._watchdog_period is not None:
            stamp = self._register_stamp.get('input_int_register_0', 0.0)
            if time.monotonic() - stamp > self._watchdog_period:
                self._log('rtde watchdog: input_int_register_0 not refreshed in '
                          f'{self._watchdog_period:.3f} s: stopping the program')
                self.rtde.send_message('RTDE watchdog: program stopped')
                self.stop_program()
                return
        if self._pending_done is not None:
            if self._pending_done():
                self._pending_done = None
                self._out_int[0] = 2
            return
        cmd = self._int(0)
        if cmd in REALTIME_COMMANDS:
            self._process(cmd)
            self._out_int[0] = 1
        elif cmd == 0:
            self._executing = False
            self._out_int[0] = 1
        elif not self._executing:
            self._executing = True
            self._process(cmd)

    def _process(self, cmd):
        name = IMPLEMENTED.get(cmd)
        t = self.cell.time
        if name is None:
            self.unsupported.append(cmd)
            self._log(f'control script command {cmd} is not implemented by the stand-in')
            self._done()
            return
        if cmd == CMD_MOVEL:
            pose = self._vector(0)
            speed, acceleration, asynchronous = self._double(6), self._double(7), self._int(1)
            self.commands.append((t, name, dict(pose=pose.tolist(), speed=speed,
                                                acceleration=acceleration,
                                                asynchronous=asynchronous == 1)))
            self._stop_async_move()
            try:
                self._arm.start(pose_from_ur_vector(pose), speed, acceleration)
            except (ValueError, arm_controller.MoveRejected) as e:
                # A real controller faults the program on an unreachable movel target.
                self._log(f'movel refused: {e}')
                self.rtde.send_message(f'movel: {e}')
                self.stop_program()
                return
            if asynchronous == 1:
                self._async_move = True
                self._async_progress(0)
                self._done()
            else:
                self._pending_done = lambda: not self._arm.busy
        elif cmd == CMD_SPEEDL:
            xd, acceleration = self._vector(0), self._double(6)
            # The script re-reads a realtime command every cycle until the next one comes:
            # a speedL is recorded when its arguments change.
            args = dict(xd=xd.tolist(), acceleration=acceleration, time=self._double(7))
            if not self.commands or self.commands[-1][1:] != (name, args):
                self.commands.append((t, name, args))
            if self._speed is None or self._speed.stopping:
                self.contact_log.begin(self.cell.time, time.time())
                self._speed = SpeedMotion(self.cell.tcp_pose(), self.cell.joint_targets())
            self._speed.command(xd, acceleration)
        elif cmd == CMD_FORCE_MODE:
            self._force_mode_command(t, name)
        elif cmd == CMD_FORCE_MODE_STOP:
            self.commands.append((t, name, {}))
            self._force = None          # end_force_mode(); the stopl(10) holds the arm here
            self._done()
        elif cmd == CMD_SPEED_STOP:
            self.commands.append((t, name, dict(deceleration=self._double(0))))
            self.contact_log.stop(self.cell.time, time.time(), 'speedStop')
            if self._speed is not None:
                self._speed.stop(self._double(0))
                self._pending_done = lambda: self._speed is None
            else:
                self._done()
        elif cmd in (CMD_STOPL, CMD_STOPJ):
            self.commands.append((t, name, dict(deceleration=self._double(0),
                                                asynchronous=self._int(1) == 1)))
            self._stop_async_move(self._double(0))
            self._pending_done = lambda: not self._arm.busy
        elif cmd == CMD_ZERO_FT:
            self.commands.append((t, name, {}))
            self._ft_zero = np.array(self._state['actual_TCP_force']) + self._ft_zero
            self._done()
        elif cmd == CMD_SET_PAYLOAD:
            self._payload = (self._double(0), [self._double(k) for k in (1, 2, 3)])
            self.commands.append((t, name, dict(mass=self._payload[0], cog=self._payload[1])))
            self._done()
        elif cmd == CMD_SET_WATCHDOG:
            frequency = self._double(0)
            self.commands.append((t, name, dict(min_frequency=frequency)))
            self._watchdog_period = 1.0 / frequency if frequency > 0 else None
            self._done()
        elif cmd == CMD_IS_STEADY:
            self._out_int[1] = 0 if self.motion_active() else 1
            self._done()
        elif cmd == CMD_STOP_SCRIPT:
            self.commands.append((t, name, {}))
            self._halt_motion()
            self.runtime_state = RUNTIME_STOPPED

    def _force_mode_command(self, t, name):
        """forceMode: re-read every cycle (realtime); the mode starts at the first."""
        args = dict(task_frame=self._vector(0).tolist(), wrench=self._vector(6).tolist(),
                    limits=self._vector(12).tolist(), type=self._int(1),
                    selection=[self._int(k) for k in range(2, 8)])
        if self._force is not None and self._force[1] == args:
            return
        self.commands.append((t, name, args))
        wrench, selection = np.array(args['wrench']), args['selection']
        # The one use this stand-in models: base frame, pushing down, x and y free or held.
        if any(args['task_frame']) or selection[2:] != [1, 0, 0, 0] or \
                selection[0] != selection[1] or any(wrench[3:]):
            self.unsupported.append(CMD_FORCE_MODE)
            self._log(f'forceMode {args} is not a case the stand-in models: ignored')
            return
        settings = ForceModeSettings()
        if not selection[0]:
            settings.lateral_gain = 0.0
        start = kinematics.forward(self.cell.joint_targets(), tool=self._tool)
        # A controller balances its reading against the wrench (the robot's force on its
        # environment): reading = -wrench. The law balances its input against its set force
        # (LAW_FORCE, which with the speed limit sets its gain), so it is given
        # reading + wrench + LAW_FORCE on z and reading + wrench sideways.
        descent = ForceModeDescent(start, start[2, 3] - 1.0, LAW_FORCE,
                                   float(args['limits'][2]), 0.5, settings,
                                   zero=np.zeros(3), ends=False)
        self._stop_async_move()
        self._speed = None
        self._force = (descent, args, wrench[:3] + (0.0, 0.0, LAW_FORCE))

    def _async_progress(self, value):
        """output_int_register_2 as the script's write_async_progress_register writes it."""
        self._async_writes = (self._async_writes + 1) % 128
        if value == 0:
            self._async_op = (self._async_op + 1) % 128
        register = self._async_writes * 65536 + self._async_op * 16777216
        if value >= 0:
            register += min(value, 32767) + 32768
        self._out_int[2] = register

    def _done(self):
        if self._int(0) not in REALTIME_COMMANDS:
            self._out_int[0] = 2

    def _stop_async_move(self, deceleration=None):
        if self._arm.busy:
            self._arm.stop(arm_controller.ERROR_STOPPED, 'stopl',
                           deceleration=deceleration or 10.0)
        if self._async_move:
            self._async_move = False
            self._async_progress(-1)

    def _halt_motion(self):
        """What a stop category 1/2 does: hold the arm where it is, now."""
        self.contact_log.stop(self.cell.time, time.time(), 'motion halted')
        self._pending_done = None
        self._speed = None
        self._force = None
        self._async_move = False
        if self._arm.busy:
            self._arm.stop(arm_controller.ERROR_STOPPED, 'halted', deceleration=20.0)

    # Motion ----------------------------------------------------------------------------

    def _motion_before_step(self):
        if self._force is not None:
            q = kinematics.inverse_nearest(self._force[0].target(self.cell.control_dt),
                                           self.cell.joint_targets(), tool=self._tool)
            if q is None:
                self._log('force mode: inverse kinematics failed: protective stop')
                self.protective_stop('force mode left the reachable workspace')
                return
            self.cell.set_joint_targets(q)
        elif self._speed is not None:
            q = self._speed.step(self.cell.control_dt, self._tool)
            if q is None:
                self._log('speedl: inverse kinematics failed: protective stop')
                self.protective_stop('speedl left the reachable workspace')
                return
            self.cell.set_joint_targets(q)
            if self._speed.at_rest:
                self._speed = None
        else:
            self._arm.before_step()

    def _motion_after_step(self):
        if self._force is not None:
            descent, _, offset = self._force
            reading = np.array(self._state['actual_TCP_force'][:3])
            descent.update(reading + offset, self.cell.control_dt)
            return
        if self._speed is None:
            finished = self._arm.after_step(np.zeros(3))
            if finished is not None and self._async_move:
                self._async_move = False
                self._async_progress(-1)
            elif self._async_move:
                self._async_progress(int(1000 * self._arm.progress()))

    def _safety_tick(self):
        force, _ = self.cell.external_wrench()
        magnitude = float(np.linalg.norm(force))
        self.peak_force = max(self.peak_force, magnitude)
        if magnitude > CONTACT_FORCE and self.first_contact is None:
            # For a latency bench: the wall time a contact began, seen by the true force.
            self.first_contact = dict(wall=time.time(), time=float(self.cell.time),
                                      force=magnitude)
        if magnitude > self.protective_force and \
                self.safety_mode == SAFETY_MODE_NORMAL:
            self.protective_stop(f'TCP force {magnitude:.0f} N over {self.protective_force:g} N')
        self.contact_log.tick(self.cell.time, time.time(), magnitude,
                              self.cell.tcp_pose()[:3, 3], moving=self._speed is not None)

    # Outputs ---------------------------------------------------------------------------

    def _snapshot(self):
        q = self.cell.joint_positions()
        qd = self.cell.joint_velocities()
        force, torque = self.cell.external_wrench()
        f, tq = self._wrench.estimate(force, torque, q)
        tcp = self.cell.tcp_pose()
        jac = kinematics.jacobian(q, tool=self._tool)
        twist = jac @ np.asarray(qd, dtype=float)
        safety_bits = {SAFETY_MODE_NORMAL: SAFETY_BIT_NORMAL,
                       SAFETY_MODE_PROTECTIVE_STOP: SAFETY_BIT_PROTECTIVE,
                       SAFETY_MODE_ROBOT_EMERGENCY_STOP: SAFETY_BIT_ROBOT_ESTOP | SAFETY_BIT_ESTOP,
                       }[self.safety_mode]
        robot_bits = (ROBOT_BIT_POWER_ON if self.robot_mode != ROBOT_MODE_POWER_OFF else 0) | (
            ROBOT_BIT_PROGRAM_RUNNING if self.runtime_state == RUNTIME_PLAYING else 0)
        state = {
            'timestamp': float(self.cell.time),
            'actual_q': [float(v) for v in q],
            'actual_qd': [float(v) for v in qd],
            'target_q': [float(v) for v in self.cell.joint_targets()],
            'actual_TCP_pose': [float(v) for v in ur_vector_from_pose(tcp)],
            'target_TCP_pose': [float(v) for v in ur_vector_from_pose(tcp)],
            'actual_TCP_speed': [float(v) for v in twist],
            'actual_TCP_force': [float(v) for v in np.concatenate([f, tq]) - self._ft_zero],
            'robot_mode': int(self.robot_mode),
            'safety_mode': int(self.safety_mode),
            'safety_status': int(self.safety_mode),
            'runtime_state': int(self.runtime_state),
            'robot_status_bits': int(robot_bits),
            'safety_status_bits': int(safety_bits),
            'speed_scaling': 1.0, 'target_speed_fraction': 1.0,
            'payload': float(self._payload[0]) if self._payload else 0.0,
            'payload_cog': list(self._payload[1]) if self._payload else [0.0, 0.0, 0.0],
            'payload_inertia': [0.0] * 6,
            'actual_digital_input_bits': 0, 'actual_digital_output_bits': 0,
        }
        for k in range(3):
            state[f'output_int_register_{k}'] = int(self._out_int[k])
        for k in range(6):
            state[f'output_double_register_{k}'] = float(self._out_double[k])
        self._state = state

    def _rtde_state(self):
        return self._outgoing

    def _publish(self):
        now = time.monotonic()
        if self._lag > 0.0:
            self._lagged.append((now + self._lag, self._state))
            while self._lagged and self._lagged[0][0] <= now:
                self._outgoing = self._lagged.popleft()[1]
                self.rtde.publish()
            return
        self._outgoing = self._state
        self.rtde.publish()
