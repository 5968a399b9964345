"""The controller's force mode for a straight-down descent, tick by tick (no rclpy, no MuJoCo).

A UR controller's ``force_mode`` (URScript; ``RTDEControlInterface.forceMode`` in ur-rtde)
makes chosen axes of a task frame compliant: along them the arm no longer holds a position but
moves so that the wrench it senses approaches a set one, at no more than a speed limit. This is
the mujoco backend's version of the one use the cell makes of it, a compliant descent:

- z of base_link compliant with a set downward force ``F``: the TCP goes down at the speed
  limit while nothing resists (as a UR's force mode does), slows as the contact force grows
  and comes to rest where the contact pushes back with ``F`` (backing off when it pushes
  harder); an admittance ``v_z = -clip(k * (F - f_up), -speed, speed)`` with
  ``k = max(gain, speed / F)``, speeding up held to the acceleration (slowing down is not).
  How hard a contact is met is then the speed's doing: one 8 ms period at 5 mm/s into the
  reference rack is a few newtons, at 20 mm/s tens;
- x and y compliant with a set force of zero: a sideways push of the contact (a vial on a
  slot's lead-in is pushed towards the hole's centre) moves the TCP with it,
  ``v_xy = lateral_gain * f_xy`` past a dead band that keeps the sensor's noise and its
  zeroing error from walking the arm away;
- the orientation held.

The sensed wrench is the controller's own estimate (``wrench_model``: on a CB3 from joint
currents, 3.6 N of noise per axis at 125 Hz and a pose-dependent offset). Like URScript's
``zero_ftsensor()`` before ``force_mode``, the descent first holds still for ``zero_time`` and
takes the mean of the estimate then as zero (0.25 s, 31 samples: 0.65 N of error per axis
where one sample would leave 3.6 N, which the lateral gain would turn into a steady drift),
and low-pass filters it (``filter_time``) before the admittance.

The descent ends (``ForceModeDescent.update``): at its goal height (``reached``), at rest
against the set force (the target's travel over ``rest_time`` under ``rest_travel`` with at
least half the set force sensed: ``at_rest``; sideways travel counts, so a vial sliding
down a lead-in is not at rest), or with the TCP pushed more than
``lateral_limit`` sideways (``drifted``). What that means for the move is the caller's
(``arm_controller``).

A descent that follows another at once (the same straight line down, no position move
between: ``ArmController`` decides) keeps that one's zero, as a UR's zero lasts until
``zero_ftsensor`` is called again; the estimate's offset depends on the pose, and a few
millimetres down it has not moved.

Gains and times are ours, set in the simulated reference cell (``bench/force_mode_capture.py``:
a 15 mm vial on the 0.75 mm lead-in of a 17 mm hole taken up to 1.5 mm off the centre, at
most about 15 N of peak contact force with 8 N set). A real controller tunes its own (the UR
manual calls them the force mode's damping and gain scaling); they are not the UR's values.
"""

import collections
import dataclasses
import math

import numpy as np


@dataclasses.dataclass
class ForceModeSettings:
    """The force mode's tuning; see the module docstring."""

    zero_time: float = 0.25         # [s] held still, the estimate's mean taken as zero
    filter_time: float = 0.02       # [s] first-order low-pass of the sensed force
    gain: float = 0.0005            # [m/s per N] vertical admittance, at least speed / force
    lateral_gain: float = 0.0005    # [m/s per N] sideways admittance; 0 holds x, y
    lateral_deadband: float = 2.0   # [N] sideways force below this moves nothing
    lateral_limit: float = 0.003    # [m] sideways travel that ends the descent
    rest_time: float = 0.3          # [s] window of the rest test
    rest_travel: float = 0.0001     # [m] the target moved less than this (3D) over the window
    max_force: float = 50.0         # [N] largest set force accepted

    def check(self):
        """Raise ValueError naming the first setting out of its range."""
        for name in ('zero_time', 'filter_time', 'gain', 'rest_time', 'rest_travel',
                     'lateral_limit', 'max_force'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'force mode {name} must be positive, got {value}')
        for name in ('lateral_gain', 'lateral_deadband'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'force mode {name} must be >= 0, got {value}')


class ForceModeDescent:
    """One compliant descent from ``start`` (4x4 TCP pose) down to ``goal_z``.

    Call ``target(dt)`` before each control period for the TCP pose to command, and
    ``update(sensed_force, dt)`` after it with the controller's force estimate (base_link, N:
    the environment's force on the tool) of that period.
    """

    def __init__(self, start, goal_z, force, speed, acceleration, settings=None, zero=None,
                 ends=True):
        """Validate and set up the descent; ValueError for a bad request.

        ``zero`` (3,) [N]: a zero taken before (``zero_value`` of the descent just ended), kept
        instead of holding still for a new one. ``ends`` False: never end by itself (a
        controller's force mode, which runs until its client stops it); ``goal_z`` may then be
        far below.
        """
        self.settings = settings or ForceModeSettings()
        self.settings.check()
        start = np.array(start, dtype=float)
        if start.shape != (4, 4) or not np.all(np.isfinite(start)):
            raise ValueError('the start pose is not a finite 4x4 pose')
        for name, value in (('set force', force), ('speed', speed),
                            ('acceleration', acceleration), ('goal height', goal_z)):
            if not math.isfinite(value):
                raise ValueError(f'force mode {name} must be finite, got {value}')
        if not 0.0 < force <= self.settings.max_force:
            raise ValueError(f'force mode set force must be in (0, {self.settings.max_force:g}]'
                             f' N, got {force:g} N')
        if speed <= 0.0 or acceleration <= 0.0:
            raise ValueError('force mode speed and acceleration must be positive')
        if goal_z >= start[2, 3]:
            raise ValueError(f'a force-mode descent goes down: goal z {goal_z:.4f} m is not '
                             f'below the start {start[2, 3]:.4f} m')
        self.start = start
        self.goal_z = float(goal_z)
        self.force = float(force)
        self.speed = float(speed)
        self.acceleration = float(acceleration)
        self._pose = start.copy()
        self._zero_sum = np.zeros(3)
        self._zero_n = 0
        self._zero = None
        if zero is not None:
            zero = np.asarray(zero, dtype=float).reshape(3)
            if not np.all(np.isfinite(zero)):
                raise ValueError('the kept force zero is not finite')
            self._zero = zero.copy()
        self._filtered = np.zeros(3)
        self._velocity = np.zeros(3)
        self._elapsed = 0.0
        self._window = collections.deque()
        self._ends = bool(ends)
        self.peak_sensed = 0.0      # [N] largest filtered upward force after zeroing
        self.ended = None           # None while running; 'reached', 'at_rest' or 'drifted'

    @property
    def zeroed(self):
        """True once the zeroing hold is over and the descent pushes."""
        return self._zero is not None

    @property
    def zero_value(self):
        """The zero [N] (3,) the descent took or was given; None while it is still taking it."""
        return None if self._zero is None else self._zero.copy()

    @property
    def velocity(self):
        """The commanded TCP velocity [m/s] (3,) of the last period."""
        return self._velocity.copy()

    @property
    def sensed(self):
        """The zeroed, filtered force [N] (3,) of the last period."""
        return self._filtered.copy()

    @property
    def lateral_travel(self):
        """[m] how far the target has moved sideways from the start."""
        return float(np.linalg.norm(self._pose[:2, 3] - self.start[:2, 3]))

    @property
    def travel(self):
        """[m] how far the target has come down from the start."""
        return float(self.start[2, 3] - self._pose[2, 3])

    def target(self, dt):
        """Return the TCP pose (4x4) to command for the coming period of ``dt`` s."""
        if self._zero is None or self.ended is not None:
            return self._pose.copy()
        s = self.settings
        f = self._filtered
        gain = max(s.gain, self.speed / self.force)
        vz = -float(np.clip(gain * (self.force - f[2]), -self.speed, self.speed))
        vxy = np.zeros(2)
        lateral = float(np.hypot(f[0], f[1]))
        if s.lateral_gain > 0.0 and lateral > s.lateral_deadband:
            vxy = s.lateral_gain * f[:2] * (lateral - s.lateral_deadband) / lateral
            n = float(np.linalg.norm(vxy))
            if n > self.speed:
                vxy *= self.speed / n
        wanted = np.array([vxy[0], vxy[1], vz])
        # Speeding up is held to the acceleration; slowing down is not, so that a contact
        # met at the speed limit is not pushed on for the time a ramp to rest would take.
        step = self.acceleration * dt
        v = self._velocity
        slower = (np.sign(wanted) == np.sign(v)) & (np.abs(wanted) <= np.abs(v))
        self._velocity = np.where(slower, wanted, v + np.clip(wanted - v, -step, step))
        self._pose[:3, 3] += self._velocity * dt
        if self._pose[2, 3] <= self.goal_z:
            self._pose[2, 3] = self.goal_z
            self._velocity[2] = 0.0
        return self._pose.copy()

    def update(self, sensed_force, dt):
        """Take the period's force estimate; return ``ended`` (None while it runs)."""
        f = np.asarray(sensed_force, dtype=float).reshape(3)
        if not np.all(np.isfinite(f)):
            raise ValueError('the sensed force is not finite')
        s = self.settings
        self._elapsed += dt
        if self._zero is None:
            self._zero_sum += f
            self._zero_n += 1
            if self._elapsed + 1e-9 >= s.zero_time:
                self._zero = self._zero_sum / self._zero_n
            return None
        alpha = dt / (s.filter_time + dt)
        self._filtered += alpha * (f - self._zero - self._filtered)
        self.peak_sensed = max(self.peak_sensed, float(self._filtered[2]))
        if not self._ends:
            return None
        if self._pose[2, 3] <= self.goal_z + 1e-12:
            self.ended = 'reached'
        elif self.lateral_travel > s.lateral_limit:
            self.ended = 'drifted'
        else:
            # At rest only when it moves in no direction: on a lead-in the vial slides
            # sideways towards the hole while it hardly sinks.
            self._window.append(self._pose[:3, 3].copy())
            if len(self._window) > max(1, int(round(s.rest_time / dt))):
                self._window.popleft()
                span = np.ptp(np.array(self._window), axis=0)
                if float(np.linalg.norm(span)) < s.rest_travel and \
                        self._filtered[2] >= 0.5 * self.force:
                    self.ended = 'at_rest'
        return self.ended
