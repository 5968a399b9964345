"""run_node's ``flag_signals``: a second signal during the node's close does not cut it short.

The node here closes slowly (one second, as a recorder writing a large bag's summary): the test
sends SIGINT, waits until the close has begun, then sends SIGINT and SIGTERM again. With
``flag_signals`` the close runs to its end and the process exits 0; with rclpy's own signal
handling (the default) the second SIGINT raises KeyboardInterrupt inside the close, which is
what cost the recorder its bag's metadata, so the contrast shows the test can fail.
"""

import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.ros

NODE = '''
import sys, time, pathlib
import rclpy
from vial_common.node_main import run_node
marks = pathlib.Path(sys.argv[1])
flag = sys.argv[2] == 'flag'

def close(node):
    with open(marks, 'a') as f:
        f.write('close begun\\n')
    time.sleep(1.0)
    with open(marks, 'a') as f:
        f.write('close done\\n')

def make():
    node = rclpy.create_node('node_main_test')
    with open(marks, 'a') as f:
        f.write('spinning\\n')
    return node

run_node(make, 'node_main_test', (), num_threads=1, close=close, flag_signals=flag)
'''


def wait_for(path, text, proc, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.is_file() and text in path.read_text():
            return
        assert proc.poll() is None, f'exited {proc.returncode} before {text!r}'
        time.sleep(0.01)
    pytest.fail(f'no {text!r} within {timeout} s')


def interrupt_during_close(tmp_path, mode):
    marks = tmp_path / f'{mode}.txt'
    proc = subprocess.Popen([sys.executable, '-c', NODE, str(marks), mode],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        wait_for(marks, 'spinning', proc)
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGINT)
        wait_for(marks, 'close begun', proc)
        os.kill(proc.pid, signal.SIGINT)
        time.sleep(0.05)
        os.kill(proc.pid, signal.SIGTERM)
        output = proc.communicate(timeout=20)[0].decode(errors='replace')
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    return proc.returncode, pathlib.Path(marks).read_text(), output


def test_with_flag_signals_the_close_runs_to_its_end(tmp_path):
    code, marks, output = interrupt_during_close(tmp_path, 'flag')
    assert code == 0, output
    assert 'close done' in marks, (marks, output)
    assert 'KeyboardInterrupt' not in output, output


def test_without_it_the_second_signal_cuts_the_close(tmp_path):
    code, marks, output = interrupt_during_close(tmp_path, 'default')
    assert 'close done' not in marks, (code, marks, output)


FAILING_NODE = '''
import threading, time
import rclpy
from vial_common.node_main import fail, run_node

def make():
    node = rclpy.create_node('node_main_fail_test')
    threading.Thread(target=lambda: (time.sleep(0.5), fail(node, 'its worker died'))).start()
    return node

run_node(make, 'node_main_fail_test', (), num_threads=2)
print('not reached')
'''


def test_a_node_that_fails_from_a_thread_exits_1_naming_why():
    proc = subprocess.Popen([sys.executable, '-c', FAILING_NODE], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)
    try:
        output = proc.communicate(timeout=30)[0].decode(errors='replace')
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    assert proc.returncode == 1, output
    assert 'stopped: its worker died' in output and 'not reached' not in output, output
