"""Tests of the modality interface, its registry and each modality's part of the trial.

They run whole trials through ``workflow.run_trial`` on ``test_workflow.FakeCell`` (pure
Python, no ROS) and look at what each modality asked of the cell.
"""

import dataclasses

import numpy as np
import pytest

from test_workflow import CONFIG, FakeCell, run, slot_xy
from vial_insertion import modalities, workflow
from vial_insertion.modalities.force import ForceModality
from vial_insertion.workflow import (GRIPPER_CLOSE, GRIPPER_OPEN, MOVE_STOPPED, MOVE_TRACKING,
                                     MOVE_UNREACHABLE)


@pytest.fixture
def scratch_registry():
    """Let a test register modalities of its own, and forget them afterwards."""
    before = dict(modalities.REGISTRY)
    yield
    modalities.REGISTRY.clear()
    modalities.REGISTRY.update(before)


def _names(cell):
    return [name for name, _ in cell.calls]


# The registry -------------------------------------------------------------------------------


def test_the_modalities_are_registered_by_name():
    # The paper's three, force_tactile, and the force-mode pair (compliant, compliant_tactile).
    assert modalities.names() == ['compliant', 'compliant_tactile', 'force', 'force_tactile',
                                  'tactile', 'visual']
    for name in modalities.names():
        a, b = modalities.create(name), modalities.create(name)
        assert a.name == name and isinstance(a, modalities.Modality)
        assert a is not b     # one instance per trial
    with pytest.raises(ValueError, match='unknown modality .*known: compliant, compliant_tactile, '
                       'force, force_tactile'):
        modalities.create('sonar')


def test_registration_needs_a_unique_name(scratch_registry):
    class Nameless(modalities.Modality):
        pass

    with pytest.raises(ValueError, match='no modality name'):
        modalities.register(Nameless)

    class Impostor(modalities.Modality):
        name = 'force'

    with pytest.raises(ValueError, match='already registered'):
        modalities.register(Impostor)
    assert modalities.REGISTRY['force'] is ForceModality
    with pytest.raises(NotImplementedError):
        modalities.Modality().insert(None)


def test_a_new_modality_is_a_new_class_not_a_new_branch(scratch_registry):
    @modalities.register
    class GentleForce(ForceModality):
        """The force method at half its acceleration."""

        name = 'gentle_force'

        def descent_acceleration(self, ctx):
            return ctx.config.force_descent_acceleration / 2.0

    cell = FakeCell(detection_error=(0.003, 0.0))
    outcome = run(cell, 'gentle_force')
    assert outcome.success and outcome.modality == 'gentle_force'
    assert outcome.attempts == 4
    guarded = [m for m in cell.moves if m['guarded']]
    assert {m['acceleration'] for m in guarded} == {CONFIG.force_descent_acceleration / 2}


# visual -------------------------------------------------------------------------------------


def test_visual_images_again_close_up_and_uses_the_revised_point():
    # 3 mm off in the home image, exact in the close-up: the re-imaging removes the error.
    cell = FakeCell(detection_error=(0.003, 0.0), refine_error=(0.0, 0.0))
    outcome = run(cell, 'visual')
    assert outcome.success and outcome.first_time_success
    assert cell.detections == [False, True]
    assert np.allclose(outcome.descent_points, [slot_xy(cell, 5)])
    assert np.allclose(outcome.refined_target[:2], slot_xy(cell, 5))
    assert np.allclose(outcome.target[:2], np.array(slot_xy(cell, 5)) + (0.003, 0.0))
    # The camera went straight above the first target (the fake checks it when imaging).
    assert 'close_up' in cell.phases() and 'refine' in cell.phases()
    assert not any(m['guarded'] for m in cell.moves)
    assert not any(name.startswith(('arm_', 'tactile')) for name in _names(cell))


@pytest.mark.parametrize('error', [(0.003, 0.0), (0.0, -0.004), (0.006, 0.006)])
def test_visual_makes_exactly_one_attempt_and_releases_blind(error):
    cell = FakeCell(refine_error=error)
    outcome = run(cell, 'visual', max_attempts=10)
    assert outcome.attempts == 1 and len(cell.descent_moves()) == 1
    assert outcome.released and not outcome.success
    assert outcome.failure_reason == 'rim'
    assert cell.vial_state == workflow.VIAL_ON_RACK
    # Blind: released at the descent target below the rack height, the vial left on the rim.
    assert outcome.release_position[2] == pytest.approx(CONFIG.descent_z)
    assert 'search' not in cell.phases() and 'assess' not in cell.phases()
    assert cell.peak > 100.0    # the unguarded push on the rim


def test_visual_into_the_neighbouring_slot_is_a_wrong_slot():
    cell = FakeCell(refine_slot=6)
    outcome = run(cell, 'visual')
    assert outcome.failure_reason == 'wrong_slot'
    assert outcome.target_slot == 5 and outcome.inserted_slot == 6


def test_visual_does_not_release_where_the_arm_stopped_above_the_rack():
    cell = FakeCell(refine_error=(0.003, 0.0))
    original = cell.move

    def jam(target, speed, acceleration, guarded):
        # The arm's own protective stop on the rim: the descent ends at the rim, not below.
        if abs(target[2, 3] - CONFIG.descent_z) < 1e-9:
            stop = target.copy()
            stop[2, 3] = CONFIG.rack_height + CONFIG.vial_grip_height
            original(stop, speed, acceleration, guarded)
            cell.moves[-1]['error'] = MOVE_TRACKING
            return workflow.MoveOutcome(MOVE_TRACKING, cell.tcp(), 'protective stop')
        return original(target, speed, acceleration, guarded)

    cell.move = jam
    outcome = run(cell, 'visual')
    assert outcome.failure_reason == 'rim' and not outcome.released
    assert 'not released' in outcome.message
    assert cell.grasped and outcome.attempts == 1


# force --------------------------------------------------------------------------------------


def test_force_zeroes_at_rest_before_every_descent_and_descends_gently():
    cell = FakeCell(detection_error=(0.003, 0.0))
    outcome = run(cell, 'force')
    assert outcome.attempts == 4
    names = _names(cell)
    arms = [i for i, n in enumerate(names) if n == 'arm_force']
    assert len(arms) == outcome.attempts
    for i in arms:
        # The FIFO restarted, then a rest of settle_time, then the zero-and-arm (the fake
        # refuses an arm after less than one second at rest: run() checks no refusal).
        assert names[i - 2:i] == ['disarm_force', 'wait']
        assert cell.calls[i][1] - cell.calls[i - 1][1] == pytest.approx(CONFIG.force_settle_time)
    guarded = [m for m in cell.moves if m['guarded']]
    assert len(guarded) == 4
    assert {m['acceleration'] for m in guarded} == {CONFIG.force_descent_acceleration}
    assert {m['speed'] for m in guarded} == {CONFIG.descent_speed}
    assert not any(n.startswith('tactile') or n == 'arm_tactile' for n in names)


def test_a_refused_zero_is_an_error_with_the_vial_kept():
    cell = FakeCell()
    cell.arm_force = lambda: workflow.ServiceOutcome(False, '|static| 2.1 N below 5 N')
    outcome = run(cell, 'force')
    assert outcome.failure_reason == 'error'
    assert 'refused to arm' in outcome.message and '2.1 N' in outcome.message
    assert outcome.attempts == 0 and cell.grasped


def test_a_fifo_with_a_gap_is_zeroed_again_after_more_rest_then_given_up():
    from vial_insertion.force_logic import WAIT_AT_REST
    from vial_insertion.modalities import force
    # Samples lost while disarmed on a loaded host: the first arming is refused with the
    # monitor's advice to wait at rest; the next, on a fresh FIFO, succeeds.
    cell = FakeCell()
    answers = [workflow.ServiceOutcome(False, f'FIFO has a 0.184 s gap between samples '
                                              f'(silence timeout 0.100 s): {WAIT_AT_REST}')]
    real_arm = cell.arm_force

    def arm_force():
        if not answers:
            return real_arm()
        cell.calls.append(('arm_force', cell.t))
        return answers.pop(0)
    cell.arm_force = arm_force
    outcome = run(cell, 'force')
    assert outcome.success, outcome.message
    names = _names(cell)
    first = names.index('arm_force')
    assert names[first - 2:first + 3] == ['disarm_force', 'wait', 'arm_force', 'disarm_force',
                                          'wait']
    # Always refused so: given up after ARM_RETRIES more tries, an error, the vial kept.
    cell = FakeCell()

    def refuse():
        cell.calls.append(('arm_force', cell.t))
        return workflow.ServiceOutcome(False, f'FIFO has a gap: {WAIT_AT_REST}')
    cell.arm_force = refuse
    outcome = run(cell, 'force')
    assert outcome.failure_reason == 'error' and 'gap' in outcome.message
    assert _names(cell).count('arm_force') == 1 + force.ARM_RETRIES and cell.grasped


def test_a_stop_without_an_event_is_assessed_like_a_contact():
    cell = FakeCell(detection_error=(0.003, 0.0))
    cell.force_event = lambda: None
    outcome = run(cell, 'force')
    assert outcome.success and outcome.attempts == 4


def _ending_with(cell, error, message):
    """Make the cell's guarded descents end with ``error`` where the move got to."""
    original = cell.move

    def move(target, speed, acceleration, guarded):
        outcome = original(target, speed, acceleration, guarded)
        if guarded:
            cell.force_armed = cell.tactile_armed = False
            return workflow.MoveOutcome(error, outcome.final_pose, message)
        return outcome
    cell.move = move


@pytest.mark.parametrize('modality', ['force', 'tactile'])
def test_a_guarded_descent_blocked_inside_the_slot_is_assessed_and_released(modality):
    # The arm held short of the target with the vial already in the slot (it rubs the wall):
    # assessed like a stop, the placed test passes, released.
    cell = FakeCell()
    _ending_with(cell, MOVE_TRACKING, 'arm blocked 0.2 mm from its goal after 0.5 s')
    outcome = run(cell, modality)
    assert outcome.success and outcome.attempts == 1, outcome.message
    assert outcome.released and 'arm blocked' in outcome.message


def test_a_guarded_descent_blocked_on_the_rim_searches():
    cell = FakeCell(detection_error=(0.003, 0.0))
    original = cell.move

    def move(target, speed, acceleration, guarded):
        outcome = original(target, speed, acceleration, guarded)
        if guarded and outcome.error == MOVE_STOPPED:
            # The same rim stop, but the arm's own: blocked, no monitor's stop.
            cell.moves[-1]['error'] = MOVE_TRACKING
            return workflow.MoveOutcome(MOVE_TRACKING, outcome.final_pose, 'arm blocked')
        return outcome
    cell.move = move
    outcome = run(cell, 'force')
    assert outcome.success and outcome.attempts == 4, outcome.message


def test_a_guarded_descent_ending_unreachable_is_an_error():
    cell = FakeCell()
    _ending_with(cell, MOVE_UNREACHABLE, 'no IK solution')
    outcome = run(cell, 'force')
    assert outcome.failure_reason == 'error' and 'unreachable' in outcome.message
    assert cell.grasped


# tactile ------------------------------------------------------------------------------------


def test_tactile_references_with_the_gripper_open_before_the_grasp():
    cell = FakeCell()
    outcome = run(cell, 'tactile')
    assert outcome.success
    names = _names(cell)
    grips = [i for i, n in enumerate(names) if n == 'gripper']
    opened, closed = grips[0], grips[1]
    assert cell.grip_commands[0][0] == GRIPPER_OPEN
    assert cell.grip_commands[1][0] == GRIPPER_CLOSE
    assert opened < names.index('tactile_reference') < closed
    # The neutral right after the close, before the vial moves (the lift comes after it).
    assert names.index('tactile_neutral') == closed + 1
    t_neutral = cell.calls[closed + 1][1]
    lift = [m for m in cell.moves if m['grasped']][0]
    assert lift['target'][2, 3] > CONFIG.pickup_position[2]
    assert t_neutral <= cell.t
    phases = cell.phases()
    assert phases.index('reference') < phases.index('neutral') < phases.index('approach')


def test_tactile_takes_the_neutral_again_before_every_descent():
    cell = FakeCell(detection_error=(0.003, 0.0))
    outcome = run(cell, 'tactile')
    n = outcome.attempts
    assert outcome.success and n > 1
    names = _names(cell)
    assert names.count('arm_tactile') == n
    # After the grasp (the paper), then at rest above every point (the vial creeps in the gel).
    assert names.count('tactile_neutral') == 1 + n
    for i, name in enumerate(names):
        if name == 'arm_tactile':
            assert names[i - 1] == 'tactile_neutral'
    assert names.count('tactile_reference') == 1
    assert 'arm_force' not in names
    guarded = [m for m in cell.moves if m['guarded']]
    # The paper lowers the acceleration for the force method only.
    assert {m['acceleration'] for m in guarded} == {CONFIG.descent_acceleration}
    assert {m['speed'] for m in guarded} == {CONFIG.descent_speed}


UNCORRECTED = dataclasses.replace(CONFIG, tactile_in_hand_correction=False)


@pytest.mark.parametrize('modality', ['tactile', 'force_tactile'])
def test_the_in_hand_correction_puts_the_vial_axis_on_the_point(modality):
    offset = (0.003, 0.0)   # the vial sits 3 mm off the TCP along the pads (TCP y = base x)
    uncorrected = run(FakeCell(grasp_offset=offset), modality, UNCORRECTED)
    assert uncorrected.success and uncorrected.attempts > 1

    cell = FakeCell(grasp_offset=offset)
    corrected = run(cell, modality)
    assert corrected.success and corrected.first_time_success
    (descent,) = [m for m in cell.moves if m['guarded']]
    target = np.array(slot_xy(cell, 5))
    assert np.allclose(descent['target'][:2, 3], target - offset)
    assert np.allclose(corrected.descent_points, [target])
    # Measured at rest above the point (after the move there), before the neutral and arming.
    names = _names(cell)
    first = names.index('tactile_position')
    assert 'arm_tactile' in names[first + 1:] and 'arm_tactile' not in names[:first]
    assert cell.feedbacks and any('in-hand correction: the vial 3.00 mm off the TCP' in m
                                  for _, _, m in cell.feedbacks)


def test_the_in_hand_correction_follows_a_vial_that_moved_in_the_grasp():
    # A rim hit turned the vial in the gel: the next point is corrected by the new offset.
    cell = FakeCell(grasp_offset=(0.0015, 0.0), detection_error=(0.003, 0.0))
    original = cell.move

    def move(target, speed, acceleration, guarded):
        outcome = original(target, speed, acceleration, guarded)
        if guarded and cell.descents == 1:
            cell.grasp_offset = np.array((-0.002, 0.0))
        return outcome

    cell.move = move
    outcome = run(cell, 'tactile')
    assert outcome.success
    guarded = [m['target'][:2, 3] for m in cell.moves if m['guarded']]
    points = np.array(outcome.descent_points)
    assert np.allclose(guarded[0], points[0] - (0.0015, 0.0))
    for tcp, point in zip(guarded[1:], points[1:]):
        assert np.allclose(tcp, point - (-0.002, 0.0))


def test_an_uncalibrated_tracker_ends_the_trial_before_a_descent():
    cell = FakeCell(grasp_offset=(0.001, 0.0), tactile_calibrated=False)
    outcome = run(cell, 'tactile')
    assert outcome.failure_reason == 'error' and outcome.attempts == 0
    assert 'not calibrated' in outcome.message and 'in_hand_correction' in outcome.message
    assert outcome.vial_held
    # Turned off, the same cell is not asked for a position.
    cell = FakeCell(grasp_offset=(0.001, 0.0), tactile_calibrated=False)
    assert run(cell, 'tactile', UNCORRECTED).success
    assert 'tactile_position' not in _names(cell)


def test_an_in_hand_offset_past_the_limit_is_refused_not_moved_to():
    cell = FakeCell(grasp_offset=(0.009, 0.0))
    outcome = run(cell, 'tactile')
    assert outcome.failure_reason == 'error' and outcome.attempts == 0
    assert 'beyond tactile.max_in_hand_offset' in outcome.message and outcome.vial_held
    # No horizontal move was made for it: the last move over the rack went above the target.
    assert not [m for m in cell.moves if m['guarded']]


def test_a_refused_tactile_reference_is_an_error_before_the_pick():
    cell = FakeCell()
    cell.tactile_reference = lambda: workflow.ServiceOutcome(False, 'no frames')
    outcome = run(cell, 'tactile')
    assert outcome.failure_reason == 'error' and 'no frames' in outcome.message
    assert not cell.grasped and GRIPPER_CLOSE not in [c for c, _ in cell.grip_commands]


# force_tactile ------------------------------------------------------------------------------


def test_force_tactile_arms_both_stop_signals_for_every_descent():
    cell = FakeCell(detection_error=(0.003, 0.0))
    armed_at_descent = []
    original = cell.move

    def move(target, speed, acceleration, guarded):
        if guarded:
            armed_at_descent.append((cell.force_armed, cell.tactile_armed))
        return original(target, speed, acceleration, guarded)

    cell.move = move
    outcome = run(cell, 'force_tactile')
    n = outcome.attempts
    assert outcome.success and n > 1
    assert armed_at_descent == [(True, True)] * n
    names = _names(cell)
    assert names.count('tactile_reference') == 1
    assert names.count('tactile_neutral') == 1 + n
    assert names.count('arm_force') == names.count('arm_tactile') == n
    guarded = [m for m in cell.moves if m['guarded']]
    assert {m['acceleration'] for m in guarded} == {CONFIG.force_descent_acceleration}
    assert outcome.peak_contact_force == pytest.approx(25.0)


def test_force_tactile_with_the_search_from_the_planner():
    cell = FakeCell(detection_error=(0.0, -0.003))
    config = dataclasses.replace(CONFIG, search_use_planner=True)
    outcome = run(cell, 'force_tactile', config)
    assert outcome.success
    # Asked with the DIGIT modalities' own S (tactile.search_spacing), half the paper's.
    assert cell.plan_spacings and set(cell.plan_spacings) == {CONFIG.tactile_search_spacing}
    r = np.array(slot_xy(cell, 5)) + (0.0, -0.003)
    # The lattice point (0, +2) of the second envelope: 0.5 mm from the slot's centre.
    assert np.allclose(outcome.descent_points[-1], r + (0.0, 2 * CONFIG.tactile_search_spacing))
    # The same points as this process's own search.
    local = run(FakeCell(detection_error=(0.0, -0.003)), 'force_tactile')
    assert local.success and np.allclose(local.descent_points, outcome.descent_points)


# The workflow's rules hold whatever a modality does ----------------------------------------


def test_the_workflow_refuses_a_release_where_the_vial_would_fall(scratch_registry):
    @modalities.register
    class Careless(modalities.Modality):
        name = 'careless'

        def insert(self, ctx):
            ctx.go_above(ctx.target[:2])
            return workflow.InsertOutcome(release=True, message='let go here')

    cell = FakeCell()
    outcome = run(cell, 'careless')   # run() checks the gripper never opened
    assert outcome.failure_reason == 'error' and not outcome.released
    assert 'above the placed height' in outcome.message
    assert cell.grasped


def test_an_unguarded_move_disarms_every_monitor_first(scratch_registry):
    from vial_insertion.modalities import force, tactile

    @modalities.register
    class Forgetful(modalities.Modality):
        name = 'forgetful'

        def before_pick(self, ctx):
            tactile.capture_reference(ctx)

        def after_grasp(self, ctx):
            tactile.set_neutral(ctx)

        def insert(self, ctx):
            ctx.go_above(ctx.target[:2])
            force.zero_and_arm_force(ctx)
            tactile.arm_tactile(ctx)
            # Never disarmed here: the next (unguarded) move must do it.
            ctx.move_to(ctx.close_up_position(ctx.target[:2]), 'away')
            return workflow.InsertOutcome(release=False,
                                          failure_reason=workflow.FAILURE_ERROR)

    cell = FakeCell()
    run(cell, 'forgetful')    # the fake flags an unguarded move with a monitor armed
    names = _names(cell)
    assert names.index('disarm_tactile') > names.index('arm_tactile')
    assert 'disarm_force' in names[names.index('arm_force'):]
