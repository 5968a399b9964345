"""Two nodes of a test, each in a context of its own: a writer and a reader spun by a
QueueAwareExecutor, as in a real node (test_polled.py, test_threaded.py)."""

import contextlib
import threading

import rclpy

from vial_common.executors import QueueAwareExecutor


@contextlib.contextmanager
def two_nodes(writer, reader, reader_overrides=()):
    """Yield (writer node, reader node); everything is shut down on exit."""
    contexts, nodes = [], []
    for name, overrides in ((writer, []), (reader, list(reader_overrides))):
        ctx = rclpy.Context()
        rclpy.init(context=ctx)
        contexts.append(ctx)
        nodes.append(rclpy.create_node(f'test_{name}', context=ctx,
                                       parameter_overrides=overrides))
    executor = QueueAwareExecutor(num_threads=2, context=contexts[1])
    executor.add_node(nodes[1])
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        yield nodes
    finally:
        executor.shutdown(timeout_sec=5)
        spinner.join(timeout=5)
        for node, ctx in zip(nodes, contexts):
            node.destroy_node()
            rclpy.try_shutdown(context=ctx)
