"""ur5_bridge, backend urscript, against the controller stand-in: each bad input of the real
cell stops the arm (or never starts it), ends the goal with the reason, and leaves the node up.

Every test that breaks the controller (a protective or emergency stop, a pulled cable, a lag,
a gripper that does not activate) has a stand-in and a bridge of its own, on a loopback
address of its own; the others share one.
"""

import math
import pathlib
import time

import pytest
from vial_common.action_client import SafeActionClient

from geometry_msgs.msg import PoseStamped
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
from std_srvs.srv import Trigger
from vial_msgs.action import MoveLinear
from vial_msgs.msg import MonitorHeartbeat
from vial_msgs.srv import Gripper

from ur_standin.harness import standin_address, StandinProcess

pytest.importorskip('rtde_control')
pytestmark = pytest.mark.ros

CONFIG = pathlib.Path(__file__).resolve().parents[1] / 'config' / 'ur5_bridge_urscript.yaml'
# The tests that break their controller, each on a loopback address of its own.
OWN_CELL = ('test_a_protective_stop_aborts_the_move_and_nothing_resumes',
            'test_an_emergency_stop_aborts_the_move',
            'test_a_lost_connection_aborts_the_move_and_the_bridge_reconnects_without_moving',
            'test_a_lagging_stream_stops_the_move',
            'test_a_program_stopped_at_rest_is_uploaded_again_and_nothing_moves',
            'test_a_gripper_that_does_not_activate_keeps_everything_still')
ERROR_NONE, ERROR_STOPPED, ERROR_UNREACHABLE, ERROR_TRACKING, ERROR_NO_MONITOR = 0, 1, 3, 4, 5


def start_bridge(nodes, host, **params):
    values = {'robot_ip': host, 'guard_wait': 0.5, 'reconnect_period': 0.5}
    values.update(params)
    args = ['--params-file', str(CONFIG)]     # before the -p: the last value wins
    for key, value in values.items():
        args += ['-p', f'{key}:={value}']
    return nodes.start('ur5_driver_sim', 'ur5_bridge', *args)


def log_text(proc):
    proc.log_file.flush()
    return pathlib.Path(proc.log_path).read_text()


def wait_log(proc, text, timeout=30.0, count=1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if log_text(proc).count(text) >= count:
            return
        assert proc.poll() is None, f'the bridge exited:\n{log_text(proc)}'
        time.sleep(0.1)
    pytest.fail(f'{text!r} not in the bridge log after {timeout} s:\n{log_text(proc)}')


class Arm:
    """The test's client of one bridge: the TCP pose, moves, stop, gripper, heartbeats."""

    def __init__(self, ros):
        self.ros = ros
        node = ros.node
        self.tcp = None
        node.create_subscription(PoseStamped, '/ur5/tcp_pose', self._on_tcp,
                                 QoSProfile(depth=5, reliability=QoSReliabilityPolicy.RELIABLE))
        self.move_client = SafeActionClient(node, MoveLinear, '/ur5/move_linear')
        self.stop_client = node.create_client(Trigger, '/ur5/stop')
        self.gripper_client = node.create_client(Gripper, '/ur5/gripper')
        self.heartbeats = node.create_publisher(MonitorHeartbeat, '/monitors/heartbeat',
                                                QoSProfile(depth=100))
        ros.wait_for_action(self.move_client, '/ur5/move_linear', timeout=30)

    def _on_tcp(self, msg):
        self.tcp = msg

    def pose(self, timeout=20.0):
        deadline = time.monotonic() + timeout
        while self.tcp is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert self.tcp is not None, 'no /ur5/tcp_pose'
        return self.tcp.pose

    def send(self, dz=0.0, dx=0.0, speed=0.05, acceleration=0.5, guarded=False,
             force_mode_force=0.0):
        target = self.pose()
        from copy import deepcopy
        target = deepcopy(target)
        target.position.z += dz
        target.position.x += dx
        goal = MoveLinear.Goal(target=target, speed=speed, acceleration=acceleration,
                               guarded=guarded, force_mode_force=force_mode_force)
        handle = self.ros.wait_future(self.move_client.send_goal_async(goal), 20, 'goal')
        assert handle.accepted
        return handle

    def result(self, handle, timeout=30.0):
        return self.ros.wait_future(handle.get_result_async(), timeout, 'the move').result

    def move(self, **kwargs):
        return self.result(self.send(**kwargs))

    def beat(self, armed=True):
        msg = MonitorHeartbeat(monitor='test_monitor', topic='/ur5/wrench', armed=armed)
        msg.header.stamp = self.ros.node.get_clock().now().to_msg()
        self.heartbeats.publish(msg)


def moving(standin, nodes, ros_client, **params):
    """A ready bridge on ``standin``, a slow move 10 cm up under way: (bridge, arm, handle)."""
    bridge = start_bridge(nodes, standin.host, **params)
    wait_ready(bridge)
    arm = Arm(ros_client)
    handle = arm.send(dz=0.1, speed=0.02)
    time.sleep(0.5)
    return bridge, arm, handle


def wait_ready(proc):
    wait_log(proc, 'control script running')
    wait_log(proc, 'gripper active')


@pytest.fixture(scope='class')
def shared(module_nodes, tmp_path_factory):
    """One stand-in and bridge for the tests of a class; down before the next test."""
    folder = tmp_path_factory.mktemp('shared')
    with StandinProcess(standin_address(41), log_path=folder / 'standin.log') as standin:
        bridge = start_bridge(module_nodes, standin.host)
        try:
            wait_ready(bridge)
            yield standin, bridge
        finally:
            module_nodes.stop(bridge)    # no second bridge in the graph of the next tests


@pytest.fixture
def own(nodes, tmp_path, request):
    """A stand-in and a bridge for one destructive test."""
    address = standin_address(50 + sorted(OWN_CELL).index(request.node.name))
    with StandinProcess(address, log_path=tmp_path / 'standin.log') as standin:
        yield standin, nodes
        nodes.stop_all()        # the bridge first, while its controller is still there


class TestOneCell:
    """Moves and refusals that leave the controller as it was: one stand-in for all."""

    def test_a_free_move_runs_and_stays_at_its_goal(self, shared, ros_client):
        arm = Arm(ros_client)
        z0 = arm.pose().position.z
        result = arm.move(dz=0.02)
        assert result.error_code == ERROR_NONE and result.success, result.message
        assert result.final_pose.position.z == pytest.approx(z0 + 0.02, abs=0.0005)

    def test_a_goal_outside_the_workspace_box_is_refused(self, shared, ros_client):
        result = Arm(ros_client).move(dz=-0.6)
        assert not result.success and result.error_code == ERROR_TRACKING
        assert 'workspace box' in result.message and 'minimum' in result.message

    def test_a_goal_over_the_speed_cap_is_refused(self, shared, ros_client):
        result = Arm(ros_client).move(dz=0.01, speed=0.5)
        assert not result.success and 'max_tool_speed' in result.message

    def test_a_force_mode_descent_runs_on_the_controller_and_ends_at_its_goal(
            self, shared, ros_client):
        # The controller's force mode (forceMode, forceModeStop): in free air it goes down at
        # the goal's speed to the goal height; the next leg, at once, keeps the offset read at
        # rest before the first; a leg aside or too hard is refused before anything is sent.
        standin, _ = shared
        arm = Arm(ros_client)
        standin.request('commands')
        z0 = arm.pose().position.z
        t0 = time.monotonic()
        result = arm.move(dz=-0.008, speed=0.008, force_mode_force=8.0)
        assert result.error_code == ERROR_NONE and result.success, result.message
        assert 'force mode' in result.message
        assert result.final_pose.position.z == pytest.approx(z0 - 0.008, abs=0.0005)
        assert time.monotonic() - t0 > 0.008 / 0.008
        result = arm.move(dz=-0.004, speed=0.008, force_mode_force=8.0)
        assert result.error_code == ERROR_NONE, result.message
        names = [c[1] for c in standin.request('commands')['commands']]
        assert names.count('forceMode') == 2, names
        assert 'zeroFtSensor' not in names          # a one-sample zero: the bridge reads its own
        assert names.count('forceModeStop') == 2, names
        for kwargs, words in ((dict(dx=0.005, dz=-0.01), 'straight down'),
                              (dict(dz=-0.01, force_mode_force=60.0), 'set force'),
                              (dict(dz=0.01), 'goes down')):
            kwargs = dict(dict(speed=0.008, force_mode_force=8.0), **kwargs)
            result = arm.move(**kwargs)
            assert not result.success and result.error_code == ERROR_UNREACHABLE
            assert words in result.message, result.message
        assert arm.move(dz=0.012).success

    def test_a_guarded_move_without_a_monitor_is_refused(self, shared, ros_client):
        result = Arm(ros_client).move(dz=-0.01, guarded=True)
        assert result.error_code == ERROR_NO_MONITOR and 'no monitor' in result.message

    def test_a_guarded_move_stops_on_request_and_when_its_monitor_falls_silent(
            self, shared, ros_client):
        standin, _ = shared
        arm = Arm(ros_client)
        for _ in range(5):
            arm.beat()
            time.sleep(0.02)
        standin.request('contacts')              # forget the moves of earlier tests
        z0 = arm.pose().position.z
        handle = arm.send(dz=-0.05, speed=0.01, guarded=True)
        for _ in range(25):                      # a monitor acknowledging for 0.5 s
            arm.beat()
            time.sleep(0.02)
        z_stop = arm.pose().position.z
        ros_client.call(arm.stop_client, Trigger.Request())
        result = arm.result(handle)
        assert result.error_code == ERROR_STOPPED, result.message
        # It had moved down, and stopped within a millimetre of where the stop was asked,
        # far short of its goal 5 cm below.
        assert z0 - z_stop > 0.002
        assert abs(result.final_pose.position.z - z_stop) < 0.001
        assert result.final_pose.position.z > z0 - 0.04
        # Now a monitor that stops acknowledging: the bridge stops the arm by itself.
        handle = arm.send(dz=-0.05, speed=0.01, guarded=True)
        arm.beat()
        t0 = time.monotonic()
        result = arm.result(handle)
        assert result.error_code == ERROR_NO_MONITOR, result.message
        assert 'silent' in result.message and time.monotonic() - t0 < 2.0
        arm.beat(armed=False)
        # The controller's contact log: two guarded (speedL) moves, both ended by speedStop
        # in the air, touching nothing, each at rest after its stop.
        records = standin.request('contacts')['records']
        assert [r['stop_by'] for r in records] == ['speedStop', 'speedStop'], records
        for record in records:
            assert record['onset'] is None
            assert 0.0 <= record['rest']['wall'] - record['stop']['wall'] < 0.5, record


def test_unreachable_at_start_then_the_controller_comes(nodes, ros_client):
    host = standin_address(60)
    bridge = start_bridge(nodes, host)
    wait_log(bridge, 'robot unreachable')
    arm = Arm(ros_client)
    goal = MoveLinear.Goal(speed=0.05, acceleration=0.5)
    goal.target.orientation.w = 1.0
    handle = ros_client.wait_future(arm.move_client.send_goal_async(goal), 20, 'goal')
    result = arm.result(handle)
    assert not result.success and 'not connected' in result.message
    assert bridge.poll() is None
    with StandinProcess(host):
        wait_ready(bridge)
        assert arm.move(dz=0.01).success
        nodes.stop_all()


def test_a_protective_stop_aborts_the_move_and_nothing_resumes(own, ros_client):
    standin, nodes = own
    bridge, arm, handle = moving(standin, nodes, ros_client)
    standin.request('protective_stop')
    result = arm.result(handle)
    assert not result.success and 'PROTECTIVE_STOP' in result.message, result.message
    refused = arm.move(dz=0.01)
    assert not refused.success and 'PROTECTIVE_STOP' in refused.message
    commands = [c[1] for c in standin.request('commands')['commands']]
    assert commands.count('moveL') == 1
    assert bridge.poll() is None


def test_an_emergency_stop_aborts_the_move(own, ros_client):
    standin, nodes = own
    bridge, arm, handle = moving(standin, nodes, ros_client)
    standin.request('emergency_stop')
    result = arm.result(handle)
    assert not result.success and 'EMERGENCY_STOP' in result.message, result.message
    assert bridge.poll() is None


def test_a_lost_connection_aborts_the_move_and_the_bridge_reconnects_without_moving(
        own, ros_client):
    standin, nodes = own
    bridge, arm, handle = moving(standin, nodes, ros_client)
    standin.request('offline', seconds=3.0)
    result = arm.result(handle)
    assert not result.success and 'no RTDE data' in result.message, result.message
    stopped_at = standin.request('truth')['time']
    before = [c for c in standin.request('commands')['commands'] if c[1] == 'moveL']
    wait_log(bridge, 'RTDE receive connected', timeout=30, count=2)
    wait_log(bridge, 'control script running', timeout=30, count=2)
    wait_log(bridge, 'gripper active', timeout=30, count=2)
    time.sleep(1.0)
    after = [c for c in standin.request('commands')['commands'] if c[1] == 'moveL']
    assert after == before, 'a move was sent after the reconnection'
    assert standin.request('truth')['time'] > stopped_at
    assert arm.move(dz=0.01).success          # a new goal runs once it is back


def test_a_lagging_stream_stops_the_move(own, ros_client):
    standin, nodes = own
    bridge, arm, handle = moving(standin, nodes, ros_client)
    standin.request('lag', seconds=0.4)
    result = arm.result(handle)
    assert not result.success and 'no RTDE data' in result.message, result.message


def test_a_gripper_that_does_not_activate_keeps_everything_still(own, ros_client):
    standin, nodes = own
    standin.request('gripper', refuse_activation=True)
    bridge = start_bridge(nodes, standin.host)
    wait_log(bridge, 'gripper not ready')
    arm = Arm(ros_client)
    result = arm.move(dz=0.01)
    assert not result.success and 'gripper is not active' in result.message
    response = ros_client.call(arm.gripper_client, Gripper.Request(command=1))
    assert not response.success and 'not active' in response.message
    assert not any(c[1] == 'moveL' for c in standin.request('commands')['commands'])
    assert math.isfinite(arm.pose().position.z) and bridge.poll() is None


@pytest.mark.parametrize('name, value', [
    ('gripper.speed_default', 5.0), ('rtde_frequency', 0.0), ('heartbeat_timeout', -1.0),
    ('max_tool_speed', 2.0), ('payload_cog', '[0.0, 0.1]'), ('robot_ip', "''")])
def test_a_bad_parameter_stops_the_start_naming_it(nodes, name, value):
    bridge = start_bridge(nodes, standin_address(61), **{name: value})
    assert bridge.wait(timeout=20) == 2
    log = log_text(bridge)
    assert 'cannot start' in log and name.split('.')[-1] in log, log


def test_open_goes_to_the_calibrated_opening(nodes, tmp_path, ros_client):
    # A gripper calibrated to open 80 mm at POS 0: open must reach it, not ask for 85 mm.
    with StandinProcess(standin_address(62), log_path=tmp_path / 'standin.log') as standin:
        bridge = start_bridge(nodes, standin.host, **{'gripper.width_open': 0.080})
        wait_ready(bridge)
        arm = Arm(ros_client)
        response = ros_client.call(arm.gripper_client, Gripper.Request(command=1))
        assert response.success, response.message
        assert response.width == pytest.approx(0.080, abs=0.001)
        too_wide = ros_client.call(arm.gripper_client, Gripper.Request(command=0, width=0.084))
        assert not too_wide.success and 'width' in too_wide.message
        nodes.stop_all()


def test_a_program_stopped_at_rest_is_uploaded_again_and_nothing_moves(own, ros_client):
    standin, nodes = own
    bridge = start_bridge(nodes, standin.host)
    wait_ready(bridge)
    arm = Arm(ros_client)
    z0 = arm.pose().position.z
    standin.request('stop_program')            # the pendant's stop, or its watchdog
    wait_log(bridge, 'stopped on the controller while the arm was at rest', timeout=10)
    wait_log(bridge, 'control script running', timeout=10, count=2)
    assert standin.request('state')['runtime_state'] == 2      # PLAYING again
    assert not any(c[1] in ('moveL', 'speedL') for c in standin.request('commands')['commands'])
    assert arm.pose().position.z == pytest.approx(z0, abs=1e-4)
    assert arm.move(dz=0.01).success
