"""ur5_bridge's held time (/sim/hold, /sim/advance, a held /sim/reset) on a real ROS graph.

While a client holds the simulation, simulated time passes only inside its commands: these
tests read the bridge's time (/sim/scene's stamp) across wall-clock pauses, moves and
advances, and check where each advance holds to the control tick.
"""

import threading
import time

import numpy as np
import pytest
from rclpy.qos import QoSProfile, QoSReliabilityPolicy

from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import Image
from std_srvs.srv import Trigger
from vial_msgs.msg import MonitorHeartbeat

from ur5_driver_sim.bridge_messages import seconds_of
from bridge_up import bridge_up

pytestmark = pytest.mark.ros

TICK = 0.008                # the control period [s]
RELIABLE = QoSProfile(depth=100, reliability=QoSReliabilityPolicy.RELIABLE)


@pytest.fixture(scope='module')
def bridge(module_nodes):
    """A bridge as vial_system starts it (triggered camera, sim time), as fast as possible;
    guard_wait short, for the refusal of a monitor that never arms."""
    params = {'real_time_factor': 0.0, 'camera_rate': 2.0, 'seed': 3, 'camera_trigger': True,
              'use_sim_time': True, 'guard_wait': 0.5}
    with bridge_up(module_nodes, 'hold_test_client', params, clean_log=True) as (client, proc):
        yield client, proc, module_nodes


@pytest.fixture
def cell(bridge):
    """The client on a new scene held from its start; time runs free again after the test."""
    client, proc, procs = bridge
    response = client.reset(5, hold=True)
    assert response.success, response.message
    yield client
    assert client.hold(False).success
    assert proc.poll() is None, 'the bridge died:\n' + procs.output(proc)


def now(client):
    return seconds_of(client.scene().header.stamp)


def held_pose(client):
    """The TCP matrix of the held tick (its sample may still be on its way)."""
    from ur5_driver_sim.bridge_messages import matrix_of
    return matrix_of(client.latest('tcp', newer_than=now(client) - 1e-6).pose)


def still(client, pause=0.3):
    """The bridge's time before and after a wall-clock pause."""
    before = now(client)
    time.sleep(pause)
    return before, now(client)


def test_held_time_passes_only_inside_a_command(cell):
    reset_at = now(cell)
    before, after = still(cell)
    assert before == after == reset_at
    # The held tick's arm state is published (no tick of the new scene has yet).
    assert seconds_of(cell.latest('tcp', newer_than=reset_at - 1e-6).header.stamp) == reset_at

    target = held_pose(cell)
    target[2, 3] += 0.02
    result = cell.move(target, 0.1, 0.5)
    assert result.success, result.message
    ended = now(cell)
    assert ended > reset_at + 0.2                  # 20 mm at 0.1 m/s
    before, after = still(cell)
    assert before == after == ended
    # Held on the tick the move ended: the newest sample is of that tick.
    assert seconds_of(cell.latest('tcp').header.stamp) == pytest.approx(ended, abs=1e-9)

    answer = cell.advance(seconds=0.1)
    assert answer.success, answer.message
    # The first tick at or after 0.1 s: 13 ticks of 8 ms.
    assert seconds_of(answer.stamp) == pytest.approx(ended + 13 * TICK, abs=1e-6)
    before, after = still(cell)
    assert before == after == pytest.approx(seconds_of(answer.stamp), abs=1e-9)

    answer = cell.advance(seconds=0.016)           # exactly two ticks
    assert seconds_of(answer.stamp) == pytest.approx(ended + 15 * TICK, abs=1e-6)

    held = cell.hold(False)
    assert held.success and 'runs free' in held.message
    before, after = still(cell)
    assert after > before


@pytest.mark.parametrize('fields, expected', [
    ({}, 'no condition'),
    ({'seconds': -1.0}, 'must be finite and >= 0'),
    ({'seconds': float('nan')}, 'must be finite and >= 0'),
    ({'digit_frames': 2}, 'publishes no DIGIT frames'),
    ({'until_released_by': 'nobody'}, "monitor 'nobody' did not arm within 0.5 s"),
])
def test_bad_advances_are_refused_and_let_no_time_pass(cell, fields, expected):
    before = now(cell)
    answer = cell.advance(**fields)
    assert not answer.success and expected in answer.message, answer.message
    assert seconds_of(answer.stamp) == before
    assert now(cell) == before


def test_an_advance_until_a_monitor_releases_holds_on_the_sample_it_decided_on(cell):
    # A monitor in lockstep on /ur5/tcp_pose acknowledges samples and, on the fifth after
    # arming, releases instead: time holds on that sample's tick, however slow the monitor.
    node = cell.node
    beats = node.create_publisher(MonitorHeartbeat, '/monitors/heartbeat', RELIABLE)
    start = now(cell)
    seen, decided = [], threading.Event()

    def beat(stamp, armed):
        msg = MonitorHeartbeat(monitor='test_monitor', topic='/ur5/tcp_pose', armed=armed)
        msg.header.stamp = stamp
        beats.publish(msg)

    def on_pose(msg):
        t = seconds_of(msg.header.stamp)
        if decided.is_set() or t <= start + 1e-9:
            return
        seen.append(t)
        time.sleep(0.01)                            # a slow monitor
        if len(seen) == 5:
            decided.set()
            beat(msg.header.stamp, False)
        else:
            beat(msg.header.stamp, True)

    subscription = node.create_subscription(PoseStamped, '/ur5/tcp_pose', on_pose, RELIABLE)
    try:
        time.sleep(0.5)                             # matched before arming
        beat(cell.latest('tcp').header.stamp, True)
        answer = cell.advance(until_released_by='test_monitor')
        assert answer.success, answer.message
        assert decided.wait(5.0)
        assert seen == pytest.approx([start + k * TICK for k in range(1, 6)], abs=1e-6)
        assert seconds_of(answer.stamp) == pytest.approx(seen[-1], abs=1e-9)
        assert still(cell) == (pytest.approx(seen[-1], abs=1e-9),) * 2
    finally:
        node.destroy_subscription(subscription)
        node.destroy_publisher(beats)


def set_parameter(cell, name, value):
    """Set one ur5_bridge parameter live (a bool or a double); its SetParametersResult."""
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    if isinstance(value, bool):
        value = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
    else:
        value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    client = cell.node.create_client(SetParameters, '/ur5_bridge/set_parameters')
    try:
        request = SetParameters.Request(parameters=[Parameter(name=name, value=value)])
        return cell._wait(client.call_async(request), 10, 'set_parameters').results[0]
    finally:
        cell.node.destroy_client(client)


@pytest.mark.parametrize('triggered', [True, False])
def test_a_frame_asked_for_while_held_is_rendered_at_the_held_time(cell, triggered):
    # Triggered or streaming: no frame falls due while time is held, so the one a reader asks
    # for (the rack detector asks either camera) is rendered at the held time.
    images, poses = [], []
    subscription = cell.node.create_subscription(
        Image, '/camera/color/image_raw', lambda m: images.append(seconds_of(m.header.stamp)),
        QoSProfile(depth=2, reliability=QoSReliabilityPolicy.RELIABLE))
    # Subscribed after the hold's one publish of the arm state: as a rack detector whose
    # subscription matched late, it has no pose until the frame asked for brings one.
    pose_subscription = cell.node.create_subscription(
        PoseStamped, '/ur5/tcp_pose', lambda m: poses.append(seconds_of(m.header.stamp)),
        RELIABLE)
    trigger = cell.node.create_client(Trigger, '/camera/trigger')
    assert set_parameter(cell, 'camera_trigger', triggered).successful
    try:
        time.sleep(0.5)                             # matched
        assert images == [] and poses == []         # held: nothing falls due
        held = now(cell)
        answer = cell._wait(trigger.call_async(Trigger.Request()), 10, '/camera/trigger')
        assert answer.success and f'time is held: a frame at t={held:.3f} s' in answer.message
        deadline = time.monotonic() + 10.0
        while not (images and poses) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert images == [held]
        assert poses == [held], 'the frame came without the arm state of its tick'
        assert now(cell) == held
    finally:
        assert set_parameter(cell, 'camera_trigger', True).successful
        cell.node.destroy_subscription(subscription)
        cell.node.destroy_subscription(pose_subscription)
        cell.node.destroy_client(trigger)


def test_a_hold_nobody_commands_expires_and_a_reset_without_hold_releases_it(cell):
    def set_timeout(seconds):
        return set_parameter(cell, 'hold_timeout', seconds)

    try:
        assert not set_timeout(0.0).successful      # must be > 0
        assert set_timeout(0.5).successful
        before = now(cell)
        time.sleep(1.0)
        assert now(cell) > before                   # expired: runs free
    finally:
        assert set_timeout(30.0).successful
    assert cell.hold(True).success
    before, after = still(cell)
    assert before == after
    assert cell.reset(6).success                    # hold false: the new scene runs free
    before, after = still(cell)
    assert after > before


def test_outcomes_of_a_held_move_do_not_depend_on_the_wall_clock(cell):
    # The same scene, the same moves, with and without wall-clock pauses between them: the
    # same simulated times and the same state, to the bit.
    def run(pause):
        response = cell.reset(8, hold=True)
        assert response.success
        start = seconds_of(response.truth.header.stamp)
        # The new scene's first sample (a reset starts one tick after the old scene's last).
        home = cell.latest('tcp', newer_than=start - 1e-6).pose
        assert seconds_of(cell.latest('tcp', newer_than=start - 1e-6).header.stamp) == start
        stamps, poses = [], []
        for dz in (0.03, -0.02, 0.01):
            time.sleep(pause)
            target = held_pose(cell)
            target[2, 3] += dz
            assert cell.move(target, 0.2, 1.0).success
            stamps.append(now(cell) - start)
            poses.append(held_pose(cell))
        time.sleep(pause)
        cell.advance(seconds=0.2)
        truth = cell.latest('truth', newer_than=now(cell) - 1e-6)
        return home, stamps, poses, truth.vial_pose

    first = run(0.0)
    second = run(0.4)
    assert first[0] == second[0]
    assert first[1] == pytest.approx(second[1], abs=1e-9)
    for a, b in zip(first[2], second[2]):
        assert np.array_equal(a, b)
    assert first[3] == second[3]
