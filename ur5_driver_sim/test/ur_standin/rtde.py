"""The controller's side of RTDE (port 30004), the subset ``ur-rtde`` 1.6.5 uses.

Source of the wire format: Universal Robots, "Real-Time Data Exchange (RTDE) Guide" (protocol
version 2), and what the pinned client was seen to send (``../shared/REAL_CELL.md``). Every
package is ``>HB`` (uint16 size including the 3 header bytes, uint8 type) and a big-endian
payload. Spoken here:

- ``V`` (86) request protocol version: accepted (1) for version 2 only.
- ``v`` (118) controller version: four uint32 (major, minor, bugfix, build).
- ``O`` (79) setup outputs: double frequency, comma-joined names; answered with a recipe id
  and the documented type of each name, ``NOT_FOUND`` for a name not in :data:`OUTPUT_TYPES`.
- ``I`` (73) setup inputs: comma-joined names; answered with a recipe id and the types.
  Registers are not shared between clients here, so ``IN_USE`` is never answered.
- ``S`` (83) start / ``P`` (80) pause: answered 1; data packages flow only while started.
- ``U`` (85) data package: decoded per the client's input recipe into the register table;
  sent at the server's rate with the client's output recipe.
- ``M`` (77) text message: written by :meth:`RtdeServer.send_message` (protocol 2 layout).

Not spoken: protocol version 1, ``get URControl version`` over other ports, several output
recipes per client (the last ``O`` replaces the first). A package of another type is logged
and ignored, as the controller does.
"""

import socket
import struct
import threading

from ur_standin.ports import close_socket, LineServer

HEADER = struct.Struct('>HB')

# The RTDE guide's field types and their struct codes.
TYPE_FORMATS = {
    'BOOL': '?', 'UINT8': 'B', 'UINT32': 'I', 'UINT64': 'Q', 'INT32': 'i', 'DOUBLE': 'd',
    'VECTOR3D': '3d', 'VECTOR6D': '6d', 'VECTOR6INT32': '6i', 'VECTOR6UINT32': '6I',
}

# The documented type of every controller output this stand-in can stream (RTDE guide).
OUTPUT_TYPES = {
    'timestamp': 'DOUBLE',
    'target_q': 'VECTOR6D', 'target_qd': 'VECTOR6D', 'target_qdd': 'VECTOR6D',
    'target_current': 'VECTOR6D', 'target_moment': 'VECTOR6D',
    'actual_q': 'VECTOR6D', 'actual_qd': 'VECTOR6D', 'actual_current': 'VECTOR6D',
    'joint_control_output': 'VECTOR6D',
    'actual_TCP_pose': 'VECTOR6D', 'actual_TCP_speed': 'VECTOR6D',
    'actual_TCP_force': 'VECTOR6D', 'target_TCP_pose': 'VECTOR6D',
    'target_TCP_speed': 'VECTOR6D',
    'actual_digital_input_bits': 'UINT64', 'actual_digital_output_bits': 'UINT64',
    'joint_temperatures': 'VECTOR6D', 'actual_execution_time': 'DOUBLE',
    'robot_mode': 'INT32', 'joint_mode': 'VECTOR6INT32', 'safety_mode': 'INT32',
    'safety_status': 'INT32',
    'actual_tool_accelerometer': 'VECTOR3D', 'speed_scaling': 'DOUBLE',
    'target_speed_fraction': 'DOUBLE', 'actual_momentum': 'DOUBLE',
    'actual_main_voltage': 'DOUBLE', 'actual_robot_voltage': 'DOUBLE',
    'actual_robot_current': 'DOUBLE', 'actual_joint_voltage': 'VECTOR6D',
    'runtime_state': 'UINT32', 'robot_status_bits': 'UINT32',
    'safety_status_bits': 'UINT32',
    'standard_analog_input0': 'DOUBLE', 'standard_analog_input1': 'DOUBLE',
    'standard_analog_output0': 'DOUBLE', 'standard_analog_output1': 'DOUBLE',
    'payload': 'DOUBLE', 'payload_cog': 'VECTOR3D', 'payload_inertia': 'VECTOR6D',
    'ft_raw_wrench': 'VECTOR6D', 'output_bit_registers0_to_31': 'UINT32',
    'output_bit_registers32_to_63': 'UINT32',
}
for _k in range(48):
    OUTPUT_TYPES[f'output_int_register_{_k}'] = 'INT32'
    OUTPUT_TYPES[f'output_double_register_{_k}'] = 'DOUBLE'

INPUT_TYPES = {'external_force_torque': 'VECTOR6D', 'speed_slider_mask': 'UINT32',
               'speed_slider_fraction': 'DOUBLE', 'standard_digital_output_mask': 'UINT8',
               'standard_digital_output': 'UINT8', 'configurable_digital_output_mask': 'UINT8',
               'configurable_digital_output': 'UINT8', 'tool_digital_output_mask': 'UINT8',
               'tool_digital_output': 'UINT8', 'standard_analog_output_mask': 'UINT8',
               'standard_analog_output_type': 'UINT8', 'standard_analog_output_0': 'DOUBLE',
               'standard_analog_output_1': 'DOUBLE'}
for _k in range(48):
    INPUT_TYPES[f'input_int_register_{_k}'] = 'INT32'
    INPUT_TYPES[f'input_double_register_{_k}'] = 'DOUBLE'
for _k in range(64, 128):
    INPUT_TYPES[f'input_bit_register_{_k}'] = 'BOOL'

V_REQUEST_PROTOCOL_VERSION = 86
V_GET_URCONTROL_VERSION = 118
V_TEXT_MESSAGE = 77
V_DATA_PACKAGE = 85
V_SETUP_OUTPUTS = 79
V_SETUP_INPUTS = 73
V_START = 83
V_PAUSE = 80


def read_exactly(sock, n):
    """``n`` bytes from ``sock``; ConnectionError when the peer closes first."""
    data = b''
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError('client closed')
        data += chunk
    return data


def packet(kind, payload=b''):
    """One RTDE package: header and payload."""
    return HEADER.pack(len(payload) + HEADER.size, kind) + payload


def recipe_struct(types):
    """struct.Struct packing the values of one recipe, in order (big-endian)."""
    return struct.Struct('>' + ''.join(TYPE_FORMATS[t] for t in types))


def flatten(values, types):
    """The values of a recipe as the flat tuple struct packs (vectors spread out)."""
    out = []
    for value, kind in zip(values, types):
        if kind.startswith('VECTOR'):
            out.extend(value)
        else:
            out.append(value)
    return out


def unflatten(flat, types):
    """The inverse of :func:`flatten`: one value (or list, for vectors) per field."""
    out, i = [], 0
    for kind in types:
        n = int(TYPE_FORMATS[kind][0]) if TYPE_FORMATS[kind][0].isdigit() else 1
        out.append(list(flat[i:i + n]) if n > 1 else flat[i])
        i += n
    return out


class RtdeClientSession:
    """One client connection: its recipes and whether it streams."""

    def __init__(self, sock, address):
        self.sock = sock
        self.address = address
        self.output_names = []
        self.output_types = []
        self.output_struct = None
        self.output_id = 0
        self.frequency = 0.0
        self.inputs = {}          # recipe id -> (names, types, struct)
        self.started = False
        self.send_lock = threading.Lock()
        self.next_input_id = 1

    def send(self, data):
        with self.send_lock:
            self.sock.sendall(data)


class RtdeServer(LineServer):
    """Accepts RTDE clients on ``host``:30004 and streams ``state()`` to each started one.

    ``state()`` returns a dict of output name -> value (a list for vectors); ``on_inputs``
    is called with a dict of input name -> value for every data package a client sends.
    ``version`` is the controller version the server reports.
    """

    def __init__(self, host, state, on_inputs, version=(3, 15, 8, 106339), port=30004,
                 log=None):
        super().__init__(host, port, 'rtde')
        self._state = state
        self._on_inputs = on_inputs
        self.version = tuple(version)
        self._log = log or (lambda message: None)
        self._sessions = []
        self.input_names_seen = []    # every input recipe, in the order clients set them up

    def drop_clients(self):
        """Close every client connection (a cable pulled, a controller rebooting)."""
        with self._lock:
            self._sessions = []        # no package goes out to a closed client
        super().drop_clients()

    @property
    def client_count(self):
        with self._lock:
            return len(self._sessions)

    # Streaming -------------------------------------------------------------------------

    def publish(self):
        """Send one data package to every started client (call at the controller's rate)."""
        with self._lock:
            sessions = [s for s in self._sessions if s.started and s.output_struct]
        if not sessions:
            return
        state = self._state()
        for session in sessions:
            try:
                values = flatten([state[n] for n in session.output_names],
                                 session.output_types)
                payload = bytes([session.output_id]) + session.output_struct.pack(*values)
                session.send(packet(V_DATA_PACKAGE, payload))
            except (OSError, struct.error) as e:
                self._log(f'rtde: dropping {session.address}: {e}')
                self._forget(session)
                close_socket(session.sock)   # its serve() ends on the closed socket

    def send_message(self, text, source='standin', level=1):
        """A text message (``M``) to every started client."""
        t, s = text.encode(), source.encode()
        payload = bytes([len(t)]) + t + bytes([len(s)]) + s + bytes([level])
        with self._lock:
            sessions = [x for x in self._sessions if x.started]
        for session in sessions:
            try:
                session.send(packet(V_TEXT_MESSAGE, payload))
            except OSError:
                pass

    # Connections -----------------------------------------------------------------------

    def serve(self, sock):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        session = RtdeClientSession(sock, sock.getpeername())
        with self._lock:
            self._sessions.append(session)
        try:
            while self._running:
                size, kind = HEADER.unpack(read_exactly(sock, HEADER.size))
                self._handle(session, kind, read_exactly(sock, size - HEADER.size))
        except (ConnectionError, struct.error):
            pass
        finally:
            self._forget(session)

    def _forget(self, session):
        with self._lock:
            if session in self._sessions:
                self._sessions.remove(session)

    def _handle(self, session, kind, payload):
        if kind == V_REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack('>H', payload[:2])
            session.send(packet(kind, bytes([1 if version == 2 else 0])))
        elif kind == V_GET_URCONTROL_VERSION:
            session.send(packet(kind, struct.pack('>IIII', *self.version)))
        elif kind == V_SETUP_OUTPUTS:
            (frequency,) = struct.unpack('>d', payload[:8])
            names = [n for n in payload[8:].decode().split(',') if n]
            types = [OUTPUT_TYPES.get(n, 'NOT_FOUND') for n in names]
            if 'NOT_FOUND' in types:
                self._log(f'rtde: unknown outputs requested: '
                          f'{[n for n, t in zip(names, types) if t == "NOT_FOUND"]}')
                session.send(packet(kind, bytes([0]) + ','.join(types).encode()))
                return
            session.output_names, session.output_types = names, types
            session.output_struct = recipe_struct(types)
            session.output_id = 1
            session.frequency = frequency
            session.send(packet(kind, bytes([session.output_id]) + ','.join(types).encode()))
        elif kind == V_SETUP_INPUTS:
            names = [n for n in payload.decode().split(',') if n]
            types = [INPUT_TYPES.get(n, 'NOT_FOUND') for n in names]
            if 'NOT_FOUND' in types:
                session.send(packet(kind, bytes([0]) + ','.join(types).encode()))
                return
            recipe = session.next_input_id
            session.next_input_id += 1
            session.inputs[recipe] = (names, types, recipe_struct(types))
            self.input_names_seen.append(names)
            session.send(packet(kind, bytes([recipe]) + ','.join(types).encode()))
        elif kind == V_START:
            session.started = True
            session.send(packet(kind, bytes([1])))
        elif kind == V_PAUSE:
            session.started = False
            session.send(packet(kind, bytes([1])))
        elif kind == V_DATA_PACKAGE:
            recipe = payload[0]
            if recipe not in session.inputs:
                self._log(f'rtde: data package for unknown input recipe {recipe}')
                return
            names, types, packer = session.inputs[recipe]
            values = unflatten(packer.unpack(payload[1:1 + packer.size]), types)
            self._on_inputs(dict(zip(names, values)))
        else:
            self._log(f'rtde: ignored package type {kind}')
