"""Tests of the controller stand-in's RTDE server, spoken to by hand over loopback (no ROS)."""

import errno
import socket
import struct
import time

import pytest

from ur_standin import rtde

HOST = '127.0.0.71'          # a loopback address of this module's own
PORT = 30004
HEADER = struct.Struct('>HB')
TIMEOUT = 2.0                # [s] per socket read: everything here is local

STATE = {
    'timestamp': 12.5,
    'actual_q': [0.1, -1.2, 1.3, -1.6, -1.5, 0.25],
    'robot_mode': 7,
}


# Helpers -------------------------------------------------------------------------------

def _release_listener(host, port):
    """Wake a listener whose accept() outlived stop() so that the port is free again.

    RtdeServer.stop() closes the listening socket without shutting it down; on Linux that
    does not end the accept() its thread is blocked in, so the port keeps listening until
    one more connection arrives (see test_stop_releases_the_port).
    """
    try:
        socket.create_connection((host, port), timeout=0.5).close()
    except OSError:
        pass


def _start_server(host, port=PORT, **kwargs):
    server = rtde.RtdeServer(host, port=port, **kwargs)
    try:
        server.start()
    except OSError as e:
        server.stop()
        if e.errno == errno.EADDRINUSE:
            pytest.skip(f'{host}:{port} is in use (another test session?)')
        raise
    return server


class Client:
    """A raw RTDE client: packages by hand, as the RTDE guide lays them out."""

    def __init__(self, host=HOST, port=PORT):
        self.sock = socket.create_connection((host, port), timeout=TIMEOUT)
        self.sock.settimeout(TIMEOUT)

    def send(self, kind, payload=b''):
        self.sock.sendall(HEADER.pack(HEADER.size + len(payload), kind) + payload)

    def _read(self, n):
        data = b''
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            if not chunk:
                raise ConnectionError('server closed')
            data += chunk
        return data

    def receive(self):
        """(type, payload) of the next package."""
        size, kind = HEADER.unpack(self._read(HEADER.size))
        return kind, self._read(size - HEADER.size)

    def request(self, kind, payload=b''):
        """Send one package and return the payload of the reply, which must be of its type."""
        self.send(kind, payload)
        reply_kind, reply = self.receive()
        assert reply_kind == kind
        return reply

    def setup_outputs(self, names, frequency=125.0):
        reply = self.request(rtde.V_SETUP_OUTPUTS, struct.pack('>d', frequency)
                             + ','.join(names).encode())
        return reply[0], reply[1:].decode()

    def setup_inputs(self, names):
        reply = self.request(rtde.V_SETUP_INPUTS, ','.join(names).encode())
        return reply[0], reply[1:].decode()

    def close(self):
        self.sock.close()


@pytest.fixture(scope='module')
def server_and_log():
    """One server for the module (each test has its own client, hence its own recipes)."""
    received = []
    log = []
    server = _start_server(HOST, state=lambda: dict(STATE), on_inputs=received.append,
                           log=log.append)
    try:
        yield server, received, log
    finally:
        server.stop()
        _release_listener(HOST, PORT)


@pytest.fixture
def server(server_and_log):
    server, received, log = server_and_log
    received.clear()
    log.clear()
    return server


@pytest.fixture
def client(server):
    c = Client()
    try:
        yield c
    finally:
        c.close()


def _wait_for(predicate, timeout=TIMEOUT):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


# Pure helpers --------------------------------------------------------------------------

def test_import_is_the_standin_module():
    assert rtde.__name__ == 'ur_standin.rtde'
    assert rtde.RtdeServer(HOST, state=dict, on_inputs=print).port == 30004


def test_flatten_unflatten_round_trip():
    types = ['DOUBLE', 'VECTOR6D', 'INT32', 'VECTOR3D', 'BOOL', 'UINT64', 'VECTOR6INT32']
    values = [1.5, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6], -7, [1.0, 2.0, 3.0], True, 2 ** 40,
              [1, -2, 3, -4, 5, -6]]
    flat = rtde.flatten(values, types)
    assert flat == [1.5, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, -7, 1.0, 2.0, 3.0, True, 2 ** 40,
                    1, -2, 3, -4, 5, -6]
    assert rtde.unflatten(flat, types) == values
    # Through the wire format and back.
    packer = rtde.recipe_struct(types)
    assert rtde.unflatten(packer.unpack(packer.pack(*flat)), types) == values


@pytest.mark.parametrize('kind, size', [
    ('VECTOR6D', 48), ('VECTOR3D', 24), ('DOUBLE', 8), ('INT32', 4), ('UINT32', 4),
    ('UINT64', 8), ('UINT8', 1), ('BOOL', 1), ('VECTOR6INT32', 24), ('VECTOR6UINT32', 24),
])
def test_recipe_struct_sizes(kind, size):
    assert rtde.recipe_struct([kind]).size == size


def test_recipe_struct_is_big_endian_and_packed():
    packer = rtde.recipe_struct(['DOUBLE', 'VECTOR6D', 'INT32'])
    assert packer.size == 8 + 48 + 4          # no alignment padding
    assert packer.pack(1.0, *[0.0] * 6, 1)[-4:] == b'\x00\x00\x00\x01'
    assert packer.pack(1.0, *[0.0] * 6, 1)[:8] == struct.pack('>d', 1.0)
    with pytest.raises(KeyError):
        rtde.recipe_struct(['NOT_A_TYPE'])


def test_packet_header():
    assert rtde.packet(rtde.V_START) == b'\x00\x03\x53'
    assert rtde.packet(rtde.V_PAUSE, b'\x01') == b'\x00\x04\x50\x01'


# Loopback: the protocol by hand --------------------------------------------------------

def test_protocol_version_and_controller_version(client):
    assert client.request(rtde.V_REQUEST_PROTOCOL_VERSION, struct.pack('>H', 2)) == b'\x01'
    assert client.request(rtde.V_REQUEST_PROTOCOL_VERSION, struct.pack('>H', 1)) == b'\x00'
    reply = client.request(rtde.V_GET_URCONTROL_VERSION)
    assert len(reply) == 16
    assert struct.unpack('>IIII', reply) == (3, 15, 8, 106339)


def test_full_session(server, server_and_log, client):
    _, received, _ = server_and_log
    # V: protocol version 2.
    assert rtde.V_REQUEST_PROTOCOL_VERSION == 86
    assert client.request(86, struct.pack('>H', 2)) == bytes([1])
    # v: controller version, four uint32.
    major, minor, _, _ = struct.unpack('>IIII', client.request(118))
    assert (major, minor) == (3, 15)
    # O: outputs at 125 Hz.
    recipe, types = client.setup_outputs(['timestamp', 'actual_q', 'robot_mode'])
    assert (recipe, types) == (1, 'DOUBLE,VECTOR6D,INT32')
    # I: inputs.
    recipe_in, types_in = client.setup_inputs(['input_int_register_0',
                                               'input_double_register_0'])
    assert recipe_in >= 1
    assert types_in == 'INT32,DOUBLE'
    assert ['input_int_register_0', 'input_double_register_0'] in server.input_names_seen
    # S: start.
    assert client.request(83) == bytes([1])
    # One data package per publish(), with the output recipe.
    server.publish()
    kind, payload = client.receive()
    assert kind == rtde.V_DATA_PACKAGE == 85
    assert payload[0] == 1
    packer = struct.Struct('>d6di')
    assert len(payload) == 1 + packer.size
    timestamp, *q, mode = packer.unpack(payload[1:])
    assert timestamp == 12.5
    assert q == STATE['actual_q']
    assert mode == 7
    # U from the client: decoded with the input recipe and handed to on_inputs.
    client.send(85, bytes([recipe_in]) + struct.pack('>id', 7, 0.5))
    assert _wait_for(lambda: received)
    assert received == [{'input_int_register_0': 7, 'input_double_register_0': 0.5}]
    # P: pause; publish() then sends nothing. The reply to a later request is the very
    # next package: publish() writes before it returns, so a data package would come first.
    assert client.request(80) == bytes([1])
    server.publish()
    assert client.request(86, struct.pack('>H', 2)) == bytes([1])
    # Started again, it streams again.
    assert client.request(83) == bytes([1])
    server.publish()
    kind, payload = client.receive()
    assert kind == 85
    assert packer.unpack(payload[1:])[0] == 12.5


def test_unknown_output_is_not_found(client):
    recipe, types = client.setup_outputs(['timestamp', 'no_such_output'])
    assert recipe == 0
    assert types == 'DOUBLE,NOT_FOUND'
    assert 'NOT_FOUND' in types


def test_unknown_output_keeps_the_earlier_recipe(server, client):
    assert client.setup_outputs(['robot_mode']) == (1, 'INT32')
    assert client.setup_outputs(['no_such_output']) == (0, 'NOT_FOUND')
    assert client.request(rtde.V_START) == b'\x01'
    server.publish()
    kind, payload = client.receive()
    assert kind == rtde.V_DATA_PACKAGE
    assert payload == b'\x01' + struct.pack('>i', 7)


def test_unknown_input_is_not_found(client):
    assert client.setup_inputs(['input_int_register_0', 'bogus']) == (0, 'INT32,NOT_FOUND')


def test_input_recipes_are_numbered_per_client(server_and_log, client):
    _, received, log = server_and_log
    assert client.setup_inputs(['input_int_register_1']) == (1, 'INT32')
    assert client.setup_inputs(['input_bit_register_64', 'speed_slider_fraction']) == (
        2, 'BOOL,DOUBLE')
    client.send(rtde.V_DATA_PACKAGE, bytes([2]) + struct.pack('>?d', True, 0.75))
    client.send(rtde.V_DATA_PACKAGE, bytes([1]) + struct.pack('>i', -3))
    assert _wait_for(lambda: len(received) == 2)
    assert received == [{'input_bit_register_64': True, 'speed_slider_fraction': 0.75},
                        {'input_int_register_1': -3}]
    # A package for a recipe never set up is logged and ignored; the session goes on.
    client.send(rtde.V_DATA_PACKAGE, bytes([9]) + struct.pack('>i', 1))
    assert client.request(rtde.V_REQUEST_PROTOCOL_VERSION, struct.pack('>H', 2)) == b'\x01'
    assert log == ['rtde: data package for unknown input recipe 9']
    assert len(received) == 2


def test_not_started_client_gets_no_data(server, client):
    assert client.setup_outputs(['timestamp']) == (1, 'DOUBLE')
    server.publish()
    assert client.request(rtde.V_REQUEST_PROTOCOL_VERSION, struct.pack('>H', 2)) == b'\x01'


def test_text_message_layout(server, client):
    assert client.request(rtde.V_START) == b'\x01'
    server.send_message('hello', source='test', level=2)
    kind, payload = client.receive()
    assert kind == rtde.V_TEXT_MESSAGE == 77
    assert payload == b'\x05hello\x04test\x02'


def test_drop_clients_closes_the_socket(server, client):
    assert client.request(rtde.V_REQUEST_PROTOCOL_VERSION, struct.pack('>H', 2)) == b'\x01'
    assert _wait_for(lambda: server.client_count >= 1)
    server.drop_clients()
    assert server.client_count == 0
    assert client.sock.recv(16) == b''
    # The server still accepts a new connection afterwards.
    again = Client()
    try:
        assert again.request(rtde.V_REQUEST_PROTOCOL_VERSION, struct.pack('>H', 2)) == b'\x01'
    finally:
        again.close()


def test_stop_releases_the_port():
    port = PORT + 10       # not the module server's port
    server = _start_server(HOST, port=port, state=dict, on_inputs=lambda inputs: None)
    try:
        c = Client(port=port)
        try:
            assert c.request(rtde.V_REQUEST_PROTOCOL_VERSION, struct.pack('>H', 2)) == b'\x01'
        finally:
            c.close()
        # The accept thread has served one connection and is back in accept().
        assert _wait_for(lambda: server.client_count == 0)
        time.sleep(0.2)
    finally:
        server.stop()
    probe = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        probe.bind((HOST, port))
    finally:
        probe.close()
        _release_listener(HOST, port)
