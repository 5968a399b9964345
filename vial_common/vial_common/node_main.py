"""The ``main()`` every node of the stack shares: start, spin, Ctrl-C, clean shutdown.

A node whose constructor raises one of its start errors (a bad parameter, an unreadable
file) logs ``cannot start: <reason>`` as fatal and exits with status 2: a clear error, not a
traceback. Ctrl-C (and an external ``rclpy.shutdown``) ends the spin quietly. A node that
can no longer serve (a thread of its own died) calls ``fail(node, reason)`` from any thread:
the spin ends, the node is shut down as on Ctrl-C, ``stopped: <reason>`` is logged as fatal
and the process exits with status 1, so that whoever started it sees it gone (not a node that
answers nothing). The order of the
shutdown matters: the node's own ``close`` first (threads of its own), then the executor (an
executor still spinning in a thread makes Python abort at exit), then the node, then rclpy.

``flag_signals=True`` is for a node whose ``close`` must run to its end (the recorder closes
its bag there): rclpy's signal handler is not installed, so no SIGINT or SIGTERM ever raises
KeyboardInterrupt in the middle of anything. The signal only sets a flag; the main thread,
which spins with a short timeout, sees it and calls ``close`` itself. A second signal (a
parent-death SIGINT after a Ctrl-C to the process group) sets the flag again and does nothing
else.
"""

import signal
import threading

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions

from vial_common.executors import QueueAwareExecutor
from vial_common.polled import destroy_threaded


# [s] How long the main thread waits for work before it looks at the signal flag again.
FLAG_POLL = 0.1
# The attribute ``fail`` leaves on a node: why it must stop.
_FATAL = '_vial_fatal_reason'


def fail(node, reason):
    """Stop the node ``run_node`` spins, from any thread: it exits 1 naming ``reason``."""
    setattr(node, _FATAL, str(reason))
    try:
        rclpy.shutdown(context=node.context)
    except Exception:  # noqa: B902 - already shut down (a Ctrl-C at the same time): fine
        pass


def run_node(make_node, name, start_errors, num_threads, close=None, args=None,
             flag_signals=False):
    """Create the node with ``make_node()`` and spin it until Ctrl-C.

    Args:
        make_node: returns the node (called after ``rclpy.init``).
        name: the node's name, for the fatal log line when it cannot start.
        start_errors: exception class(es) the constructor raises for bad configuration.
        num_threads: worker threads of the QueueAwareExecutor.
        close: called with the node before the executor is shut down, or None.
        args: command-line arguments for ``rclpy.init`` (None: ``sys.argv``).
        flag_signals: SIGINT and SIGTERM set a flag the spin loop checks instead of raising
            KeyboardInterrupt (see the module doc).

    Raises:
        SystemExit: with status 2 when the node cannot start.

    """
    stop = threading.Event()
    if flag_signals:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda *_: stop.set())
    else:
        rclpy.init(args=args)
    node = None
    executor = None
    try:
        try:
            node = make_node()
        except start_errors as e:
            rclpy.logging.get_logger(name).fatal(f'cannot start: {e}')
            raise SystemExit(2)
        executor = QueueAwareExecutor(num_threads=num_threads)
        executor.add_node(node)
        try:
            if flag_signals:
                while not stop.is_set() and rclpy.ok():
                    executor.spin_once(timeout_sec=FLAG_POLL)
            else:
                executor.spin()
        except Exception:
            if rclpy.ok():
                raise
            # The Ctrl-C shut the context down while the executor was building its wait set:
            # rclpy 7.1 then raises RCLError ('the given context is not valid') instead of
            # ExternalShutdownException. It is the same shutdown (seen once in CI).
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None and close is not None:
            close(node)
        if node is not None:
            destroy_threaded(node)      # the readers with threads of their own
        if executor is not None:
            executor.shutdown(timeout_sec=5.0)
        if node is not None:
            node.destroy_node()
        shutdown_quietly()
    reason = getattr(node, _FATAL, None) if node is not None else None
    if reason:
        rclpy.logging.get_logger(name).fatal(f'stopped: {reason}')
        raise SystemExit(1)


def shutdown_quietly():
    """``rclpy.try_shutdown()``, which may lose a race with rclpy's own SIGINT handler.

    The handler shuts the default context down from a thread of its own; when it does so
    between try_shutdown's check and its shutdown, rclpy raises RCLError ('rcl_shutdown
    already called'), and the node exited 1 after a clean Ctrl-C (seen once in a fresh-clone
    CI). The context is shut down either way.
    """
    from rclpy._rclpy_pybind11 import RCLError
    try:
        rclpy.try_shutdown()
    except RCLError:
        if rclpy.ok():
            raise
