"""A mujoco ur5_bridge for one test module, with a CellClient of it (the bridge tests' fixture)."""

import contextlib

from ur5_driver_sim.cell_client import CellClient


@contextlib.contextmanager
def bridge_up(module_nodes, client_name, params, clean_log=False):
    """Start the bridge with ``params`` and yield ``(client, proc)`` once it serves; the
    client is closed after. ``clean_log``: then assert the bridge printed no traceback."""
    proc = module_nodes.start('ur5_driver_sim', 'ur5_bridge', params=params)
    client = CellClient(client_name)
    try:
        client.wait_ready(timeout=60)
    except Exception:
        print(module_nodes.output(proc))
        client.close()
        raise
    try:
        yield client, proc
    finally:
        client.close()
    if clean_log:
        output = module_nodes.output(proc)
        assert 'Traceback' not in output, output
