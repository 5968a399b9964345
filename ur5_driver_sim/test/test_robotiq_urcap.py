"""The Robotiq URCap client against its loopback stand-in (no robot, no simulator, fast)."""

import errno
import itertools
import math
import socket
import threading
import time

import pytest

from robotiq_standin import KinematicGripper, RobotiqStandin
from ur5_driver_sim.robotiq_urcap import GripperCalibration, GripperError, GripperMove
from ur5_driver_sim.robotiq_urcap import RobotiqUrcapClient, URCAP_PORT

STEP = 0.085 / 255          # one POS register of the nominal calibration [m]
_hosts = itertools.count(61)


def _free_host():
    """Return a loopback address whose port 63352 is free (127.0.0.61, .62, ...)."""
    for n in _hosts:
        if n > 250:
            break
        host = f'127.0.0.{n}'
        probe = socket.socket()
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, URCAP_PORT))
            return host
        except OSError as exc:
            if exc.errno != errno.EADDRINUSE:
                raise
        finally:
            probe.close()
    raise RuntimeError('no free loopback address for the URCap stand-in')


@pytest.fixture
def cell():
    """Yield a function that starts a stand-in (on its own address) and a connected client."""
    started = []

    def make(activation_time=0.05, timeout=1.0, gripper=None, **options):
        gripper = gripper if gripper is not None else KinematicGripper()
        standin = RobotiqStandin(_free_host(), gripper, activation_time=activation_time,
                                 **options).start()
        client = RobotiqUrcapClient(standin.host, timeout=timeout)
        started.append((standin, client))
        client.connect()
        return standin, client, gripper

    yield make
    for standin, client in started:
        client.close()
        standin.stop()
        assert standin.threads_alive == 0
        assert standin.errors == []


# --- calibration ------------------------------------------------------------------------

def test_nominal_calibration_round_trip():
    cal = GripperCalibration()
    assert cal.width_to_position(0.085) == 0
    assert cal.width_to_position(0.0) == 255
    assert cal.width_to_position(0.0425) == 128
    assert cal.position_to_width(0) == pytest.approx(0.085)
    assert cal.position_to_width(255) == pytest.approx(0.0)
    for width in (0.0, 0.0123, 0.04, 0.0789, 0.085):
        back = cal.position_to_width(cal.width_to_position(width))
        assert abs(back - width) <= STEP / 2 + 1e-12
    for p in (0, 1, 100, 227, 255):
        assert cal.width_to_position(cal.position_to_width(p)) == p


def test_calibrated_closed_point():
    cal = GripperCalibration(position_open=3, width_open=0.085, position_closed=227,
                             width_closed=0.0)
    assert cal.width_to_position(0.0) == 227
    assert cal.width_to_position(0.085) == 3
    assert cal.position_to_width(227) == pytest.approx(0.0)
    assert cal.position_to_width(115) == pytest.approx(0.0425)
    assert cal.position_to_width(255) < 0.0      # past the calibrated point: extrapolated


def test_speed_and_force_registers():
    cal = GripperCalibration()
    assert cal.speed_to_register(0.020) == 0
    assert cal.speed_to_register(0.150) == 255
    assert cal.speed_to_register(0.085) == 128
    assert cal.force_to_register(20.0) == 0
    assert cal.force_to_register(235.0) == 255
    assert cal.force_to_register(127.5) == 128
    assert cal.register_to_speed(255) == pytest.approx(0.150)
    assert cal.register_to_force(0) == pytest.approx(20.0)
    for v in (0.03, 0.1, 0.149):
        assert cal.register_to_speed(cal.speed_to_register(v)) == pytest.approx(
            v, abs=0.13 / 255 / 2 + 1e-12)


@pytest.mark.parametrize('call, value, limit', [
    ('width_to_position', -0.001, '0 m'),
    ('width_to_position', 0.0851, '0.085 m'),
    ('width_to_position', math.nan, 'finite'),
    ('speed_to_register', 0.019, '0.02 m/s'),
    ('speed_to_register', 0.2, '0.15 m/s'),
    ('speed_to_register', math.inf, 'finite'),
    ('force_to_register', 19.0, '20 N'),
    ('force_to_register', 236.0, '235 N'),
    ('force_to_register', math.nan, 'finite'),
    ('position_to_width', 256, '0..255'),
    ('position_to_width', -1, '0..255'),
])
def test_out_of_range_is_refused_naming_the_limit(call, value, limit):
    with pytest.raises(ValueError, match=limit.replace('.', r'\.')):
        getattr(GripperCalibration(), call)(value)


def test_unusable_calibration_is_refused():
    with pytest.raises(ValueError, match='position_closed'):
        GripperCalibration(position_open=10, position_closed=10)
    with pytest.raises(ValueError, match='width_open'):
        GripperCalibration(width_open=0.0, width_closed=0.01)
    with pytest.raises(ValueError, match='position_closed 300'):
        GripperCalibration(position_closed=300)


# --- activation -------------------------------------------------------------------------

def test_activation_sequence_as_the_gripper_saw_it(cell):
    standin, client, _ = cell(activation_time=0.3)
    start = time.monotonic()
    client.activate()
    elapsed = time.monotonic() - start
    assert 0.3 <= elapsed < 1.0
    seen = standin.requests
    sets = [line for line in seen if line.startswith('SET')]
    assert sets == ['SET ACT 0', 'SET ATR 0', 'SET ACT 1']
    reset, activate = seen.index('SET ATR 0'), seen.index('SET ACT 1')
    assert {'GET ACT', 'GET STA'} <= set(seen[reset + 1:activate])
    polls = [line for line in seen[activate + 1:] if line == 'GET STA']
    assert 5 <= len(polls) <= 40          # ~20 ms polls over the 0.3 s of activation
    assert client.is_active()
    assert client.get('STA') == 3 and client.get('ACT') == 1

    standin.clear_requests()
    client.activate()                     # already active: no reset
    assert [line for line in standin.requests if line.startswith('SET')] == []
    client.activate(force=True)
    assert [line for line in standin.requests if line.startswith('SET')] == [
        'SET ACT 0', 'SET ATR 0', 'SET ACT 1']


def test_refused_activation_times_out_naming_sta(cell):
    standin, client, _ = cell(refuse_activation=True)
    start = time.monotonic()
    with pytest.raises(GripperError, match=r'did not activate within 0\.4 s \(STA stayed 1'):
        client.activate(timeout=0.4)
    assert 0.4 <= time.monotonic() - start < 0.8
    assert client.get('STA') == 1
    assert not client.is_active()


# --- moves ------------------------------------------------------------------------------

def test_move_reports_the_reached_width(cell):
    standin, client, gripper = cell()
    client.activate()
    result = client.move(0.04, speed=0.15, force=100.0)
    assert isinstance(result, GripperMove)
    assert result.position == GripperCalibration().width_to_position(0.04) == 135
    assert result.width == pytest.approx(0.04, abs=STEP / 2)
    assert result.object_detected is False
    assert gripper.state()['width'] == pytest.approx(0.04, abs=STEP / 2)
    width, speed, force = gripper.commands[-1]
    assert (width, speed, force) == pytest.approx((0.04, 0.15, 100.0), abs=0.5)
    assert speed == pytest.approx(0.15) and force == pytest.approx(100.0, abs=215 / 255)
    assert 'SET POS 135 SPE 255 FOR 95 GTO 1' in standin.requests
    assert client.status() == dict(STA=3, OBJ=3, FLT=0, POS=135, PRE=135)


def test_object_stops_the_fingers(cell):
    _, client, gripper = cell(gripper=KinematicGripper(width=0.05, object_width=0.0213))
    client.activate()
    start = time.monotonic()
    result = client.move(0.0, speed=0.15, force=40.0)
    assert time.monotonic() - start == pytest.approx(0.0287 / 0.15, abs=0.15)
    assert result.object_detected is True
    assert result.width == pytest.approx(0.0213, abs=STEP / 2)
    assert result.position == 191
    assert client.get('OBJ') == 2
    gripper.object_width = None
    opened = client.move(0.085, speed=0.15, force=40.0)
    assert opened.object_detected is False and opened.position == 0


def test_move_timeout_names_the_wait(cell):
    _, client, _ = cell()
    client.activate()
    start = time.monotonic()
    with pytest.raises(GripperError, match='OBJ stayed 0'):
        client.move(0.0, speed=0.02, force=20.0, timeout=0.3)
    assert 0.3 <= time.monotonic() - start < 0.6


def test_fault_during_move_is_reported(cell):
    standin, client, _ = cell()
    client.activate()
    standin.inject_fault(0x0E)
    with pytest.raises(GripperError, match=r'FLT 14 \(0x0E: overcurrent'):
        client.move(0.02, speed=0.15, force=50.0)


def test_move_while_not_active_is_refused(cell):
    standin, client, gripper = cell()
    with pytest.raises(GripperError, match=r'not active \(STA 0.*activate\(\)'):
        client.move(0.03, speed=0.1, force=50.0)
    with pytest.raises(ValueError, match='0.15 m/s'):
        client.move(0.03, speed=0.5, force=50.0)
    assert not any(line.startswith('SET') for line in standin.requests)
    assert gripper.commands == []


# --- failures of the socket -------------------------------------------------------------

def test_emergency_stop_is_named(cell):
    standin, client, _ = cell()
    client.activate()
    standin.emergency_stop()
    with pytest.raises(GripperError, match='emergency-stop state.*STA \\?'):
        client.get('STA')
    with pytest.raises(GripperError, match='emergency-stop'):
        client.move(0.02, speed=0.15, force=50.0)
    standin.clear_emergency_stop()        # re-powered: must be activated again
    assert client.get('STA') == 0
    client.activate()
    assert client.is_active()


def test_dropped_connection(cell):
    standin, client, _ = cell()
    client.activate()
    standin.drop_connections()
    start = time.monotonic()
    with pytest.raises(GripperError, match=r'connection to the gripper URCap at 127\.0\.0\.'
                                           r'\d+:63352 lost.*reconnect'):
        client.get('STA')
    assert time.monotonic() - start < 0.5
    assert not client.connected
    with pytest.raises(GripperError, match='not connected'):
        client.get('STA')
    client.connect()
    assert client.get('STA') == 3         # the gripper kept its state


def test_unreachable_urcap():
    host = _free_host()
    client = RobotiqUrcapClient(host, timeout=0.5)
    with pytest.raises(GripperError, match=f'cannot reach the gripper URCap at {host}:63352'):
        client.connect()


def test_lag_below_the_timeout_still_works(cell):
    standin, client, _ = cell(timeout=0.5, lag=0.2)
    start = time.monotonic()
    client.set(ACT=1)
    assert client.get('ACT') == 1
    assert 0.4 <= time.monotonic() - start < 0.8
    standin.lag = 0.8
    with pytest.raises(GripperError, match=r'no reply .* within 0\.5 s to .GET ACT'):
        client.get('ACT')
    assert not client.connected


@pytest.mark.parametrize('request_, reply, match', [
    ('STA', b'STA abc\n', 'not in 0..255'),
    ('STA', b'STA 300\n', 'not in 0..255'),
    ('STA', b'POS 3\n', "instead of b'STA <int>"),
    ('STA', b'STA 3\nSTA 3\n', 'malformed'),
    ('STA', b'STA 3', 'no reply'),                    # no newline: times out
    ('STA', b'x' * 100, 'no newline'),
    ('set', b'ok!', "instead of b'ack'"),
    ('set', b'\n', "instead of b'ack'"),
])
def test_malformed_replies_raise(cell, request_, reply, match):
    standin, client, _ = cell(timeout=0.3)
    standin.replace_replies(reply)
    with pytest.raises(GripperError, match=match):
        if request_ == 'set':
            client.set(GTO=0)
        else:
            client.get(request_)
    assert not client.connected           # the stream is out of step: closed
    standin.replace_replies(None)
    client.connect()
    assert client.get('STA') == 0


def test_unknown_variable_is_refused_clearly(cell):
    standin, client, _ = cell()
    with pytest.raises(GripperError, match='refused GET XYZ.*readable: ACT'):
        client.get('XYZ')
    with pytest.raises(GripperError, match="refused 'SET XYZ 1'.*writable"):
        client.set(XYZ=1)
    with pytest.raises(GripperError, match="refused 'SET STA 3'"):
        client.set(STA=3)                 # read-only
    assert client.get('STA') == 0         # the stream stayed in step
    with pytest.raises(ValueError, match='three capital letters'):
        client.get('sta\nSET ACT 1')
    with pytest.raises(ValueError, match='0..255'):
        client.set(POS=256)
    assert standin.requests == ['GET XYZ', 'SET XYZ 1', 'SET STA 3', 'GET STA']


def _raw(sock, request, size):
    sock.sendall(request)
    data = b''
    while len(data) < size:
        data += sock.recv(size - len(data))
    return data


def test_standin_framing_on_the_wire(cell):
    standin, client, _ = cell()
    client.close()
    with socket.create_connection((standin.host, URCAP_PORT), timeout=1.0) as sock:
        assert _raw(sock, b'SET ACT 0 ATR 0\n', 3) == b'ack'
        assert _raw(sock, b'GET ACT\n', 6) == b'ACT 0\n'
        assert _raw(sock, b'SET ACT\n', 3) == b'nak'             # no value
        assert _raw(sock, b'SET POS 256\n', 3) == b'nak'         # out of range
        assert _raw(sock, b'SET POS 10 GTO x\n', 3) == b'nak'    # nothing of it applied
        assert _raw(sock, b'GET PRE\n', 6) == b'PRE 0\n'
        assert _raw(sock, b'HELLO\n', 4) == b'nak\n'
        assert _raw(sock, b'GET ACT\r\nGET STA\n', 12) == b'ACT 0\nSTA 0\n'
        sock.settimeout(0.2)
        with pytest.raises(socket.timeout):                       # nothing more was sent
            sock.recv(1)


def test_threads_share_a_client_and_the_standin_serves_many(cell):
    standin, client, _ = cell()
    client.activate()
    other = RobotiqUrcapClient(standin.host, timeout=1.0)
    other.connect()
    errors, reads = [], []

    def worker(c, var, expected):
        try:
            for _ in range(40):
                value = c.get(var)
                reads.append(value == expected)
        except Exception as exc:            # noqa: B902 - reported by the assert below
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(c, var, want))
               for c in (client, other) for var, want in (('STA', 3), ('ACT', 1), ('FLT', 0))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(5.0)
    other.close()
    assert errors == []
    assert len(reads) == 240 and all(reads)


def test_stop_ends_every_thread():
    standin = RobotiqStandin(_free_host(), KinematicGripper()).start()
    clients = [RobotiqUrcapClient(standin.host, timeout=0.5) for _ in range(3)]
    for c in clients:
        c.connect()
        assert c.get('STA') == 0
    assert standin.threads_alive == 4
    standin.stop()
    assert standin.threads_alive == 0
    with pytest.raises(GripperError):
        clients[0].get('STA')
    with pytest.raises(GripperError, match='cannot reach'):
        RobotiqUrcapClient(standin.host, timeout=0.5).connect()
