"""The simulated cell through its public API: grasp, carry, insert, catch on a rim, reset."""

import math
import os

# Offscreen rendering needs a headless GL before mujoco is imported (callers may set it).
os.environ.setdefault('MUJOCO_GL', 'egl')

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from ur5_driver_sim import kinematics  # noqa: E402
from ur5_driver_sim.cell import Cell, VIAL_STATES  # noqa: E402
from ur5_driver_sim.scenario import load_scenario  # noqa: E402

# The fields of vial_msgs/SceneTruth that Cell.truth() must provide, by name.
TRUTH_FIELDS = ('seed', 'rack_pose', 'rows', 'columns', 'pitch', 'slot_diameter',
                'rack_height', 'slot_centres', 'slot_occupied', 'vial_state', 'vial_slot',
                'vial_pose', 'vial_grasp_offset', 'vial_tilt', 'contact_force',
                'peak_contact_force', 'camera_pose', 'hand_eye_error', 'camera_mount',
                'rack_height_error')

DESCENT_SPEED = 0.02     # m/s; a careful insertion descent
TRAVEL_SPEED = 0.2       # m/s


# --- a tiny motion layer: straight TCP lines through the analytic IK -------------------------

def move_linear(cell, goal, speed, settle=0.3, watch=None):
    """Move the TCP along a straight line to ``goal`` (x, y, z), orientation kept."""
    tool = cell.tool_transform()
    start = cell.tcp_pose()
    p0, p1 = start[:3, 3].copy(), np.asarray(goal, dtype=float)
    steps = max(1, int(math.ceil(np.linalg.norm(p1 - p0) / speed / cell.control_dt)))
    q = cell.joint_targets()
    for k in range(1, steps + settle_steps(cell, settle) + 1):
        if k <= steps:
            T = start.copy()
            T[:3, 3] = p0 + (p1 - p0) * k / steps
            q = kinematics.inverse_nearest(T, q, tool)
            assert q is not None, f'unreachable {T[:3, 3]}'
            cell.set_joint_targets(q)
        cell.control_step()
        if watch is not None:
            watch(cell)


def settle_steps(cell, seconds):
    return int(round(seconds / cell.control_dt))


def wait(cell, seconds):
    for _ in range(settle_steps(cell, seconds)):
        cell.control_step()


def grip(cell, width, speed=0.05, force=60.0, timeout=3.0):
    """Command the gripper and step until it stops; return its state."""
    cell.command_gripper(width, speed, force)
    start = cell.time
    while cell.time - start < timeout:
        cell.control_step()
        if not cell.gripper_state()['moving']:
            break
    wait(cell, 0.1)
    return cell.gripper_state()


def pickup_slot_centre(scenario):
    """The known pick-up slot 0 centre (x, y) in base_link, from the scenario."""
    p = scenario['pickup_rack']
    local = np.array([-(p['columns'] - 1) / 2.0 * p['pitch'], 0.0])
    c, s = math.cos(p['yaw']), math.sin(p['yaw'])
    return np.array(p['position']) + np.array([[c, -s], [s, c]]) @ local


def pick(cell, force=60.0):
    """Grasp the vial top-down at its known pick-up slot and lift it 0.1 m; return the grip."""
    s = cell.scenario
    x, y = pickup_slot_centre(s)
    top = s['pickup_rack']['plate_thickness'] + s['vial']['height']
    grip(cell, 0.03, 0.15, force)
    move_linear(cell, (x, y, top + 0.05), TRAVEL_SPEED)
    move_linear(cell, (x, y, top - s['vial']['nominal_grasp_depth']), 0.1)
    state = grip(cell, 0.0, 0.05, force)
    move_linear(cell, (x, y, top + 0.10), 0.1)
    return state


def aim_over(cell, slot_xy, offset_xy=(0.0, 0.0)):
    """TCP (x, y) that puts the vial's axis at ``slot_xy + offset_xy`` (in-grasp offset known)."""
    truth = cell.truth()
    R = cell.tcp_pose()[:3, :3]
    in_grasp = R @ np.array([0.0, truth['vial_grasp_offset'], 0.0])
    return np.asarray(slot_xy) + np.asarray(offset_xy) - in_grasp[:2]


def vacant_slot(truth):
    """Index of the vacant slot nearest the rack centre (neighbours on every side)."""
    vacant = np.nonzero(~truth['slot_occupied'])[0]
    centre = truth['rack_pose'][:3, 3]
    return int(vacant[np.argmin(np.linalg.norm(truth['slot_centres'][vacant] - centre, axis=1))])


@pytest.fixture(scope='module')
def scenario():
    return load_scenario('reference')


@pytest.fixture(scope='module')
def cell(scenario):
    return Cell(scenario, render=False)


# --- grasp and carry --------------------------------------------------------------------------

def test_grip_lift_and_carry_keeps_the_vial_in_the_grasp(cell):
    truth = cell.reset(1)
    assert truth['vial_state'] == 'at_pickup'
    start = truth['vial_pose'][:3, 3]
    state = pick(cell)
    assert state['object_detected'] and not state['moving']
    assert state['width'] == pytest.approx(cell.scenario['vial']['diameter'], abs=0.001)
    lifted = cell.truth()
    assert lifted['vial_state'] == 'in_grasp'
    assert lifted['vial_pose'][2, 3] > start[2] + 0.09
    # The fingers centre the vial along the grip axis; along the pad it keeps its offset from
    # the pick-up slot centre (the in-grasp error).
    R = cell.tcp_pose()[:3, :3]
    slot = np.append(pickup_slot_centre(cell.scenario), start[2])
    expected = (R.T @ (start - slot))[1]
    assert lifted['vial_grasp_offset'] == pytest.approx(expected, abs=0.5e-3)
    v_h = cell.vial_in_grasp_height()
    depth = cell.scenario['vial']['nominal_grasp_depth']
    assert v_h == pytest.approx(cell.scenario['vial']['height'] - depth, abs=1e-3)
    # Sideways at travel speed, and back down a little: the grasp holds.
    p = cell.tcp_pose()[:3, 3]
    move_linear(cell, p + (0.12, 0.10, 0.0), TRAVEL_SPEED)
    move_linear(cell, p + (0.12, 0.10, -0.05), TRAVEL_SPEED)
    carried = cell.truth()
    assert carried['vial_state'] == 'in_grasp'
    assert carried['vial_grasp_offset'] == pytest.approx(lifted['vial_grasp_offset'], abs=0.5e-3)
    assert cell.vial_in_grasp_height() == pytest.approx(v_h, abs=0.5e-3)
    assert carried['vial_tilt'] < 0.01
    # Nothing touches the gripper in the air: the ideal wrench is zero (payload compensated).
    force, torque = cell.external_wrench()
    assert np.linalg.norm(force) < 1e-9 and np.linalg.norm(torque) < 1e-9


# --- insertion --------------------------------------------------------------------------------

def _descend(cell, slot, offset_xy, below_contact, forces=None):
    """Carry the grasped vial over ``slot`` (+ offset) and lower it straight down.

    ``below_contact``: how far the TCP goes below where the vial's bottom meets the top face.
    """
    truth = cell.truth()
    centre = truth['slot_centres'][slot]
    x, y = aim_over(cell, centre[:2], offset_xy)
    v_h = cell.vial_in_grasp_height()
    move_linear(cell, (x, y, centre[2] + v_h + 0.02), TRAVEL_SPEED)

    def record(c):
        if forces is not None:
            forces.append(c.external_wrench()[0])

    move_linear(cell, (x, y, centre[2] + v_h - below_contact), DESCENT_SPEED, settle=0.3,
                watch=record)
    return centre


def test_on_centre_vial_goes_into_the_vacant_slot(cell, scenario):
    cell.reset(2)
    pick(cell)
    truth = cell.truth()
    slot = vacant_slot(truth)
    depth = scenario['target_rack']['height'] - scenario['target_rack']['plate_thickness']
    centre = _descend(cell, slot, (0.0, 0.0), depth + 0.002)
    held = cell.truth()
    # Fully inside before release: the success criterion.
    assert held['vial_state'] == 'in_slot'
    assert held['vial_slot'] == slot
    assert held['vial_pose'][2, 3] == pytest.approx(centre[2] - depth, abs=1e-3)
    grip(cell, 0.03)
    move_linear(cell, cell.tcp_pose()[:3, 3] + (0.0, 0.0, 0.05), 0.1)
    released = cell.truth()
    assert released['vial_state'] == 'in_slot'
    assert released['vial_slot'] == slot
    assert released['vial_tilt'] < 0.05


def test_a_held_vial_10_mm_deep_is_inside_before_it_touches_the_floor(cell, scenario):
    # The orchestrator's descents end 10 mm below the rack top, 6 mm above the slot floor.
    cell.reset(2)
    pick(cell)
    slot = vacant_slot(cell.truth())
    _descend(cell, slot, (0.0, 0.0), 0.010)
    held = cell.truth()
    assert held['vial_state'] == 'in_slot' and held['vial_slot'] == slot
    # Only 3 mm in, it is not yet inside: part way.
    cell.reset(2)
    pick(cell)
    _descend(cell, slot, (0.0, 0.0), 0.003)
    assert cell.truth()['vial_state'] == 'partial'


@pytest.mark.parametrize('axis', [0, 1], ids=['along_grip_axis', 'along_pad'])
def test_off_centre_vial_catches_on_the_rim_and_the_wrench_rises(cell, scenario, axis):
    cell.reset(4)
    pick(cell)
    truth = cell.truth()
    slot = vacant_slot(truth)
    # 3 mm off centre: beyond the slot's 1 mm clearance plus its 0.75 mm lead-in.
    offset = 0.003 * cell.tcp_pose()[:2, axis]
    forces = []
    centre = _descend(cell, slot, offset, 0.004, forces)
    pushed = cell.truth()
    # It stays on top of the rack (no part of it in the hole), pressing on the rim.
    assert pushed['vial_pose'][2, 3] > centre[2] - 0.0005
    assert pushed['vial_state'] in ('on_rack', 'in_grasp')
    assert pushed['vial_slot'] == slot
    assert pushed['contact_force'] > 5.0
    assert pushed['peak_contact_force'] >= pushed['contact_force']
    # The ideal wrench: nothing before contact, then newtons pushing the gripper up.
    fz = np.array([f[2] for f in forces])
    assert np.all(np.abs(fz[:10]) < 1e-9)
    assert fz[-1] > 20.0
    assert np.max(fz) > 50.0


@pytest.mark.parametrize('tip, holds', [('rubber', True), ('digit', False)])
def test_fingertip_friction_decides_whether_the_vial_slides_up(tip, holds):
    cell = Cell(load_scenario('reference', {'gripper.fingertips': tip}), render=False)
    cell.reset(5)
    pick(cell)
    slot = vacant_slot(cell.truth())
    v_h = cell.vial_in_grasp_height()
    offset = 0.003 * cell.tcp_pose()[:2, 0]
    _descend(cell, slot, offset, 0.001)
    slid = v_h - cell.vial_in_grasp_height()
    push = cell.external_wrench()[0][2]
    if holds:
        # Rubber at 60 N (2 mu F = 120 N) holds: the arm's stiffness builds up the force.
        assert slid < 0.4e-3 and push > 50.0
    else:
        # The DIGIT gel (mu 0.5, 40 N) gives way: the vial slides up, the force stays low.
        assert slid > 0.5e-3 and push < 35.0


# --- reset ------------------------------------------------------------------------------------

def _same(a, b):
    return all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in TRUTH_FIELDS)


def test_seeded_resets_are_reproducible(cell, scenario):
    first = cell.reset(11)
    for _ in range(50):
        cell.control_step()
    other = cell.reset(12)
    again = cell.reset(11)
    assert _same(first, again)
    assert not np.allclose(first['rack_pose'], other['rack_pose'])
    # A fresh cell gives the same scene bit for bit, and the same hand-eye error (campaign).
    fresh = Cell(scenario, render=False).reset(11)
    assert _same(first, fresh)
    assert np.array_equal(other['hand_eye_error'], first['hand_eye_error'])
    # Stepping is deterministic too.
    cell.reset(11)
    pick(cell)
    a = cell.truth()
    cell.reset(11)
    pick(cell)
    assert _same(a, cell.truth())


def test_reset_draws_within_the_scenario_ranges(cell, scenario):
    t = scenario['target_rack']
    n = t['rows'] * t['columns']
    errors = []
    for seed in range(12):
        truth = cell.reset(seed)
        assert set(TRUTH_FIELDS) <= set(truth)
        assert truth['vial_state'] in VIAL_STATES and truth['vial_state'] == 'at_pickup'
        x, y = truth['rack_pose'][:2, 3]
        yaw = math.atan2(truth['rack_pose'][1, 0], truth['rack_pose'][0, 0])
        assert t['x_range'][0] <= x <= t['x_range'][1]
        assert t['y_range'][0] <= y <= t['y_range'][1]
        assert t['yaw_range'][0] <= yaw <= t['yaw_range'][1]
        assert truth['slot_centres'].shape == (n, 3)
        assert truth['slot_occupied'].sum() == round(t['occupied_fraction'] * n) < n
        assert truth['rack_height'] == pytest.approx(t['height'] + truth['rack_height_error'])
        assert np.allclose(truth['slot_centres'][:, 2], truth['rack_height'])
        assert truth['peak_contact_force'] == 0.0 and cell.time == 0.0
        assert cell.gripper_state()['width'] == pytest.approx(0.085, abs=1e-6)
        home = np.asarray(scenario['robot']['home_joint_positions'])
        assert np.array_equal(cell.joint_positions(), home)
        errors.append(truth['rack_height_error'])
    assert len(set(errors)) == len(errors)
    assert np.max(np.abs(errors)) < 5.0 * scenario['errors']['rack_height_std']
    # At least one slot stays vacant even when asked for an almost full rack.
    full = Cell(load_scenario('reference', {'target_rack.occupied_fraction': 0.99}),
                render=False)
    assert (~full.reset(0)['slot_occupied']).sum() == 1


def test_campaign_seed_sets_the_hand_eye_error(scenario):
    a = Cell(scenario, render=False)
    b = Cell(load_scenario('reference', {'errors.seed': 1}), render=False)
    none = Cell(load_scenario('reference', {'errors.hand_eye_translation_std': 0.0,
                                            'errors.hand_eye_rotation_std': 0.0}), render=False)
    ea, eb = a.truth()['hand_eye_error'], b.truth()['hand_eye_error']
    assert not np.allclose(ea, eb)
    assert 1e-5 < np.linalg.norm(ea) < 0.01
    assert np.allclose(none.camera_pose(true=True), none.camera_pose(true=False), atol=1e-12)


# --- camera -----------------------------------------------------------------------------------

def test_camera_poses_and_intrinsics(scenario):
    cell = Cell(scenario, render=True)
    try:
        cell.reset(0)
        k = cell.camera_intrinsics()
        assert k == dict(width=640, height=480, fx=615.0, fy=615.0, cx=320.0, cy=240.0)
        nominal = cell.nominal_camera_extrinsic()
        assert np.allclose(cell.camera_pose(true=False), cell.flange_pose() @ nominal)
        true = cell.camera_pose()
        assert np.allclose(cell.truth()['camera_pose'], true)
        assert np.allclose(cell.truth()['hand_eye_error'],
                           true[:3, 3] - cell.camera_pose(true=False)[:3, 3])
        # Looking along the tool axis: straight down at home.
        assert true[:3, 2] @ np.array([0.0, 0.0, -1.0]) > 0.999
        image = cell.render_camera()
        assert image.shape == (480, 640, 3) and image.dtype == np.uint8
        assert image.std() > 5.0     # the bench and the rack, not a blank frame
    finally:
        cell.close()
    with pytest.raises(RuntimeError, match='render=False'):
        Cell(scenario, render=False).render_camera()


# --- gripper and bad input --------------------------------------------------------------------

def test_gripper_reports_motion_and_objects(cell):
    cell.reset(0)
    cell.command_gripper(0.04, 0.1, 50.0)
    cell.control_step()
    assert cell.gripper_state()['moving']
    state = grip(cell, 0.04, 0.1, 50.0)
    assert state['width'] == pytest.approx(0.04, abs=2e-4)
    assert not state['moving'] and not state['object_detected']
    state = grip(cell, 0.0, 0.15, 100.0)
    assert state['width'] < 1e-3 and not state['object_detected']
    assert state['force'] == 100.0
    state = grip(cell, 0.085, 0.15, 20.0)
    assert state['width'] == pytest.approx(0.085, abs=2e-4)


def test_digit_fingertip_limits_the_force():
    cell = Cell(load_scenario('reference', {'gripper.fingertips': 'digit'}), render=False)
    cell.command_gripper(0.0, 0.05, 235.0)
    assert cell.gripper_state()['force'] == 40.0


@pytest.mark.parametrize('q', [
    [math.nan, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, math.inf], [0.0] * 5, [[0.0] * 6], 'home'])
def test_bad_joint_targets_raise(cell, q):
    with pytest.raises(ValueError):
        cell.set_joint_targets(q)


@pytest.mark.parametrize('width, speed, force', [
    (-0.001, 0.05, 60.0), (0.086, 0.05, 60.0), (math.nan, 0.05, 60.0),
    (0.02, 0.01, 60.0), (0.02, 0.2, 60.0), (0.02, math.inf, 60.0),
    (0.02, 0.05, 19.9), (0.02, 0.05, 235.1), (0.02, 0.05, math.nan), (0.02, 0.05, None)])
def test_bad_gripper_commands_raise(cell, width, speed, force):
    before = cell.gripper_state()
    with pytest.raises(ValueError):
        cell.command_gripper(width, speed, force)
    assert cell.gripper_state()['target'] == before['target']


def test_control_period_must_be_whole_physics_steps(scenario):
    cell = Cell(scenario, render=False)
    assert cell.substeps == 8
    assert cell.physics_dt == 0.001 and cell.control_dt == 0.008
    bad = load_scenario('reference')
    bad['physics']['control_period'] = 0.0085
    with pytest.raises(ValueError, match='whole number'):
        Cell(bad, render=False)


def test_time_advances_one_control_period_per_step(cell):
    cell.reset(0)
    for i in range(1, 6):
        cell.control_step()
        assert cell.time == pytest.approx(i * cell.control_dt, abs=1e-12)
    assert cell.joint_velocities().shape == (6,)
    assert cell.joint_names == kinematics.JOINT_NAMES
