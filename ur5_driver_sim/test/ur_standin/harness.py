"""Start the controller stand-in as a process for a test, talk to its harness port, stop it.

Each stand-in needs a loopback address of its own (the client's ports are fixed):
:func:`standin_address` derives one from the test session's ROS domain (so that parallel test
sessions never share one) and a number of the caller's.
"""

import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
HARNESS_PORT = 30100


def standin_address(k):
    """127.0.<ROS domain>.<k>: one loopback address per test session and stand-in."""
    return f"127.0.{int(os.environ.get('ROS_DOMAIN_ID', '0')) % 256}.{int(k)}"


class StandinProcess:
    """``python ur5_driver_sim/test/ur_standin HOST ARGS...``, up until :meth:`stop`."""

    def __init__(self, host, *args, log_path=None, timeout=60.0):
        self.host = host
        self._args = list(args)
        self._timeout = timeout
        self.log_path = log_path
        self.proc = None

    def start(self):
        log = open(self.log_path, 'w') if self.log_path else subprocess.DEVNULL
        from vial_insertion.system import parent_death_signal
        # A test runner killed outright must not leave the stand-in holding its address.
        self.proc = subprocess.Popen([sys.executable, '-u', str(HERE), self.host, *self._args],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, start_new_session=True,
                                     preexec_fn=parent_death_signal(signal.SIGTERM))
        deadline = time.monotonic() + self._timeout
        lines = []
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if line.startswith('standin up'):
                break
        else:
            line = ''
        if not lines or not lines[-1].startswith('standin up'):
            self.stop()
            raise RuntimeError('controller stand-in did not come up:\n' + ''.join(lines))
        # The rest of its output goes to the log, read by a thread that keeps the pipe empty.
        import threading

        def drain():
            for text in self.proc.stdout:
                if log is not subprocess.DEVNULL:
                    log.write(text)
                    log.flush()
        threading.Thread(target=drain, daemon=True).start()
        return self

    def request(self, do, **fields):
        """One harness request (see ``__main__``); returns the decoded reply."""
        with socket.create_connection((self.host, HARNESS_PORT), timeout=10.0) as sock:
            sock.sendall((json.dumps(dict(do=do, **fields)) + '\n').encode())
            data = b''
            while not data.endswith(b'\n'):
                chunk = sock.recv(1 << 20)
                if not chunk:
                    break
                data += chunk
        reply = json.loads(data)
        if 'error' in reply:
            raise RuntimeError(f'stand-in harness: {reply["error"]}')
        return reply

    def stop(self):
        if self.proc is None or self.proc.poll() is not None:
            return
        os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=5.0)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
