"""A loopback stand-in for the gripper side of the Robotiq URCap socket, for tests.

It listens on ``host``:``port`` (default 63352, the URCap's port) and serves any number of
sequential or concurrent connections, each in its own thread, until :meth:`stop`. It speaks
exactly this subset of the URCap protocol (REAL_CELL.md, "The Robotiq URCap socket"):

- ``SET VAR value [VAR value ...]\\n`` with VAR in ACT, GTO, ATR, ADR, FOR, SPE, POS and
  integer values 0..255, answered by the three bytes ``ack`` (no newline). The whole SET is
  applied at once, in order.
- ``GET VAR\\n`` with VAR in ACT, GTO, STA, PRE, OBJ, FLT, POS, answered by ``VAR <int>\\n``;
  in the emergency-stop state by ``VAR ?\\n``.

Anything else is refused, and nothing of it applied; the stand-in's choice (the real URCap's
answer to an unknown variable is not documented in REAL_CELL.md) keeps the reply framing of the
request so the client's stream stays in step: a line starting with ``SET`` that names an
unknown or read-only variable, lacks a value or has one that is not an integer 0..255 is
answered by the three bytes ``nak``; any other line (a GET of an unknown variable, an unknown
command) by the line ``nak\\n``. A request line longer than 1 kB without a newline closes the
connection.

Behaviour behind the registers:

- ``SET ACT 1`` from ACT 0 starts the activation: STA reads 1 for ``activation_time`` seconds,
  then 3 (with ``refuse_activation`` it stays 1). ``SET ACT 0`` resets: ACT, GTO and STA read 0
  and an injected fault is cleared. The fingers do not move during activation.
- While active (STA 3) and not in emergency stop, a SET that leaves GTO at 1 and writes any of
  POS, SPE, FOR or GTO commands the gripper: ``gripper.command(width, speed, force)`` with the
  registers converted by the stand-in's own :class:`GripperCalibration` (the width clamped to
  its stroke). PRE echoes the last POS written. GTO 0 only records the bit.
- OBJ: 0 while GTO is 0 or the gripper reports ``moving``; 2 (1 when opening) when it stopped
  with ``object_detected``; else 3. POS: the gripper's width converted back to a register.
- ATR and ADR are stored and read back nowhere (no automatic release is simulated).
- :meth:`emergency_stop`: every GET answers ``?``; SETs are acknowledged and ignored.
  :meth:`clear_emergency_stop` brings the gripper back unpowered-then-powered: ACT, GTO and
  STA read 0 and it must be activated again.

Fault injection for tests: ``refuse_activation``, :meth:`emergency_stop`,
:meth:`inject_fault` (FLT reads the code), :meth:`drop_connections`, ``lag`` (seconds before
each reply) and :meth:`replace_replies` (every reply replaced by given bytes). Every request
line received is recorded in :attr:`requests`, in order of arrival. An exception raised by the
gripper object while serving a request closes that connection (as a crashed URCap would) and
is kept in :attr:`errors`, for the test to assert on.

``gripper`` is duck-typed: ``command(width_m, speed_mps, force_n)`` and ``state()`` ->
dict(width=m, moving=bool, object_detected=bool), as ``Cell.command_gripper`` and
``Cell.gripper_state`` of ur5_driver_sim/cell.py offer (an object with ``command_gripper`` and
``gripper_state`` instead, such as a ``Cell``, is used through those); :class:`KinematicGripper`
is a fast stand-in for the cell. A cell must be stepped by its owner meanwhile. Calls to the
gripper are serialized by ``gripper_lock`` (pass the lock that guards the cell's stepping).
"""

import math
import socket
import threading
import time

from ur5_driver_sim.robotiq_urcap import GripperCalibration, URCAP_PORT

SETTABLE = ('ACT', 'GTO', 'ATR', 'ADR', 'FOR', 'SPE', 'POS')
GETTABLE = ('ACT', 'GTO', 'STA', 'PRE', 'OBJ', 'FLT', 'POS')
_MAX_REQUEST = 1024
_TICK_S = 0.05          # how often blocked accept/recv calls look at the stop flag


class KinematicGripper:
    """A 2F-85 without physics: the fingers' opening moves at the commanded speed.

    Closing onto ``object_width`` (when set, and between the start and the target at the time
    of the command) the fingers stop there and report ``object_detected``. Ranges as the 2F-85
    datasheet: stroke 0..0.085 m, speed 0.020..0.150 m/s, force 20..235 N.
    """

    STROKE = (0.0, 0.085)
    SPEED = (0.020, 0.150)
    FORCE = (20.0, 235.0)

    def __init__(self, width=0.085, object_width=None, clock=time.monotonic):
        """Start at rest at ``width`` [m]."""
        self.object_width = object_width
        self.commands = []
        self._clock = clock
        self._lock = threading.Lock()
        self._start = float(width)
        self._t0 = clock()
        self._stop = float(width)
        self._target = float(width)
        self._speed = self.SPEED[1]
        self._force = self.FORCE[0]
        self._blocked = False

    def command(self, width_m, speed_mps, force_n):
        """Start moving toward ``width_m`` at ``speed_mps`` with ``force_n`` (non-blocking).

        Raises:
            ValueError: on a non-finite value or one outside the 2F-85's ranges.

        """
        for name, value, (lo, hi) in (('width', width_m, self.STROKE),
                                      ('speed', speed_mps, self.SPEED),
                                      ('force', force_n, self.FORCE)):
            value = float(value)
            if not (math.isfinite(value) and lo - 1e-12 <= value <= hi + 1e-12):
                raise ValueError(f'gripper {name} {value!r} outside [{lo:g}, {hi:g}]')
        with self._lock:
            now = self._clock()
            start = self._width_at(now)
            target = float(width_m)
            obj = self.object_width
            blocked = obj is not None and target < obj < start
            self._start, self._t0, self._target = start, now, target
            self._stop = float(obj) if blocked else target
            self._blocked = blocked
            self._speed, self._force = float(speed_mps), float(force_n)
            self.commands.append((target, float(speed_mps), float(force_n)))

    def _width_at(self, now):
        travel = self._speed * max(0.0, now - self._t0)
        distance = self._stop - self._start
        if travel >= abs(distance):
            return self._stop
        return self._start + math.copysign(travel, distance)

    def state(self):
        """Return dict(width, target, moving, object_detected, force)."""
        with self._lock:
            width = self._width_at(self._clock())
            moving = width != self._stop
            return dict(width=width, target=self._target, moving=moving,
                        object_detected=(not moving) and self._blocked, force=self._force)


class RobotiqStandin:
    """Serves the URCap socket's subset (module docstring) on ``host``:``port``."""

    def __init__(self, host, gripper, port=URCAP_PORT, activation_time=0.3,
                 refuse_activation=False, lag=0.0, calibration=None, gripper_lock=None,
                 max_connections=16):
        """Prepare the server; :meth:`start` binds and listens."""
        self.host = host
        self.port = int(port)
        self.gripper = gripper
        # A Cell offers the same two calls as command_gripper / gripper_state.
        self._gripper_command = getattr(gripper, 'command', None) or gripper.command_gripper
        self._gripper_state = getattr(gripper, 'state', None) or gripper.gripper_state
        self.activation_time = float(activation_time)
        self.refuse_activation = bool(refuse_activation)
        self.lag = float(lag)
        self.calibration = calibration if calibration is not None else GripperCalibration()
        self.max_connections = int(max_connections)
        self._gripper_lock = gripper_lock if gripper_lock is not None else threading.Lock()
        self._lock = threading.RLock()
        self._stopping = threading.Event()
        self._listener = None
        self._threads = []
        self._conns = set()
        self._requests = []
        self._replace = None
        self._estop = False
        self._regs = dict(ACT=0, GTO=0, ATR=0, ADR=0, FOR=0, SPE=0, POS=0, PRE=0, STA=0,
                          FLT=0)
        self._activated_at = None
        self._closing = False
        self.errors = []

    # --- lifecycle ----------------------------------------------------------------------

    def start(self):
        """Bind (SO_REUSEADDR), listen and serve in background threads; return self."""
        if self._listener is not None:
            return self
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((self.host, self.port))
            listener.listen(self.max_connections)
        except OSError:
            listener.close()
            raise
        listener.settimeout(_TICK_S)
        self._stopping.clear()
        self._listener = listener
        thread = threading.Thread(target=self._accept_loop, name='robotiq-standin-accept',
                                  daemon=True)
        self._threads.append(thread)
        thread.start()
        return self

    def stop(self, timeout=2.0):
        """Stop serving: close the listener and every connection, join the threads."""
        with self._lock:
            self._stopping.set()
            threads = list(self._threads)
        self.drop_connections()
        deadline = time.monotonic() + timeout
        for thread in threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        self._threads = [t for t in self._threads if t.is_alive()]
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def __enter__(self):
        """Start serving."""
        return self.start()

    def __exit__(self, *exc):
        """Stop serving."""
        self.stop()

    @property
    def threads_alive(self):
        """Return how many of the stand-in's threads still run."""
        return sum(t.is_alive() for t in self._threads)

    def _accept_loop(self):
        while not self._stopping.is_set():
            try:
                conn, _ = self._listener.accept()
            except socket.timeout:
                continue
            except OSError:
                break
            with self._lock:
                if self._stopping.is_set() or len(self._conns) >= self.max_connections:
                    conn.close()
                    continue
                self._conns.add(conn)
                conn.settimeout(_TICK_S)
                thread = threading.Thread(target=self._serve, args=(conn,),
                                          name='robotiq-standin-conn', daemon=True)
                self._threads = [t for t in self._threads if t.is_alive()] + [thread]
                thread.start()

    def _serve(self, conn):
        buf = b''
        try:
            while not self._stopping.is_set():
                try:
                    data = conn.recv(4096)
                except socket.timeout:
                    continue
                if not data:
                    break
                buf += data
                while b'\n' in buf:
                    line, buf = buf.split(b'\n', 1)
                    reply = self._handle(line.decode('ascii', errors='replace').rstrip('\r'))
                    if self.lag > 0.0 and self._stopping.wait(self.lag):
                        return
                    with self._lock:
                        if self._replace is not None:
                            reply = self._replace
                    conn.sendall(reply)
                if len(buf) > _MAX_REQUEST:
                    break
        except OSError:
            pass
        except Exception as exc:  # noqa: B902 - a broken gripper object ends the connection
            with self._lock:
                self.errors.append(exc)
        finally:
            with self._lock:
                self._conns.discard(conn)
            conn.close()

    # --- fault injection ----------------------------------------------------------------

    def emergency_stop(self):
        """Enter the emergency-stop state: every GET answers ``?``, SETs are ignored."""
        with self._lock:
            self._estop = True

    def clear_emergency_stop(self):
        """Leave the emergency stop as a re-powered gripper: ACT, GTO and STA read 0."""
        with self._lock:
            self._estop = False
            self._regs.update(ACT=0, GTO=0, STA=0, FLT=0)
            self._activated_at = None

    def inject_fault(self, code):
        """Make FLT read ``code`` (0 clears) until the next reset (SET ACT 0)."""
        with self._lock:
            self._regs['FLT'] = int(code)

    def drop_connections(self):
        """Shut down every client connection (the serving threads close them)."""
        with self._lock:
            conns = list(self._conns)
        for conn in conns:
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def replace_replies(self, reply):
        """Answer every request with the bytes ``reply`` from now on (None: normal replies)."""
        with self._lock:
            self._replace = None if reply is None else bytes(reply)

    @property
    def requests(self):
        """Return a copy of the request lines received so far, in order of arrival."""
        with self._lock:
            return list(self._requests)

    def clear_requests(self):
        """Forget the recorded request lines."""
        with self._lock:
            self._requests.clear()

    # --- the protocol -------------------------------------------------------------------

    def _handle(self, line):
        with self._lock:
            self._requests.append(line)
            words = line.split(' ')
            if words[0] == 'SET':
                pairs = self._parse_set(words[1:])
                if pairs is None:
                    return b'nak'
                if not self._estop:
                    self._apply(pairs)
                return b'ack'
            if words[0] == 'GET' and len(words) == 2 and words[1] in GETTABLE:
                var = words[1]
                if self._estop:
                    return f'{var} ?\n'.encode('ascii')
                return f'{var} {self._read(var)}\n'.encode('ascii')
            return b'nak\n'

    @staticmethod
    def _parse_set(words):
        if not words or len(words) % 2:
            return None
        pairs = []
        for var, value in zip(words[::2], words[1::2]):
            if var not in SETTABLE or not value.isdigit() or int(value) > 255:
                return None
            pairs.append((var, int(value)))
        return pairs

    def _apply(self, pairs):
        regs = self._regs
        motion = False
        for var, value in pairs:
            if var == 'ACT':
                if value == 0:
                    regs.update(ACT=0, GTO=0, STA=0, FLT=0)
                    self._activated_at = None
                elif regs['ACT'] == 0:
                    regs.update(ACT=1, STA=1)
                    self._activated_at = time.monotonic()
                continue
            regs[var] = value
            if var == 'POS':
                regs['PRE'] = value
            motion = motion or var in ('POS', 'SPE', 'FOR', 'GTO')
        if motion and regs['GTO'] == 1 and self._read('STA') == 3:
            self._command()

    def _command(self):
        cal = self.calibration
        lo, hi = cal.width_closed, cal.width_open
        width = min(hi, max(lo, cal.position_to_width(self._regs['POS'])))
        speed = cal.register_to_speed(self._regs['SPE'])
        force = cal.register_to_force(self._regs['FOR'])
        with self._gripper_lock:
            before = float(self._gripper_state()['width'])
            self._gripper_command(width, speed, force)
        self._closing = width < before

    def _read(self, var):
        regs = self._regs
        if var == 'STA':
            if (regs['STA'] == 1 and not self.refuse_activation and
                    time.monotonic() - self._activated_at >= self.activation_time):
                regs['STA'] = 3
            return regs['STA']
        if var == 'POS':
            return self._gripper_position()
        if var == 'OBJ':
            if regs['GTO'] == 0 or self._read('STA') != 3:
                return 0
            with self._gripper_lock:
                state = self._gripper_state()
            if state['moving']:
                return 0
            if state['object_detected']:
                return 2 if self._closing else 1
            return 3
        return regs[var]

    def _gripper_position(self):
        cal = self.calibration
        with self._gripper_lock:
            width = float(self._gripper_state()['width'])
        return cal.width_to_position(min(cal.width_open, max(cal.width_closed, width)))
