"""What the urscript backend enforces on a real UR5, whatever a client asks (no rclpy).

- :class:`SafetyLimits` and :func:`check_move`: a move is refused before anything is sent to
  the controller when its goal (or any point of its straight path: the box is convex, so the
  two ends suffice) leaves the workspace box, or its speed or acceleration is over the cap.
  The refusal names the limit.
- :func:`state_violation`: checked on every RTDE sample while the arm moves: the TCP outside
  the box (by more than a margin for the arm's own overshoot) or the wrench over the force
  cap stops the arm.
- :class:`MonitorWatchdog`: on the real cell there is no lockstep (the controller does not
  wait for anyone), so what replaces it is a dead-man: every armed monitor must acknowledge
  samples (``/monitors/heartbeat``) at least every ``timeout`` seconds of wall time while a
  guarded move runs, or the bridge stops the arm.
- :class:`GuardedTracker`: a guarded move is a ``speedL`` towards the goal, re-commanded on
  every RTDE cycle from the planned trapezoidal path (``trajectory.LinearMove``) with a
  proportional correction of the position error, so that the monitors can stop it at any
  instant (``speedStop``) and it ends on the goal when nobody does.
- :func:`check_force_mode` and :class:`ForceModeWatch`: a force-mode descent (``MoveLinear``
  ``force_mode_force``) is the controller's ``force_mode``, which runs until its client stops
  it; the bridge refuses one that is not straight down or pushes too hard, and ends it from
  the RTDE samples as the mujoco backend's ``force_mode.ForceModeDescent`` ends itself: at the
  goal height, at rest against the set force, pushed too far sideways, or out of time.
"""

import dataclasses
import math
import threading

import numpy as np

from ur5_driver_sim import arm_controller
from ur5_driver_sim.force_mode import ForceModeSettings
from ur5_driver_sim.trajectory import LinearMove
from vial_common.transforms import rotation_vector_from_matrix

# Result codes (vial_msgs/action/MoveLinear's ERROR_* values) and the refusal, shared with the
# simulated arm's controller.
ERROR_NONE = arm_controller.ERROR_NONE
ERROR_STOPPED = arm_controller.ERROR_STOPPED
ERROR_CANCELED = arm_controller.ERROR_CANCELED
ERROR_UNREACHABLE = arm_controller.ERROR_UNREACHABLE
ERROR_TRACKING = arm_controller.ERROR_TRACKING
ERROR_NO_MONITOR = arm_controller.ERROR_NO_MONITOR
# Not in MoveLinear: the move was refused or ended by a safety limit of the bridge or by the
# controller's safety system; reported as ERROR_TRACKING with the reason in the message.
ERROR_SAFETY = ERROR_TRACKING
# A move the bridge will not send; ``code`` is an ERROR_* value, the message says why.
MoveRefused = arm_controller.MoveRejected


@dataclasses.dataclass
class SafetyLimits:
    """The bridge's own limits (ur5_bridge_urscript.yaml documents each)."""

    workspace_min: tuple = (-0.75, -0.75, 0.0)    # [m] base_link
    workspace_max: tuple = (0.75, 0.75, 0.8)      # [m]
    workspace_margin: float = 0.005               # [m] allowed overshoot while moving
    max_tool_speed: float = 0.25                  # [m/s]
    max_tool_acceleration: float = 1.2            # [m/s^2]
    force_limit: float = 140.0                    # [N] on /ur5/wrench's force

    def __post_init__(self):
        self.workspace_min = tuple(float(v) for v in self.workspace_min)
        self.workspace_max = tuple(float(v) for v in self.workspace_max)
        if len(self.workspace_min) != 3 or len(self.workspace_max) != 3:
            raise ValueError('workspace_min and workspace_max need 3 values each (x, y, z)')
        values = self.workspace_min + self.workspace_max + (
            self.workspace_margin, self.max_tool_speed, self.max_tool_acceleration,
            self.force_limit)
        if not all(math.isfinite(v) for v in values):
            raise ValueError('safety limits must be finite numbers')
        if any(lo >= hi for lo, hi in zip(self.workspace_min, self.workspace_max)):
            raise ValueError('workspace_min must be below workspace_max on every axis')
        if self.workspace_margin < 0.0:
            raise ValueError('workspace_margin must be >= 0')
        if min(self.max_tool_speed, self.max_tool_acceleration, self.force_limit) <= 0.0:
            raise ValueError('max_tool_speed, max_tool_acceleration and force_limit must be > 0')
        # The UR5's own ceilings (CB3 data sheet: tool speed about 1 m/s).
        if self.max_tool_speed > 1.0:
            raise ValueError('max_tool_speed over the UR5 limit of 1 m/s')

    def outside(self, position, margin=0.0):
        """The axis and bound ``position`` is beyond, as a phrase, or None when inside."""
        for axis, value, lo, hi in zip('xyz', position, self.workspace_min,
                                       self.workspace_max):
            if not math.isfinite(value):
                return f'{axis} is not a finite number ({value})'
            if value < lo - margin:
                return f'{axis} {value:.3f} m below the workspace box minimum {lo:.3f} m'
            if value > hi + margin:
                return f'{axis} {value:.3f} m above the workspace box maximum {hi:.3f} m'
        return None


def check_move(start, goal, speed, acceleration, limits):
    """Raise :class:`MoveRefused` unless the move from ``start`` to ``goal`` (4x4) is allowed."""
    goal = np.asarray(goal, dtype=float)
    if goal.shape != (4, 4) or not np.all(np.isfinite(goal)):
        raise MoveRefused(ERROR_UNREACHABLE, 'goal pose is not finite')
    for name, value, cap, unit, key in (
            ('speed', speed, limits.max_tool_speed, 'm/s', 'max_tool_speed'),
            ('acceleration', acceleration, limits.max_tool_acceleration, 'm/s^2',
             'max_tool_acceleration')):
        if not math.isfinite(value) or value <= 0.0:
            raise MoveRefused(ERROR_UNREACHABLE, f'{name} must be positive, got {value}')
        if value > cap:
            raise MoveRefused(ERROR_SAFETY, f'{name} {value:g} {unit} over the bridge limit '
                                            f'{key} = {cap:g} {unit}')
    where = limits.outside(goal[:3, 3])
    if where is not None:
        raise MoveRefused(ERROR_SAFETY, f'goal outside the workspace box: {where}')
    where = limits.outside(np.asarray(start)[:3, 3], margin=limits.workspace_margin)
    if where is not None:
        raise MoveRefused(ERROR_SAFETY, f'the arm is outside the workspace box ({where}): '
                                        'move it back by hand (freedrive) first')


def state_violation(tcp_position, force, limits):
    """Why the arm must stop now (TCP out of the box, force over the cap), or None."""
    where = limits.outside(tcp_position, margin=limits.workspace_margin)
    if where is not None:
        return f'TCP left the workspace box: {where}'
    magnitude = float(np.linalg.norm(force))
    if not math.isfinite(magnitude):
        return 'wrench reading is not finite'
    if magnitude > limits.force_limit:
        return (f'TCP force {magnitude:.0f} N over the bridge limit force_limit = '
                f'{limits.force_limit:g} N')
    return None


class MonitorWatchdog:
    """Armed monitors and the wall time of each one's newest heartbeat.

    Thread-safe: heartbeats arrive on executor threads while the control loop reads it (the
    simulation's LockstepGate died of the same unguarded dict once: sim_clock).
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._armed = {}

    def heartbeat(self, monitor, topic, armed, now):
        key = (monitor, topic)
        with self._lock:
            if armed:
                self._armed[key] = now
            else:
                self._armed.pop(key, None)

    @property
    def armed(self):
        with self._lock:
            return sorted(self._armed)

    def silent(self, now, timeout):
        """(monitor, topic, seconds) of every armed monitor silent for more than ``timeout``."""
        with self._lock:
            items = sorted(self._armed.items())
        return [(m, t, now - seen) for (m, t), seen in items if now - seen > timeout]


class GuardedTracker:
    """The twist to command on each RTDE cycle of a guarded move (``speedL`` in base_link)."""

    def __init__(self, start, goal, speed, acceleration, gain=5.0, tolerance=0.0002):
        """``gain`` [1/s]: proportional correction of the position error along the path."""
        self.move = LinearMove(start, goal, speed, acceleration)
        self.goal = np.asarray(goal, dtype=float)
        self.gain = float(gain)
        self.tolerance = float(tolerance)
        self.speed_cap = float(speed)

    def twist(self, t, actual):
        """Twist [vx, vy, vz, wx, wy, wz] at ``t`` s into the move for the ``actual`` pose."""
        planned = self.move.pose(t)
        twist = np.array(self.move.tool_twist(t), dtype=float)
        error = planned[:3, 3] - np.asarray(actual)[:3, 3]
        twist[:3] += self.gain * error
        actual_rotation = np.asarray(actual)[:3, :3]
        rotation_error = rotation_vector_from_matrix(planned[:3, :3] @ actual_rotation.T)
        twist[3:] += self.gain * rotation_error
        linear = float(np.linalg.norm(twist[:3]))
        cap = 1.1 * self.speed_cap      # the correction may not push past the asked speed
        if linear > cap:
            twist[:3] *= cap / linear
        return twist

    def arrived(self, t, actual):
        """The path is done and the TCP is on the goal."""
        return self.move.is_finished(t) and float(
            np.linalg.norm(np.asarray(actual)[:3, 3] - self.goal[:3, 3])) < self.tolerance


def path_fraction(start, goal, now):
    """How far ``now`` is along the straight path from ``start`` to ``goal`` (4x4), [0, 1]."""
    total = float(np.linalg.norm(goal[:3, 3] - start[:3, 3]))
    if total < 1e-9:
        return 1.0
    done = float(np.dot(now[:3, 3] - start[:3, 3], goal[:3, 3] - start[:3, 3])) / total ** 2
    return min(1.0, max(0.0, done))


# [m], [deg]: a force-mode goal must lie this near straight below the TCP, in its orientation
# (the mujoco backend's arm_controller.Limits.force_mode_straightness and its 0.5 deg).
FORCE_MODE_STRAIGHTNESS = 0.001
FORCE_MODE_TURN = 0.5


def check_force_mode(start, goal, force, settings=None):
    """Refuse (MoveRefused, ERROR_UNREACHABLE) a force-mode goal that is not a descent straight
    down from ``start`` in its orientation, or whose set force is out of (0, max_force]."""
    settings = settings or ForceModeSettings()
    if not (math.isfinite(force) and 0.0 < force <= settings.max_force):
        raise MoveRefused(ERROR_UNREACHABLE, f'force mode set force must be in (0, '
                          f'{settings.max_force:g}] N, got {force:g} N')
    off = float(np.linalg.norm(goal[:2, 3] - start[:2, 3]))
    turn = math.degrees(float(np.linalg.norm(rotation_vector_from_matrix(
        start[:3, :3].T @ goal[:3, :3]))))
    if off > FORCE_MODE_STRAIGHTNESS or turn > FORCE_MODE_TURN:
        raise MoveRefused(ERROR_UNREACHABLE, "a force-mode move goes straight down in the TCP's "
                          f'orientation: the goal is {1000 * off:.1f} mm aside and turned '
                          f'{turn:.1f} deg')
    if goal[2, 3] >= start[2, 3]:
        raise MoveRefused(ERROR_UNREACHABLE, f'a force-mode descent goes down: goal z '
                          f'{goal[2, 3]:.4f} m is not below the start {start[2, 3]:.4f} m')


class ForceModeWatch:
    """Ends a controller force-mode descent from RTDE samples (no rclpy).

    ``update(tcp, force, now)`` with each sample's TCP pose (4x4), its force reading less the
    offset read at rest (N, base_link: the environment's force on the tool) and the wall time;
    returns None while the descent goes on, else ``'reached'`` (the TCP at the goal height),
    ``'at_rest'`` (it moved less than ``rest_travel`` over ``rest_time`` pushing, on the mean
    of the window's samples, at least half the set force: one sample carries 3.6 N of noise,
    and a controller slow to start must not read as a rest on a rim), ``'drifted'`` (pushed
    more than ``lateral_limit`` sideways) or
    ``'timeout'`` (neither within three times the descent at the speed limit, plus 2 s).
    """

    def __init__(self, start, goal_z, force, speed, now, settings=None):
        """Watch a descent from ``start`` (4x4) to ``goal_z`` begun at wall time ``now``."""
        self.settings = settings or ForceModeSettings()
        self.start = np.array(start, dtype=float)
        self.goal_z = float(goal_z)
        self.force = float(force)
        self.began = float(now)
        self.budget = 3.0 * (self.start[2, 3] - self.goal_z) / float(speed) + 2.0
        self._window = []
        self.last_force = 0.0
        self.lateral = 0.0

    def update(self, tcp, force, now):
        """Take a sample; return how the descent ended, or None."""
        s = self.settings
        p = np.asarray(tcp, dtype=float)[:3, 3]
        self.last_force = float(force[2])
        self.lateral = float(np.linalg.norm(p[:2] - self.start[:2, 3]))
        if p[2] <= self.goal_z + 1e-4:
            return 'reached'
        if self.lateral > s.lateral_limit:
            return 'drifted'
        self._window.append((now, p.copy(), self.last_force))
        while self._window and now - self._window[0][0] > s.rest_time:
            self._window.pop(0)
        span = np.ptp(np.array([q for _, q, _ in self._window]), axis=0)
        pushing = float(np.mean([f for _, _, f in self._window]))
        if now - self.began >= s.rest_time and self._window[0][0] <= now - 0.9 * s.rest_time \
                and float(np.linalg.norm(span)) < s.rest_travel \
                and pushing >= 0.5 * self.force:
            return 'at_rest'
        if now - self.began > self.budget:
            return 'timeout'
        return None
