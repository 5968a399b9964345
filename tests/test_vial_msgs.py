"""Every vial_msgs interface is generated, importable, and survives a real DDS round trip."""

import importlib
import threading
import time

import pytest
import rclpy
from rclpy.action import ActionClient, ActionServer
from rclpy.executors import MultiThreadedExecutor

pytestmark = pytest.mark.ros

MESSAGES = ['ContactEvent', 'MonitorHeartbeat', 'RackDetection', 'SceneTruth', 'SlotCandidate',
            'TactileContact', 'TrialResult']
SERVICES = ['CalibrateTactile', 'DetectRack', 'GetScene', 'Gripper', 'PlanSearch', 'ResetScene',
            'TriggerInsertion']
ACTIONS = ['InsertVial', 'MoveLinear']

_PRIMITIVES = {
    'boolean': lambda i: bool(i % 2 == 0),
    'string': lambda i: f'value-{i}',
    'double': lambda i: 0.25 * i + 0.125,
    'float': lambda i: 0.5 * i,
    'int32': lambda i: -3 * i - 1,
    'uint32': lambda i: 7 * i + 2,
    'int64': lambda i: -11 * i,
    'uint64': lambda i: 13 * i,
    'uint8': lambda i: (5 * i + 1) % 256,
    'int8': lambda i: -(i % 100),
    'uint16': lambda i: 17 * i,
    'int16': lambda i: -17 * i,
    'octet': lambda i: bytes([i % 256]),
}


def _type_class(type_name):
    package, name = type_name.split('/')
    return getattr(importlib.import_module(f'{package}.msg'), name)


def _value(type_name, seed):
    if type_name.startswith('sequence<'):
        inner = type_name[len('sequence<'):-1].split(',')[0]
        return [_value(inner, seed + k) for k in range(3)]
    if type_name in _PRIMITIVES:
        return _PRIMITIVES[type_name](seed)
    return filled(_type_class(type_name)(), seed)


def filled(msg, seed=1):
    """Fill every field of a message with distinct non-default values."""
    for k, (field, type_name) in enumerate(sorted(msg.get_fields_and_field_types().items())):
        value = _value(type_name, seed + k)
        if field == 'orientation' or (type_name == 'geometry_msgs/Quaternion'):
            value = _type_class('geometry_msgs/Quaternion')(x=0.0, y=0.0, z=0.6, w=0.8)
        if type_name == 'builtin_interfaces/Time':
            value = _type_class('builtin_interfaces/Time')(sec=seed, nanosec=1000 * seed)
        setattr(msg, field, value)
    return msg


class _Graph:
    """Two rclpy contexts (two DDS participants) that talk through the middleware."""

    def __init__(self):
        self.contexts, self.nodes, self.executors, self.threads = [], [], [], []
        # Entities live until close(): destroying one while an executor spins races in
        # rclpy (the executor thread dies with InvalidHandle).
        self.keep = []
        for name in ('roundtrip_a', 'roundtrip_b'):
            ctx = rclpy.Context()
            rclpy.init(context=ctx)
            node = rclpy.create_node(name, context=ctx)
            ex = MultiThreadedExecutor(context=ctx)
            ex.add_node(node)
            th = threading.Thread(target=ex.spin, daemon=True)
            th.start()
            self.contexts.append(ctx)
            self.nodes.append(node)
            self.executors.append(ex)
            self.threads.append(th)

    def close(self):
        for ex, th, node, ctx in zip(self.executors, self.threads, self.nodes, self.contexts):
            ex.shutdown(timeout_sec=5)
            th.join(timeout=5)
            node.destroy_node()
            rclpy.try_shutdown(context=ctx)


@pytest.fixture(scope='module')
def graph():
    g = _Graph()
    yield g
    g.close()


def _wait(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f'{what} did not happen within {timeout} s')
        time.sleep(0.01)


@pytest.mark.parametrize('name', MESSAGES)
def test_message_round_trip(graph, name):
    msg_type = getattr(importlib.import_module('vial_msgs.msg'), name)
    sent = filled(msg_type())
    received = []
    pub_node, sub_node = graph.nodes
    sub = sub_node.create_subscription(msg_type, f'/roundtrip/{name}', received.append, 10)
    pub = pub_node.create_publisher(msg_type, f'/roundtrip/{name}', 10)
    graph.keep += [pub, sub]
    _wait(lambda: pub.get_subscription_count() > 0, 10, f'discovery of /roundtrip/{name}')
    pub.publish(sent)
    _wait(lambda: received, 10, f'delivery of {name}')
    assert received[0] == sent


@pytest.mark.parametrize('name', SERVICES)
def test_service_round_trip(graph, name):
    srv_type = getattr(importlib.import_module('vial_msgs.srv'), name)
    request, response = filled(srv_type.Request(), 3), filled(srv_type.Response(), 5)
    seen = []

    def handle(req, resp):
        seen.append(req)
        return response

    server_node, client_node = graph.nodes
    server = server_node.create_service(srv_type, f'/roundtrip/{name}', handle)
    client = client_node.create_client(srv_type, f'/roundtrip/{name}')
    graph.keep += [server, client]
    assert client.wait_for_service(timeout_sec=10), f'/roundtrip/{name} not discovered'
    future = client.call_async(request)
    _wait(future.done, 10, f'call of {name}')
    assert seen[0] == request
    assert future.result() == response


@pytest.mark.parametrize('name', ACTIONS)
def test_action_round_trip(graph, name):
    action_type = getattr(importlib.import_module('vial_msgs.action'), name)
    goal = filled(action_type.Goal(), 2)
    feedback = filled(action_type.Feedback(), 4)
    result = filled(action_type.Result(), 6)
    goals_seen, feedback_seen = [], []

    def execute(handle):
        goals_seen.append(handle.request)
        handle.publish_feedback(feedback)
        time.sleep(0.2)
        handle.succeed()
        return result

    server_node, client_node = graph.nodes
    server = ActionServer(server_node, action_type, f'/roundtrip/{name}', execute)
    client = ActionClient(client_node, action_type, f'/roundtrip/{name}')
    graph.keep += [server, client]
    assert client.wait_for_server(timeout_sec=10), f'/roundtrip/{name} not discovered'
    send = client.send_goal_async(goal, feedback_callback=lambda m: feedback_seen.append(
        m.feedback))
    _wait(send.done, 10, f'{name} goal acceptance')
    handle = send.result()
    assert handle.accepted
    result_future = handle.get_result_async()
    _wait(result_future.done, 10, f'{name} result')
    assert goals_seen[0] == goal
    assert result_future.result().result == result
    _wait(lambda: feedback_seen, 5, f'{name} feedback')
    assert feedback_seen[0] == feedback


def test_constants_are_typed():
    from vial_msgs.action import MoveLinear
    from vial_msgs.msg import ContactEvent, SceneTruth, TactileContact, TrialResult
    from vial_msgs.srv import Gripper
    assert TrialResult.FAILURE_RIM == 'rim'
    assert TrialResult.FAILURE_NONE == ''
    assert Gripper.Request.COMMAND_CLOSE == 2
    assert MoveLinear.Result.ERROR_UNREACHABLE == 3
    assert ContactEvent.REASON_SENSOR_SILENT == 2
    assert SceneTruth.VIAL_IN_SLOT == 2
    assert TactileContact.STATUS_SENSOR_SILENT == 2
