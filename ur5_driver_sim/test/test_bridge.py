"""ur5_bridge (mujoco backend) on a real ROS graph: moves, stops, gripper, resets, refusals."""

import json
import math
import re
import threading
import time

import numpy as np
import pytest
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from vial_common.executors import QueueAwareExecutor
from rclpy.qos import qos_profile_sensor_data

from geometry_msgs.msg import PoseStamped
from std_srvs.srv import Trigger
from vial_msgs.action import MoveLinear
from vial_msgs.msg import MonitorHeartbeat, SceneTruth
from vial_msgs.srv import Gripper

from bridge_up import bridge_up
from ur5_driver_sim.scenario import load_scenario
from ur5_driver_sim.bridge_messages import pose_msg, seconds_of

pytestmark = pytest.mark.ros

SPEED, ACCEL = 0.1, 0.5


@pytest.fixture(scope='module')
def contact_log(tmp_path_factory):
    return tmp_path_factory.mktemp('bridge') / 'contacts.jsonl'


@pytest.fixture(scope='module')
def bridge(module_nodes, contact_log):
    """One bridge for the module, as fast as the host allows, camera slowed down, with
    use_sim_time as vial_system starts it."""
    params = {'real_time_factor': 0.0, 'camera_rate': 2.0, 'seed': 3, 'use_sim_time': True,
              'contact_log': str(contact_log)}
    with bridge_up(module_nodes, 'bridge_test_client', params) as (client, proc):
        yield client, proc, module_nodes


def fresh_scene(client, seed):
    """Reset, then wait until the arm has settled at home (0.3 s of simulated time)."""
    response = client.reset(seed)
    assert response.success, response.message
    # The servo takes a moment to settle after the reset places the arm; a pose read at once
    # can be a fraction of a millimetre off the settled home.
    client.latest('tcp', newer_than=seconds_of(response.truth.header.stamp) + 0.3, timeout=30)
    return response


@pytest.fixture
def cell(bridge):
    """The client, after a fresh scene so every test starts at home with the gripper open."""
    client, proc, procs = bridge
    fresh_scene(client, 11)
    yield client
    assert proc.poll() is None, 'the bridge died:\n' + procs.output(proc)


def _offset(T, dx=0.0, dy=0.0, dz=0.0):
    out = np.array(T, dtype=float)
    out[:3, 3] += (dx, dy, dz)
    return out


class TcpRecorder:
    """Records (sim time, position) of every /ur5/tcp_pose sample."""

    def __init__(self, client):
        self.samples = []
        self._closed = False
        self._sub = client.node.create_subscription(
            PoseStamped, '/ur5/tcp_pose', self._on, qos_profile_sensor_data)
        self._node = client.node

    def _on(self, msg):
        if self._closed:
            return
        p = msg.pose.position
        self.samples.append((seconds_of(msg.header.stamp), np.array([p.x, p.y, p.z])))

    def close(self):
        # Not destroyed here: destroying a subscription while the client's executor spins
        # races in rclpy; it goes with the client's node.
        self._closed = True


def test_linear_move_reaches_goal_without_exceeding_speed(cell):
    home = cell.tcp_matrix()
    goal = _offset(home, dx=0.06, dy=-0.04, dz=-0.05)
    recorder = TcpRecorder(cell)
    result = cell.move(goal, SPEED, ACCEL)
    recorder.close()
    assert result.success, result.message
    assert result.error_code == MoveLinear.Result.ERROR_NONE
    final = cell.tcp_matrix()
    assert np.linalg.norm(final[:3, 3] - goal[:3, 3]) < 0.0005
    times = np.array([t for t, _ in recorder.samples])
    points = np.array([p for _, p in recorder.samples])
    keep = np.concatenate([[True], np.diff(times) > 0])
    times, points = times[keep], points[keep]
    speeds = np.linalg.norm(np.diff(points, axis=0), axis=1) / np.diff(times)
    assert speeds.max() > 0.8 * SPEED, 'the move never reached cruise speed'
    assert speeds.max() <= SPEED * 1.03, f'peak tool speed {speeds.max():.4f} m/s'
    # The path is a straight line: every sample within 0.5 mm of the start-goal segment.
    d = goal[:3, 3] - home[:3, 3]
    rel = points - home[:3, 3]
    perp = rel - np.outer(rel @ d / (d @ d), d)
    assert np.linalg.norm(perp, axis=1).max() < 0.0005


def test_stop_mid_move_decelerates_and_holds(cell):
    home = cell.tcp_matrix()
    goal = _offset(home, dx=0.2)
    handle = cell.send_move(goal, SPEED, ACCEL)
    assert handle is not None
    deadline = time.monotonic() + 60
    while cell.tcp_matrix()[0, 3] - home[0, 3] < 0.08:
        assert time.monotonic() < deadline, 'the arm never got 8 cm along'
        time.sleep(0.001)
    response = cell.stop()
    assert response.success, response.message
    result = cell.result_of(handle).result
    assert result.error_code == MoveLinear.Result.ERROR_STOPPED, result.message
    stopped_at = np.array([result.final_pose.position.x, result.final_pose.position.y,
                           result.final_pose.position.z])
    travelled = stopped_at[0] - home[0, 3]
    # Stopped well before the goal (0.2 m); at RTF 0 the sim runs ahead of this test's
    # polling, so the distance past 8 cm is not exact, but the deceleration is.
    assert 0.08 < travelled < 0.15, f'stopped after {travelled:.3f} m of 0.2 m'
    # It holds: half a second later it has not moved.
    t1 = cell.sim_time()
    later = cell.latest('tcp', newer_than=t1 + 0.5, timeout=30).pose.position
    assert np.linalg.norm(np.array([later.x, later.y, later.z]) - stopped_at) < 0.0005
    stop_again = cell.stop()
    assert stop_again.success and 'at rest' in stop_again.message


def test_grip_and_carry(cell):
    scenario = load_scenario('reference')
    truth = cell.latest('truth', timeout=10)
    assert truth.vial_state == SceneTruth.VIAL_AT_PICKUP
    home = cell.tcp_matrix()
    vial = truth.vial_pose.position
    grasp_z = vial.z + scenario['vial']['height'] - scenario['vial']['nominal_grasp_depth']
    above = home.copy()
    above[:3, 3] = (vial.x, vial.y, grasp_z + 0.06)
    assert cell.gripper(Gripper.Request.COMMAND_OPEN).success
    assert cell.move(above, 0.25, 1.0).success
    assert cell.move(_offset(above, dz=-0.06), 0.05, 0.5).success
    closed = cell.gripper(Gripper.Request.COMMAND_CLOSE, force=60.0)
    assert closed.success and closed.object_detected, closed.message
    assert abs(closed.width - scenario['vial']['diameter']) < 0.002
    assert cell.move(_offset(above, dz=0.1), 0.1, 0.5).success
    assert cell.move(_offset(above, dx=0.1, dy=0.1, dz=0.1), 0.25, 1.0).success
    t = cell.sim_time()
    truth = cell.latest('truth', newer_than=t, timeout=10)
    assert truth.vial_state == SceneTruth.VIAL_IN_GRASP
    tcp = cell.tcp_matrix()
    vial = truth.vial_pose.position
    # The vial hangs where it was grasped: its bottom V_h below the TCP.
    v_h = scenario['vial']['height'] - scenario['vial']['nominal_grasp_depth']
    assert abs((tcp[2, 3] - vial.z) - v_h) < 0.002


def test_seeded_resets_are_reproducible(cell):
    first = cell.reset(42).truth
    second = cell.reset(42).truth
    other = cell.reset(43).truth
    assert first.rack_pose == second.rack_pose
    assert list(first.slot_occupied) == list(second.slot_occupied)
    assert first.rack_height == second.rack_height
    assert first.rack_pose != other.rack_pose
    # /sim/scene answers with the scene the last reset made, stamped no earlier than it.
    scene = cell.scene()
    assert scene.seed == 43 and scene.rack_pose == other.rack_pose
    assert seconds_of(scene.header.stamp) >= seconds_of(other.header.stamp)


@pytest.mark.parametrize('case', ['nan', 'unreachable', 'too_fast', 'zero_speed',
                                  'negative_acceleration', 'too_much_acceleration'])
def test_bad_move_goals_are_refused_with_a_reason(cell, case):
    home = cell.tcp_matrix()
    target, speed, accel = home.copy(), SPEED, ACCEL
    if case == 'nan':
        target = pose_msg(home)
        target.position.x = math.nan
    elif case == 'unreachable':
        target[:3, 3] = (1.5, 0.0, 0.3)
    elif case == 'too_fast':
        speed = 3.0
    elif case == 'zero_speed':
        speed = 0.0
    elif case == 'negative_acceleration':
        accel = -1.0
    elif case == 'too_much_acceleration':
        accel = 50.0
    handle = cell.send_move(target, speed, accel)
    assert handle is not None
    result = cell.result_of(handle).result
    assert not result.success
    assert result.message.startswith('move refused'), result.message
    expected = {'nan': 'NaN', 'unreachable': 'unreachable', 'too_fast': 'exceeds',
                'zero_speed': 'positive', 'negative_acceleration': 'positive',
                'too_much_acceleration': 'exceeds'}[case]
    assert expected in result.message
    # The bridge keeps running and still moves.
    assert cell.move(_offset(home, dz=0.01), SPEED, ACCEL).success


@pytest.mark.parametrize('case, expected', [
    ('aside', 'straight down'), ('up', 'goes down'), ('too_hard', 'set force'),
    ('negative', 'force_mode_force')])
def test_bad_force_mode_goals_are_refused_with_a_reason(cell, case, expected):
    # Force mode (ur5_driver_sim.force_mode) descends straight down, pushing at most 50 N.
    home = cell.tcp_matrix()
    force = {'too_hard': 60.0, 'negative': -1.0}.get(case, 8.0)
    target = {'aside': _offset(home, dx=0.005, dz=-0.01), 'up': _offset(home, dz=0.01)}.get(
        case, _offset(home, dz=-0.01))
    handle = cell.send_move(target, 0.005, 0.1, force_mode_force=force)
    result = cell.result_of(handle).result
    assert not result.success and result.message.startswith('move refused'), result.message
    assert expected in result.message, result.message
    assert cell.move(_offset(home, dz=0.01), SPEED, ACCEL).success


def test_a_force_mode_descent_in_free_air_reaches_its_goal_after_zeroing(cell):
    # Nothing below: 0.25 s held still to zero the estimate, then 10 mm at the 5 mm/s limit.
    home = cell.tcp_matrix()
    start = cell.scene().header.stamp
    result = cell.move(_offset(home, dz=-0.01), 0.005, 0.1, force_mode_force=8.0)
    assert result.success and 'force mode' in result.message, result.message
    assert result.final_pose.position.z == pytest.approx(home[2, 3] - 0.01, abs=0.0003)
    elapsed = seconds_of(cell.scene().header.stamp) - seconds_of(start)
    assert elapsed >= 0.25 + 0.01 / 0.005


def test_second_move_while_running_is_rejected(cell):
    home = cell.tcp_matrix()
    first = cell.send_move(_offset(home, dx=0.1), SPEED, ACCEL)
    assert first is not None
    assert cell.send_move(_offset(home, dy=0.1), SPEED, ACCEL) is None
    assert cell.result_of(first).result.success


@pytest.mark.parametrize('request_fields, expected', [
    ({'command': Gripper.Request.COMMAND_MOVE, 'width': 0.1}, 'outside the 2F-85 stroke'),
    ({'command': Gripper.Request.COMMAND_MOVE, 'width': -0.01}, 'outside the 2F-85 stroke'),
    ({'command': Gripper.Request.COMMAND_CLOSE, 'force': 500.0}, 'force'),
    ({'command': Gripper.Request.COMMAND_CLOSE, 'speed': 1.0}, 'speed'),
    ({'command': 9}, 'unknown command'),
    ({'command': Gripper.Request.COMMAND_MOVE, 'width': math.nan}, 'finite'),
])
def test_bad_gripper_commands_are_refused(cell, request_fields, expected):
    response = cell.gripper(**request_fields)
    assert not response.success
    assert expected in response.message
    assert cell.gripper(Gripper.Request.COMMAND_MOVE, width=0.05).success


def test_cancel_stops_the_arm(cell):
    home = cell.tcp_matrix()
    handle = cell.send_move(_offset(home, dy=0.2), SPEED, ACCEL)
    t0 = cell.sim_time()
    cell.latest('tcp', newer_than=t0 + 0.8, timeout=30)
    cancel = handle.cancel_goal_async()
    while not cancel.done():
        time.sleep(0.01)
    result = cell.result_of(handle).result
    assert result.error_code == MoveLinear.Result.ERROR_CANCELED
    assert result.final_pose.position.y - home[1, 3] < 0.19


class SlowMonitor:
    """A monitor armed in lockstep that stops the arm when the TCP passes below a height.

    It acknowledges every /ur5/tcp_pose sample after an artificial processing delay, and only
    after its stop call was answered, like force_monitor does with /ur5/wrench.
    """

    def __init__(self, z_stop, delay):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('slow_monitor', context=self.context)
        self.z_stop, self.delay = z_stop, delay
        self.stop_stamp = None
        self._closing = False
        # The stop's response must be handled while the sample callback waits for it.
        self._stop = self.node.create_client(
            Trigger, '/ur5/stop', callback_group=MutuallyExclusiveCallbackGroup())
        self._beat = self.node.create_publisher(MonitorHeartbeat, '/monitors/heartbeat', 100)
        self._sub = None
        self._executor = QueueAwareExecutor(num_threads=2, context=self.context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._executor.spin, daemon=True)
        self._thread.start()
        assert self._stop.wait_for_service(timeout_sec=20)

    def arm(self, client):
        self._armed_event = threading.Event()
        # Reliable, as a lockstep monitor must: the bridge waits for every sample it sends.
        self._sub = self.node.create_subscription(PoseStamped, '/ur5/tcp_pose', self._on, 50)
        deadline = time.monotonic() + 10
        while self._beat.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        # Arm only once a sample has arrived: the bridge holds time for an armed monitor, and
        # samples published before the subscription matched would never reach it.
        assert self._armed_event.wait(10), 'no /ur5/tcp_pose sample reached the monitor'

    def _heartbeat(self, stamp, armed):
        msg = MonitorHeartbeat(monitor='slow_monitor', topic='/ur5/tcp_pose', armed=armed)
        msg.header.stamp = stamp
        self._beat.publish(msg)

    def _on(self, msg):
        if self._closing:
            return
        if not self._armed_event.is_set():
            self._heartbeat(msg.header.stamp, True)
            self._armed_event.set()
            return
        time.sleep(self.delay)
        if self.stop_stamp is None and msg.pose.position.z < self.z_stop:
            self.stop_stamp = seconds_of(msg.header.stamp)
            future = self._stop.call_async(Trigger.Request())
            deadline = time.monotonic() + 10
            while not future.done() and time.monotonic() < deadline:
                time.sleep(0.0005)
        self._heartbeat(msg.header.stamp, True)

    def close(self, client):
        # No sample callback may publish an armed heartbeat after the disarming one.
        self._closing = True
        time.sleep(self.delay + 0.05)
        self._heartbeat(client.latest('tcp').header.stamp, False)
        time.sleep(0.2)
        self._executor.shutdown(timeout_sec=5)
        self._thread.join(timeout=5)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _guarded_descent(cell, delay):
    home = cell.tcp_matrix()
    z_stop = home[2, 3] - 0.03
    monitor = SlowMonitor(z_stop, delay)
    try:
        monitor.arm(cell)
        result = cell.move(_offset(home, dz=-0.1), 0.05, 0.2, guarded=True, timeout=120)
    finally:
        monitor.close(cell)
    assert result.error_code == MoveLinear.Result.ERROR_STOPPED, result.message
    return home[2, 3] - result.final_pose.position.z, monitor.stop_stamp


def test_guarded_stop_reaction_does_not_depend_on_host_speed(cell, contact_log):
    """A slow monitor (25 ms a sample, 3x the 8 ms period) stops where a fast one does."""
    logged = len(contact_log.read_text().splitlines())
    fast_depth, _ = _guarded_descent(cell, delay=0.0)
    fresh_scene(cell, 11)
    slow_depth, _ = _guarded_descent(cell, delay=0.025)
    # 30 mm to the trigger, then at most 0.05^2 / (2 * 2.0) = 0.6 mm to decelerate.
    assert 0.030 <= fast_depth < 0.0315
    assert abs(slow_depth - fast_depth) < 1e-5, (fast_depth, slow_depth)
    # The bridge's contact log has both descents: stopped in the air, touching nothing, at
    # rest after the stop (0.05 m/s at 2 m/s^2 takes 25 ms of simulated time).
    records = [json.loads(line) for line in contact_log.read_text().splitlines()[logged:]]
    assert len(records) == 2, records
    for record in records:
        assert record['onset'] is None and record['stop_by'] == 'stopped by /ur5/stop'
        assert 0.024 <= record['rest']['t'] - record['stop']['t'] < 0.1, record


def test_the_contact_log_has_a_contacts_onset_stop_and_rest(cell, contact_log):
    # A guarded descent onto whatever is below home (the bench or the rack), its monitor
    # acknowledging every sample and never stopping: the contact is stopped by the bridge's
    # own protective stop (150 N), from within the control tick.
    logged = len(contact_log.read_text().splitlines())
    home = cell.tcp_matrix()
    monitor = SlowMonitor(z_stop=-math.inf, delay=0.0)
    try:
        monitor.arm(cell)
        result = cell.move(_offset(home, dz=-0.02 - home[2, 3]), 0.05, 0.2, guarded=True,
                           timeout=120)
    finally:
        monitor.close(cell)
    assert 'protective stop' in result.message, result.message
    records = [json.loads(line) for line in contact_log.read_text().splitlines()[logged:]]
    assert len(records) == 1, records
    record = records[0]
    assert record['onset'] is not None and record['onset_force'] > 1.0
    assert record['stop_by'].startswith('protective stop') and record['peak_force'] > 150.0
    assert record['begin']['t'] < record['onset']['t'] <= record['stop']['t'] \
        <= record['rest']['t']
    # At 50 mm/s onto a rigid surface the force passes 150 N within a few control ticks.
    assert record['stop']['t'] - record['onset']['t'] < 0.1, record


def test_guarded_move_without_monitor_is_refused(cell):
    home = cell.tcp_matrix()
    handle = cell.send_move(_offset(home, dz=-0.05), 0.05, 0.2, guarded=True)
    result = cell.result_of(handle).result
    assert result.error_code == MoveLinear.Result.ERROR_NO_MONITOR
    assert 'no monitor' in result.message


@pytest.mark.parametrize('params, key', [
    ({'scene.target_rack.bogus': 3}, 'target_rack.bogus'),
    ({'scene.target_rack.rows': -2}, 'target_rack.rows'),
    ({'scenario': '/nonexistent/scenario.yaml'}, 'scenario.yaml'),
    ({'backend': 'teleport'}, 'teleport'),
    ({'truth_rate': 0.0}, 'truth_rate must be > 0'),
    ({'real_time_factor': -1.0}, 'real_time_factor must be >= 0'),
    ({'max_tool_speed': 3.0}, 'max_tool_speed must be > 0 and <= 1'),
    ({'contact_log': '/nonexistent/contacts.jsonl'}, 'contact_log: cannot write'),
    ({'clock_rate': -5.0}, 'clock_rate must be > 0'),
    ({'camera_trigger': 3}, 'parameter camera_trigger refused'),
    ({'lockstep': 'often'}, 'parameter lockstep refused'),
])
def test_bad_scenario_is_refused_at_start(nodes, params, key):
    proc = nodes.start('ur5_driver_sim', 'ur5_bridge', params=params)
    try:
        proc.wait(timeout=60)
    except Exception:
        pytest.fail('the bridge did not refuse the bad scenario')
    output = nodes.output(proc)
    assert proc.returncode != 0
    assert key in output, output


def test_clock_rate_sets_how_often_clock_is_published(cell):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from rosgraph_msgs.msg import Clock
    stamps = []
    cell.node.create_subscription(Clock, '/clock', lambda m: stamps.append(seconds_of(m.clock)),
                                  200)
    client = cell.node.create_client(SetParameters, '/ur5_bridge/set_parameters')

    def set_rate(hz):
        value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=hz)
        request = SetParameters.Request(parameters=[Parameter(name='clock_rate', value=value)])
        response = cell._wait(client.call_async(request), 10, 'set_parameters')
        return response.results[0]

    try:
        for hz in (125.0, 25.0):
            assert set_rate(hz).successful
            time.sleep(0.5)
            stamps.clear()
            time.sleep(2.0)
            gaps = np.diff(sorted(set(stamps)))
            # Every 8 ms control tick at 125 Hz; every fifth at 25 Hz (simulated time).
            assert len(gaps) > 20 and np.median(gaps) == pytest.approx(1.0 / hz, abs=1e-6), hz
        refused = set_rate(0.0)
        assert not refused.successful and 'clock_rate must be > 0' in refused.reason
    finally:
        set_rate(125.0)


def test_ctrl_c_exits_cleanly(nodes):
    proc = nodes.start('ur5_driver_sim', 'ur5_bridge', params={'real_time_factor': 0.0})
    # Wait for this bridge's own word: the module's bridge serves the same names.
    deadline = time.monotonic() + 60
    while 'mujoco backend up' not in nodes.output(proc):
        assert proc.poll() is None and time.monotonic() < deadline, nodes.output(proc)
        time.sleep(0.1)
    time.sleep(1.0)   # the simulation is stepping and publishing
    code = nodes.stop(proc)
    output = nodes.output(proc)
    assert code == 0, output
    assert 'Traceback' not in output, output


def test_the_bridge_keeps_its_own_clock_without_subscribing_to_clock(cell):
    # Under use_sim_time the bridge's node clock is the simulation's, set every tick: no
    # /clock subscription of its own (125 messages a simulated second it would pay for).
    subscribers = {info.node_name for info in
                   cell.node.get_subscriptions_info_by_topic('/clock')}
    assert 'ur5_bridge' not in subscribers, subscribers
    # Its clock stamps an accepted goal (rclpy's action server): simulated time, not wall.
    before = cell.sim_time()
    handle = cell.send_move(cell.tcp_matrix(), SPEED, ACCEL)
    assert handle is not None
    cell.result_of(handle)
    after = cell.sim_time()
    accepted = handle.stamp.sec + handle.stamp.nanosec * 1e-9
    assert before - 0.05 <= accepted <= after + 0.05, (before, accepted, after)


def test_with_an_image_subscriber_each_camera_info_has_its_frame(cell):
    # The client subscribes to the image: every camera_info then has its frame, same stamp.
    # (No subscriber, no render, camera_info still: test_bridge_camera.py, without a graph.)
    from sensor_msgs.msg import CameraInfo
    infos = []
    cell.node.create_subscription(CameraInfo, '/camera/color/camera_info',
                                  lambda m: infos.append(seconds_of(m.header.stamp)), 50)
    first = cell.sim_time()
    deadline = time.monotonic() + 30.0
    while len([t for t in infos if t > first]) < 3:
        assert time.monotonic() < deadline, 'no camera_info'
        time.sleep(0.05)
    stamp = max(infos)
    frame = cell.latest('image', newer_than=stamp - 1e-6, timeout=10.0)
    assert seconds_of(frame.header.stamp) >= stamp - 1e-6
    assert frame.width == 640 and frame.height == 480


def test_a_triggered_camera_renders_only_the_frame_asked_for(cell):
    # camera_trigger (vial_system sets it): a subscriber gets no frame until /camera/trigger
    # asks, then the next due one; camera_info streams either way.
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from sensor_msgs.msg import CameraInfo, Image
    from std_srvs.srv import Trigger
    images, infos = [], []
    cell.node.create_subscription(Image, '/camera/color/image_raw',
                                  lambda m: images.append(seconds_of(m.header.stamp)), 10)
    cell.node.create_subscription(CameraInfo, '/camera/color/camera_info',
                                  lambda m: infos.append(seconds_of(m.header.stamp)), 50)
    params = cell.node.create_client(SetParameters, '/ur5_bridge/set_parameters')
    trigger = cell.node.create_client(Trigger, '/camera/trigger')

    def set_triggered(on):
        value = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=on)
        request = SetParameters.Request(parameters=[Parameter(name='camera_trigger',
                                                              value=value)])
        return cell._wait(params.call_async(request), 10, 'set_parameters').results[0]

    try:
        # Not a bool: refused, and the camera streams on.
        value = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=1)
        refused = cell._wait(params.call_async(SetParameters.Request(parameters=[
            Parameter(name='camera_trigger', value=value)])), 10, 'set_parameters').results[0]
        assert not refused.successful and "expected 'Type.BOOL'" in refused.reason, refused.reason
        assert set_triggered(True).successful
        time.sleep(0.5)                 # a frame rendered before the change may be in flight
        start = cell.sim_time()
        while cell.sim_time() < start + 2.0:        # four frames due at the module's 2 Hz
            time.sleep(0.05)
        assert [t for t in images if t > start] == []
        assert len([t for t in infos if t > start]) >= 3
        asked = cell.sim_time()
        answer = cell._wait(trigger.call_async(Trigger.Request()), 10, '/camera/trigger')
        assert answer.success and 'will be rendered' in answer.message, answer.message
        due = float(re.search(r'due at t=([0-9.]+) s', answer.message).group(1))
        while cell.sim_time() < due + 2.0:
            time.sleep(0.05)
        rendered = [t for t in images if t > start]
        # One frame: the first due when the request came (on the first 8 ms tick at or
        # after its due time; the answer rounds the time to 1 ms).
        assert len(rendered) == 1 and due - 0.001 <= rendered[0] <= due + 0.009, (
            asked, due, rendered)
    finally:
        assert set_triggered(False).successful
