"""Shared pytest fixtures: ROS graph isolation and node processes that are always cleaned up.

Every test session talks ROS on a domain of its own (derived from the process id) with
discovery limited to localhost, so parallel sessions on one machine and any other ROS graph on
the network never see each other. Nodes run as their installed executables (what `ros2 run`
starts) in their own process group, and every process a test starts is killed at teardown.
"""

import fcntl
import os
import pathlib
import re
import signal
import subprocess
import threading
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parent
INSTALL = ROOT / 'install'


def _claim_domain():
    """Claim a ROS domain no other test session on this machine holds (a file lock)."""
    if os.environ.get('VIAL_TEST_DOMAIN_ID'):
        return int(os.environ['VIAL_TEST_DOMAIN_ID']), None
    for domain in range(101, 0, -1):
        handle = open(f'/tmp/vial_test_ros_domain_{domain}.lock', 'w')
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        return domain, handle  # held (open) for the whole session
    raise RuntimeError('no free ROS domain for the test session')


# Set before any test imports rclpy: the DDS participant reads these at creation.
_DOMAIN, _DOMAIN_LOCK = _claim_domain()
os.environ['ROS_DOMAIN_ID'] = str(_DOMAIN)
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('MUJOCO_GL', 'egl')
os.environ.setdefault('PYOPENGL_PLATFORM', 'egl')
os.environ.setdefault('RCUTILS_COLORIZED_OUTPUT', '0')
# The stack's Fast DDS profile, for the test process and every node it starts (tools/env.sh
# sets it too; vial_common/config/fastdds_profile.xml says why).
os.environ.setdefault('FASTRTPS_DEFAULT_PROFILES_FILE', str(
    pathlib.Path(__file__).resolve().parent / 'vial_common' / 'config' / 'fastdds_profile.xml'))


# The test modules that take longest, longest first (seconds of their tests in a two-worker
# fresh-clone run on this 2-core machine, 2026-12-24, code of 14d488c). pytest.ini runs the
# suite on two xdist workers, a module to a worker (`--dist loadfile`, so module-scoped cells
# start once) in collection order (`--no-loadscope-reorder`): these go first so that none of
# them is left to run alone at the end while the other worker idles. A module not listed keeps
# its place after them.
SLOWEST_MODULES = (
    'vial_insertion/test/test_campaign.py',             # 172 s
    'vial_insertion/test/test_tactile_calibration.py',  # 126 s
    'vial_insertion/test/test_orchestrator.py',         # 156 s (at real-time factor 1 then)
    'vial_insertion/test/test_orchestrator_digit.py',   # 59 s (likewise)
    'ur5_driver_sim/test/test_bridge_urscript.py',      # 67 s
    'ur5_driver_sim/test/test_bridge.py',               # 55 s
    'vial_perception/test/test_calibrate_hand_eye_node.py',  # 37 s
)


def pytest_collection_modifyitems(session, config, items):
    """Put the slowest modules first; the order within every module is kept."""
    rank = {str(ROOT / path): i for i, path in enumerate(SLOWEST_MODULES)}
    # A test file outside the repository (pytest given another path) keeps its place too.
    items.sort(key=lambda item: rank.get(str(pathlib.Path(item.path).resolve()), len(rank)))


def executable(package: str, name: str) -> pathlib.Path:
    """Return the installed executable `ros2 run <package> <name>` would start."""
    path = INSTALL / package / 'lib' / package / name
    if not path.is_file():
        pytest.fail(f'{path} is not built: run `make build` (or `make test`, which builds)')
    return path


class NodeProcesses:
    """Starts node executables and guarantees that each one is gone at teardown."""

    def __init__(self, log_dir: pathlib.Path):
        self._log_dir = log_dir
        self._procs = []

    def start(self, package, name, *ros_args, params=None, args=()):
        """Start `ros2 run package name [args] --ros-args -p k:=v ... [ros_args]`."""
        cmd = [str(executable(package, name)), *args, '--ros-args']
        for key, value in (params or {}).items():
            cmd += ['-p', f'{key}:={value}']
        cmd += list(ros_args)
        log = open(self._log_dir / f'{name}-{len(self._procs)}.log', 'w')
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True, env=os.environ.copy())
        proc.log_path = log.name
        proc.log_file = log
        self._procs.append(proc)
        return proc

    @staticmethod
    def output(proc) -> str:
        """Everything the process printed so far."""
        if not proc.log_file.closed:
            proc.log_file.flush()
        return pathlib.Path(proc.log_path).read_text()

    def stop(self, proc, timeout=10.0):
        """SIGINT (as Ctrl-C), then SIGKILL the whole process group if it does not exit."""
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
        proc.log_file.close()
        return proc.returncode

    def stop_all(self):
        """Stop every process started, newest first."""
        for proc in reversed(self._procs):
            if not proc.log_file.closed or proc.poll() is None:
                self.stop(proc)
        self._procs.clear()


@pytest.fixture
def nodes(tmp_path):
    """Start node executables for one test; all are stopped at teardown."""
    procs = NodeProcesses(tmp_path)
    yield procs
    procs.stop_all()


@pytest.fixture(scope='module')
def module_nodes(tmp_path_factory):
    """Start node executables shared by one test module; all are stopped at its end."""
    procs = NodeProcesses(tmp_path_factory.mktemp('nodes'))
    yield procs
    procs.stop_all()


class RosClient:
    """An rclpy context with one node spun by a multi-threaded executor in a thread."""

    def __init__(self, name):
        import rclpy
        from vial_common.executors import QueueAwareExecutor
        self._rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = QueueAwareExecutor(num_threads=4, context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def wait_for_service(self, client, timeout=30.0):
        """Wait for a service with a clear failure message, like the UR driver's tests."""
        if not client.wait_for_service(timeout_sec=timeout):
            pytest.fail(f'service {client.srv_name} not available after {timeout} s')

    def wait_for_action(self, client, name, timeout=30.0):
        """Wait for an action server with a clear failure message."""
        if not client.wait_for_server(timeout_sec=timeout):
            pytest.fail(f'action {name} not available after {timeout} s')

    def call(self, client, request, timeout=30.0):
        """Call a service and return its response, failing the test on timeout."""
        future = client.call_async(request)
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                pytest.fail(f'service {client.srv_name} did not answer in {timeout} s')
            time.sleep(0.005)
        return future.result()

    @staticmethod
    def wait_future(future, timeout, what):
        """Wait for a future, failing the test on timeout."""
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                pytest.fail(f'{what} did not finish in {timeout} s')
            time.sleep(0.005)
        return future.result()

    def close(self):
        """Shut the executor down before the context (or Python aborts at exit)."""
        self.executor.shutdown(timeout_sec=5)
        self._thread.join(timeout=5)
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)


@pytest.fixture
def ros_client(request):
    """An rclpy node in its own context for one test."""
    name = re.sub(r'[^A-Za-z0-9_]', '_', request.node.name)[:40]
    client = RosClient('test_client_' + name)
    yield client
    client.close()


@pytest.fixture
def busy_core():
    """A load generator for the test's length: one process spinning on a core, at the
    graph's own priority (as a second campaign or a compile beside it would), killed after.

    Outcomes must not depend on load (lockstep holds simulated time for the monitors; a
    trial's scene is pinned by /sim/scene): a test with this fixture proves it where it matters.
    """
    import subprocess
    import sys
    spinner = subprocess.Popen([sys.executable, '-c', 'while True: pass'],
                               start_new_session=True)
    yield spinner
    spinner.kill()
    spinner.wait(10)
