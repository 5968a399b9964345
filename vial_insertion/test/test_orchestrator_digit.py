"""The orchestrator with the DIGIT fingertips (tactile, force_tactile), and alone.

A module of its own: each module brings up one system (``System``) for its tests, and two
systems on one ROS domain are refused. See test_orchestrator.py for what is checked.
"""

import math
import pathlib
import time

import pytest

from vial_msgs.srv import TriggerInsertion

from vial_insertion.system import System

from test_orchestrator import Cell, run_and_check

pytestmark = pytest.mark.ros


def test_a_missing_graph_is_named(nodes, ros_client):
    """The orchestrator alone: a trial is refused naming what it waits for; it lives on."""
    proc = nodes.start('vial_insertion', 'orchestrator', params={'use_sim_time': True})
    client = ros_client.node.create_client(TriggerInsertion, '/trigger_insertion')
    ros_client.wait_for_service(client, timeout=60)
    reply = ros_client.call(client, TriggerInsertion.Request(modality='force'), timeout=60)
    assert not reply.success
    for name in ('/ur5/move_linear', '/ur5/gripper', '/rack_detector/detect',
                 '/force_monitor/arm'):
        assert name in reply.message, reply.message
    assert not math.isfinite(reply.result.target.x)
    deadline = time.monotonic() + 15
    while 'waiting for' not in nodes.output(proc):
        assert time.monotonic() < deadline, nodes.output(proc)
        time.sleep(0.1)
    assert proc.poll() is None


@pytest.fixture(scope='module')
def digit_system(tmp_path_factory):
    system = System(fingertips='digit', real_time_factor=1.0,
                    log_dir=tmp_path_factory.mktemp('digit_system'))
    with system:
        yield system


def test_tactile_and_force_tactile_trials_are_judged_as_the_truth_says(
        digit_system, ros_client):
    cell = Cell(ros_client)
    result, names = run_and_check(cell, 'tactile')
    assert 'reference' in names and 'neutral' in names
    result, names = run_and_check(cell, 'force_tactile')
    assert 'zero' in names and 'neutral' in names
    # The simulated DIGITs come calibrated, and both methods corrected every descent for
    # where the vial sat in the grasp (the paper's in-hand correction).
    tracker = pathlib.Path(digit_system.log_path('digit_tracker')).read_text()
    assert "loaded calibration of 'left' from" in tracker and \
        'digit_calibration_sim.yaml' in tracker, tracker[-2000:]
    log = pathlib.Path(digit_system.log_path('orchestrator')).read_text()
    for modality in ('tactile', 'force_tactile'):
        assert f'[{modality}] approach (attempts 0): in-hand correction: the vial' in log, \
            log[-3000:]
