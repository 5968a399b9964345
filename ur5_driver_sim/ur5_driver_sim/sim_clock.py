"""Pacing of simulated time against the wall clock, and the lockstep gate (no rclpy).

Stop loops cross processes: a monitor reads ``/ur5/wrench`` or a DIGIT image, decides, and
calls ``/ur5/stop``. If the simulation ran ahead freely, the simulated time between a contact
and the stop would grow with the host's load and the real-time factor. The gate prevents
that: while a monitor is armed, the simulation does not advance past the newest sample that
every armed monitor has confirmed processing, so a stop lands after the same simulated time
on any host. A monitor that falls silent while armed would hold the
simulation forever; after ``timeout`` seconds of wall time it is reported, so the bridge can
stop the arm and drop it.
"""

import dataclasses
import threading
import time


class Pacer:
    """Sleeps so that simulated time advances at ``real_time_factor`` x wall time.

    A factor of 0 runs as fast as possible. Changing the factor re-anchors the clocks so a
    slow stretch is not made up for later by running faster than asked.
    """

    def __init__(self, real_time_factor=1.0, clock=time.monotonic, sleep=time.sleep):
        """Start pacing at the given factor."""
        self._clock = clock
        self._sleep = sleep
        self._anchor_wall = None
        self._anchor_sim = 0.0
        self.real_time_factor = 0.0
        self.set_factor(real_time_factor)

    def set_factor(self, real_time_factor):
        """Change the factor (>= 0); refuse a negative or non-finite one."""
        factor = float(real_time_factor)
        if not factor >= 0.0 or factor == float('inf'):
            raise ValueError(f'real_time_factor must be >= 0 and finite, got {real_time_factor}')
        self.real_time_factor = factor
        self._anchor_wall = None

    def wait(self, sim_time):
        """Block until the wall clock has caught up with ``sim_time``."""
        now = self._clock()
        if self._anchor_wall is None or self.real_time_factor == 0.0:
            self._anchor_wall, self._anchor_sim = now, sim_time
            return
        due = self._anchor_wall + (sim_time - self._anchor_sim) / self.real_time_factor
        if due > now:
            self._sleep(due - now)
        elif now - due > 0.5:
            # Far behind (e.g. a long render or a lockstep wait): re-anchor, do not sprint.
            self._anchor_wall, self._anchor_sim = now, sim_time


@dataclasses.dataclass
class _Monitor:
    stamp: float
    wall: float


class LockstepGate:
    """Tracks armed monitors and tells whether simulated time may advance.

    Each armed monitor watches one sensor topic and acknowledges every sample of it. The
    simulation may not step while the newest sample published on a watched topic has not been
    acknowledged by every monitor armed on it: a stop decided on a sample then lands before
    the next physics step, at the same simulated time on any host.

    Thread-safe: heartbeats come from the node's executor threads while the simulation thread
    asks what blocks it (an unguarded dict read beside a heartbeat's write killed the
    simulation thread of a campaign on a loaded host, 2026-12-24: "dictionary changed size
    during iteration").
    """

    def __init__(self, timeout=2.0, clock=time.monotonic):
        """``timeout`` [s wall]: a monitor silent for this long while armed is dropped."""
        self.timeout = float(timeout)
        self._clock = clock
        self._lock = threading.Lock()
        self._armed = {}
        self._published = {}

    def heartbeat(self, monitor, topic, stamp, armed):
        """Record that ``monitor`` has processed every sample of ``topic`` up to ``stamp``."""
        key = (monitor, topic)
        with self._lock:
            if armed:
                self._armed[key] = _Monitor(float(stamp), self._clock())
            else:
                self._armed.pop(key, None)

    def published(self, topic, stamp):
        """Record that a sample of ``topic`` stamped ``stamp`` was published."""
        with self._lock:
            self._published[topic] = float(stamp)

    @property
    def armed(self):
        """(monitor, topic) pairs currently armed."""
        with self._lock:
            return sorted(self._armed)

    def _blocking(self):
        return sorted(key for key, m in self._armed.items()
                      if m.stamp < self._published.get(key[1], -1.0) - 1e-9)

    def blocking(self):
        """Armed (monitor, topic) pairs that have not yet acknowledged their newest sample."""
        with self._lock:
            return self._blocking()

    def describe_blocking(self):
        """Return a text naming each blocking monitor, its newest acknowledgement and sample."""
        now = self._clock()
        with self._lock:
            return '; '.join(
                f"'{monitor}' on {topic}: acknowledged {self._armed[(monitor, topic)].stamp:.3f}"
                f' s ({now - self._armed[(monitor, topic)].wall:.3f} s ago), newest sample '
                f'{self._published.get(topic, float("nan")):.3f} s'
                for monitor, topic in self._blocking()) or 'nothing'

    def expire(self):
        """Drop and return the armed monitors whose last heartbeat is older than the timeout."""
        now = self._clock()
        with self._lock:
            stale = sorted(key for key, m in self._armed.items()
                           if now - m.wall > self.timeout)
            for key in stale:
                del self._armed[key]
        return stale
