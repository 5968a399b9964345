"""The controller's force mode in the simulated cell (ur5_driver_sim.force_mode through
ArmController, sensing the CB3's estimate with its noise and offset): the set force is what
the rack feels at rest, a centred vial goes in untouched, one on the lead-in is given way to.

The figures asserted come from bench/force_mode_capture.py's runs of 2026-12-24 (seed 4,
set force 8 N, 4 mm/s): rim peaks 11.5-12.7 N, in from 1.25 mm off the centre 8 of 8.
"""

import math

import numpy as np
import pytest

import test_digit_cell as cellkit   # the cell tests' motion helpers (tests/)
from ur5_driver_sim import arm_controller
from ur5_driver_sim.cell import Cell
from ur5_driver_sim.scenario import load_scenario
from ur5_driver_sim.wrench_model import WrenchEstimate

SEED = 4
SET_FORCE = 8.0
SPEED = 0.004
START_CLEARANCE = 0.003    # vial bottom above the true rack top where the descent starts
DEPTH = 0.010              # goal: vial bottom this far below the rack top


@pytest.fixture(scope='module')
def cell():
    c = Cell(load_scenario('reference', {}), render=False)
    yield c
    c.close()


def hold_over(cell, seed, offset, clearance=START_CLEARANCE):
    """Reset, grasp the vial and hold its axis ``offset`` (xy, m) off the centre of the
    vacant slot nearest the rack's centre, its bottom ``clearance`` above the true rack top
    (the truth aims it: neither camera nor grasp adds an error); return the rack top z."""
    cell.reset(seed)
    top = cellkit._grasp_point(cell)
    cellkit._grip(cell, 0.03)
    cellkit._move(cell, top + (0.0, 0.0, 0.04), speed=0.2)
    cellkit._move(cell, top, speed=0.05)
    cellkit._grip(cell, 0.0, cellkit.CLOSE_SPEED)
    cellkit._move(cell, top + (0.0, 0.0, 0.1), speed=0.1)
    truth = cell.truth()
    vacant = np.nonzero(~truth['slot_occupied'])[0]
    slot = truth['slot_centres'][vacant[np.argmin(np.linalg.norm(
        truth['slot_centres'][vacant] - truth['rack_pose'][:3, 3], axis=1))]]
    aim = slot[:2] + np.asarray(offset)
    rack_top = float(truth['rack_pose'][2, 3])
    above = np.array([aim[0], aim[1], rack_top + cell.vial_in_grasp_height() + clearance])
    cellkit._move(cell, above, speed=0.2, settle=0.3)
    for _ in range(2):      # aim the vial's own axis (it creeps in the grasp on a carry)
        above[:2] -= cell.truth()['vial_pose'][:2, 3] - aim
        cellkit._move(cell, above, speed=0.05, settle=0.3)
    return rack_top


def compliant_descent(cell, seed, force=SET_FORCE, speed=SPEED, depth=DEPTH, settings=None):
    """One force-mode descent by the backend's ArmController, sensing the CB3 estimate, from
    where the TCP is to ``depth`` below the rack top; return (the ArmController, its
    MoveOutcome, the peak vial-rack force in N, the descent's simulated seconds)."""
    limits = arm_controller.Limits()
    if settings is not None:
        limits.force_mode = settings
    arm = arm_controller.ArmController(cell, cell.tool_transform(), limits=limits)
    estimate = WrenchEstimate(cell.scenario['wrench'], np.random.default_rng(seed))
    rack_top = float(cell.truth()['rack_pose'][2, 3])
    # Straight below the commanded pose (the controller's start), in its orientation.
    goal = arm_controller.kinematics.forward(cell.joint_targets(), cell.tool_transform())
    goal[2, 3] = rack_top + cell.vial_in_grasp_height() - depth
    arm.start(goal, speed, 0.1, force_mode_force=force)
    t0, peak = cell.time, 0.0
    while arm.busy:
        arm.before_step()
        cell.control_step()
        true_force, torque = cell.external_wrench()
        sensed, _ = estimate.estimate(true_force, torque, cell.joint_positions())
        arm.after_step(true_force, sensed)
        peak = max(peak, cell.truth()['contact_force'])
    return arm, arm.outcome, peak, cell.time - t0


def descend_off_centre(cell, offset):
    """Hold the vial ``offset`` off the slot's centre and descend in force mode; return
    (outcome, peak vial-rack force, rack top z); the controller is kept for the next step."""
    rack_top = hold_over(cell, SEED, offset)
    arm, outcome, peak, _ = compliant_descent(cell, SEED)
    descend_off_centre.arm = arm
    return outcome, peak, rack_top


def test_on_the_rim_it_rests_pushing_with_the_set_force(cell):
    outcome, peak, rack_top = descend_off_centre(cell, (0.0025, 0.0))
    assert outcome.code == arm_controller.ERROR_STOPPED, outcome.message
    assert 'at rest' in outcome.message
    # What the rack feels while the arm rests on it: the set force, within the estimate's
    # zeroing error and the gel-free grasp's give (the truth, not the sensed value).
    resting = []
    hold = arm_controller.ArmController(cell, cell.tool_transform())
    for _ in range(25):
        hold.before_step()
        cell.control_step()
        resting.append(cell.truth()['contact_force'])
    assert float(np.mean(resting)) == pytest.approx(SET_FORCE, abs=2.5)
    assert peak < 20.0
    assert cell.truth()['vial_pose'][2, 3] > rack_top - 0.001     # on the rim, not in


def test_a_centred_vial_goes_in_without_touching(cell):
    outcome, peak, rack_top = descend_off_centre(cell, (0.0, 0.0))
    assert outcome.code == arm_controller.ERROR_NONE, outcome.message
    assert cell.truth()['vial_pose'][2, 3] < rack_top - 0.002
    assert peak < 1.0


def test_a_leg_that_follows_another_keeps_its_zero_and_a_position_move_clears_it(cell):
    outcome, _, _ = descend_off_centre(cell, (0.0, 0.0))
    assert outcome.code == arm_controller.ERROR_NONE, outcome.message
    arm = descend_off_centre.arm
    here = arm_controller.kinematics.forward(cell.joint_targets(), cell.tool_transform())
    lower = here.copy()
    lower[2, 3] -= 0.002
    arm.start(lower, SPEED, 0.1, force_mode_force=SET_FORCE)
    assert arm.force_mode.zeroed          # pushing from its first period: no 0.25 s hold
    while arm.busy:
        arm.before_step()
        cell.control_step()
        arm.after_step(cell.external_wrench()[0])
    assert arm.outcome.code == arm_controller.ERROR_NONE, arm.outcome.message
    up = lower.copy()
    up[2, 3] += 0.004
    arm.start(up, 0.01, 0.1)
    while arm.busy:
        arm.before_step()
        cell.control_step()
        arm.after_step(cell.external_wrench()[0])
    arm.start(lower, SPEED, 0.1, force_mode_force=SET_FORCE)
    assert not arm.force_mode.zeroed      # after a position move it zeroes again
    arm.stop()
    arm.before_step()
    cell.control_step()
    arm.after_step(cell.external_wrench()[0])
    assert not arm.busy


@pytest.mark.parametrize('angle_deg', [17, 197])
def test_on_the_lead_in_it_gives_way_sideways_into_the_hole(cell, angle_deg):
    a = math.radians(angle_deg)
    outcome, peak, rack_top = descend_off_centre(cell, 0.00125 * np.array([math.cos(a),
                                                                           math.sin(a)]))
    assert outcome.code == arm_controller.ERROR_NONE, outcome.message
    assert cell.truth()['vial_pose'][2, 3] < rack_top - 0.002
    give = float(outcome.message.split('(')[1].split(' mm')[0])
    assert give > 0.2, outcome.message
    assert peak < 20.0
