"""The contacts of guarded moves as the physics sees them: onset, stop and rest, per move.

A stop-latency figure needs three instants that no ROS topic carries: when the held vial (or
the gripper) began to touch something, when the stop reached the thing that moves the arm,
and when the arm was at rest again. Whatever steps the physics knows all three: the
controller stand-in (its speedL / speedStop on the MuJoCo cell, wall time) and the mujoco
backend of ``ur5_bridge`` (its arm controller, simulated time). Each feeds this log once a
control tick; a bench reads the finished records (``bench/stop_latency.py --trial``).

Each event carries two clocks: ``t``, the physics' own (simulated seconds, or the
controller's), and ``wall``, ``time.time()`` on the host when the tick ran. Definitions:

- *onset*: the first tick of the move with the true external force above ``onset_force``
  (1 N: far below any stop threshold, well above the solver's noise at rest);
- *stop*: the first stop that reached the motion (``/ur5/stop``, ``speedStop``, a protective
  stop, a silent monitor), with what it was;
- *rest*: the first tick at which the motion has ended (the controller no longer commands
  the arm) and the TCP moves slower than ``rest_speed`` (1 mm/s, the urscript bridge's own
  test of rest). A vial pressed on a rim barely moves before the stop: the TCP speed alone
  would call it at rest while the controller still drives it down, hence both conditions.

A record ends at rest; one with no onset is a guarded move that touched nothing.
"""

import math

ONSET_FORCE = 1.0      # [N]
REST_SPEED = 0.001     # [m/s]


class GuardedContactLog:
    """One record a guarded move: ``begin``, then ``stop`` and ``tick`` as they come."""

    def __init__(self, onset_force=ONSET_FORCE, rest_speed=REST_SPEED, keep=1000):
        self.onset_force = float(onset_force)
        self.rest_speed = float(rest_speed)
        self._keep = int(keep)
        self._current = None
        self._finished = []
        self._last = None            # (t, position) of the previous tick

    @property
    def active(self):
        return self._current is not None

    def begin(self, t, wall):
        """A guarded move starts (one already open is closed unfinished: ``rest`` None)."""
        if self._current is not None:
            self._close()
        self._current = dict(begin=_event(t, wall), onset=None, onset_force=None, stop=None,
                             stop_by=None, rest=None, peak_force=0.0)

    def stop(self, t, wall, by):
        """A stop reached the motion; only the first one of a move counts."""
        if self._current is not None and self._current['stop'] is None:
            self._current['stop'] = _event(t, wall)
            self._current['stop_by'] = str(by)

    def tick(self, t, wall, force, position, moving):
        """A control tick: |true external force| [N], TCP position [m], motion still commanded."""
        speed = None
        if self._last is not None and t > self._last[0]:
            speed = math.dist(position, self._last[1]) / (t - self._last[0])
        self._last = (float(t), tuple(float(v) for v in position))
        record = self._current
        if record is None:
            return
        force = float(force)
        if record['onset'] is None and force > self.onset_force:
            record['onset'] = _event(t, wall)
            record['onset_force'] = force
        if record['onset'] is not None:
            record['peak_force'] = max(record['peak_force'], force)
        if not moving and speed is not None and speed < self.rest_speed:
            record['rest'] = _event(t, wall)
            self._close()

    def take(self):
        """The records finished since the last call, oldest first (and forget them)."""
        finished, self._finished = self._finished, []
        return finished

    def _close(self):
        self._finished.append(self._current)
        del self._finished[:-self._keep]
        self._current = None


def _event(t, wall):
    return dict(t=float(t), wall=float(wall))


def latencies(record, clock='t'):
    """(contact to stop, contact to rest) of a finished record [s of ``clock``, 't' or 'wall'];
    None unless it has all three.

    Only a contact that came before its stop is a stop's latency: a move stopped while
    touching nothing and decelerating onto something is not one.
    """
    onset, stop, rest = record.get('onset'), record.get('stop'), record.get('rest')
    if onset is None or stop is None or rest is None or stop[clock] < onset[clock]:
        return None
    return stop[clock] - onset[clock], rest[clock] - onset[clock]
