"""CameraTrigger: asks a triggered camera at once, then once a period, and never a streaming
one (a fake node and client; the bridge's service in the graph is test_bridge.py's)."""

import pytest

from vial_perception.camera_trigger import CameraTrigger


class FakeClient:
    def __init__(self, name):
        self.srv_name = name
        self.ready = True
        self.calls = 0

    def service_is_ready(self):
        return self.ready

    def call_async(self, request):
        self.calls += 1


class FakeNode:
    def __init__(self):
        self.clients = []

    def create_client(self, srv_type, name):
        self.clients.append(FakeClient(name))
        return self.clients[-1]


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_the_first_look_asks_and_the_next_ones_once_a_period():
    node, clock = FakeNode(), Clock()
    trigger = CameraTrigger(node, period=0.1, clock=clock)
    assert trigger.service == '/camera/trigger'
    assert trigger.request() and not trigger.request()
    clock.t += 0.05
    assert not trigger.request()
    clock.t += 0.06
    assert trigger.request()
    trigger.start()                 # a new frame is awaited: ask at once
    assert trigger.request()
    assert node.clients[0].calls == trigger.requests == 3


def test_a_camera_that_serves_no_trigger_is_never_asked():
    node = FakeNode()
    trigger = CameraTrigger(node)
    node.clients[0].ready = False   # the RealSense driver: a stream, no trigger service
    assert not trigger.request() and node.clients[0].calls == 0
    silent = CameraTrigger(FakeNode(), service='')
    assert silent.service is None and not silent.request()


def test_a_period_that_is_not_positive_is_refused():
    with pytest.raises(ValueError, match='period must be > 0'):
        CameraTrigger(FakeNode(), period=0.0)


def test_a_service_name_that_is_not_one_is_refused_as_a_value_error():
    from rclpy.exceptions import InvalidServiceNameException

    class RefusingNode(FakeNode):
        def create_client(self, srv_type, name):
            raise InvalidServiceNameException(name, 'bad characters', 3)
    with pytest.raises(ValueError, match="camera trigger service 'bad name!'"):
        CameraTrigger(RefusingNode(), service='bad name!')
