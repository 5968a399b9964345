"""Cartesian linear moves of the simulated UR5, executed tick by tick (no rclpy).

The controller turns a ``movel``-like request into joint servo targets: every control tick it
samples the planned :class:`~ur5_driver_sim.trajectory.LinearMove` at the tick's time, solves
the inverse kinematics nearest to the previous target, and hands the joint angles to the cell.
It validates a request before accepting it (finite pose, limits, reachability along the whole
path, joint speeds), stops like ``stopl`` on request, and guards the arm: a protective stop on
excessive external force, and a tracking check that reports a blocked arm instead of
pretending the goal was reached.
"""

import dataclasses
import math

import numpy as np

from ur5_driver_sim import kinematics
from ur5_driver_sim.force_mode import ForceModeDescent, ForceModeSettings
from ur5_driver_sim.trajectory import LinearMove
from vial_common.transforms import invert_transform

# Result codes; the same values as vial_msgs/action/MoveLinear's ERROR_* constants.
ERROR_NONE = 0
ERROR_STOPPED = 1
ERROR_CANCELED = 2
ERROR_UNREACHABLE = 3
ERROR_TRACKING = 4
ERROR_NO_MONITOR = 5


@dataclasses.dataclass
class Limits:
    """What the bridge accepts and enforces, whatever a client asks for."""

    max_tool_speed: float = 1.0           # [m/s] UR5 CB3 spec: tool speed about 1 m/s
    max_tool_acceleration: float = 2.5    # [m/s^2] our cap for a lab cell
    max_joint_speed: float = math.pi      # [rad/s] UR5 CB3 spec: 180 deg/s on every joint
    angular_speed: float = 1.0            # [rad/s] tool rotation rate during linear moves
    angular_acceleration: float = 2.0     # [rad/s^2]
    stop_deceleration: float = 2.0        # [m/s^2] /ur5/stop and cancel deceleration
    protective_force: float = 150.0       # [N] UR5 CB3 default safety limit on TCP force
    goal_tolerance: float = 0.0002        # [m] a move succeeds within this of its goal
    settle_time: float = 0.5              # [s] time allowed after the path to reach the goal
    path_check_step: float = 0.005        # [m] reachability is checked at least this densely
    force_mode: ForceModeSettings = dataclasses.field(default_factory=ForceModeSettings)
    force_mode_straightness: float = 0.001  # [m] a force-mode goal's xy this near the start
    force_mode_zero_age: float = 5.0      # [s] a force-mode move this soon after another keeps
    # its zero (the next leg of one descent), unless a position move came between


class MoveRejected(Exception):
    """A move request that cannot be executed; ``code`` is one of the ERROR_* values."""

    def __init__(self, code, message):
        super().__init__(message)
        self.code = code
        self.message = message


@dataclasses.dataclass
class MoveOutcome:
    """How a move ended."""

    code: int
    message: str
    final_pose: np.ndarray

    @property
    def success(self):
        return self.code == ERROR_NONE


class ArmController:
    """Executes one linear move at a time on a :class:`~ur5_driver_sim.cell.Cell`."""

    def __init__(self, cell, tool, limits=None, rng=None, repeatability=0.0):
        """Drive ``cell``; ``tool`` is the 4x4 tool0 -> TCP transform of the fitted gripper.

        ``repeatability`` is the standard deviation [m] per axis of the position error added
        to every move's goal (the arm's repeatability), drawn from ``rng``.
        """
        self._cell = cell
        self._tool = np.asarray(tool, dtype=float)
        self.limits = limits or Limits()
        self._rng = rng or np.random.default_rng(0)
        self._repeatability = float(repeatability)
        self._move = None
        self._force_mode = None     # a running ForceModeDescent (then _move stays None)
        self._kept_zero = None      # (zero, cell time) of the last force-mode move's end
        self._t0 = 0.0
        self._q_target = np.asarray(cell.joint_positions(), dtype=float)
        self._pending_code = None
        self._pending_message = ''
        self._settle_deadline = None
        self.outcome = None

    # Queries ---------------------------------------------------------------------------

    @property
    def busy(self):
        """True while a move runs (including its stop and settling)."""
        return self._move is not None or self._force_mode is not None

    @property
    def force_mode(self):
        """The running force-mode descent (``force_mode.ForceModeDescent``), else None."""
        return self._force_mode

    def progress(self):
        """Path fraction done of the running move, [0, 1]."""
        fm = self._force_mode
        if fm is not None:
            return float(min(1.0, fm.travel / max(1e-9, fm.start[2, 3] - fm.goal_z)))
        if self._move is None:
            return 1.0
        return float(self._move.progress(self._cell.time - self._t0))

    def commanded_speed(self):
        """Tool speed of the planned path now [m/s]."""
        if self._force_mode is not None:
            return float(np.linalg.norm(self._force_mode.velocity))
        if self._move is None:
            return 0.0
        return float(self._move.tool_speed(self._cell.time - self._t0))

    # Requests --------------------------------------------------------------------------

    def validate(self, goal, speed, acceleration):
        """Check a request without starting it; raise :class:`MoveRejected` if it is bad."""
        goal = np.asarray(goal, dtype=float)
        if goal.shape != (4, 4) or not np.all(np.isfinite(goal)):
            raise MoveRejected(ERROR_UNREACHABLE, 'goal pose is not finite (NaN or inf)')
        for name, value, limit, unit in (
                ('speed', speed, self.limits.max_tool_speed, 'm/s'),
                ('acceleration', acceleration, self.limits.max_tool_acceleration, 'm/s^2')):
            if not math.isfinite(value) or value <= 0.0:
                raise MoveRejected(ERROR_UNREACHABLE, f'{name} must be positive, got {value}')
            if value > limit:
                raise MoveRejected(
                    ERROR_UNREACHABLE,
                    f'{name} {value:g} {unit} exceeds the UR5 limit of {limit:g} {unit}')
        start = self._cell.tcp_pose()
        move = LinearMove(start, goal, speed, acceleration,
                          angular_speed=self.limits.angular_speed,
                          angular_acceleration=self.limits.angular_acceleration)
        self._check_path(move)
        return move

    def start(self, goal, speed, acceleration, force_mode_force=0.0):
        """Validate and start a move; raise :class:`MoveRejected` when it cannot run.

        ``force_mode_force`` > 0 [N]: a compliant descent in force mode (``force_mode``)
        straight down to the goal's height at up to ``speed``, pushing with at most that
        force; the goal must lie straight below the TCP in its orientation.
        """
        if self.busy:
            raise MoveRejected(ERROR_UNREACHABLE, 'another move is running')
        goal = np.array(goal, dtype=float)
        if not math.isfinite(force_mode_force) or force_mode_force < 0.0:
            raise MoveRejected(ERROR_UNREACHABLE, 'force_mode_force must be 0 (position '
                               f'mode) or a positive force, got {force_mode_force}')
        move = self.validate(goal, speed, acceleration)
        if force_mode_force > 0.0:
            self._start_force_mode(goal, speed, acceleration, force_mode_force)
            return
        self._kept_zero = None      # the arm moves by position: the next force mode zeroes
        if self._repeatability > 0.0:
            # The arm lands near, not exactly on, the commanded pose (UR5 repeatability).
            goal[:3, 3] += self._rng.normal(0.0, self._repeatability, 3)
            move = LinearMove(self._cell.tcp_pose(), goal, speed, acceleration,
                              angular_speed=self.limits.angular_speed,
                              angular_acceleration=self.limits.angular_acceleration)
        self._move = move
        self._t0 = self._cell.time
        self._q_target = np.asarray(self._cell.joint_positions(), dtype=float)
        self._pending_code = None
        self._pending_message = ''
        self._settle_deadline = None
        self.outcome = None

    def _start_force_mode(self, goal, speed, acceleration, force):
        # From the commanded pose, not the measured one: the servo holds a small steady error,
        # which commanding the measured pose would add to.
        q_target = np.asarray(self._cell.joint_targets(), dtype=float)
        start = kinematics.forward(q_target, tool=self._tool)
        off = float(np.linalg.norm(goal[:2, 3] - start[:2, 3]))
        turn = float(np.degrees(np.arccos(np.clip(
            (np.trace(start[:3, :3].T @ goal[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))
        if off > self.limits.force_mode_straightness or turn > 0.5:
            raise MoveRejected(
                ERROR_UNREACHABLE,
                f'a force-mode move goes straight down in the TCP\'s orientation: the goal is '
                f'{1000 * off:.1f} mm aside and turned {turn:.1f} deg')
        zero = None
        if self._kept_zero is not None and \
                self._cell.time - self._kept_zero[1] <= self.limits.force_mode_zero_age:
            zero = self._kept_zero[0]
        try:
            descent = ForceModeDescent(start, goal[2, 3], force, speed, acceleration,
                                       self.limits.force_mode, zero=zero)
        except ValueError as e:
            raise MoveRejected(ERROR_UNREACHABLE, str(e)) from None
        self._force_mode = descent
        self._t0 = self._cell.time
        self._q_target = q_target
        self._pending_code = None
        self._pending_message = ''
        self._settle_deadline = None
        self.outcome = None

    @property
    def commanding(self):
        """True while the running move's path still moves the joint targets.

        False in the settle wait after it (``settle_time``): the target holds still there, and
        an arm pressed on a rim by a stopped move is at rest although the move has not ended.
        """
        if self._force_mode is not None:
            return self._force_mode.ended is None
        return self._move is not None and not self._move.is_finished(self._cell.time - self._t0)

    @property
    def stopped_by(self):
        """The first stop's message while the running move decelerates to rest, else None."""
        if not self.busy or self._pending_code is None:
            return None
        return self._pending_message

    def stop(self, code=ERROR_STOPPED, message='stopped by request', deceleration=None):
        """Decelerate the running move to rest on its line (stopl); False if none runs.

        A force-mode descent (slow, and pushing at most its set force) holds its target at
        once and ends at the next tick.
        """
        if self._force_mode is not None:
            if self._pending_code is None:
                self._pending_code = code
                self._pending_message = message
            return True
        if self._move is None:
            return False
        decel = deceleration or self.limits.stop_deceleration
        self._move.stop(self._cell.time - self._t0, decel)
        if self._pending_code is None:
            self._pending_code = code
            self._pending_message = message
        return True

    # The control tick ------------------------------------------------------------------

    def before_step(self):
        """Set the joint targets for the coming control period."""
        if self._force_mode is not None:
            if self._pending_code is not None:
                return                  # stopped: the last target holds
            pose = self._force_mode.target(self._cell.control_dt)
        elif self._move is None:
            return
        else:
            pose = self._move.pose(self._cell.time + self._cell.control_dt - self._t0)
        q = kinematics.inverse_nearest(pose, self._q_target, tool=self._tool)
        if q is None:
            self._abort(ERROR_UNREACHABLE, 'inverse kinematics failed along the path')
            return
        joint_speed = np.max(np.abs(q - self._q_target)) / self._cell.control_dt
        if joint_speed > 1.5 * self.limits.max_joint_speed:
            self._abort(ERROR_UNREACHABLE,
                        f'path needs {math.degrees(joint_speed):.0f} deg/s of joint speed '
                        '(near a singularity)')
            return
        self._q_target = q
        self._cell.set_joint_targets(q)

    def after_step(self, external_force, sensed_force=None):
        """Check safety and completion after a control period; returns a finished outcome.

        ``external_force`` is the true force on the tool (the protective stop's);
        ``sensed_force`` the controller's own estimate, which force mode acts on (the true
        force when None: an ideal sensor).
        """
        if self._force_mode is not None:
            return self._force_mode_step(external_force, sensed_force)
        if self._move is None:
            return None
        if np.linalg.norm(external_force) > self.limits.protective_force:
            self.stop(ERROR_TRACKING,
                      f'protective stop: TCP force {np.linalg.norm(external_force):.0f} N above '
                      f'{self.limits.protective_force:.0f} N', deceleration=10.0)
        t = self._cell.time - self._t0
        if not self._move.is_finished(t):
            return None
        tcp = self._cell.tcp_pose()
        error = float(np.linalg.norm(tcp[:3, 3] - self._move.pose(t)[:3, 3]))
        if self._settle_deadline is None:
            self._settle_deadline = self._cell.time + self.limits.settle_time
        if error > self.limits.goal_tolerance and self._cell.time < self._settle_deadline:
            return None
        if self._pending_code is not None:
            code, message = self._pending_code, self._pending_message
        elif error > self.limits.goal_tolerance:
            code = ERROR_TRACKING
            message = (f'arm blocked {1000 * error:.1f} mm from its goal after '
                       f'{self.limits.settle_time:g} s')
        else:
            code, message = ERROR_NONE, 'goal reached'
        return self._finish(code, message)

    def _force_mode_step(self, external_force, sensed_force):
        fm = self._force_mode
        force = float(np.linalg.norm(external_force))
        if force > self.limits.protective_force:
            return self._finish(ERROR_TRACKING, f'protective stop: TCP force {force:.0f} N '
                                f'above {self.limits.protective_force:.0f} N')
        if self._pending_code is not None:
            return self._finish(self._pending_code, self._pending_message)
        sensed = external_force if sensed_force is None else sensed_force
        ended = fm.update(sensed, self._cell.control_dt)
        tcp = self._cell.tcp_pose()
        above = float(tcp[2, 3] - fm.goal_z)
        if ended == 'reached':
            if self._settle_deadline is None:
                self._settle_deadline = self._cell.time + self.limits.settle_time
            if above <= self.limits.goal_tolerance:
                return self._finish(ERROR_NONE, 'goal height reached in force mode '
                                    f'({1000 * fm.lateral_travel:.2f} mm of sideways give)')
            if self._cell.time >= self._settle_deadline:
                return self._finish(ERROR_TRACKING, f'arm blocked {1000 * above:.1f} mm above '
                                    f'its goal after {self.limits.settle_time:g} s in force mode')
        elif ended == 'at_rest':
            return self._finish(ERROR_STOPPED, f'force mode: at rest against '
                                f'{fm.sensed[2]:.1f} N (set {fm.force:g} N) '
                                f'{1000 * above:.2f} mm above the goal, '
                                f'{1000 * fm.lateral_travel:.2f} mm of sideways give')
        elif ended == 'drifted':
            return self._finish(ERROR_TRACKING, f'force mode: pushed '
                                f'{1000 * fm.lateral_travel:.2f} mm sideways, beyond '
                                f'{1000 * fm.settings.lateral_limit:g} mm')
        else:
            s = fm.settings
            budget = s.zero_time + 3.0 * (fm.start[2, 3] - fm.goal_z) / fm.speed + 2.0
            if self._cell.time - self._t0 > budget:
                return self._finish(ERROR_TRACKING, f'force mode: neither at the goal nor at '
                                    f'rest after {budget:.1f} s')
        return None

    # Internals -------------------------------------------------------------------------

    def _abort(self, code, message):
        """Hold the last reachable target and end the move at once."""
        self._cell.set_joint_targets(self._q_target)
        self._finish(code, message)

    def _finish(self, code, message):
        self.outcome = MoveOutcome(code, message, self._cell.tcp_pose())
        self._move = None
        if self._force_mode is not None and code == ERROR_NONE and \
                self._force_mode.zero_value is not None:
            self._kept_zero = (self._force_mode.zero_value, self._cell.time)
        else:
            self._kept_zero = None
        self._force_mode = None
        return self.outcome

    def _check_path(self, move):
        """Refuse a path that leaves the workspace or needs more than the joint speed limit."""
        n = max(2, int(math.ceil(move.length / self.limits.path_check_step)) + 1,
                int(math.ceil(move.angle / 0.05)) + 1)
        q_prev = np.asarray(self._cell.joint_positions(), dtype=float)
        ts = np.linspace(0.0, move.duration, n)
        for k, t in enumerate(ts):
            q = kinematics.inverse_nearest(move.pose(t), q_prev, tool=self._tool)
            if q is None:
                where = 'goal' if k == n - 1 else f'{100 * k / (n - 1):.0f} % along the path'
                raise MoveRejected(ERROR_UNREACHABLE,
                                   f'pose unreachable by the UR5 at the {where}')
            if k > 0:
                dt = ts[k] - ts[k - 1]
                if dt > 0 and np.max(np.abs(q - q_prev)) / dt > self.limits.max_joint_speed:
                    raise MoveRejected(
                        ERROR_UNREACHABLE,
                        'path passes too close to a singularity: it needs more than '
                        f'{math.degrees(self.limits.max_joint_speed):.0f} deg/s of joint speed')
            q_prev = q


def tool_transform(cell):
    """Return the tool0 -> TCP transform of the cell's fitted gripper."""
    return invert_transform(cell.flange_pose()) @ cell.tcp_pose()
