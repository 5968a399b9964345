"""Cartesian linear tool moves like URScript ``movel`` and stops like ``stopl``.

A :class:`LinearMove` moves the TCP along the straight line from its start to its goal
position while the orientation follows the shortest-arc slerp between the two; both follow
one path parameter s(t) in [0, 1] with a rest-to-rest trapezoidal profile
(:class:`TrapezoidProfile`), so the tool arrives at the goal position and orientation at the
same instant and never leaves the line. :meth:`LinearMove.stop` replaces the rest of the
profile with a constant deceleration to rest along the same line.

Times are seconds from the start of the move. Poses are 4x4 transforms in the frame the
caller uses (base_link in this package); quaternions are (w, x, y, z).

Pure numpy: no rclpy, no MuJoCo.
"""

import math

import numpy as np

from vial_common.transforms import check_transform
from vial_common.transforms import matrix_from_quat
from vial_common.transforms import quat_from_matrix
from vial_common.transforms import quat_multiply
from vial_common.transforms import quat_slerp

# Default rotational limits of a linear move: the joint speed and acceleration defaults of
# URScript movej (v = 1.05 rad/s, a = 1.4 rad/s^2). Source: Universal Robots, "The URScript
# Programming Language" (CB3 3.x manual), movej. URScript gives movel no separate
# orientation limits, so these are the controller's own "unhurried" rotational rates.
DEFAULT_ANGULAR_SPEED = 1.05
DEFAULT_ANGULAR_ACCELERATION = 1.4

# A move shorter than this (m) / turning less than this (rad) does not constrain the path
# speed: dividing a speed limit by a length of float noise would only make the limit inf.
# 1e-12 m and rad are far below the UR5's 0.1 mm repeatability and any encoder resolution.
_ZERO_LENGTH = 1e-12
_ZERO_ANGLE = 1e-12


def _positive_finite(value, name, unit):
    """Return value as a float, or raise ValueError unless it is positive and finite."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a number in {unit}, got {value!r}') from None
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f'{name} must be positive and finite ({unit}), got {value}')
    return value


def _finite_time(t, name='t'):
    """Return t as a float, or raise ValueError unless it is finite."""
    try:
        t = float(t)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a time in s, got {t!r}') from None
    if not math.isfinite(t):
        raise ValueError(f'{name} must be finite, got {t}')
    return t


class TrapezoidProfile:
    """Rest-to-rest trapezoidal velocity profile over a distance (triangular when short).

    Accelerate at ``a_max`` up to ``v_max``, cruise, decelerate at ``a_max`` to rest. When
    the distance is too short to reach ``v_max`` (distance < v_max^2 / a_max) the profile
    is triangular with peak speed sqrt(distance * a_max). The distance unit is the caller's
    (m, rad, or the dimensionless path parameter); speeds and accelerations are per s and
    per s^2 of it.

    Attributes:
        distance, v_max, a_max: the inputs.
        v_peak: the speed actually reached.
        t_acc: duration of the acceleration (and of the deceleration) phase.
        t_cruise: duration of the constant-speed phase (0 when triangular).
        duration: total time, 2 t_acc + t_cruise.
        is_triangular: True when v_max is not reached.

    """

    def __init__(self, distance, v_max, a_max):
        """Build the profile; raise ValueError on negative distance or non-positive limits."""
        try:
            distance = float(distance)
        except (TypeError, ValueError):
            raise ValueError(f'distance must be a number, got {distance!r}') from None
        if not math.isfinite(distance) or distance < 0.0:
            raise ValueError(f'distance must be finite and >= 0, got {distance}')
        self.distance = distance
        self.v_max = _positive_finite(v_max, 'v_max', 'distance/s')
        self.a_max = _positive_finite(a_max, 'a_max', 'distance/s^2')
        if distance == 0.0:
            self.v_peak = 0.0
            self.t_acc = 0.0
            self.t_cruise = 0.0
            self.is_triangular = True
        elif distance * self.a_max <= self.v_max ** 2:
            # Accelerating to v_max and back would already cover v_max^2 / a_max >= distance.
            self.v_peak = math.sqrt(distance * self.a_max)
            self.t_acc = self.v_peak / self.a_max
            self.t_cruise = 0.0
            self.is_triangular = True
        else:
            self.v_peak = self.v_max
            self.t_acc = self.v_max / self.a_max
            self.t_cruise = distance / self.v_max - self.t_acc
            self.is_triangular = False
        self.duration = 2.0 * self.t_acc + self.t_cruise
        self._d_acc = 0.5 * self.a_max * self.t_acc ** 2

    def position(self, t):
        """Return the distance covered at time t (0 before the start, distance after)."""
        t = _finite_time(t)
        if t <= 0.0:
            return 0.0
        if t >= self.duration:
            return self.distance
        if t < self.t_acc:
            return 0.5 * self.a_max * t * t
        if t < self.t_acc + self.t_cruise:
            return self._d_acc + self.v_peak * (t - self.t_acc)
        # Counted back from the end so the last sample lands on the distance exactly.
        t_left = self.duration - t
        return self.distance - 0.5 * self.a_max * t_left * t_left

    def velocity(self, t):
        """Return the speed at time t (0 outside [0, duration])."""
        t = _finite_time(t)
        if t <= 0.0 or t >= self.duration:
            return 0.0
        if t < self.t_acc:
            return self.a_max * t
        if t < self.t_acc + self.t_cruise:
            return self.v_peak
        return self.a_max * (self.duration - t)

    def acceleration(self, t):
        """Return the acceleration at time t: +a_max, 0 or -a_max (0 outside the profile)."""
        t = _finite_time(t)
        if t <= 0.0 or t >= self.duration:
            return 0.0
        if t < self.t_acc:
            return self.a_max
        if t < self.t_acc + self.t_cruise:
            return 0.0
        return -self.a_max


class LinearMove:
    """A straight-line TCP move with slerped orientation, like URScript ``movel``.

    The path parameter s(t) follows one :class:`TrapezoidProfile` from 0 to 1. Its limits
    are the tightest of the translational ones divided by the length (speed / L,
    acceleration / L) and the rotational ones divided by the angle (angular_speed / theta,
    angular_acceleration / theta), so the tool speed never exceeds ``speed``, the angular
    speed never exceeds ``angular_speed``, and the same holds for the accelerations. (Taking
    the slower of two separate profiles and time-scaling the other can break a limit: a
    long triangular profile has a higher peak than a cruising one of the same duration.)

    Args:
        T_start: 4x4 TCP pose at the start.
        T_goal: 4x4 TCP pose at the goal, in the same frame.
        speed: tool speed limit (m/s), like movel's v.
        acceleration: tool acceleration limit (m/s^2), like movel's a.
        angular_speed: limit on the tool's rotation rate (rad/s).
        angular_acceleration: limit on the tool's angular acceleration (rad/s^2).

    Raises:
        ValueError: when a pose is not a finite rigid transform or a limit is not positive
            and finite.

    """

    def __init__(self, T_start, T_goal, speed, acceleration,
                 angular_speed=DEFAULT_ANGULAR_SPEED,
                 angular_acceleration=DEFAULT_ANGULAR_ACCELERATION):
        """Plan the move; see the class docstring for the arguments."""
        self.T_start = check_transform(T_start, 'T_start').copy()
        self.T_goal = check_transform(T_goal, 'T_goal').copy()
        self.speed = _positive_finite(speed, 'speed', 'm/s')
        self.acceleration = _positive_finite(acceleration, 'acceleration', 'm/s^2')
        self.angular_speed = _positive_finite(angular_speed, 'angular_speed', 'rad/s')
        self.angular_acceleration = _positive_finite(
            angular_acceleration, 'angular_acceleration', 'rad/s^2')

        self._p0 = self.T_start[:3, 3].copy()
        self._delta_p = self.T_goal[:3, 3] - self._p0
        self.length = float(np.linalg.norm(self._delta_p))
        self._q0 = quat_from_matrix(self.T_start[:3, :3])
        q1 = quat_from_matrix(self.T_goal[:3, :3])
        if np.dot(self._q0, q1) < 0.0:
            q1 = -q1  # the shortest arc, as quat_slerp takes it
        self._q1 = q1
        # The rotation from start to goal in the start frame: axis and angle in [0, pi].
        q_rel = quat_multiply(self._q0 * (1.0, -1.0, -1.0, -1.0), q1)
        v_norm = float(np.linalg.norm(q_rel[1:]))
        self.angle = 2.0 * math.atan2(v_norm, abs(float(q_rel[0])))
        axis_local = q_rel[1:] / v_norm if v_norm > 0.0 else np.zeros(3)
        # Slerp turns about a fixed axis, the same in the start frame and in the world frame.
        self._axis_world = self.T_start[:3, :3] @ axis_local

        s_speed, s_accel = math.inf, math.inf
        if self.length > _ZERO_LENGTH:
            s_speed = min(s_speed, self.speed / self.length)
            s_accel = min(s_accel, self.acceleration / self.length)
        if self.angle > _ZERO_ANGLE:
            s_speed = min(s_speed, self.angular_speed / self.angle)
            s_accel = min(s_accel, self.angular_acceleration / self.angle)
        if math.isinf(s_speed):
            self._profile = TrapezoidProfile(0.0, 1.0, 1.0)
        else:
            self._profile = TrapezoidProfile(1.0, s_speed, s_accel)
        self._stop = None  # (t_stop, s_stop, sdot_stop, s_decel, t_end, s_end) once stopped

    # Path parameter ------------------------------------------------------------------

    def _state(self, t):
        """Return (s, ds/dt) at time t, with the stop applied if there is one."""
        t = _finite_time(t)
        if self._stop is not None and t >= self._stop[0]:
            t_stop, s_stop, sdot_stop, s_decel, t_end, s_end = self._stop
            if t >= t_end:
                return s_end, 0.0
            tau = t - t_stop
            s = s_stop + sdot_stop * tau - 0.5 * s_decel * tau * tau
            return min(s, s_end), max(sdot_stop - s_decel * tau, 0.0)
        if self._profile.distance == 0.0:
            return 1.0, 0.0
        return self._profile.position(t), self._profile.velocity(t)

    @property
    def duration(self):
        """Time (s) from the start until the tool is at rest (at the goal, or where stopped)."""
        return self._stop[4] if self._stop is not None else self._profile.duration

    @property
    def stopped(self):
        """True once :meth:`stop` has cut the move short."""
        return self._stop is not None

    def progress(self, t):
        """Return the path parameter s(t) in [0, 1]: the fraction of the line covered."""
        return self._state(t)[0]

    def is_finished(self, t):
        """Return True when the tool is at rest at the end of the (possibly stopped) move."""
        return _finite_time(t) >= self.duration

    # Tool state ----------------------------------------------------------------------

    def pose(self, t):
        """Return the 4x4 TCP pose at time t (start before 0, final pose after duration)."""
        s, _ = self._state(t)
        if s >= 1.0:
            return self.T_goal.copy()
        if s <= 0.0:
            return self.T_start.copy()
        T = np.eye(4)
        T[:3, :3] = matrix_from_quat(quat_slerp(self._q0, self._q1, s))
        T[:3, 3] = self._p0 + s * self._delta_p
        return T

    def tool_speed(self, t):
        """Return the TCP's translational speed (m/s) at time t."""
        return self.length * self._state(t)[1]

    def tool_angular_speed(self, t):
        """Return the TCP's rotation rate (rad/s) at time t."""
        return self.angle * self._state(t)[1]

    def tool_twist(self, t):
        """Return the TCP twist (v_x, v_y, v_z, w_x, w_y, w_z) in the poses' frame at time t."""
        sdot = self._state(t)[1]
        return np.concatenate((self._delta_p * sdot, self._axis_world * (self.angle * sdot)))

    # Stopping ------------------------------------------------------------------------

    def stop(self, t_now, deceleration, angular_deceleration=None):
        """Decelerate from the current path speed to rest along the same line, like stopl(a).

        After this call :attr:`duration`, :meth:`pose` and the speeds describe the stop:
        the path speed falls linearly from its value at ``t_now`` to 0. The stop uses the
        tightest of ``deceleration`` / length and ``angular_deceleration`` / angle, so for a
        translation-bound move the tool decelerates at exactly ``deceleration`` and stops
        v^2 / (2 deceleration) further on. It never runs past the goal: when the requested
        deceleration would, it decelerates just hard enough to come to rest on the goal
        (the original profile already would). A stop after the end changes nothing, a second
        stop never softens one already under way.

        Args:
            t_now: time (s) the stop starts (clamped to [0, duration]).
            deceleration: tool deceleration (m/s^2), like stopl's a.
            angular_deceleration: rotational deceleration (rad/s^2); by default the move's
                angular_acceleration scaled by deceleration / acceleration, so the ratio of
                the two limits that shaped the move is kept.

        Raises:
            ValueError: on a non-finite t_now or a non-positive or non-finite deceleration.

        """
        t_now = _finite_time(t_now, 't_now')
        deceleration = _positive_finite(deceleration, 'deceleration', 'm/s^2')
        if angular_deceleration is None:
            angular_deceleration = self.angular_acceleration * deceleration / self.acceleration
        angular_deceleration = _positive_finite(
            angular_deceleration, 'angular_deceleration', 'rad/s^2')
        if t_now >= self.duration:
            return
        t_now = max(t_now, 0.0)
        s_now, sdot_now = self._state(t_now)
        s_decel = math.inf
        if self.length > _ZERO_LENGTH:
            s_decel = min(s_decel, deceleration / self.length)
        if self.angle > _ZERO_ANGLE:
            s_decel = min(s_decel, angular_deceleration / self.angle)
        if self._stop is not None and t_now >= self._stop[0]:
            s_decel = max(s_decel, self._stop[3])
        if sdot_now <= 0.0 or math.isinf(s_decel):
            self._stop = (t_now, s_now, 0.0, 1.0, t_now, s_now)
            return
        s_end = s_now + sdot_now * sdot_now / (2.0 * s_decel)
        if s_end >= 1.0:
            if s_now >= 1.0:
                self._stop = (t_now, 1.0, 0.0, 1.0, t_now, 1.0)
                return
            # Braking this softly would overshoot: brake at the rate that ends on the goal.
            s_decel = sdot_now * sdot_now / (2.0 * (1.0 - s_now))
            s_end = 1.0
        self._stop = (t_now, s_now, sdot_now, s_decel, t_now + sdot_now / s_decel, s_end)
