"""The simulated cell's DIGIT fingertips, read by the tactile tracker as the running system does.

The cell (ur5_driver_sim) renders each pad's frames from its depth camera; the tracker
(vial_tactile) finds the contact in them. Only this test uses both: grasped at known offsets
along the pad, a vial's tracked position follows the offset linearly; a vial grasped tilted
turns the band; no contact shows no band; a rim hit turns the vial in the gel's grasp and the
frames show it; in the DIGIT grasp of the tactile trials (``tactile.grasp_raise``) a rim stops
the tracker, by the vial's top edge moving in the image (the gel shears under the load, then
the vial slides up it), within 50 ms of simulated time of the first contact (issue 4), and a
vial held still moves neither cue.
"""

import math
import os
import pathlib

# Offscreen rendering needs a headless GL before mujoco is imported (callers may set it).
os.environ.setdefault('MUJOCO_GL', 'egl')

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import yaml  # noqa: E402

from ur5_driver_sim import kinematics  # noqa: E402
from ur5_driver_sim.cell import Cell  # noqa: E402
from ur5_driver_sim.scenario import load_scenario  # noqa: E402
from vial_tactile.calibration import fit  # noqa: E402
from vial_tactile.pipeline import ContactTracker  # noqa: E402

SENSORS = ('left', 'right')
# Grip force on the gel (the DIGIT fingertip's limit) and the slow, careful closing speed.
FORCE, CLOSE_SPEED = 40.0, 0.05
ROOT = pathlib.Path(__file__).resolve().parents[1]
DESCENT_SPEED = 0.02   # [m/s] orchestrator.yaml motion.descent_speed
RIM_OFFSET = 0.003     # [m] off a slot's centre: beyond the 1 mm clearance and 0.75 mm lead-in


def default_thresholds():
    """The tracker's default (deviation_threshold, slip_threshold) from its parameter file."""
    path = ROOT / 'vial_tactile' / 'config' / 'digit_tracker.yaml'
    params = yaml.safe_load(path.read_text())['digit_tracker']['ros__parameters']
    return float(params['deviation_threshold']), float(params['slip_threshold'])


def default_grasp_raise():
    """tactile.grasp_raise of the orchestrator's parameter file [m]."""
    path = ROOT / 'vial_insertion' / 'config' / 'orchestrator.yaml'
    params = yaml.safe_load(path.read_text())['orchestrator']['ros__parameters']
    return float(params['tactile']['grasp_raise'])


def add_bench_options(parser):
    """Add the options of the DIGIT benches (bench/tactile_*.py) to an argparse parser."""
    parser.add_argument('--shear-stiffness', type=float, default=None,
                        help='N/m: gripper.fingertip_kinds.digit.shear_stiffness (default: '
                             "the reference scenario's)")
    parser.add_argument('--slip-threshold', type=float, default=None,
                        help="normalised slip threshold (default: digit_tracker.yaml's)")
    parser.add_argument('--scenario', default='reference',
                        help='a scenario of ur5_driver_sim/config/scenarios (default: reference)')


def bench_setup(args):
    """Return (the scenario's cell with DIGIT fingertips, (deviation, slip) thresholds) for the
    options of ``add_bench_options`` (the reference scenario unless ``--scenario``); the caller
    closes the cell."""
    thresholds = default_thresholds()
    if args.slip_threshold is not None:
        thresholds = (thresholds[0], args.slip_threshold)
    overrides = {'gripper.fingertips': 'digit'}
    if args.shear_stiffness is not None:
        overrides['gripper.fingertip_kinds.digit.shear_stiffness'] = args.shear_stiffness
    return Cell(load_scenario(getattr(args, 'scenario', 'reference'), overrides),
                render=True), thresholds


# --- a small motion layer: straight TCP lines through the analytic IK ------------------------

def _rx(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _step(cell, seconds):
    for _ in range(int(round(seconds / cell.control_dt))):
        cell.control_step()


def _move(cell, position, rotation=None, speed=0.1, settle=0.1, watch=None):
    """Move the TCP along a line to ``position``, turning it to ``rotation`` on the way;
    ``watch(cell)`` after every control tick of the line, when given."""
    start = cell.tcp_pose()
    p0, p1 = start[:3, 3].copy(), np.asarray(position, dtype=float)
    R1 = start[:3, :3] if rotation is None else np.asarray(rotation, dtype=float)
    # The turn about tool x between the two orientations, spread along the move.
    rel = start[:3, :3].T @ R1
    angle = math.atan2(rel[2, 1], rel[1, 1])
    steps = max(10, int(math.ceil(np.linalg.norm(p1 - p0) / speed / cell.control_dt)))
    q = cell.joint_targets()
    tool = cell.tool_transform()
    for k in range(1, steps + 1):
        T = np.eye(4)
        T[:3, :3] = start[:3, :3] @ _rx(angle * k / steps)
        T[:3, 3] = p0 + (p1 - p0) * k / steps
        q = kinematics.inverse_nearest(T, q, tool)
        assert q is not None, f'unreachable {T[:3, 3]}'
        cell.set_joint_targets(q)
        cell.control_step()
        if watch is not None:
            watch(cell)
    _step(cell, settle)


def _grip(cell, width, speed=0.15, timeout=3.0):
    cell.command_gripper(width, speed, FORCE)
    start = cell.time
    cell.control_step()
    while cell.gripper_state()['moving'] and cell.time - start < timeout:
        cell.control_step()
    _step(cell, 0.2)
    return cell.gripper_state()


def _grasp_point(cell):
    """Return the TCP position of the nominal top-down grasp of the vial where it stands."""
    s = cell.scenario['vial']
    vial = cell.vial_pose()
    return vial[:3, 3] + vial[:3, 2] * (s['height'] - s['nominal_grasp_depth'])


def _trackers(cell, count=5):
    """Return a tracker per sensor, its references taken with nothing on the gel."""
    frames = [cell.render_digits() for _ in range(count)]
    trackers = {}
    for name in SENSORS:
        trackers[name] = ContactTracker()
        trackers[name].set_references([f[name] for f in frames])
    return trackers


def _track(cell, trackers):
    frames = cell.render_digits()
    return {name: trackers[name].process(frames[name]) for name in SENSORS}


def rim_press_latency(cell, seed, axis, sign, thresholds, raise_, offset, speed):
    """Press the grasped vial onto a rim; return ({cue: latency s or None}, turn in rad,
    whether the vial ended below the rack top: the lead-in guided it into the slot).

    Grasped ``raise_`` above the nominal grasp, carried over the vacant slot nearest the rack
    centre, ``offset`` off its centre along tool ``axis`` (1: along the pad, 0: the grip
    axis) with ``sign``, the neutral taken at rest, then lowered 14 mm at ``speed``. A cue's
    latency runs from the first 8 ms tick with a vial-rack force to the first 60 Hz frame
    past its threshold (``thresholds``: deviation, slip; a slip threshold of 0 is off).
    """
    cell.reset(seed)
    trackers = _trackers(cell)
    top = _grasp_point(cell) + (0.0, 0.0, raise_)
    _grip(cell, 0.03)
    _move(cell, top + (0.0, 0.0, 0.04), speed=0.2)
    _move(cell, top, speed=0.05)
    _grip(cell, 0.0, CLOSE_SPEED)
    _move(cell, top + (0.0, 0.0, 0.1), speed=0.1)
    truth = cell.truth()
    vacant = np.nonzero(~truth['slot_occupied'])[0]
    slot = truth['slot_centres'][vacant[np.argmin(np.linalg.norm(
        truth['slot_centres'][vacant] - truth['rack_pose'][:3, 3], axis=1))]]
    tool = cell.tcp_pose()[:3, :3]
    in_grasp = tool @ np.array([0.0, truth['vial_grasp_offset'], 0.0])
    above = slot + sign * offset * tool[:, axis] - in_grasp + \
        (0.0, 0.0, cell.vial_in_grasp_height() + 0.01)
    _move(cell, above, speed=0.2, settle=0.3)
    for name in SENSORS:
        trackers[name].process(cell.render_digits()[name])
        trackers[name].set_neutral()
    tilt0 = cell.truth()['vial_tilt']
    deviation_limit, slip_limit = thresholds
    events = {'contact': None, 'deviation': None, 'slip': None}
    next_frame = [cell.time]

    def watch(c):
        if events['contact'] is None and c.truth()['contact_force'] > 0.0:
            events['contact'] = c.time
        if c.time + 1e-9 >= next_frame[0]:
            next_frame[0] += 1.0 / 60.0
            frames = c.render_digits()
            for name in SENSORS:
                r = trackers[name].process(frames[name])
                if events['deviation'] is None and r.deviation is not None and \
                        abs(r.deviation) > deviation_limit:
                    events['deviation'] = c.time
                if events['slip'] is None and slip_limit > 0.0 and r.slip is not None and \
                        abs(r.slip) > slip_limit:
                    events['slip'] = c.time
    _move(cell, above - (0.0, 0.0, 0.014), speed=speed, settle=0.0, watch=watch)
    truth = cell.truth()
    turn = truth['vial_tilt'] - tilt0
    went_in = truth['vial_pose'][2, 3] < truth['rack_pose'][2, 3] - 0.002
    latency = {}
    for cue in ('deviation', 'slip'):
        hit = events[cue]
        latency[cue] = None if events['contact'] is None or hit is None else \
            hit - events['contact']
    return latency, turn, went_in


@pytest.fixture(scope='module')
def cell():
    c = Cell(load_scenario('reference', {'gripper.fingertips': 'digit'}), render=True)
    yield c
    c.close()


# --- no contact -------------------------------------------------------------------------------

def test_open_gripper_shows_no_contact(cell):
    cell.reset(1)
    trackers = _trackers(cell)
    before = cell.digit_render_stats()['depth_renders']
    for _ in range(5):
        _step(cell, 1.0 / 60.0)
        for name, result in _track(cell, trackers).items():
            assert not result.in_contact, name
    for name, gap in cell.digit_indentation().items():
        assert gap.shape == (240, 320) and not gap.any(), name
    # Nothing touches the pads: no depth image was rendered for these frames.
    assert cell.digit_render_stats()['depth_renders'] == before


# --- offsets along the pad --------------------------------------------------------------------

def test_grasp_offsets_track_monotonically_and_linearly(cell):
    cell.reset(2)
    trackers = _trackers(cell)
    top = _grasp_point(cell)
    y_axis = cell.tcp_pose()[:3, 1]          # the pad's horizontal axis, tool y
    _grip(cell, 0.03)
    _move(cell, top + (0.0, 0.0, 0.04), speed=0.2)
    _move(cell, top, speed=0.05)
    offsets, positions = [], {name: [] for name in SENSORS}
    for offset in np.linspace(-0.006, 0.006, 13):
        _grip(cell, 0.03)
        _move(cell, top - offset * y_axis, speed=0.05)
        state = _grip(cell, 0.0, CLOSE_SPEED)
        assert state['object_detected']
        truth = cell.truth()
        assert truth['vial_grasped']
        offsets.append(truth['vial_grasp_offset'])
        for name, result in _track(cell, trackers).items():
            assert result.in_contact, (name, offset)
            assert result.region_count == 1
            positions[name].append(result.position_normalized)
    offsets = np.array(offsets)
    assert offsets[0] < -0.0055 and offsets[-1] > 0.0055
    assert np.all(np.diff(offsets) > 0.0)
    # Each image shows the vial as its own pad's camera sees it: left image +x is tool -y,
    # right image +x is tool +y.
    assert np.all(np.diff(positions['left']) < 0.0), positions['left']
    assert np.all(np.diff(positions['right']) > 0.0), positions['right']
    for name, sign in (('left', -1.0), ('right', 1.0)):
        cal = fit(positions[name], offsets)
        assert cal.r_squared >= 0.98, (name, cal)
        # One unit of normalised position spans the 20 mm the image shows.
        assert cal.slope == pytest.approx(sign * 0.020, rel=0.1), (name, cal)
        residual = np.array([cal.to_physical(p) for p in positions[name]]) - offsets
        assert np.max(np.abs(residual)) < 0.0005, (name, residual)


# --- tilt ---------------------------------------------------------------------------------------

def _tilted_grasp(cell, seed, angle):
    """Grasp the upright vial with the tool turned ``angle`` about its grip axis (tool x)."""
    cell.reset(seed)
    trackers = _trackers(cell)
    top = _grasp_point(cell)
    R = cell.tcp_pose()[:3, :3] @ _rx(angle)
    _grip(cell, 0.03)
    _move(cell, top + (0.0, 0.0, 0.04), R, speed=0.2)
    _move(cell, top, R, speed=0.05)
    assert _grip(cell, 0.0, CLOSE_SPEED)['object_detected']
    results = _track(cell, trackers)
    # The vial's upward axis in each image (x right, y down), from the true poses.
    tool = cell.tcp_pose()[:3, :3]
    up = tool.T @ cell.vial_pose()[:3, 2]
    expected = {'left': math.atan2(-up[1], -up[2]), 'right': math.atan2(up[1], -up[2])}
    return results, expected


@pytest.mark.parametrize('angle_deg', [8.0, -8.0])
def test_a_tilted_vial_turns_the_band(cell, angle_deg):
    results, expected = _tilted_grasp(cell, 3, math.radians(angle_deg))
    straight, _ = _tilted_grasp(cell, 3, 0.0)
    for name in SENSORS:
        assert results[name].in_contact and straight[name].in_contact
        tilt, want = math.degrees(results[name].tilt), math.degrees(expected[name])
        assert abs(want) > 6.0
        # The band turns with the vial: same sense, about the same angle (the region is cut
        # off by the image's top and bottom, which stretches its principal axis's angle).
        assert math.copysign(1.0, tilt) == math.copysign(1.0, want), (name, tilt, want)
        assert 0.6 * abs(want) < abs(tilt) < 2.0 * abs(want), (name, tilt, want)
        assert abs(math.degrees(straight[name].tilt)) < 1.0, name
    # Mirrored images: the two sensors see opposite tilts.
    assert results['left'].tilt * results['right'].tilt < 0.0


# --- a rim hit turns the vial in the gel's grasp ------------------------------------------------

def test_rim_hit_turns_the_vial_and_the_frames_show_it(cell):
    cell.reset(4)
    trackers = _trackers(cell)
    top = _grasp_point(cell)
    _grip(cell, 0.03)
    _move(cell, top + (0.0, 0.0, 0.04), speed=0.2)
    _move(cell, top, speed=0.05)
    assert _grip(cell, 0.0, CLOSE_SPEED)['object_detected']
    _move(cell, top + (0.0, 0.0, 0.1), speed=0.1)
    truth = cell.truth()
    vacant = np.nonzero(~truth['slot_occupied'])[0]
    centre = truth['rack_pose'][:3, 3]
    slot = truth['slot_centres'][vacant[np.argmin(
        np.linalg.norm(truth['slot_centres'][vacant] - centre, axis=1))]]
    # 3 mm off the slot centre along the pad: the vial's bottom lands on the rim off its axis.
    tool = cell.tcp_pose()[:3, :3]
    in_grasp = tool @ np.array([0.0, truth['vial_grasp_offset'], 0.0])
    v_h = cell.vial_in_grasp_height()
    above = slot + 0.003 * tool[:, 1] - in_grasp + (0.0, 0.0, v_h + 0.01)
    _move(cell, above, speed=0.2, settle=0.3)
    before = _track(cell, trackers)
    tilt_before = cell.truth()['vial_tilt']
    _move(cell, above - (0.0, 0.0, 0.014), speed=0.02, settle=0.3)
    after = _track(cell, trackers)
    truth = cell.truth()
    assert truth['peak_contact_force'] > 20.0
    assert truth['vial_grasped']
    # The gel gives way: the vial turns in the grasp (and slides up it).
    turned = truth['vial_tilt'] - tilt_before
    assert turned > math.radians(1.0)
    for name in SENSORS:
        change = math.degrees(after[name].tilt - before[name].tilt)
        assert abs(change) == pytest.approx(math.degrees(turned), abs=1.0), name
    assert (after['left'].tilt - before['left'].tilt) * \
        (after['right'].tilt - before['right'].tilt) < 0.0


# --- the tactile stop on a rim: issue 4's bar, 50 ms of simulated time from the first contact -

@pytest.mark.parametrize('axis, sign', [(1, 1), (0, 1), (0, -1)],
                         ids=['along the pad', 'along the grip axis +', 'along the grip axis -'])
def test_a_rim_stops_the_tracker_within_50_ms_in_the_digit_grasp(cell, axis, sign):
    # The rim holds the vial while the arm goes on down: the gel shears, then the vial slides
    # up it; in the DIGIT grasp its top edge is inside the image, so the band's end shows
    # both. Pushed along the grip axis the vial does not turn, and the paper's deviation
    # across the pad never moves.
    latency, _, went_in = rim_press_latency(cell, 4, axis, sign, default_thresholds(),
                                            default_grasp_raise(), RIM_OFFSET, DESCENT_SPEED)
    assert not went_in
    assert latency['slip'] is not None and latency['slip'] <= 0.050, latency
    if axis == 0:
        assert latency['deviation'] is None or latency['deviation'] > 0.050, latency


def test_at_rest_in_the_digit_grasp_neither_cue_moves(cell):
    _neither_cue_moves_at_rest(cell)


def _neither_cue_moves_at_rest(cell):
    # The stop's false-alarm side: held still over the rack, 0.5 s of frames.
    cell.reset(6)
    trackers = _trackers(cell)
    top = _grasp_point(cell) + (0.0, 0.0, default_grasp_raise())
    _grip(cell, 0.03)
    _move(cell, top + (0.0, 0.0, 0.04), speed=0.2)
    _move(cell, top, speed=0.05)
    assert _grip(cell, 0.0, CLOSE_SPEED)['object_detected']
    _move(cell, top + (0.0, 0.0, 0.1), speed=0.1, settle=0.3)
    for name, result in _track(cell, trackers).items():
        trackers[name].set_neutral()
        assert trackers[name].neutral_ends[0] is not None, name   # the vial's top in view
    deviation_limit, slip_limit = default_thresholds()
    for _ in range(30):
        _step(cell, 1.0 / 60.0)
        for name, result in _track(cell, trackers).items():
            assert abs(result.deviation) < deviation_limit / 2, name
            assert abs(result.slip) < slip_limit / 2, name


# --- the gel's shear (gripper.fingertip_kinds.digit.shear_stiffness) ---------------------------

def test_the_sheared_gel_shows_the_load_before_the_vial_slips(cell):
    # Seed 7 along the pad: the vial rides the lead-in, and the contact force climbs to the
    # gel's grip over 50 ms before the vial slips; with the gel rigid along its face (shear
    # stiffness 0) nothing in the frames moved until then and the stop came at 64 ms
    # (docs/benchmarks.md). On its spring the gel carries the vial up as the load grows, and
    # the band's end shows it at once.
    assert cell.scenario['gripper']['fingertip_kinds']['digit']['shear_stiffness'] > 0.0
    latency, _, _ = rim_press_latency(cell, 7, 1, 1, default_thresholds(),
                                      default_grasp_raise(), RIM_OFFSET, DESCENT_SPEED)
    assert latency['slip'] is not None and latency['slip'] <= 0.050, latency
