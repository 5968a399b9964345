"""Client of the Robotiq 2F-85 URCap socket on a UR controller (stdlib only, no rclpy).

The Robotiq Grippers URCap serves the gripper's registers on TCP port 63352 of the UR
controller as a line protocol (see /work/shared/REAL_CELL.md, "The Robotiq URCap socket"):

- ``SET VAR value [VAR value ...]\\n`` is answered by exactly the three bytes ``ack``;
- ``GET VAR\\n`` is answered by ``VAR <int>\\n``; the value ``?`` means the gripper is in an
  emergency-stop state.

Writable: ACT, GTO, ATR, ADR, FOR, SPE, POS. Readable: ACT, GTO, STA (0 reset, 1 activating,
3 active), PRE (requested position echoed), OBJ (0 moving, 1 or 2 stopped on an object, 3 at
the requested position), FLT (fault), POS. Every register holds 0..255; POS 0 is fully open.

The client never blocks forever: every receive runs under the exchange's timeout. After a
timeout, a malformed reply or a dropped connection the socket is closed (a late reply would
otherwise be read as the answer to the next request) and the error says to reconnect. A
``nak`` (the answer of the test stand-in, ``test/robotiq_standin.py``, to a variable it does
not know) keeps the stream in step, so the connection stays open.
"""

import dataclasses
import math
import operator
import re
import socket
import threading
import time

URCAP_PORT = 63352
"""The URCap's TCP port on the UR controller (REAL_CELL.md, "The Robotiq URCap socket")."""

WRITABLE = ('ACT', 'GTO', 'ATR', 'ADR', 'FOR', 'SPE', 'POS')
"""Registers the URCap accepts in a SET (REAL_CELL.md)."""

READABLE = ('ACT', 'GTO', 'STA', 'PRE', 'OBJ', 'FLT', 'POS')
"""Registers the URCap answers in a GET (REAL_CELL.md)."""

STA_RESET, STA_ACTIVATING, STA_ACTIVE = 0, 1, 3
OBJ_MOVING, OBJ_AT_POSITION = 0, 3
OBJ_ON_OBJECT = (1, 2)

# gFLT codes, Robotiq 2F-85 instruction manual, section "Gripper status" (fault status).
FAULTS = {
    0x05: 'action delayed: the (re)activation must complete first',
    0x07: 'the activation bit must be set before the action',
    0x08: 'maximum operating temperature exceeded: let the gripper cool down',
    0x09: 'no communication for at least 1 s',
    0x0A: 'under minimum operating voltage',
    0x0B: 'automatic release in progress',
    0x0C: 'internal fault: contact Robotiq support',
    0x0D: 'activation fault: check nothing obstructs the fingers',
    0x0E: 'overcurrent triggered',
    0x0F: 'automatic release completed',
}

_NAME = re.compile(r'[A-Z]{3}')
_MAX_LINE = 64          # a reply is 'VAR 255\n' (8 bytes); anything much longer is garbage
_POLL_S = 0.02


class GripperError(Exception):
    """The gripper or its URCap socket failed; the message says what to check."""


def _finite(name, value, unit):
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'gripper {name} must be a number, got {value!r}') from None
    if not math.isfinite(value):
        raise ValueError(f'gripper {name} must be finite, got {value!r} {unit}')
    return value


def _in_range(name, value, lo, hi, unit):
    value = _finite(name, value, unit)
    eps = 1e-9 * max(1.0, abs(lo), abs(hi))
    if value < lo - eps:
        raise ValueError(f'gripper {name} {value!r} {unit} below the limit {lo:g} {unit}')
    if value > hi + eps:
        raise ValueError(f'gripper {name} {value!r} {unit} above the limit {hi:g} {unit}')
    return min(max(value, lo), hi)


def _register(name, value):
    try:
        value = operator.index(value)
    except TypeError:
        raise ValueError(f'{name} must be an integer register value, got {value!r}') from None
    if not 0 <= value <= 255:
        raise ValueError(f'{name} {value} outside the register range 0..255')
    return value


def _to_register(value, lo, hi):
    return min(255, max(0, int(round((value - lo) / (hi - lo) * 255.0))))


@dataclasses.dataclass
class GripperCalibration:
    """Conversion between SI units and the 2F-85's 0..255 registers.

    Width is linear between two calibrated points: register ``position_open`` at
    ``width_open`` and ``position_closed`` at ``width_closed``. The defaults are the nominal
    ones of the Robotiq 2F-85 instruction manual (POS 0 fully open at 85 mm, POS 255 fully
    closed); a real gripper is calibrated, e.g. its fingers touch near POS 227, which then is
    ``position_closed`` with ``width_closed`` 0.0. Positions past ``position_closed``
    extrapolate (a slightly negative width: the pads squeezed past the calibrated point).

    Speed SPE 0..255 maps linearly onto ``speed_min``..``speed_max`` (0.020..0.150 m/s) and
    force FOR 0..255 onto ``force_min``..``force_max`` (20..235 N): the ranges of the Robotiq
    2F-85 datasheet.
    """

    position_open: int = 0
    width_open: float = 0.085
    position_closed: int = 255
    width_closed: float = 0.0
    speed_min: float = 0.020
    speed_max: float = 0.150
    force_min: float = 20.0
    force_max: float = 235.0

    def __post_init__(self):
        """Refuse a calibration that is not a usable linear map."""
        self.position_open = _register('position_open', self.position_open)
        self.position_closed = _register('position_closed', self.position_closed)
        if self.position_closed <= self.position_open:
            raise ValueError(f'position_closed {self.position_closed} must be above '
                             f'position_open {self.position_open} (POS 0 is open)')
        for name in ('width_open', 'width_closed', 'speed_min', 'speed_max', 'force_min',
                     'force_max'):
            setattr(self, name, _finite(name, getattr(self, name), ''))
        if not self.width_open > self.width_closed:
            raise ValueError(f'width_open {self.width_open} m must exceed width_closed '
                             f'{self.width_closed} m')
        if not 0.0 < self.speed_min < self.speed_max:
            raise ValueError(f'speed range [{self.speed_min}, {self.speed_max}] m/s must be '
                             'positive and increasing')
        if not 0.0 < self.force_min < self.force_max:
            raise ValueError(f'force range [{self.force_min}, {self.force_max}] N must be '
                             'positive and increasing')

    def width_to_position(self, width):
        """Return the POS register [0..255] for an opening ``width`` [m] (rounded, clamped).

        Raises:
            ValueError: on a non-finite width or one outside [width_closed, width_open].

        """
        width = _in_range('width', width, self.width_closed, self.width_open, 'm')
        fraction = (width - self.width_open) / (self.width_closed - self.width_open)
        p = self.position_open + fraction * (self.position_closed - self.position_open)
        return min(255, max(0, int(round(p))))

    def position_to_width(self, position):
        """Return the opening width [m] of the POS register value ``position`` (linear)."""
        position = _register('position', position)
        slope = (self.width_closed - self.width_open) / (self.position_closed -
                                                         self.position_open)
        return self.width_open + (position - self.position_open) * slope

    def speed_to_register(self, speed):
        """Return the SPE register for a finger ``speed`` [m/s] (rounded).

        Raises:
            ValueError: on a non-finite speed or one outside [speed_min, speed_max].

        """
        speed = _in_range('speed', speed, self.speed_min, self.speed_max, 'm/s')
        return _to_register(speed, self.speed_min, self.speed_max)

    def register_to_speed(self, register):
        """Return the finger speed [m/s] of an SPE register value."""
        register = _register('SPE', register)
        return self.speed_min + register / 255.0 * (self.speed_max - self.speed_min)

    def force_to_register(self, force):
        """Return the FOR register for a grip ``force`` [N] (rounded).

        Raises:
            ValueError: on a non-finite force or one outside [force_min, force_max].

        """
        force = _in_range('force', force, self.force_min, self.force_max, 'N')
        return _to_register(force, self.force_min, self.force_max)

    def register_to_force(self, register):
        """Return the grip force [N] of a FOR register value."""
        register = _register('FOR', register)
        return self.force_min + register / 255.0 * (self.force_max - self.force_min)


@dataclasses.dataclass(frozen=True)
class GripperMove:
    """Outcome of :meth:`RobotiqUrcapClient.move`.

    ``width`` [m] is where the fingers stopped (from the POS read back), ``position`` that
    POS register, ``object_detected`` whether they stopped on an object (OBJ 1 or 2).
    """

    width: float
    object_detected: bool
    position: int


def _fault_text(code):
    meaning = FAULTS.get(code, 'see the fault table of the 2F-85 instruction manual')
    return f'FLT {code} (0x{code:02X}: {meaning})'


class RobotiqUrcapClient:
    """Blocking, thread-safe client of the Robotiq URCap socket.

    One lock guards each request/reply exchange, so threads may share a client; sequences
    (:meth:`activate`, :meth:`move`) are not atomic with respect to each other.
    """

    def __init__(self, host, port=URCAP_PORT, timeout=2.0, calibration=None):
        """Prepare a client of ``host``:``port``; :meth:`connect` opens the socket.

        ``timeout`` [s] bounds connecting and every request/reply exchange.
        """
        timeout = float(timeout)
        if not (math.isfinite(timeout) and timeout > 0.0):
            raise ValueError(f'timeout must be a positive number of seconds, got {timeout}')
        self.host = str(host)
        self.port = int(port)
        self.timeout = timeout
        self.calibration = calibration if calibration is not None else GripperCalibration()
        self._lock = threading.Lock()
        self._sock = None

    @property
    def address(self):
        """Return 'host:port' of the URCap."""
        return f'{self.host}:{self.port}'

    def __enter__(self):
        """Connect; the context closes the socket."""
        self.connect()
        return self

    def __exit__(self, *exc):
        """Close the socket."""
        self.close()

    def connect(self):
        """Open the socket (no-op when open).

        Raises:
            GripperError: the URCap cannot be reached.

        """
        with self._lock:
            if self._sock is not None:
                return
            try:
                sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
            except OSError as exc:
                raise GripperError(
                    f'cannot reach the gripper URCap at {self.address}: {exc}: check the '
                    'controller is on the network and the Robotiq Grippers URCap is '
                    'installed') from exc
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sock = sock

    def close(self):
        """Close the socket (no-op when closed)."""
        with self._lock:
            self._drop()

    @property
    def connected(self):
        """Whether the socket is open (as far as the client knows)."""
        return self._sock is not None

    def _drop(self):
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
            self._sock = None

    # --- one exchange -------------------------------------------------------------------

    def _recv(self, deadline, limit):
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            raise TimeoutError
        self._sock.settimeout(remaining)
        data = self._sock.recv(limit)
        if not data:
            raise ConnectionAbortedError('closed by the URCap')
        return data

    def _exchange(self, request, is_set):
        """Send ``request`` and return the raw reply (3 bytes for a SET, a line for a GET)."""
        text = request.strip()
        with self._lock:
            if self._sock is None:
                raise GripperError(f'not connected to the gripper URCap at {self.address}: '
                                   'call connect() first')
            deadline = time.monotonic() + self.timeout
            buf = b''
            try:
                self._sock.sendall(request.encode('ascii'))
                if is_set:
                    while len(buf) < 3 and b'\n' not in buf:
                        buf += self._recv(deadline, 3 - len(buf))
                else:
                    while b'\n' not in buf:
                        if len(buf) > _MAX_LINE:
                            self._drop()
                            raise GripperError(
                                f'malformed reply from the gripper URCap at {self.address} to '
                                f'{text!r}: {buf[:_MAX_LINE]!r}... (no newline): reconnect')
                        buf += self._recv(deadline, _MAX_LINE)
            except TimeoutError:
                self._drop()
                raise GripperError(
                    f'no reply from the gripper URCap at {self.address} within '
                    f'{self.timeout:g} s to {text!r} (got {buf!r}): check the controller '
                    'and the URCap; reconnect with connect()') from None
            except OSError as exc:
                self._drop()
                raise GripperError(
                    f'connection to the gripper URCap at {self.address} lost during {text!r}: '
                    f'{exc}: reconnect with connect()') from exc
            if not is_set and not buf.endswith(b'\n'):
                self._drop()
                raise GripperError(
                    f'malformed reply from the gripper URCap at {self.address} to {text!r}: '
                    f'{buf!r} (bytes after the line): reconnect with connect()')
            if is_set and buf not in (b'ack', b'nak'):
                self._drop()
                raise GripperError(
                    f'malformed reply from the gripper URCap at {self.address} to {text!r}: '
                    f"{buf!r} instead of b'ack': reconnect with connect()")
            return buf

    def get(self, var):
        """Return the register ``var`` (e.g. 'STA') as an int.

        Raises:
            GripperError: on the emergency-stop answer ``?``, a refused or malformed reply, a
                timeout or a dropped connection.

        """
        var = self._name(var)
        reply = self._exchange(f'GET {var}\n', is_set=False)
        line = reply.decode('ascii', errors='replace').rstrip('\n').rstrip('\r')
        if line == 'nak':
            raise GripperError(f'the gripper URCap at {self.address} refused GET {var} '
                               f'(answered nak): {var} is not a register it serves; readable: '
                               f'{", ".join(READABLE)}')
        parts = line.split(' ')
        if len(parts) != 2 or parts[0] != var:
            self.close()
            raise GripperError(f'malformed reply from the gripper URCap at {self.address} to '
                               f"GET {var}: {reply!r} instead of b'{var} <int>\\n': reconnect")
        if parts[1] == '?':
            raise GripperError(f'the gripper is in an emergency-stop state (the URCap at '
                               f'{self.address} answered {var} ?): release the robot\'s '
                               'emergency stop, then activate() the gripper again')
        if not re.fullmatch(r'[0-9]{1,3}', parts[1]) or int(parts[1]) > 255:
            self.close()
            raise GripperError(f'malformed reply from the gripper URCap at {self.address} to '
                               f'GET {var}: {reply!r} (value not in 0..255): reconnect')
        return int(parts[1])

    def set(self, **variables):
        """Write registers in one request, in the order given: ``set(POS=128, GTO=1)``.

        Raises:
            ValueError: on a bad name or a value outside 0..255 (nothing is sent).
            GripperError: when the URCap does not answer ``ack``, times out or drops.

        """
        if not variables:
            raise ValueError('set() needs at least one register, e.g. set(ACT=1)')
        fields = []
        for var, value in variables.items():
            fields.append(f'{self._name(var)} {_register(var, value)}')
        request = 'SET ' + ' '.join(fields)
        if self._exchange(request + '\n', is_set=True) == b'nak':
            raise GripperError(f'the gripper URCap at {self.address} refused {request!r} '
                               f'(answered nak): writable registers are {", ".join(WRITABLE)}')

    @staticmethod
    def _name(var):
        if not isinstance(var, str) or not _NAME.fullmatch(var):
            raise ValueError(f'register name must be three capital letters, got {var!r}')
        return var

    # --- sequences ----------------------------------------------------------------------

    def _wait(self, names, done, deadline, describe, check_fault=False):
        """Poll ``names`` every ~20 ms until ``done(values)``; raise ``describe(values)``."""
        while True:
            values = {name: self.get(name) for name in names}
            if check_fault:
                fault = self.get('FLT')
                if fault != 0:
                    raise GripperError(f'gripper fault {_fault_text(fault)}')
            if done(values):
                return values
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                raise GripperError(describe(values))
            time.sleep(min(_POLL_S, remaining))

    def is_active(self):
        """Return whether the gripper is activated (STA 3 and ACT 1)."""
        return self.get('STA') == STA_ACTIVE and self.get('ACT') == 1

    def activate(self, timeout=5.0, force=False):
        """Activate the gripper; skip when already active unless ``force``.

        The sequence of REAL_CELL.md: SET ACT 0, SET ATR 0, wait until ACT and STA read 0,
        SET ACT 1, wait until ACT reads 1 and STA 3, all within ``timeout`` seconds.

        Raises:
            GripperError: the reset or the activation did not complete within ``timeout``.

        """
        deadline = time.monotonic() + float(timeout)
        if not force and self.is_active():
            return
        self.set(ACT=0)
        self.set(ATR=0)
        self._wait(('ACT', 'STA'), lambda v: v['ACT'] == 0 and v['STA'] == STA_RESET,
                   deadline,
                   lambda v: f'gripper did not reset within {timeout:g} s of SET ACT 0 (ACT '
                             f'stayed {v["ACT"]}, STA {v["STA"]}): check the gripper is '
                             'powered and its cable is plugged into the tool flange')
        self.set(ACT=1)

        def not_active(v):
            fault = self.get('FLT')
            hint = f', {_fault_text(fault)}' if fault else ''
            return (f'gripper did not activate within {timeout:g} s (STA stayed {v["STA"]}, '
                    f'ACT {v["ACT"]}{hint}): check the URCap is installed and the gripper is '
                    'powered, and that nothing blocks the fingers')

        self._wait(('ACT', 'STA'), lambda v: v['ACT'] == 1 and v['STA'] == STA_ACTIVE,
                   deadline, not_active)

    def move(self, width, speed, force, timeout=5.0):
        """Move the fingers to ``width`` [m] at ``speed`` [m/s] with ``force`` [N]; block.

        SET POS p SPE s FOR f GTO 1, wait until PRE reads p, wait until OBJ is not 0 (the
        fingers stopped), read POS.

        Raises:
            ValueError: on a width, speed or force outside the calibration (nothing is sent).
            GripperError: when the gripper is not active, reports a fault, or a wait timed
                out.

        """
        cal = self.calibration
        p = cal.width_to_position(width)
        s = cal.speed_to_register(speed)
        f = cal.force_to_register(force)
        sta = self.get('STA')
        if sta != STA_ACTIVE:
            raise GripperError(f'gripper is not active (STA {sta}, 3 = active): call '
                               'activate() before move()')
        deadline = time.monotonic() + float(timeout)
        self.set(POS=p, SPE=s, FOR=f, GTO=1)
        self._wait(('PRE',), lambda v: v['PRE'] == p, deadline,
                   lambda v: f'gripper did not take the request within {timeout:g} s: PRE '
                             f'stayed {v["PRE"]}, waiting for {p} (width {width:g} m)',
                   check_fault=True)
        values = self._wait(('OBJ',), lambda v: v['OBJ'] != OBJ_MOVING, deadline,
                            lambda v: f'gripper fingers did not stop within {timeout:g} s of '
                                      f'the move to POS {p} (width {width:g} m): OBJ stayed 0 '
                                      '(moving); allow more time or a higher speed',
                            check_fault=True)
        position = self.get('POS')
        return GripperMove(width=cal.position_to_width(position),
                           object_detected=values['OBJ'] in OBJ_ON_OBJECT, position=position)

    def status(self):
        """Return dict(STA, OBJ, FLT, POS, PRE) read from the gripper."""
        return {name: self.get(name) for name in ('STA', 'OBJ', 'FLT', 'POS', 'PRE')}
