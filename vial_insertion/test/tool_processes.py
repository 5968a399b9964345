"""Test helpers for command-line tools run as subprocesses: their output and their processes.

A tool runs in a session of its own, like a command in a terminal; its output lines are
collected as they come; the processes it starts are found and checked in /proc.
"""

import os
import pathlib
import re
import signal
import subprocess
import threading
import time

import pytest


class Tool:
    """A command-line tool as a subprocess whose output lines are collected as they come."""

    def __init__(self, command, name=None):
        self.name = name or pathlib.Path(command[0]).name
        if not pathlib.Path(command[0]).is_file():
            pytest.fail(f'{command[0]} is not built: run `make build`')
        self.proc = subprocess.Popen(
            [str(c) for c in command], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, start_new_session=True, env=os.environ.copy())
        self.lines = []
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.rstrip('\n'))
                self._cond.notify_all()
        with self._cond:
            self.lines.append(None)   # end of output
            self._cond.notify_all()

    @property
    def output(self):
        with self._cond:
            return '\n'.join(line for line in self.lines if line is not None)

    def wait_line(self, text, timeout):
        """Wait for a line holding ``text``; fail with the output on exit or timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not any(line is not None and text in line for line in self.lines):
                remaining = deadline - time.monotonic()
                if None in self.lines or remaining <= 0:
                    pytest.fail(f'no {text!r} from {self.name} (exit code '
                                f'{self.proc.poll()}):\n{self.output}')
                self._cond.wait(remaining)

    def node_pids(self):
        """{node name: pid} from the 'started <node> (pid <n>' status lines."""
        return {m.group(1): int(m.group(2))
                for m in re.finditer(r'started (\w+) \(pid (\d+)', self.output)}

    def wait(self, timeout):
        """Exit code once the tool exited and its output is read to the end."""
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f'{self.name} did not exit within {timeout} s:\n{self.output}')
        self._reader.join(5.0)
        return code

    def kill(self, pgids=()):
        """Teardown whatever happened: SIGKILL the tool, every node group it printed, pgids."""
        for pgid in [self.proc.pid, *self.node_pids().values(), *pgids]:
            try:
                os.killpg(pgid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        self.proc.wait(10)


def processes():
    """[(pid, ppid, pgid, state)] of every process, from /proc."""
    out = []
    for entry in pathlib.Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / 'stat').read_text()
        except OSError:
            continue   # gone meanwhile
        fields = stat[stat.rindex(')') + 2:].split()
        out.append((int(entry.name), int(fields[1]), int(fields[2]), fields[0]))
    return out


def children(pid):
    """Pids of the live children of ``pid``."""
    return {p for p, ppid, _, state in processes() if ppid == pid and state != 'Z'}


def survivors(pids):
    """Live (not zombie) processes that are one of ``pids`` or in one of their groups."""
    pids = set(pids)
    return [(pid, pgid, state) for pid, _, pgid, state in processes()
            if (pid in pids or pgid in pids) and state != 'Z']


def wait_gone(pids, timeout=10.0):
    """Wait until ``survivors(pids)`` is empty; return what is left."""
    deadline = time.monotonic() + timeout
    while survivors(pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    return survivors(pids)


# Opens a bag as a user without this project would: rosbags' AnyReader in a Python started
# isolated (-I: no PYTHONPATH, so no vial_msgs, no vial_insertion), with an empty typestore,
# the types taken from the definitions the bag embeds; every message deserialized.
INDEPENDENT_READER = '''
import sys
from rosbags.highlevel import AnyReader
from rosbags.typesys import get_typestore, Stores
try:
    import vial_insertion  # noqa: F401
    sys.exit('the project is importable: not an independent reader')
except ImportError:
    pass
counts = {}
with AnyReader([__import__('pathlib').Path(p) for p in sys.argv[1:]],
               default_typestore=get_typestore(Stores.EMPTY)) as reader:
    for connection in reader.connections:
        counts.setdefault(connection.topic, 0)
    for connection, _, raw in reader.messages():
        reader.deserialize(raw, connection.msgtype)
        counts[connection.topic] += 1
print(repr(counts))
'''


def independent_read(*bags):
    """{topic: messages} of ``bags`` read by rosbags' AnyReader alone; fails saying why not."""
    import ast
    import sys
    done = subprocess.run([sys.executable, '-I', '-c', INDEPENDENT_READER,
                           *[str(b) for b in bags]], capture_output=True, text=True, timeout=120)
    if done.returncode != 0:
        pytest.fail(f'AnyReader, without the project, refused {", ".join(map(str, bags))}:\n'
                    f'{done.stderr[-2000:]}')
    return ast.literal_eval(done.stdout.strip().splitlines()[-1])
