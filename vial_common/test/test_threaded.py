"""ThreadedSubscription and the threaded /clock: a thread of its own reads the stream."""

import threading
import time

import pytest
from rclpy.clock import ClockType
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import UInt32

from vial_common.polled import ThreadedSubscription
from vial_common.threaded_clock import on_clock_tick, PeriodSchedule, take_clock_in_a_thread

from two_nodes import two_nodes   # this folder's helper

pytestmark = pytest.mark.ros

RELIABLE = QoSProfile(depth=50, reliability=QoSReliabilityPolicy.RELIABLE)


@pytest.fixture
def graph():
    """A publishing node and a reading node (use_sim_time), each in its own context; the
    reading node is spun by an executor, as in a real node."""
    with two_nodes('threaded_pub', 'threaded_sub', [
            Parameter('use_sim_time', Parameter.Type.BOOL, True)]) as nodes:
        yield nodes


def wait_for(condition, what, timeout=20.0):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


def wait_matched(publisher, reader):
    # Discovery is per side: samples published before both ends matched are lost.
    wait_for(lambda: publisher.get_subscription_count() >= 1 and
             reader.get_publisher_count() >= 1, 'never matched')


def test_every_message_reaches_the_callback_in_order_in_the_readers_thread(graph):
    pub_node, sub_node = graph
    publisher = pub_node.create_publisher(UInt32, '/threaded_test/a', RELIABLE)
    got, threads = [], set()

    def on_message(msg):
        got.append(msg.data)
        threads.add(threading.current_thread().name)
    reader = ThreadedSubscription(sub_node, UInt32, '/threaded_test/a', on_message, depth=50)
    try:
        wait_matched(publisher, reader)
        # Not a subscription of the node's executor: nothing of it is in the node's list.
        assert all(s.topic_name != '/threaded_test/a' for s in sub_node.subscriptions)
        assert reader.topic_name == '/threaded_test/a'
        for i in range(200):
            publisher.publish(UInt32(data=i))
            if i % 20 == 0:
                time.sleep(0.01)
        wait_for(lambda: len(got) >= 200, f'{len(got)} of 200 delivered')
        assert got == list(range(200))
        assert threads == {'threaded /threaded_test/a'}
    finally:
        reader.destroy()
    # Destroyed: the thread has ended and nothing more is delivered.
    assert not reader._thread.is_alive()
    publisher.publish(UInt32(data=999))
    time.sleep(0.3)
    assert got[-1] == 199


def test_a_callback_that_raises_is_reported_and_ends_the_reader(graph):
    pub_node, sub_node = graph
    publisher = pub_node.create_publisher(UInt32, '/threaded_test/b', RELIABLE)
    errors, got = [], []

    def on_message(msg):
        got.append(msg.data)
        if msg.data == 3:
            raise ValueError('sample 3 is bad')
    reader = ThreadedSubscription(sub_node, UInt32, '/threaded_test/b', on_message,
                                  on_error=errors.append)
    try:
        wait_matched(publisher, reader)
        for i in range(6):
            publisher.publish(UInt32(data=i))
            time.sleep(0.02)
        wait_for(lambda: errors, 'no error reported')
        assert isinstance(errors[0], ValueError) and 'sample 3' in str(errors[0])
        reader._thread.join(timeout=2.0)
        assert not reader._thread.is_alive() and got == [0, 1, 2, 3]
    finally:
        reader.destroy()


def test_a_callback_failing_because_the_context_shut_down_is_the_shutdown_not_an_error(graph):
    # A Ctrl-C shuts the context down from rclpy's signal handler while a message is being
    # handed over; the callback's publish then fails. The reader ends without an error.
    import rclpy
    pub_node, sub_node = graph
    publisher = pub_node.create_publisher(UInt32, '/threaded_test/shutdown', RELIABLE)
    out = sub_node.create_publisher(UInt32, '/threaded_test/echo', RELIABLE)
    errors, entered, shut = [], threading.Event(), threading.Event()

    def on_message(msg):
        entered.set()
        shut.wait(10.0)
        out.publish(msg)            # raises: the context is gone
    reader = ThreadedSubscription(sub_node, UInt32, '/threaded_test/shutdown', on_message,
                                  on_error=errors.append)
    try:
        wait_matched(publisher, reader)
        publisher.publish(UInt32(data=1))
        assert entered.wait(10.0), 'the message never reached the callback'
        rclpy.shutdown(context=sub_node.context)
        shut.set()
        reader._thread.join(timeout=5.0)
        assert not reader._thread.is_alive()
        assert errors == []
    finally:
        shut.set()
        reader.destroy()


def test_the_node_clock_follows_clock_read_by_its_own_thread(graph):
    pub_node, sub_node = graph
    take_clock_in_a_thread(sub_node)
    take_clock_in_a_thread(sub_node)        # twice is once
    assert all(s.topic_name != '/clock' for s in sub_node.subscriptions)
    publisher = pub_node.create_publisher(Clock, '/clock', 10)
    clock = sub_node.get_clock()
    assert clock.clock_type == ClockType.ROS_TIME and clock.ros_time_is_active

    def publish_until(seconds):
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = seconds, 500
        deadline = time.monotonic() + 20.0
        while clock.now().nanoseconds != seconds * 1_000_000_000 + 500:
            assert time.monotonic() < deadline, f'the node clock is at {clock.now()}'
            publisher.publish(msg)
            time.sleep(0.01)
    publish_until(42)
    publish_until(43)
    # use_sim_time false: system time, the subscription gone; true again: /clock again.
    sub_node.set_parameters([Parameter('use_sim_time', Parameter.Type.BOOL, False)])
    assert not clock.ros_time_is_active and sub_node._time_source._clock_sub is None
    assert abs(clock.now().nanoseconds * 1e-9 - time.time()) < 5.0
    sub_node.set_parameters([Parameter('use_sim_time', Parameter.Type.BOOL, True)])
    publish_until(44)


def test_a_period_is_due_at_the_first_reading_in_each_and_at_once_after_the_clock_went_back():
    schedule = PeriodSchedule(0.010)
    ms = 1_000_000
    readings = [0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 33, 58, 59, 61]
    due = [t for t in readings if schedule.due(t * ms)]
    # As a 10 ms timer fires on a clock stepping 3 ms: once in each whole period it enters,
    # and once only after a jump over several periods (no burst).
    assert due == [0, 12, 21, 30, 58, 61]
    assert schedule.due(5 * ms)             # back: a restarted simulation checks at once
    assert not schedule.due(6 * ms)
    for bad in (0.0, -0.01, float('nan'), float('inf'), True, '0.01'):
        with pytest.raises(ValueError, match='period'):
            PeriodSchedule(bad)


def test_a_tick_callback_runs_on_the_clock_thread_once_a_period(graph):
    pub_node, sub_node = graph
    with pytest.raises(RuntimeError, match='take_clock_in_a_thread'):
        on_clock_tick(sub_node, lambda: None, 0.01)
    take_clock_in_a_thread(sub_node)
    with pytest.raises(ValueError, match='period'):
        on_clock_tick(sub_node, lambda: None, 0.0)
    clock = sub_node.get_clock()
    seen = []
    on_clock_tick(sub_node, lambda: seen.append((clock.now().nanoseconds,
                                                 threading.current_thread().name)), 0.010)
    publisher = pub_node.create_publisher(Clock, '/clock', 10)
    wait_for(lambda: publisher.get_subscription_count() >= 1, 'never matched')
    sent = []
    for k in range(1, 400):
        msg = Clock()                           # 3 ms of simulated time a message
        msg.clock.sec, msg.clock.nanosec = 7, k * 3_000_000
        publisher.publish(msg)
        sent.append(7_000_000_000 + k * 3_000_000)
        time.sleep(0.002)
        if len(seen) >= 20:
            break
    wait_for(lambda: len(seen) >= 20, f'{len(seen)} ticks of {len(sent)} /clock messages')
    # Each call sees the node clock already at a time /clock sent (depth 1: some may be
    # skipped, never reordered), at most one a 10 ms period, on the clock's own thread.
    times = [t for t, _ in seen]
    assert set(times) <= set(sent)
    periods = [t // 10_000_000 for t in times]
    assert periods == sorted(set(periods)), times
    assert len(seen) < len(sent) * 0.5, 'called at every /clock, not once a period'
    assert all(name != threading.main_thread().name for _, name in seen)
    assert len({name for _, name in seen}) == 1


def test_nothing_is_handed_over_before_start_and_what_came_is_kept(graph):
    pub_node, sub_node = graph
    publisher = pub_node.create_publisher(UInt32, '/threaded_test/c', RELIABLE)
    got = []
    reader = ThreadedSubscription(sub_node, UInt32, '/threaded_test/c',
                                  lambda m: got.append(m.data), depth=10, autostart=False)
    try:
        wait_matched(publisher, reader)
        for i in range(3):
            publisher.publish(UInt32(data=i))
        time.sleep(0.3)
        assert got == []                # not started: kept by the middleware
        reader.start()
        wait_for(lambda: len(got) >= 3, f'{got} after start')
        assert got == [0, 1, 2]
    finally:
        reader.destroy()


def test_a_wait_that_fails_while_open_is_reported(graph):
    # The reader's wait raising (here: its handle destroyed under it, as a bug would) ends
    # the thread through on_error, not silently.
    pub_node, sub_node = graph
    errors = []
    reader = ThreadedSubscription(sub_node, UInt32, '/threaded_test/d', lambda m: None,
                                  on_error=errors.append, autostart=False)

    class BrokenWaitSet:
        def clear_entities(self):
            raise RuntimeError('the wait set is broken')
    try:
        assert reader._wait(BrokenWaitSet()) is False
        assert len(errors) == 1 and 'broken' in str(errors[0])
        reader._closed.set()            # closed: the same failure is the expected end
        assert reader._wait(BrokenWaitSet()) is False and len(errors) == 1
    finally:
        reader.destroy()
