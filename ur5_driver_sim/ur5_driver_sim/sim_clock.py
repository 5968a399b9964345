"""Pacing of simulated time against the wall clock, the lockstep gate and the workflow's
hold (no rclpy).

Stop loops cross processes: a monitor reads ``/ur5/wrench`` or a DIGIT image, decides, and
calls ``/ur5/stop``. If the simulation ran ahead freely, the simulated time between a contact
and the stop would grow with the host's load and the real-time factor. The gate prevents
that: while a monitor is armed, the simulation does not advance past the newest sample that
every armed monitor has confirmed processing, so a stop lands after the same simulated time
on any host. A monitor that falls silent while armed would hold the
simulation forever; after ``timeout`` seconds of wall time it is reported, so the bridge can
stop the arm and drop it.
"""

import collections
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

    def reanchor(self):
        """Start pacing afresh from the next ``wait`` (after a hold: do not sprint to make up
        the wall time it took)."""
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
        self._releases = collections.Counter()   # monitor -> disarms of an armed topic

    def heartbeat(self, monitor, topic, stamp, armed):
        """Record that ``monitor`` has processed every sample of ``topic`` up to ``stamp``."""
        key = (monitor, topic)
        with self._lock:
            if armed:
                self._armed[key] = _Monitor(float(stamp), self._clock())
            elif self._armed.pop(key, None) is not None:
                self._releases[monitor] += 1

    def is_armed(self, monitor):
        """Whether ``monitor`` is armed on any topic."""
        with self._lock:
            return any(key[0] == monitor for key in self._armed)

    def releases(self, monitor):
        """How many times ``monitor`` has disarmed a topic it was armed on (only grows)."""
        with self._lock:
            return self._releases[monitor]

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


class Advance:
    """What one ``/sim/advance`` waits for (see ``TimeHold``).

    ``seconds``: until simulated time ``end`` (``start`` + seconds); ``digit_frames``: until
    that many more ticks have published the DIGIT frames; ``monitor``: until it has disarmed
    a topic more often than ``releases`` (its count when the advance began).
    """

    def __init__(self, start, seconds=0.0, digit_frames=0, monitor='', releases=0):
        self.end = start + seconds
        self.frames_left = int(digit_frames)
        self.monitor = monitor
        self.releases = releases
        self.done = threading.Event()
        self.stamp = None          # simulated time at which it ended

    def met(self, now, releases):
        """Whether every condition holds at simulated time ``now``."""
        return (now >= self.end - 1e-9 and self.frames_left <= 0
                and (not self.monitor or releases > self.releases))


class TimeHold:
    """Whether simulated time is held for a client between its commands.

    A client (the orchestrator, for the length of a trial) enables the hold; from then the
    simulation steps only while a command runs: a move, a gripper command, an ``Advance``. It
    is held at once when enabled with nothing running and again on the tick the last running
    command ends, so that what the client does between commands (detecting, planning,
    deciding, its middleware's latency) takes no simulated time: where a trial is in
    simulated time at each step is then the same on any host and at any real-time factor.
    Disabled, time runs free (every command still counts, so enabling in the middle of a
    move holds at its end).

    Not thread-safe by itself: the bridge calls it under its cell lock.
    """

    def __init__(self, timeout=30.0, clock=time.monotonic):
        """``timeout`` [s wall]: held this long with no command, the hold is dropped (its
        client is gone: the simulation must not stay frozen for everyone else)."""
        self.timeout = float(timeout)
        self._clock = clock
        self.enabled = False
        self._running = 0
        self._held_since = None        # wall time the current hold began, or None
        self.advance = None

    @property
    def held(self):
        """Whether the simulation must not step now."""
        return self._held_since is not None

    def enable(self, on):
        """Enable (hold now if nothing runs) or disable (run free) the hold."""
        self.enabled = bool(on)
        if self.enabled and self._running == 0:
            self._hold()
        elif not self.enabled:
            self._held_since = None

    def started(self):
        """A command starts: time runs while it does."""
        self._running += 1
        self._held_since = None

    def ended(self):
        """A command ended on this tick: hold here when enabled and nothing else runs."""
        self._running = max(0, self._running - 1)
        if self.enabled and self._running == 0:
            self._hold()

    def _hold(self):
        if self._held_since is None:
            self._held_since = self._clock()

    def begin_advance(self, advance):
        """Run until ``advance`` is met (``check_advance``); False when one already runs."""
        if self.advance is not None:
            return False
        self.advance = advance
        self.started()
        return True

    def check_advance(self, now, releases):
        """End the running advance if it is met at ``now`` (``releases`` of its monitor);
        return it when it ended."""
        advance = self.advance
        if advance is None or not advance.met(now, releases):
            return None
        self.advance = None
        advance.stamp = now
        self.ended()
        advance.done.set()
        return advance

    def abandon_advance(self):
        """Drop the running advance unmet (its caller gave up); return it, or None."""
        advance, self.advance = self.advance, None
        if advance is not None:
            self.ended()
        return advance

    def expired(self):
        """Whether the hold has lasted longer than the timeout; disables it if so."""
        if self._held_since is None or self._clock() - self._held_since <= self.timeout:
            return False
        self.enable(False)
        return True
