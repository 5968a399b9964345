"""vial_system: the whole graph of the cell, one process per node, up and down as one.

Each node is started by its installed executable with its installed parameter file, i.e. what
``ros2 run <package> <executable> --ros-args --params-file <file>`` would run (ros2cli and
launch are not served as wheels here; ``launch/vial_system.launch.py`` does the same on a full
ROS 2 install). Started:

- ``ur5_bridge`` (ur5_driver_sim): the simulated cell (backend ``mujoco``), with the scenario,
  seed, fingertip kind and any scenario override (``-p scene.<dotted.key>:=value``); or, with
  backend ``urscript``, a real UR5 (or the controller stand-in) at ``robot_ip``, with its own
  parameter file ``ur5_bridge_urscript.yaml`` and the orchestrator judging by the paper's
  placed test (``use_truth`` false: there is no ``/sim/truth``);
- ``rack_detector`` (vial_perception);
- ``digit_tracker`` (vial_tactile), only with DIGIT fingertips: with rubber ones no DIGIT frame
  is ever published, and the tracker would only report silent sensors;
- ``force_monitor``, ``search_planner`` and ``orchestrator`` (vial_insertion).

In simulation every node runs with ``use_sim_time`` (the bridge publishes ``/clock``), and the
nodes take the cell's nominal geometry from the scenario the bridge runs
(:func:`scenario_geometry`: the camera mount, the TCP offset, the rack's height, slot diameter
and pitch, as ``-p`` values over their parameter files), never its ``errors.*``: a scenario
that tilts the camera or changes the rack tells the detector and the orchestrator so. A
``params`` value that contradicts the scenario is refused before anything starts (change the
scenario instead). The detector's mount is replaced by a ``camera_calibration_file`` when one
is given.

``System.start`` refuses to start when another graph of the cell is already up on this ROS
domain (two bridges would publish two ``/clock`` streams and answer the same services), then
starts every process in a process group of its own (so that a stop reaches any process a node
forks, and a Ctrl-C in vial_system's terminal reaches vial_system only, which then stops the
nodes in order), logging each to ``<log_dir>/<node>.log``. It returns once every service and
action of the interface contract (DESIGN section 4) is served, and raises ``SystemStartError``
naming what is missing, or the node that exited and the tail of its log, otherwise.
``System.stop`` sends SIGINT (a Ctrl-C, which every node handles by shutting down) to each
process group, waits, then SIGKILLs what is left; it is idempotent. Used as a context manager,
the system is up inside the ``with`` block and down after it, whatever happens.

Readiness is read from the ROS graph by a node of vial_system's own, in an rclpy Context of its
own (so that a caller's rclpy use is not disturbed), which only exists during ``start``: the
running system holds no participant of vial_system's in the graph. A service is served when the
graph holds a server for it; an action when the graph holds its three services.

A vial_system (or campaign) killed by SIGKILL cannot stop its nodes itself: each node is
started with a parent-death signal (SIGINT, Linux ``PR_SET_PDEATHSIG``), so it shuts down as on
a Ctrl-C when the process that started it dies. A node that ignores it is left running in its
process group (``kill -- -<pid>`` of each pid printed at start ends it).
"""

import argparse
import collections
import json
import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import time

from ament_index_python.packages import get_package_prefix, get_package_share_directory
import yaml
from ament_index_python.packages import PackageNotFoundError
from vial_common import dds

BACKENDS = ('mujoco', 'urscript')
FINGERTIPS = ('rubber', 'digit')
FINGERTIPS_KEY = 'gripper.fingertips'   # the scenario key of the fingertip kind

NodeSpec = collections.namedtuple('NodeSpec', 'package executable params_file services actions')

# In start order. Services and actions are those of the interface contract that the node serves
# (plus the digit tracker's arm, which the tactile modality needs).
NODES = collections.OrderedDict([
    ('ur5_bridge', NodeSpec('ur5_driver_sim', 'ur5_bridge', 'ur5_bridge.yaml',
                            ('/ur5/stop', '/ur5/gripper', '/sim/reset'), ('/ur5/move_linear',))),
    ('rack_detector', NodeSpec('vial_perception', 'rack_detector', 'rack_detector.yaml',
                               ('/rack_detector/detect',), ())),
    ('digit_tracker', NodeSpec('vial_tactile', 'digit_tracker', 'digit_tracker.yaml',
                               ('/digit_tracker/calibrate', '/digit_tracker/arm'), ())),
    ('force_monitor', NodeSpec('vial_insertion', 'force_monitor', 'force_monitor.yaml',
                               ('/force_monitor/arm', '/force_monitor/zero'), ())),
    ('search_planner', NodeSpec('vial_insertion', 'search_planner', 'search_planner.yaml',
                                ('/search_planner/plan',), ())),
    ('orchestrator', NodeSpec('vial_insertion', 'orchestrator', 'orchestrator.yaml',
                              ('/trigger_insertion',), ('/insert_vial',))),
])
SIM_ONLY_SERVICES = ('/sim/reset',)
URSCRIPT_BRIDGE_PARAMS = 'ur5_bridge_urscript.yaml'   # the bridge's parameters on a real UR5
# In vial_tactile's share/config: the calibration of the simulated DIGITs that digit_tracker
# loads with the mujoco backend (params={'digit_tracker': {'calibration_file': ...}} for
# another; vial_calibrate_tactile always names its own file, so it never rewrites this one).
SIM_TACTILE_CALIBRATION = 'digit_calibration_sim.yaml'
ACTION_SERVICES = ('_action/send_goal', '_action/get_result', '_action/cancel_goal')
LOG_TAIL_LINES = 25
CONFLICT_SETTLE = 0.5   # [s] discovery after the first sign of another system, for the message


class SystemStartError(RuntimeError):
    """The system could not be brought up; the message says what is missing and why."""


class SystemConflictError(SystemStartError):
    """Another graph of the cell is already up on this ROS domain."""


def ros_value(value):
    """A Python value as the text of a ``-p name:=value`` (YAML; strings are passed as given)."""
    if isinstance(value, str):
        return value
    return json.dumps(value)   # JSON is YAML: true/false, numbers, [lists]


def scenario_geometry(scenario):
    """Return the nominal cell geometry of a scenario dict as node parameters, by node.

    What the robot is told of the cell, from the scenario's nominal values (never its
    ``errors.*``): the camera mount (tool0 -> optical frame), the TCP offset (tool0 -> TCP,
    axes those of tool0), the target rack's height, slot diameter and pitch, and the
    orchestrator's camera offset and rotation (the optical frame in the TCP frame, which aim
    the close-up).
    """
    cam, rack = scenario['camera'], scenario['target_rack']
    mount = [float(v) for v in cam['mount_xyz']]
    tcp = [float(v) for v in scenario['robot']['tcp_offset']]
    return {
        'rack_detector': {
            'camera_mount_xyz': mount, 'camera_mount_rpy': [float(v) for v in cam['mount_rpy']],
            'tcp_offset_xyz': tcp, 'tcp_offset_rpy': [0.0, 0.0, 0.0],
            'rack_height': float(rack['height']), 'slot_diameter': float(rack['slot_diameter']),
            'slot_pitch': float(rack['pitch'])},
        'orchestrator': {
            'rack.height': float(rack['height']),
            'visual.camera_offset': [round(m - t, 9) for m, t in zip(mount, tcp)],
            'visual.camera_rpy': [float(v) for v in cam['mount_rpy']]},
    }


def _same_value(text_or_value, value):
    """True when a --param value (text, parsed as YAML like the node does) equals ``value``."""
    given = text_or_value
    if isinstance(given, str):
        try:
            given = yaml.safe_load(given)
        except yaml.YAMLError:
            return False
    try:
        return bool(abs(float(given) - float(value)) <= 1e-9) if not isinstance(value, list) \
            else len(given) == len(value) and all(
                abs(float(g) - float(v)) <= 1e-9 for g, v in zip(given, value))
    except (TypeError, ValueError):
        return False


def parse_assignment(text, what='--set'):
    """Split ``key=value`` (the value stays text: the node parses it as YAML, as ros2 run)."""
    key, sep, value = text.partition('=')
    if not sep or not key.strip():
        raise ValueError(f'{what} expects KEY=VALUE, got {text!r}')
    return key.strip(), value


def parse_node_params(texts):
    """Parse ``--param NODE:NAME=VALUE`` texts into ``{node: {name: value text}}``.

    Raises:
        ValueError: a text without ``NODE:`` or ``=``, or a node the system does not run.

    """
    params = {}
    for text in texts:
        node, sep, assignment = text.partition(':')
        if not sep or not node.strip():
            raise ValueError(f'--param expects NODE:NAME=VALUE, got {text!r}')
        node = node.strip()
        if node not in NODES:
            raise ValueError(f'--param {text!r}: no node {node!r}; the nodes are {list(NODES)}')
        key, value = parse_assignment(assignment, '--param')
        params.setdefault(node, {})[key] = value
    return params


def _absolute_scenario(scenario):
    """A scenario path made absolute (a name stays a name): the nodes may run elsewhere."""
    path = pathlib.Path(scenario).expanduser()
    if path.suffix in ('.yaml', '.yml') or path.parent != pathlib.Path('.'):
        return str(path.resolve())
    return scenario


def log_tail(path, lines=LOG_TAIL_LINES):
    """The last lines of a log file ('' when there is none)."""
    try:
        text = pathlib.Path(path).read_text(errors='replace')
    except OSError:
        return ''
    return '\n'.join(text.rstrip().splitlines()[-lines:])


def parent_death_signal(signum=signal.SIGINT):
    """Return a ``preexec_fn`` that has the child get ``signum`` when its parent dies (Linux).

    For ``subprocess.Popen``: a node (or a recorder) whose runner is killed, even by SIGKILL,
    then shuts down (closes its bag) instead of being left running. Linux sends it when the
    THREAD that started the child ends: start children from a thread that lives as long as
    they should (the main thread, as every tool here does).
    """
    import ctypes
    libc = ctypes.CDLL(None, use_errno=True)
    pr_set_pdeathsig = 1   # <linux/prctl.h>

    def preexec():
        libc.prctl(pr_set_pdeathsig, int(signum), 0, 0, 0)
    return preexec


class System:
    """The cell's nodes as processes, started and stopped together (see the module doc)."""

    def __init__(self, fingertips='rubber', scenario='reference', seed=0, overrides=None,
                 backend='mujoco', real_time_factor=None, use_sim_time=None, params=None,
                 without=(), log_dir=None, discovery_wait=2.0, status=None, robot_ip=None):
        """Describe a system; nothing starts before ``start``.

        ``overrides``: scenario values by dotted key (``{'target_rack.rows': 3}``; values may
        be text, parsed as YAML by the bridge). ``params``: extra ROS parameters by node name
        (``{'force_monitor': {'ratio': 0.3}}``). ``without``: node names to leave out (a node
        under development, one run by hand in a debugger). ``use_sim_time`` defaults to true
        with the mujoco backend. ``discovery_wait`` [s]: how long start looks for another
        graph before starting. ``status``: a callable given one-line progress messages.
        ``robot_ip``: the controller's address with the urscript backend (required there).
        """
        if fingertips not in FINGERTIPS:
            raise ValueError(f'fingertips must be one of {list(FINGERTIPS)}, got {fingertips!r}')
        if backend not in BACKENDS:
            raise ValueError(f'backend must be one of {list(BACKENDS)}, got {backend!r}')
        self.overrides = dict(overrides or {})
        if FINGERTIPS_KEY in self.overrides:
            # Two sources for one fact: the tracker is started from `fingertips` alone.
            raise ValueError(f'set the fingertip kind with fingertips=, not the scenario '
                             f'override {FINGERTIPS_KEY}')
        self.params = {name: dict(values) for name, values in (params or {}).items()}
        unknown = sorted((set(self.params) | set(without)) - set(NODES))
        if unknown:
            raise ValueError(f'unknown node(s) {unknown}: the nodes are {list(NODES)}')
        self.fingertips = fingertips
        self.scenario = scenario
        self.seed = int(seed)
        self.backend = backend
        if backend == 'urscript':
            if not robot_ip:
                raise ValueError('the urscript backend needs robot_ip (the controller\'s '
                                 'address)')
            given = [name for name, value, default in (
                ('scenario', scenario, 'reference'), ('seed', seed, 0),
                ('overrides', overrides, None), ('real_time_factor', real_time_factor, None))
                if value not in (default, {}, ())]
            if given:
                raise ValueError(f'{", ".join(given)} describe the simulated cell: the urscript '
                                 'backend drives a real one (leave them out)')
        elif robot_ip:
            raise ValueError('robot_ip is for the urscript backend; the mujoco backend '
                             'simulates the cell')
        self.robot_ip = robot_ip
        self.geometry = self._scenario_geometry() if backend == 'mujoco' else {}
        self.real_time_factor = real_time_factor
        self.use_sim_time = backend == 'mujoco' if use_sim_time is None else bool(use_sim_time)
        self.discovery_wait = float(discovery_wait)
        self.without = tuple(without)
        self.node_names = [name for name in NODES if name not in without
                           and (name != 'digit_tracker' or fingertips == 'digit')]
        self._log_dir = log_dir
        self.log_dir = None
        self.processes = collections.OrderedDict()   # node name -> Popen
        self._logs = {}
        self._status = status or (lambda message: None)
        self._started = False
        self._stopped = None    # {node name: exit code} once stopped

    def _scenario_geometry(self):
        """The scenario's nominal geometry by node; ValueError on a param contradicting it.

        A scenario that does not load is left to the bridge, which names the key at start
        (SystemStartError with its log): the geometry is then not passed to anyone.
        """
        from ur5_driver_sim.scenario import load_scenario, ScenarioError
        try:
            scenario = load_scenario(_absolute_scenario(self.scenario), self.overrides)
        except ScenarioError:
            return {}
        geometry = scenario_geometry(scenario)
        for node, values in geometry.items():
            for key, value in values.items():
                given = self.params.get(node, {}).get(key)
                if given is not None and not _same_value(given, value):
                    raise ValueError(
                        f'{node}:{key}={given} contradicts the scenario, which puts it at '
                        f'{ros_value(value)}: in the simulated cell the nodes take the nominal '
                        'geometry from the scenario the bridge runs (change the scenario with '
                        '--set, or give the detector a camera_calibration_file)')
        return geometry

    # What is started ---------------------------------------------------------------------

    def interfaces(self):
        """(services, actions) that start waits for: those of the nodes started."""
        services, actions = [], []
        for name in self.node_names:
            spec = NODES[name]
            services += [s for s in spec.services
                         if self.backend == 'mujoco' or s not in SIM_ONLY_SERVICES]
            actions += list(spec.actions)
        return services, actions

    def command(self, name):
        """The command line of one node: its installed executable and parameters."""
        spec = NODES[name]
        try:
            prefix = get_package_prefix(spec.package)
            share = get_package_share_directory(spec.package)
        except PackageNotFoundError:
            raise SystemStartError(f'package {spec.package} is not installed: build the '
                                   'workspace (make build) and source tools/env.sh') from None
        executable = pathlib.Path(prefix) / 'lib' / spec.package / spec.executable
        params_file = pathlib.Path(share) / 'config' / (
            URSCRIPT_BRIDGE_PARAMS if name == 'ur5_bridge' and self.backend == 'urscript'
            else spec.params_file)
        for path in (executable, params_file):
            if not path.is_file():
                raise SystemStartError(f'{path} is missing: build the workspace (make build)')
        values = collections.OrderedDict()
        if self.use_sim_time:
            values['use_sim_time'] = True
        if name == 'ur5_bridge' and self.backend == 'urscript':
            values['backend'] = self.backend
            values['robot_ip'] = self.robot_ip
        elif name == 'ur5_bridge':
            values['backend'] = self.backend
            values['scenario'] = _absolute_scenario(self.scenario)
            values['seed'] = self.seed
            if self.real_time_factor is not None:
                values['real_time_factor'] = float(self.real_time_factor)
            values['scene.' + FINGERTIPS_KEY] = self.fingertips
            # Every camera reader of the system asks for its frames (the rack detector,
            # vial_calibrate_hand_eye): no 38 ms render of a frame nobody takes.
            values['camera_trigger'] = True
            for key, value in self.overrides.items():
                values['scene.' + key] = value
        if name == 'orchestrator' and self.backend != 'mujoco':
            values['use_truth'] = False     # no /sim/truth: the paper's placed test judges
        if name == 'digit_tracker' and self.backend == 'mujoco':
            # The simulated DIGITs come calibrated: vial_calibrate_tactile measured this file
            # on the simulated cell (its header says when and how well).
            values['calibration_file'] = str(pathlib.Path(share) / 'config' /
                                             SIM_TACTILE_CALIBRATION)
        values.update(self.geometry.get(name, {}))
        values.update(self.params.get(name, {}))
        cmd = [str(executable), '--ros-args', '--params-file', str(params_file)]
        for key, value in values.items():
            cmd += ['-p', f'{key}:={ros_value(value)}']
        return cmd

    @property
    def pids(self):
        """Process id (= process group id) of each node started, by node name."""
        return {name: proc.pid for name, proc in self.processes.items()}

    def exited(self):
        """{node name: exit code} of the nodes that are no longer running (not reaped)."""
        codes = {name: _exit_code(proc) for name, proc in self.processes.items()}
        return {name: code for name, code in codes.items() if code is not None}

    def log_path(self, name):
        """The log file of a node."""
        return self._logs[name].name

    # Up ------------------------------------------------------------------------------------

    def start(self, timeout=120.0):
        """Start every node and wait until all its services and actions are served.

        Raises ``SystemConflictError`` when another graph is up on this ROS domain (nothing
        is started then), and ``SystemStartError`` when a node exits or an interface is not
        served within ``timeout`` seconds; every process started is stopped before it raises.
        """
        if self._started:
            raise SystemStartError('this System was started already (make a new one)')
        self._started = True
        commands = [(name, self.command(name)) for name in self.node_names]
        probe = _GraphProbe()
        try:
            self._refuse_if_up(probe)
            self.log_dir = pathlib.Path(self._log_dir or tempfile.mkdtemp(prefix='vial_system_'))
            self.log_dir.mkdir(parents=True, exist_ok=True)
            # Our Fast DDS profile (vial_common/config/fastdds_profile.xml: a DIGIT frame's
            # lost fragment repaired in 50 ms, not Fast DDS's 3 s heartbeat).
            env = dds.with_profile(os.environ.copy())
            env.setdefault('PYTHONUNBUFFERED', '1')         # log tails show the latest lines
            env.setdefault('RCUTILS_COLORIZED_OUTPUT', '0')  # plain log files
            for name, cmd in commands:
                log = open(self.log_dir / f'{name}.log', 'w')
                self._logs[name] = log
                self.processes[name] = subprocess.Popen(
                    cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                    start_new_session=True, env=env,
                    preexec_fn=parent_death_signal(signal.SIGINT))
                self._status(f'started {name} (pid {self.processes[name].pid}, '
                             f'log {log.name})')
            self._wait_served(probe, timeout)
        except BaseException:
            self.stop()
            raise
        finally:
            probe.close()

    def _refuse_if_up(self, probe):
        """Raise SystemConflictError when any part of a cell is already on this domain.

        Every node of the cell counts (a digit tracker left over from another system would
        stop this one's arm), except those left out with ``without``: a user who runs one of
        them by hand may well have started it first.
        """
        mine = [name for name in NODES if name not in self.without]
        services = [s for name in mine for s in NODES[name].services]
        actions = [a for name in mine for a in NODES[name].actions]
        ros_domain = os.environ.get('ROS_DOMAIN_ID', '0')
        served, clock, running = {}, False, {}   # dicts: ordered sets
        found_at = None
        deadline = time.monotonic() + self.discovery_wait
        while True:
            # Discovery takes a moment: an empty graph is only believed after discovery_wait,
            # and once something is found, a little more is seen before the message is made.
            served.update((name, True) for name in services if probe.served(name))
            served.update((f'action {name}', True) for name in actions
                          if probe.action_served(name))
            clock = clock or probe.node.count_publishers('/clock') > 0
            names = probe.node_names()
            running.update((name, True) for name in mine if name in names)
            now = time.monotonic()
            if found_at is None and (served or clock or running):
                found_at = now
            if found_at is not None and (now >= found_at + CONFLICT_SETTLE or now >= deadline):
                found = ['served: ' + ', '.join(served)] if served else []
                found += ['/clock has publishers'] if clock else []
                found += ['nodes running: ' + ', '.join(running)] if running else []
                raise SystemConflictError(
                    f'another system is already up on ROS domain {ros_domain} ('
                    + '; '.join(found) + '): stop it first, or use another ROS_DOMAIN_ID')
            if now >= deadline:
                return
            time.sleep(0.1)

    def _wait_served(self, probe, timeout):
        services, actions = self.interfaces()
        pending = [(name, probe.served) for name in services]
        pending += [(name, probe.action_served) for name in actions]
        self._status(f'waiting for {len(services)} services and {len(actions)} actions')
        deadline = time.monotonic() + timeout
        while True:
            for name, rc in self.exited().items():
                self._logs[name].flush()
                raise SystemStartError(
                    f'{name} exited with code {rc} during start; the end of its log '
                    f'({self.log_path(name)}):\n{log_tail(self.log_path(name))}')
            pending = [(name, served) for name, served in pending if not served(name)]
            if not pending:
                return
            if time.monotonic() >= deadline:
                missing = ', '.join(name for name, _ in pending)
                raise SystemStartError(
                    f'not served after {timeout:g} s: {missing} (node logs in {self.log_dir})')
            time.sleep(0.1)

    # Down ----------------------------------------------------------------------------------

    def stop(self, timeout=15.0):
        """SIGINT each node's process group, wait up to ``timeout`` s, SIGKILL what is left.

        Returns {node name: exit code} (negative: the signal that ended it). Idempotent.
        """
        if self._stopped is not None:
            return dict(self._stopped)
        procs = list(self.processes.items())
        # The orchestrator first, the bridge last: no node sees the cell vanish mid-call.
        for name, proc in reversed(procs):
            if _exit_code(proc) is None:
                self._signal_group(proc.pid, signal.SIGINT)
        deadline = time.monotonic() + timeout
        for name, proc in procs:
            while _exit_code(proc) is None and time.monotonic() < deadline:
                time.sleep(0.05)
            if _exit_code(proc) is None:
                self._status(f'{name} did not stop within {timeout:g} s of SIGINT: SIGKILL')
        for name, proc in procs:
            # Also after a clean exit: a process the node forked may still hold its group.
            # The leader is not reaped yet (a zombie at most), so its pid, and with it the
            # group id, cannot have been reused by an unrelated process.
            self._signal_group(proc.pid, signal.SIGKILL)
            proc.wait()
        for log in self._logs.values():
            log.close()
        self._stopped = {name: proc.returncode for name, proc in procs}
        return dict(self._stopped)

    @staticmethod
    def _signal_group(pgid, signum):
        try:
            os.killpg(pgid, signum)
        except (ProcessLookupError, PermissionError):
            pass   # the group is gone (a pgid is not reused while any member lives)

    def __enter__(self):
        if not self._started:
            self.start()
        return self

    def __exit__(self, *exc_info):
        self.stop()
        return False


def _exit_code(proc):
    """A node's exit code once it has exited, None while it runs; it is not reaped.

    Only ``stop`` reaps (after its last SIGKILL to the group): until then an exited node is a
    zombie that keeps its pid, the id of its process group, from being given to another
    process, so no signal of ``stop`` can reach a stranger.
    """
    if proc.returncode is not None:
        return proc.returncode
    try:
        info = os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
    except ChildProcessError:   # reaped elsewhere
        return proc.poll()
    if info is None:
        return None
    return info.si_status if info.si_code == os.CLD_EXITED else -info.si_status


class _GraphProbe:
    """An rclpy node in a Context of its own that reads the ROS graph (no executor needed)."""

    def __init__(self):
        import rclpy
        self._rclpy = rclpy
        self.context = rclpy.Context()
        # A non-default context: rclpy installs no signal handler, vial_system's own stay.
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(f'vial_system_probe_{os.getpid()}', context=self.context,
                                      start_parameter_services=False)

    def served(self, service):
        """Whether the graph holds a server of ``service``."""
        return self.node.count_services(service) > 0

    def action_served(self, action):
        """Whether the graph holds an action server of ``action`` (its three services)."""
        return all(self.served(f'{action}/{part}') for part in ACTION_SERVICES)

    def node_names(self):
        """Names of the nodes in the graph, without namespace."""
        return set(self.node.get_node_names())

    def close(self):
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)


# Command line ------------------------------------------------------------------------------

def _parser():
    parser = argparse.ArgumentParser(
        prog='vial_system',
        description='Bring the whole vial insertion graph up (one process per node, each its '
                    'installed executable with its parameter file), wait until every service '
                    'and action is served, and take it down on Ctrl-C or SIGTERM.')
    parser.add_argument('--backend', choices=BACKENDS, default='mujoco',
                        help='ur5_bridge backend (default mujoco, the simulated cell)')
    parser.add_argument('--robot-ip', default=None,
                        help='the UR controller\'s address (with --backend urscript)')
    parser.add_argument('--fingertips', choices=FINGERTIPS, default='rubber',
                        help='fingertip kind (scenario key gripper.fingertips); digit also '
                             'starts digit_tracker (default rubber)')
    parser.add_argument('--scenario', default='reference',
                        help="scenario name in ur5_driver_sim's config/scenarios/ or a YAML "
                             'path (default reference)')
    parser.add_argument('--seed', type=int, default=0, help='scene seed at start (default 0)')
    parser.add_argument('--real-time-factor', type=float, default=None,
                        help="simulated s per wall s; 0 = as fast as possible (default: the "
                             "bridge's parameter file, 1.0)")
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='KEY=VALUE',
                        help='scenario override by dotted key, e.g. target_rack.rows=3 '
                             '(repeatable)')
    parser.add_argument('--param', dest='params', action='append', default=[],
                        metavar='NODE:NAME=VALUE',
                        help='extra ROS parameter of one node, e.g. force_monitor:ratio=0.3 '
                             '(repeatable)')
    parser.add_argument('--without', action='append', default=[], choices=list(NODES),
                        metavar='NODE', help='leave a node out (repeatable)')
    parser.add_argument('--log-dir', default=None,
                        help='directory of the node logs (default: a new temporary one)')
    parser.add_argument('--timeout', type=float, default=120.0,
                        help='seconds to wait for every service and action (default 120)')
    return parser


def _system_from_args(args):
    overrides = dict(parse_assignment(text) for text in args.overrides)
    params = parse_node_params(args.params)
    return System(fingertips=args.fingertips, scenario=args.scenario, seed=args.seed,
                  overrides=overrides, backend=args.backend,
                  real_time_factor=args.real_time_factor, params=params,
                  without=args.without, log_dir=args.log_dir, robot_ip=args.robot_ip,
                  status=lambda message: print(f'vial_system: {message}', flush=True))


def main(argv=None):
    """Run the system until Ctrl-C or SIGTERM; exit 0 after a clean stop, 1 on a failure."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        system = _system_from_args(args)
    except ValueError as e:
        parser.error(str(e))
    stopping = []

    def on_signal(signum, frame):
        # The first signal interrupts whatever runs (start, the wait); later ones while
        # stopping are ignored: stop() escalates to SIGKILL by itself.
        if not stopping:
            stopping.append(signum)
            raise KeyboardInterrupt
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)   # as Ctrl-C: a service manager's stop

    code = 0
    try:
        system.start(timeout=args.timeout)
        names = ', '.join(system.node_names)
        print(f'vial_system: system up: {names}; backend {args.backend}, fingertips '
              f'{args.fingertips}, scenario {args.scenario}, seed {args.seed}; logs in '
              f'{system.log_dir} (Ctrl-C to stop)', flush=True)
        while True:
            time.sleep(0.5)
            dead = system.exited()
            if dead:
                name, rc = next(iter(dead.items()))
                print(f'vial_system: {name} exited with code {rc}; the end of its log:\n'
                      f'{log_tail(system.log_path(name))}\nvial_system: stopping the system',
                      file=sys.stderr, flush=True)
                code = 1
                break
    except KeyboardInterrupt:
        print('vial_system: stopping', flush=True)
    except SystemStartError as e:
        print(f'vial_system: cannot start: {e}', file=sys.stderr, flush=True)
        code = 1
    finally:
        stopping.append('stop')
        codes = system.stop()
    if codes:
        summary = ', '.join(f'{name} exit {rc}' for name, rc in codes.items())
        print(f'vial_system: stopped: {summary}', flush=True)
    return code


if __name__ == '__main__':
    sys.exit(main())
