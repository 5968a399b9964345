"""PolledSubscription: a real subscription of its node, read on demand, never woken."""

import time

import pytest
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
from std_msgs.msg import UInt32

from vial_common.polled import PolledSubscription

from two_nodes import two_nodes   # this folder's helper

pytestmark = pytest.mark.ros


@pytest.fixture
def graph():
    """A publishing node and a polling node, each in its own context; the polling node is
    spun by an executor (as in a real node), which must never run anything for the poll."""
    with two_nodes('polled_pub', 'polled_sub') as nodes:
        yield nodes


def wait_matched(publisher, polled, timeout=20.0):
    """Both ends matched (discovery is per side: samples before are lost)."""
    deadline = time.monotonic() + timeout
    while publisher.get_subscription_count() < 1 or polled.get_publisher_count() < 1:
        assert time.monotonic() < deadline, 'the polled subscription never matched'
        time.sleep(0.01)


def take_until(subscription, n, timeout=10.0):
    taken, deadline = [], time.monotonic() + timeout
    while len(taken) < n and time.monotonic() < deadline:
        taken += subscription.take()
        time.sleep(0.01)
    return taken


def test_it_keeps_the_newest_depth_messages_in_order(graph):
    pub_node, sub_node = graph
    publisher = pub_node.create_publisher(
        UInt32, '/polled_test/a', QoSProfile(depth=50, reliability=QoSReliabilityPolicy.RELIABLE))
    polled = PolledSubscription(sub_node, UInt32, '/polled_test/a', depth=5)
    # A subscription of the node in the graph, as one made by create_subscription.
    assert [i.node_name for i in sub_node.get_subscriptions_info_by_topic('/polled_test/a')] \
        == ['test_polled_sub']
    assert polled.topic_name == '/polled_test/a'
    wait_matched(publisher, polled)
    assert polled.take() == []
    for i in range(12):
        publisher.publish(UInt32(data=i))
    time.sleep(0.5)          # all delivered: the middleware kept the newest five
    assert [m.data for m in polled.take()] == [7, 8, 9, 10, 11]
    assert polled.take() == []
    publisher.publish(UInt32(data=99))
    assert [m.data for m in take_until(polled, 1)] == [99]
    polled.destroy()
    polled.destroy()             # idempotent
    assert polled.take() == []
    with pytest.raises(RuntimeError, match='destroyed'):
        polled.get_publisher_count()
    deadline = time.monotonic() + 10.0
    while publisher.get_subscription_count() != 0:
        assert time.monotonic() < deadline, 'the destroyed subscription is still matched'
        time.sleep(0.01)


def test_a_latched_topic_is_read_by_a_late_polled_subscription(graph):
    pub_node, sub_node = graph
    latched = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                         durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
    publisher = pub_node.create_publisher(UInt32, '/polled_test/latched', latched)
    publisher.publish(UInt32(data=7))
    polled = PolledSubscription(sub_node, UInt32, '/polled_test/latched',
                                durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
    assert [m.data for m in take_until(polled, 1)] == [7]
    polled.destroy()


@pytest.mark.parametrize('depth', [0, -1, 2.5, True, None])
def test_a_depth_that_keeps_nothing_is_refused(graph, depth):
    _, sub_node = graph
    with pytest.raises(ValueError, match='at least one sample'):
        PolledSubscription(sub_node, UInt32, '/polled_test/bad', depth=depth)
