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

from test_orchestrator import Cell, run_and_check, set_double, set_string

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


def test_an_unreadable_aim_offset_file_refuses_learning_trials_until_a_reset(
        nodes, ros_client, tmp_path):
    """The orchestrator alone, its learned aim offset file not one: it starts, says so, and
    refuses a trial that would use it (not a silent zero); the reset replaces the file."""
    from std_srvs.srv import Trigger
    path = tmp_path / 'aim_offset.yaml'
    path.write_text('version: 1\noffsets: {force: {x: 0.001}}\n')
    proc = nodes.start('vial_insertion', 'orchestrator', params={
        'use_sim_time': True, 'aim_offset_file': str(path), 'aim.learn_offset': True})
    client = ros_client.node.create_client(TriggerInsertion, '/trigger_insertion')
    reset = ros_client.node.create_client(Trigger, '/insertion/reset_aim_offset')
    ros_client.wait_for_service(client, timeout=60)
    ros_client.wait_for_service(reset, timeout=60)
    reply = ros_client.call(client, TriggerInsertion.Request(modality='force'), timeout=60)
    assert not reply.success
    assert f'aim offset file {path}' in reply.message and 'reset_aim_offset' in reply.message, \
        reply.message
    answer = ros_client.call(reset, Trigger.Request())
    assert answer.success and str(path) in answer.message, answer.message
    assert 'offsets: {}' in path.read_text()
    # The offset is fine now: the trial is refused only for the graph that is not up.
    reply = ros_client.call(client, TriggerInsertion.Request(modality='force'), timeout=60)
    assert not reply.success and '/ur5/move_linear' in reply.message, reply.message
    assert 'aim offset' not in reply.message
    assert proc.poll() is None
    assert 'trials with aim.learn_offset are refused until then' in nodes.output(proc)


@pytest.fixture(scope='module')
def digit_system(tmp_path_factory):
    # As fast as the host allows: lockstep holds the simulation for the trackers' frames.
    system = System(fingertips='digit', real_time_factor=0.0,
                    log_dir=tmp_path_factory.mktemp('digit_system'))
    with system:
        yield system


def test_tactile_and_force_tactile_trials_are_judged_as_the_truth_says(
        digit_system, ros_client):
    cell = Cell(ros_client)
    first, names = run_and_check(cell, 'tactile')
    assert 'reference' in names and 'neutral' in names
    result, names = run_and_check(cell, 'force_tactile')
    assert 'zero' in names and 'neutral' in names
    # Held time: the same scene again lands at the same simulated times with the same noise
    # and frames (the captures' and the in-hand correction's frames included), to the bit,
    # whatever ran on the host meanwhile (issue 15, item 3).
    again, _ = run_and_check(cell, 'tactile')
    outcome = [(r.success, r.attempts, r.failure_reason, round(r.runtime, 9),
                r.peak_contact_force, r.release_position.x, r.release_position.y)
               for r in (first, again)]
    assert outcome[0] == outcome[1], outcome
    # The simulated DIGITs come calibrated, and both methods corrected every descent for
    # where the vial sat in the grasp (the paper's in-hand correction).
    tracker = pathlib.Path(digit_system.log_path('digit_tracker')).read_text()
    assert "loaded calibration of 'left' from" in tracker and \
        'digit_calibration_sim.yaml' in tracker, tracker[-2000:]
    log = pathlib.Path(digit_system.log_path('orchestrator')).read_text()
    for modality in ('tactile', 'force_tactile'):
        assert f'[{modality}] approach (attempts 0): in-hand correction: the vial' in log, \
            log[-3000:]


SEARCHED_SEED = 1000      # a scene whose first tactile descent misses the slot
# The gentle tactile descent of docs/results.md: 3 mm/s from 2 mm above r_z to 2 mm below.
GENTLE = (('motion.slow_approach_clearance', 0.002, 0.0),
          ('motion.slow_approach_depth', 0.002, 0.0),
          ('motion.slow_descent_speed', 0.003, 0.005))


def test_a_tactile_trial_searches_by_its_stops_heights(digit_system, ros_client):
    # Beyond the paper (search.strategy stop_height, set live, with the gentle descent): the
    # scene's first descent stops on the lead-in; the search reads where and how high each
    # failed descent stopped, and the vial goes in. Known answer of this scene (held time:
    # every run the same): 5 descents. The paper's envelope at tactile.search_spacing takes 3
    # here (bench/trial_cpu.py --seeds 1000 with these settings, 2026-12-24): the reference's
    # hand-eye bias lies where the envelope's first ring looks first (docs/results.md, "A
    # gentle tactile descent").
    cell = Cell(ros_client)
    try:
        for name, value, _ in GENTLE:
            set_double(ros_client, 'orchestrator', name, value)
        set_string(ros_client, 'orchestrator', 'search.strategy', 'stop_height')
        result, names = run_and_check(cell, 'tactile', seed=SEARCHED_SEED)
    finally:
        set_string(ros_client, 'orchestrator', 'search.strategy', 'envelope')
        for name, _, default in reversed(GENTLE):
            set_double(ros_client, 'orchestrator', name, default)
    assert result.success, result.message
    assert 'search' in names and result.attempts == 5
    log = pathlib.Path(digit_system.log_path('orchestrator')).read_text()
    assert 'on the rim at GRIP_z' in log
