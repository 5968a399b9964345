"""SafeActionClient gets the response of every goal it sends (none is ignored as unexpected).

A trivial action server answers at once; the client sends goals one after the other from a
thread of its own while a multi-threaded executor spins it, as the orchestrator's port does.
Every goal response and every result must arrive. (With rclpy's own ActionClient a response
that overtakes the filing of its future is dropped with "Ignoring unexpected goal response";
how often depends on the host's timing, so that is not asserted here.)
"""

import threading
import time

import pytest
import rclpy
from rclpy.action import ActionServer

from vial_msgs.action import MoveLinear

from vial_common.action_client import SafeActionClient
from vial_common.executors import QueueAwareExecutor

pytestmark = pytest.mark.ros

GOALS = 400


def _wait(future, timeout):
    deadline = time.monotonic() + timeout
    while not future.done():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.0005)
    return True


def test_every_goal_response_and_result_arrives():
    contexts, executors, threads = [], [], []

    def execute(goal_handle):
        goal_handle.succeed()
        return MoveLinear.Result(success=True)
    try:
        nodes = []
        for name in ('server', 'client'):
            ctx = rclpy.Context()
            rclpy.init(context=ctx)
            contexts.append(ctx)
            nodes.append(rclpy.create_node(f'action_test_{name}', context=ctx))
        server_node, client_node = nodes
        server = ActionServer(server_node, MoveLinear, '/action_test/move', execute)
        client = SafeActionClient(client_node, MoveLinear, '/action_test/move')
        for node, ctx in zip(nodes, contexts):
            executor = QueueAwareExecutor(num_threads=4, context=ctx)
            executor.add_node(node)
            executors.append(executor)
            threads.append(threading.Thread(target=executor.spin, daemon=True))
            threads[-1].start()
        assert client.wait_for_server(timeout_sec=20.0), 'the action server was not found'
        for i in range(GOALS):
            sent = client.send_goal_async(MoveLinear.Goal(speed=0.1))
            assert _wait(sent, 5.0), f'goal {i}: no goal response within 5 s'
            handle = sent.result()
            assert handle.accepted
            assert _wait(handle.get_result_async(), 5.0), f'goal {i}: no result within 5 s'
        server.destroy()
        client.destroy()
    finally:
        for executor in executors:
            executor.shutdown(timeout_sec=2)
        for thread in threads:
            thread.join(timeout=2)
        for node in nodes:
            node.destroy_node()
        for ctx in contexts:
            ctx.try_shutdown()
