"""Campaign bags: the TrialResults of a rosbag2 bag as plain dicts, without rclpy.

Campaigns are recorded into rosbag2 bags (MCAP storage) with the ``rosbags`` library; this
module reads the ``/insertion/trial_result`` topic of such a bag back (``read_trial_results``)
and writes one from known results (``write_trial_results``, for tests and fixtures). The
vial_msgs types come from the installed ``share/vial_msgs/msg/*.msg`` (or the source tree when
the package is not installed) and are registered into a Jazzy typestore (``vial_typestore``).

Every problem with a bag (missing, not a bag, corrupt or truncated, no trial topic, a topic of
another type) raises ``BagError`` with a message meant for a person.

A bag whose recorder was killed before it closed (SIGKILL, a crash, the power) has neither an
MCAP summary nor ``metadata.yaml``. ``checkpoint`` (the recorder calls it after every trial
result) writes rosbags' pending chunk to disk, so that such a bag holds everything up to the
last checkpoint; ``recover_bag`` rebuilds a readable bag from it.
"""

import functools
import math
import os
import pathlib
import struct
import tempfile

from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import get_types_from_msg, get_typestore, Stores
from rosbags.interfaces import Nodetype

TRIAL_RESULT_TOPIC = '/insertion/trial_result'
TRIAL_RESULT_TYPE = 'vial_msgs/msg/TrialResult'

# Keys of the dicts read_trial_results returns (and write_trial_results takes).
RESULT_KEYS = ('modality', 'success', 'first_time_success', 'attempts', 'runtime',
               'peak_contact_force', 'failure_reason', 'message', 'target_slot',
               'inserted_slot', 'judged_from_truth', 'seed', 'stamp', 'bag')

_SOURCE_MSG_DIR = pathlib.Path(__file__).resolve().parents[2] / 'vial_msgs' / 'msg'


class BagError(Exception):
    """A bag that cannot be read as a campaign bag; the message says why."""


def _msg_dir():
    """Return the folder of vial_msgs' .msg files: installed share dir, else the source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory
        share = pathlib.Path(get_package_share_directory('vial_msgs')) / 'msg'
        if any(share.glob('*.msg')):
            return share
    except (ImportError, LookupError, ValueError, OSError):
        pass
    return _SOURCE_MSG_DIR


@functools.lru_cache(maxsize=None)
def vial_typestore():
    """Return a ROS 2 Jazzy rosbags Typestore with every vial_msgs/msg type registered.

    The result is cached and shared: do not register further types into it.
    """
    folder = _msg_dir()
    paths = sorted(folder.glob('*.msg'))
    if not paths:
        raise BagError(f'no vial_msgs message definitions found in {folder}')
    types = {}
    for path in paths:
        types.update(get_types_from_msg(path.read_text(), f'vial_msgs/msg/{path.stem}'))
    typestore = get_typestore(Stores.ROS2_JAZZY)
    typestore.register(types)   # all at once: they may refer to each other
    return typestore


def _interface_file(msgtype):
    """The installed .msg file of ``pkg/msg/Name`` (vial_msgs: also the source tree), or None."""
    package, _, name = msgtype.split('/')
    if package == 'vial_msgs':
        folder = _msg_dir()
    else:
        try:
            from ament_index_python.packages import get_package_share_directory
            folder = pathlib.Path(get_package_share_directory(package)) / 'msg'
        except (ImportError, LookupError, ValueError, OSError):
            return None
    path = folder / f'{name}.msg'
    return path if path.is_file() else None


def _used_types(typestore, msgtype):
    """Every message type ``msgtype``'s fields use, recursively, each once, in first use order."""
    found = []

    def visit(name):
        for _, (kind, args) in typestore.fielddefs[name][1]:
            if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
                kind, args = args[0]
            if kind == Nodetype.NAME and args not in found:
                found.append(args)
                visit(args)

    visit(msgtype)
    return found


@functools.lru_cache(maxsize=None)
def interface_msgdef(msgtype):
    """The ``ros2msg`` definition of ``msgtype`` that ``ros2 bag record`` embeds in a bag.

    The type's own .msg text first, then each type it uses, once, after a line of 80 '=' and
    ``MSG: pkg/msg/Name`` (rosbag2's docs/message_definition_encoding.md), each taken from
    the installed interface file. Not rosbags' ``generate_msgdef``: it writes string constants
    without their quotes, so that ``string FAILURE_NONE = ""`` became ``string
    FAILURE_NONE=``, which no parser (rosbags' own AnyReader included) reads back. A type with
    no interface file on this machine falls back to rosbags' text, its constants quoted.
    """
    typestore = vial_typestore()
    parts = []
    for k, name in enumerate([msgtype] + _used_types(typestore, msgtype)):
        path = _interface_file(name)
        if path is not None:
            text = path.read_text()
        else:
            text = _generated_text(typestore, name)
        text = text if text.endswith('\n') else text + '\n'
        parts.append(text if k == 0 else f'{"=" * 80}\nMSG: {name}\n{text}')
    return ''.join(parts)


def _generated_text(typestore, msgtype):
    """rosbags' definition of one type, with string constants quoted."""
    lines = []
    for name, typ, value in typestore.fielddefs[msgtype][0]:
        if typ == 'string':
            value = '"' + str(value).replace('\\', '\\\\').replace('"', '\\"') + '"'
        lines.append(f'{typ} {name}={value}')
    text, _ = typestore.generate_msgdef(msgtype, ros_version=2)
    own = text.split('=' * 80)[0].splitlines()
    lines += [line for line in own if line and '=' not in line]
    return '\n'.join(lines) + '\n'


def add_connection(writer, topic, msgtype, **kwargs):
    """``writer.add_connection`` with the definition a standard reader parses back."""
    return writer.add_connection(topic, msgtype, msgdef=interface_msgdef(msgtype),
                                 rihs01=vial_typestore().hash_rihs01(msgtype), **kwargs)


def _bag_dir(path):
    """Return the bag directory for a path (a bag directory or a storage file inside one)."""
    path = pathlib.Path(path)
    if not path.exists():
        raise BagError(f'{path}: no such file or directory')
    if path.is_file():
        if path.suffix not in ('.mcap', '.db3'):
            raise BagError(f'{path}: not a rosbag2 bag (give the bag directory or its .mcap)')
        path = path.parent
    if not (path / 'metadata.yaml').is_file():
        storage = sorted(p.name for p in path.glob('*.mcap')) + sorted(
            p.name for p in path.glob('*.db3'))
        if storage:
            raise BagError(
                f'{path}: not a readable rosbag2 bag: it has no metadata.yaml next to '
                f'{", ".join(storage)} (was the recording killed before its writer was '
                'closed?)')
        raise BagError(f'{path}: not a rosbag2 bag (no metadata.yaml)')
    return path


def _reason(err):
    """Return an exception's message on one line (rosbags' YAML errors span several)."""
    return ' '.join(str(err).split()) or type(err).__name__


def _stamp(header):
    """Return a std_msgs/Header stamp as float seconds."""
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _as_dict(msg, bag):
    """Return the plain dict of one deserialized TrialResult."""
    return {
        'modality': msg.modality,
        'success': bool(msg.success),
        'first_time_success': bool(msg.first_time_success),
        'attempts': int(msg.attempts),
        'runtime': float(msg.runtime),
        'peak_contact_force': float(msg.peak_contact_force),
        'failure_reason': msg.failure_reason,
        'message': msg.message,
        'target_slot': int(msg.target_slot),
        'inserted_slot': int(msg.inserted_slot),
        'judged_from_truth': bool(msg.judged_from_truth),
        'seed': int(msg.seed),
        'stamp': _stamp(msg.header),
        'bag': bag,
    }


def read_trial_results(path):
    """Return the TrialResults of a bag as a list of plain dicts, in recorded order.

    ``path`` is a rosbag2 bag directory, or a storage file (``.mcap``) inside one. Each dict
    has the keys of ``RESULT_KEYS``: the TrialResult fields (``stamp`` is header.stamp in float
    seconds; the target/release points are left out) and ``bag``, the bag directory as a str.
    A bag whose trial topic holds no message gives an empty list. Raises BagError when the
    path is missing, is not a (readable) rosbag2 bag, has no ``/insertion/trial_result``
    topic, or that topic has another type or cannot be deserialized.
    """
    folder = _bag_dir(path)
    bag = str(folder)
    typestore = vial_typestore()
    try:
        reader = Reader(folder)
        reader.open()
    except Exception as err:   # rosbags raises ReaderError, FileNotFoundError, TypeError, ...
        raise BagError(f'{bag}: not a readable rosbag2 bag: {_reason(err)}') from err
    try:
        connections = [c for c in reader.connections if c.topic == TRIAL_RESULT_TOPIC]
        if not connections:
            topics = ', '.join(sorted({c.topic for c in reader.connections})) or '(none)'
            raise BagError(f'{bag}: not a campaign bag: it has no {TRIAL_RESULT_TOPIC} topic; '
                           f'topics: {topics}')
        foreign = sorted({c.msgtype for c in connections if c.msgtype != TRIAL_RESULT_TYPE})
        if foreign:
            raise BagError(f'{bag}: {TRIAL_RESULT_TOPIC} has type {", ".join(foreign)}, '
                           f'expected {TRIAL_RESULT_TYPE}')
        expected_hash = typestore.hash_rihs01(TRIAL_RESULT_TYPE)
        results = []
        try:
            for connection, _, raw in reader.messages(connections=connections):
                try:
                    msg = typestore.deserialize_cdr(raw, TRIAL_RESULT_TYPE)
                except Exception as err:
                    hint = ''
                    if connection.digest and connection.digest != expected_hash:
                        hint = (f' (the bag was recorded with another TrialResult definition: '
                                f'{connection.digest}, installed {expected_hash})')
                    raise BagError(f'{bag}: trial result {len(results) + 1} could not be '
                                   f'deserialized: {_reason(err)}{hint}') from err
                results.append(_as_dict(msg, bag))
        except BagError:
            raise
        except Exception as err:   # a corrupt chunk, a truncated record, ...
            raise BagError(f'{bag}: corrupt bag, reading stopped after {len(results)} trial '
                           f'results: {_reason(err)}') from err
        return results
    finally:
        try:
            reader.close()
        except Exception:
            pass


def _time(typestore, seconds):
    """Return a builtin_interfaces/Time for float seconds."""
    time_type = typestore.types['builtin_interfaces/msg/Time']
    nanoseconds = int(round(seconds * 1e9))
    return time_type(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def trial_result_message(result, typestore=None, stamp=0.0):
    """Return a rosbags vial_msgs/msg/TrialResult built from a result dict.

    Missing keys take defaults (a failed trial of 1 attempt, slots -1); ``stamp`` is used when
    the dict has no ``stamp``.
    """
    typestore = typestore or vial_typestore()
    types = typestore.types
    header = types['std_msgs/msg/Header'](
        stamp=_time(typestore, float(result.get('stamp', stamp))), frame_id='base_link')
    point = types['geometry_msgs/msg/Point']
    return types[TRIAL_RESULT_TYPE](
        header=header,
        modality=str(result.get('modality', '')),
        success=bool(result.get('success', False)),
        first_time_success=bool(result.get('first_time_success', False)),
        attempts=int(result.get('attempts', 1)),
        runtime=float(result.get('runtime', 0.0)),
        peak_contact_force=float(result.get('peak_contact_force', 0.0)),
        failure_reason=str(result.get('failure_reason', '')),
        message=str(result.get('message', '')),
        target=point(x=0.0, y=0.0, z=0.0),
        release_position=point(x=0.0, y=0.0, z=0.0),
        target_slot=int(result.get('target_slot', -1)),
        inserted_slot=int(result.get('inserted_slot', -1)),
        judged_from_truth=bool(result.get('judged_from_truth', True)),
        seed=int(result.get('seed', 0)),
    )


def write_trial_results(path, results, typestore=None):
    """Write a new MCAP rosbag2 bag at ``path`` with the results on the trial topic.

    ``results`` are dicts like those read_trial_results returns (missing keys take the
    defaults of ``trial_result_message``; a result without ``stamp`` is stamped at its index
    in seconds). Bag timestamps are the stamps, made strictly increasing so that reading gives
    the results back in this order. ``path`` must not exist yet. Returns the path.
    """
    typestore = typestore or vial_typestore()
    path = pathlib.Path(path)
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    with writer:
        connection = add_connection(writer, TRIAL_RESULT_TOPIC, TRIAL_RESULT_TYPE)
        last = -1
        for index, result in enumerate(results):
            msg = trial_result_message(result, typestore, stamp=float(index))
            stamp = float(result.get('stamp', index))
            nanoseconds = int(round(stamp * 1e9)) if math.isfinite(stamp) else 0
            last = max(nanoseconds, last + 1)
            writer.write(connection, last, typestore.serialize_cdr(msg, TRIAL_RESULT_TYPE))
    return path


# MCAP (https://mcap.dev/spec): the 8-byte magic, then records of opcode (1 byte), length
# (uint64 little-endian) and content; a Footer record (opcode 0x02, 20 bytes) and the magic
# end the file.
MCAP_MAGIC = b'\x89MCAP0\r\n'
MCAP_FOOTER = 0x02


def checkpoint(writer):
    """Write a rosbags MCAP writer's pending chunk to disk and flush it; True if it could.

    rosbags (0.11) keeps the chunk being filled, up to 1 MiB and with the schemas and
    channels, in memory until it is full or the bag closes: a recorder killed before then
    leaves an empty file. This closes that chunk early (the writer's own ``close_chunk``) and
    fsyncs the file. It uses the writer's storage internals, so it checks they are there and
    otherwise does nothing (False): the pinned rosbags has them.
    """
    storage = getattr(writer, 'storage', None)
    chunk = getattr(storage, 'chunk', None)
    bio = getattr(storage, 'bio', None)
    if chunk is None or bio is None or not hasattr(storage, 'close_chunk'):
        return False
    if chunk.bio.tell():
        storage.close_chunk()
    bio.flush()
    os.fsync(bio.fileno())
    return True


def _complete_records(data):
    """Return the length of ``data`` up to the end of its last complete MCAP record."""
    if not data.startswith(MCAP_MAGIC):
        raise BagError('not an MCAP file (no MCAP magic at its start)')
    pos = end = len(MCAP_MAGIC)
    while pos + 9 <= len(data):
        (length,) = struct.unpack_from('<Q', data, pos + 1)
        if pos + 9 + length > len(data):
            break
        pos += 9 + length
        end = pos
    return end


def recover_bag(path, output):
    """Rebuild a readable bag at ``output`` from a bag whose writer never closed.

    Keeps every complete record of its .mcap file (what the last ``checkpoint`` wrote), ends
    it with an MCAP footer, reads it back with rosbags and writes every message, with its
    connection's definition, into a new bag at ``output``. Returns {topic: message count}.
    Raises BagError when there is nothing to recover.
    """
    folder = pathlib.Path(path)
    files = sorted(folder.glob('*.mcap')) if folder.is_dir() else [folder]
    if not files or not files[0].is_file():
        raise BagError(f'{path}: no .mcap file to recover')
    data = files[0].read_bytes()
    try:
        end = _complete_records(data)
    except BagError as err:
        raise BagError(f'{files[0]}: {err}') from None
    footer = bytes([MCAP_FOOTER]) + struct.pack('<Q', 20) + struct.pack('<QQI', 0, 0, 0)
    counts = {}
    with tempfile.TemporaryDirectory() as scratch:
        repaired = pathlib.Path(scratch) / files[0].name
        repaired.write_bytes(data[:end] + footer + MCAP_MAGIC)
        try:
            with Reader(repaired) as reader, \
                    Writer(output, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
                out = {}
                known = vial_typestore().fielddefs
                for c in reader.connections:
                    # A type we know (Jazzy's and vial_msgs') gets its definition again from
                    # the interface files: without its summary the file carries no type hash,
                    # and a bag written before interface_msgdef embedded an unreadable one.
                    if c.msgtype in known:
                        out[c.id] = add_connection(writer, c.topic, c.msgtype)
                    else:   # kept as it is (without a hash, refused as before)
                        out[c.id] = writer.add_connection(
                            c.topic, c.msgtype, msgdef=c.msgdef.data, rihs01=c.digest or None,
                            typestore=vial_typestore())
                    counts[c.topic] = 0
                for connection, timestamp, raw in reader.messages():
                    writer.write(out[connection.id], timestamp, raw)
                    counts[connection.topic] += 1
        except BagError:
            raise
        except Exception as err:
            raise BagError(f'{path}: nothing readable to recover: {_reason(err)}') from err
    return counts
