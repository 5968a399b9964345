"""Tests of the urscript backend's safety limits, watchdog and guarded tracker (pure numpy)."""

import math

import numpy as np
import pytest

from ur5_driver_sim import ur_safety
from ur5_driver_sim.ur_safety import check_move
from ur5_driver_sim.ur_safety import GuardedTracker
from ur5_driver_sim.ur_safety import MonitorWatchdog
from ur5_driver_sim.ur_safety import MoveRefused
from ur5_driver_sim.ur_safety import SafetyLimits
from ur5_driver_sim.ur_safety import state_violation
from vial_common.transforms import matrix_from_rotation_vector
from vial_common.transforms import pose_from_ur_vector

# The tool pointing down (rx = pi), as on the cell, above the vial rack.
START = pose_from_ur_vector([0.4, 0.1, 0.3, math.pi, 0.0, 0.0])
# A 5 cm descent along -z, same orientation.
GOAL = pose_from_ur_vector([0.4, 0.1, 0.25, math.pi, 0.0, 0.0])
SPEED = 0.05          # [m/s]
ACCELERATION = 0.5    # [m/s^2]
DT = 0.008            # [s] one RTDE cycle at 125 Hz


def _pose_at(x, y, z):
    return pose_from_ur_vector([x, y, z, math.pi, 0.0, 0.0])


def _refusal(start, goal, speed=SPEED, acceleration=ACCELERATION, limits=None):
    with pytest.raises(MoveRefused) as info:
        check_move(start, goal, speed, acceleration, limits or SafetyLimits())
    assert str(info.value) == info.value.message
    return info.value


# Result codes --------------------------------------------------------------------------

def test_error_codes_match_move_linear():
    assert ur_safety.ERROR_NONE == 0
    assert ur_safety.ERROR_UNREACHABLE == 3
    assert ur_safety.ERROR_TRACKING == 4
    assert ur_safety.ERROR_SAFETY == ur_safety.ERROR_TRACKING == 4


# SafetyLimits --------------------------------------------------------------------------

def test_limits_defaults_are_stored_as_float_tuples():
    limits = SafetyLimits(workspace_min=[-1, -1, 0], workspace_max=[1, 1, 1])
    assert limits.workspace_min == (-1.0, -1.0, 0.0)
    assert limits.workspace_max == (1.0, 1.0, 1.0)
    assert all(isinstance(v, float) for v in limits.workspace_min + limits.workspace_max)
    default = SafetyLimits()
    assert default.max_tool_speed == 0.25
    assert default.max_tool_acceleration == 1.2
    assert default.force_limit == 140.0
    assert default.workspace_margin == 0.005


@pytest.mark.parametrize('workspace_min, workspace_max', [
    ((0.0, -0.75, 0.0), (0.0, 0.75, 0.8)),       # x: min == max
    ((-0.75, 0.8, 0.0), (0.75, 0.75, 0.8)),      # y: min > max
    ((-0.75, -0.75, 0.9), (0.75, 0.75, 0.8)),    # z: min > max
])
def test_limits_refuse_min_not_below_max(workspace_min, workspace_max):
    with pytest.raises(ValueError, match='workspace_min must be below workspace_max'):
        SafetyLimits(workspace_min=workspace_min, workspace_max=workspace_max)


@pytest.mark.parametrize('field, value', [
    ('workspace_min', (-0.75, math.nan, 0.0)),
    ('workspace_max', (0.75, 0.75, math.inf)),
    ('workspace_margin', math.nan),
    ('max_tool_speed', math.nan),
    ('max_tool_acceleration', math.inf),
    ('force_limit', -math.inf),
])
def test_limits_refuse_non_finite(field, value):
    with pytest.raises(ValueError, match='finite'):
        SafetyLimits(**{field: value})


@pytest.mark.parametrize('field', ['max_tool_speed', 'max_tool_acceleration', 'force_limit'])
@pytest.mark.parametrize('value', [0.0, -1.0])
def test_limits_refuse_non_positive_caps(field, value):
    with pytest.raises(ValueError, match='must be > 0'):
        SafetyLimits(**{field: value})


def test_limits_refuse_speed_over_ur5_limit():
    with pytest.raises(ValueError, match='1 m/s'):
        SafetyLimits(max_tool_speed=1.01)
    # The UR5's own limit itself is allowed.
    assert SafetyLimits(max_tool_speed=1.0).max_tool_speed == 1.0


@pytest.mark.parametrize('field, value', [
    ('workspace_min', (-0.75, -0.75)),
    ('workspace_max', (0.75, 0.75, 0.8, 1.0)),
])
def test_limits_refuse_wrong_length(field, value):
    with pytest.raises(ValueError, match='3 values'):
        SafetyLimits(**{field: value})


@pytest.mark.parametrize('position, phrase', [
    ((0.8, 0.0, 0.4), 'x 0.800 m above the workspace box maximum 0.750 m'),
    ((-0.76, 0.0, 0.4), 'x -0.760 m below the workspace box minimum -0.750 m'),
    ((0.0, -0.8, 0.4), 'y -0.800 m below the workspace box minimum -0.750 m'),
    ((0.0, 0.9, 0.4), 'y 0.900 m above the workspace box maximum 0.750 m'),
    ((0.0, 0.0, -0.01), 'z -0.010 m below the workspace box minimum 0.000 m'),
    ((0.0, 0.0, 0.85), 'z 0.850 m above the workspace box maximum 0.800 m'),
])
def test_outside_names_axis_and_bound(position, phrase):
    assert SafetyLimits().outside(position) == phrase


def test_outside_inside_and_margin():
    limits = SafetyLimits()
    assert limits.outside((0.4, 0.1, 0.3)) is None
    assert limits.outside((0.75, -0.75, 0.0)) is None          # on the faces: inside
    assert limits.outside((0.0, 0.0, -0.004)) is not None
    assert limits.outside((0.0, 0.0, -0.004), margin=0.005) is None
    assert limits.outside((0.0, 0.0, -0.006), margin=0.005) == (
        'z -0.006 m below the workspace box minimum 0.000 m')


# check_move ----------------------------------------------------------------------------

def test_good_move_passes():
    assert check_move(START, GOAL, SPEED, ACCELERATION, SafetyLimits()) is None
    # Right at the caps is allowed.
    assert check_move(START, GOAL, 0.25, 1.2, SafetyLimits()) is None


def test_goal_outside_box_refused_with_safety_code():
    refused = _refusal(START, _pose_at(0.4, 0.1, -0.01))
    assert refused.code == ur_safety.ERROR_SAFETY == 4
    assert refused.message == (
        'goal outside the workspace box: z -0.010 m below the workspace box minimum 0.000 m')


def test_goal_outside_is_refused_even_within_the_moving_margin():
    # The margin is for the arm's overshoot while moving, not for where a goal may be.
    refused = _refusal(START, _pose_at(0.753, 0.1, 0.3))
    assert refused.code == ur_safety.ERROR_SAFETY
    assert 'workspace box' in refused.message
    assert 'x 0.753 m above' in refused.message


def test_speed_over_cap_refused_naming_max_tool_speed():
    refused = _refusal(START, GOAL, speed=0.3)
    assert refused.code == ur_safety.ERROR_SAFETY
    assert refused.message == 'speed 0.3 m/s over the bridge limit max_tool_speed = 0.25 m/s'


def test_acceleration_over_cap_refused_naming_max_tool_acceleration():
    refused = _refusal(START, GOAL, acceleration=2.0)
    assert refused.code == ur_safety.ERROR_SAFETY
    assert refused.message == (
        'acceleration 2 m/s^2 over the bridge limit max_tool_acceleration = 1.2 m/s^2')


def test_caps_come_from_the_limits_given():
    limits = SafetyLimits(max_tool_speed=0.04)
    refused = _refusal(START, GOAL, speed=SPEED, limits=limits)
    assert 'max_tool_speed = 0.04 m/s' in refused.message


@pytest.mark.parametrize('speed', [0.0, -0.05, math.nan, math.inf])
def test_bad_speed_refused_as_unreachable(speed):
    refused = _refusal(START, GOAL, speed=speed)
    assert refused.code == ur_safety.ERROR_UNREACHABLE == 3
    assert refused.message.startswith('speed must be positive')


@pytest.mark.parametrize('acceleration', [0.0, -1.0, math.nan])
def test_bad_acceleration_refused_as_unreachable(acceleration):
    refused = _refusal(START, GOAL, acceleration=acceleration)
    assert refused.code == ur_safety.ERROR_UNREACHABLE
    assert refused.message.startswith('acceleration must be positive')


def test_nan_goal_refused():
    goal = GOAL.copy()
    goal[2, 3] = math.nan
    refused = _refusal(START, goal)
    assert refused.code == ur_safety.ERROR_UNREACHABLE
    assert refused.message == 'goal pose is not finite'


def test_wrong_shape_goal_refused():
    refused = _refusal(START, GOAL[:3, :])
    assert refused.code == ur_safety.ERROR_UNREACHABLE


def test_start_outside_box_refused():
    refused = _refusal(_pose_at(0.76, 0.1, 0.3), GOAL)
    assert refused.code == ur_safety.ERROR_SAFETY
    assert refused.message == (
        'the arm is outside the workspace box (x 0.760 m above the workspace box maximum '
        '0.750 m): move it back by hand (freedrive) first')


def test_start_within_margin_passes():
    # The arm may have overshot the face by less than workspace_margin and still move back.
    assert check_move(_pose_at(0.754, 0.1, 0.3), GOAL, SPEED, ACCELERATION,
                      SafetyLimits()) is None


def test_nan_start_refused():
    start = START.copy()
    start[0, 3] = math.nan
    _refusal(start, GOAL)


# state_violation -----------------------------------------------------------------------

def test_state_inside_is_fine():
    assert state_violation((0.4, 0.1, 0.3), (0.0, 0.0, -20.0), SafetyLimits()) is None
    # Overshoot within the margin is tolerated.
    assert state_violation((0.754, 0.1, 0.3), (0.0, 0.0, 0.0), SafetyLimits()) is None


def test_state_force_over_cap_names_force_limit():
    # Each component under 140 N, the magnitude (141.4 N) over: the norm is what counts.
    message = state_violation((0.4, 0.1, 0.3), (100.0, 100.0, 0.0), SafetyLimits())
    assert message == 'TCP force 141 N over the bridge limit force_limit = 140 N'
    assert state_violation((0.4, 0.1, 0.3), (0.0, 0.0, 139.0), SafetyLimits()) is None


def test_state_nan_force():
    assert state_violation((0.4, 0.1, 0.3), (0.0, math.nan, 0.0), SafetyLimits()) == (
        'wrench reading is not finite')
    assert state_violation((0.4, 0.1, 0.3), (math.inf, 0.0, 0.0), SafetyLimits()) == (
        'wrench reading is not finite')


def test_state_tcp_beyond_margin():
    message = state_violation((0.756, 0.1, 0.3), (0.0, 0.0, 0.0), SafetyLimits())
    assert message == (
        'TCP left the workspace box: x 0.756 m above the workspace box maximum 0.750 m')
    message = state_violation((0.4, 0.1, -0.01), (0.0, 0.0, 0.0), SafetyLimits())
    assert message.startswith('TCP left the workspace box: z -0.010 m below')


def test_state_box_is_reported_before_force():
    message = state_violation((0.4, 0.1, 0.9), (0.0, 0.0, 500.0), SafetyLimits())
    assert message.startswith('TCP left the workspace box')


def test_state_nan_tcp_is_a_violation():
    assert state_violation((math.nan, 0.1, 0.3), (0.0, 0.0, 0.0), SafetyLimits()) is not None


# MonitorWatchdog -----------------------------------------------------------------------

def test_watchdog_armed_bookkeeping():
    dog = MonitorWatchdog()
    assert dog.armed == []
    dog.heartbeat('slip', '/tactile/slip', True, 10.0)
    dog.heartbeat('force', '/ur5/wrench', True, 10.1)
    dog.heartbeat('force', '/ur5/wrench', True, 10.2)      # a second beat: still one entry
    assert dog.armed == [('force', '/ur5/wrench'), ('slip', '/tactile/slip')]
    dog.heartbeat('slip', '/tactile/slip', False, 10.3)
    assert dog.armed == [('force', '/ur5/wrench')]
    dog.heartbeat('never', '/armed', False, 10.3)          # disarming an unknown: no error
    assert dog.armed == [('force', '/ur5/wrench')]
    # Same monitor on another topic is a separate entry.
    dog.heartbeat('force', '/other', True, 10.4)
    assert dog.armed == [('force', '/other'), ('force', '/ur5/wrench')]


def test_watchdog_silent_after_timeout_with_age():
    dog = MonitorWatchdog()
    dog.heartbeat('slip', '/tactile/slip', True, 10.0)
    dog.heartbeat('force', '/ur5/wrench', True, 10.2)
    assert dog.silent(10.0, 0.25) == []
    assert dog.silent(10.25, 0.25) == []                   # exactly the timeout: not yet
    silent = dog.silent(10.3, 0.25)
    assert len(silent) == 1
    monitor, topic, age = silent[0]
    assert (monitor, topic) == ('slip', '/tactile/slip')
    assert age == pytest.approx(0.3)
    silent = dog.silent(11.0, 0.25)
    assert [(m, t) for m, t, _ in silent] == [('force', '/ur5/wrench'),
                                              ('slip', '/tactile/slip')]
    assert [a for _, _, a in silent] == pytest.approx([0.8, 1.0])


def test_watchdog_heartbeat_resets_and_disarm_silences():
    dog = MonitorWatchdog()
    dog.heartbeat('slip', '/tactile/slip', True, 10.0)
    assert len(dog.silent(10.5, 0.25)) == 1
    dog.heartbeat('slip', '/tactile/slip', True, 10.5)
    assert dog.silent(10.6, 0.25) == []
    dog.heartbeat('slip', '/tactile/slip', False, 10.6)
    assert dog.silent(20.0, 0.25) == []


# GuardedTracker ------------------------------------------------------------------------

def _simulate(tracker, start, t_end, dt=DT):
    """Follow the tracker's twist like an ideal speedL: returns times, poses, twists."""
    actual = np.array(start, dtype=float)
    times, poses, twists = [], [], []
    n = int(round(t_end / dt))
    for k in range(n + 1):
        t = k * dt
        twist = tracker.twist(t, actual)
        times.append(t)
        poses.append(actual.copy())
        twists.append(twist)
        actual = actual.copy()
        actual[:3, 3] += twist[:3] * dt
        actual[:3, :3] = matrix_from_rotation_vector(twist[3:] * dt) @ actual[:3, :3]
    return times, poses, twists


def test_tracker_reaches_goal_and_arrives():
    tracker = GuardedTracker(START, GOAL, SPEED, ACCELERATION)
    duration = tracker.move.duration
    assert duration == pytest.approx(1.1)      # 0.1 s ramps, 0.9 s cruise at 5 cm/s
    times, poses, _ = _simulate(tracker, START, duration + 1.0)
    arrived = [tracker.arrived(t, pose) for t, pose in zip(times, poses)]
    assert any(arrived)
    first = arrived.index(True)
    assert times[first] >= duration
    assert times[first] < duration + 0.5
    # Stays arrived once there, on the goal within tolerance, orientation kept.
    assert all(arrived[first:])
    final = poses[-1]
    assert np.linalg.norm(final[:3, 3] - GOAL[:3, 3]) < tracker.tolerance
    assert np.allclose(final[:3, :3], GOAL[:3, :3], atol=1e-9)
    # The path is a descent: x and y never move.
    assert max(abs(p[0, 3] - 0.4) for p in poses) < 1e-9
    assert max(abs(p[1, 3] - 0.1) for p in poses) < 1e-9


def test_tracker_not_arrived_before_the_end():
    tracker = GuardedTracker(START, GOAL, SPEED, ACCELERATION)
    duration = tracker.move.duration
    times, poses, _ = _simulate(tracker, START, duration + 0.5)
    for t, pose in zip(times, poses):
        if t < duration:
            assert not tracker.arrived(t, pose), t
    # Even on the goal, the path must be done.
    assert not tracker.arrived(0.5 * duration, GOAL)
    # And after the end, away from the goal is not arrived.
    assert not tracker.arrived(duration + 1.0, START)
    assert not tracker.arrived(duration + 1.0, _pose_at(0.4, 0.1, 0.2505))
    assert tracker.arrived(duration + 1.0, GOAL)


def test_tracker_speed_never_over_requested():
    tracker = GuardedTracker(START, GOAL, SPEED, ACCELERATION)
    _, _, twists = _simulate(tracker, START, tracker.move.duration + 1.0)
    speeds = [float(np.linalg.norm(tw[:3])) for tw in twists]
    assert max(speeds) <= 1.1 * SPEED + 1e-12
    # It does cruise at the requested speed, downwards.
    assert max(speeds) == pytest.approx(SPEED, rel=0.02)
    assert min(tw[2] for tw in twists) < -0.9 * SPEED


def test_tracker_follows_the_plan_closely():
    tracker = GuardedTracker(START, GOAL, SPEED, ACCELERATION)
    times, poses, _ = _simulate(tracker, START, tracker.move.duration + 1.0)
    # One cycle of zero-order hold lags/leads the plan by a fraction of a millimetre only.
    errors = [np.linalg.norm(p[:3, 3] - tracker.move.pose(t)[:3, 3])
              for t, p in zip(times, poses)]
    assert max(errors) < 0.0005
    # It never overshoots the goal by more than the arrival tolerance.
    assert min(p[2, 3] for p in poses) > GOAL[2, 3] - tracker.tolerance


def test_tracker_caps_a_large_correction():
    tracker = GuardedTracker(START, GOAL, SPEED, ACCELERATION)
    # The arm is 10 cm off the path (it was held back): the correction alone would be 0.5 m/s.
    behind = _pose_at(0.5, 0.1, 0.3)
    twist = tracker.twist(0.5, behind)
    assert float(np.linalg.norm(twist[:3])) == pytest.approx(1.1 * SPEED)
    assert twist[0] < 0.0        # still towards the path


def test_tracker_corrects_position_error_towards_plan():
    tracker = GuardedTracker(START, GOAL, SPEED, ACCELERATION)
    t = 0.5                                           # cruising
    planned = tracker.move.pose(t)
    assert tracker.twist(t, planned)[:3] == pytest.approx([0.0, 0.0, -SPEED])
    actual = planned.copy()
    # Off in x, y and z; small enough that the correction stays under the 1.1 x speed cap.
    actual[:3, 3] += (0.001, -0.0005, 0.0005)
    twist = tracker.twist(t, actual)
    assert float(np.linalg.norm(twist[:3])) < 1.1 * SPEED
    gain = tracker.gain
    assert twist[0] == pytest.approx(-gain * 0.001)
    assert twist[1] == pytest.approx(gain * 0.0005)
    assert twist[2] == pytest.approx(-SPEED - gain * 0.0005)
    assert twist[3:] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)


def test_tracker_corrects_orientation_error_towards_plan():
    tracker = GuardedTracker(START, GOAL, SPEED, ACCELERATION)
    t = 0.5
    planned = tracker.move.pose(t)
    actual = planned.copy()
    # Actual turned by +0.01 rad about base z: the correction turns it back (-z).
    actual[:3, :3] = matrix_from_rotation_vector([0.0, 0.0, 0.01]) @ planned[:3, :3]
    twist = tracker.twist(t, actual)
    assert twist[3:] == pytest.approx([0.0, 0.0, -tracker.gain * 0.01], abs=1e-9)
    assert twist[:3] == pytest.approx([0.0, 0.0, -SPEED])


def test_tracker_holds_goal_after_end():
    tracker = GuardedTracker(START, GOAL, SPEED, ACCELERATION)
    t = tracker.move.duration + 0.2
    assert tracker.twist(t, GOAL) == pytest.approx(np.zeros(6), abs=1e-9)
    short = _pose_at(0.4, 0.1, 0.251)                 # 1 mm above the goal
    twist = tracker.twist(t, short)
    assert twist[2] == pytest.approx(-tracker.gain * 0.001)


def test_path_fraction_of_a_free_move():
    start = pose_from_ur_vector([-0.4, -0.1, 0.45, math.pi, 0.0, 0.0])
    goal = pose_from_ur_vector([-0.4, -0.1, 0.35, math.pi, 0.0, 0.0])
    half = pose_from_ur_vector([-0.4, -0.09, 0.40, math.pi, 0.0, 0.0])   # off the line
    assert ur_safety.path_fraction(start, goal, start) == 0.0
    assert ur_safety.path_fraction(start, goal, half) == pytest.approx(0.5)
    assert ur_safety.path_fraction(start, goal, goal) == pytest.approx(1.0)
    assert ur_safety.path_fraction(start, goal, pose_from_ur_vector(
        [-0.4, -0.1, 0.30, math.pi, 0.0, 0.0])) == 1.0          # overshoot clamps
    assert ur_safety.path_fraction(start, start, goal) == 1.0   # a move of no length


# --- force mode on the controller: what the bridge refuses and how it ends a descent -------

def test_a_force_mode_goal_must_be_straight_down_and_within_the_set_force_range():
    start = _pose_at(0.1, 0.2, 0.06)
    ur_safety.check_force_mode(start, _pose_at(0.1, 0.2, 0.05), 8.0)
    for goal, force, words in ((_pose_at(0.1, 0.203, 0.05), 8.0, 'straight down'),
                               (_pose_at(0.1, 0.2, 0.07), 8.0, 'goes down'),
                               (_pose_at(0.1, 0.2, 0.05), 0.0, 'set force'),
                               (_pose_at(0.1, 0.2, 0.05), 51.0, 'set force')):
        with pytest.raises(ur_safety.MoveRefused, match=words):
            ur_safety.check_force_mode(start, goal, force)


def _watch_until_end(watch, zs, forces, dt=0.008, lateral=0.0):
    t = 0.0
    for z, f in zip(zs, forces):
        t += dt
        ended = watch.update(_pose_at(0.1 + lateral * t, 0.2, z), np.array([0.0, 0.0, f]), t)
        if ended is not None:
            return ended, t
    return None, t


def test_the_watch_ends_a_descent_at_its_goal_at_rest_on_a_rim_sideways_or_late():
    start = _pose_at(0.1, 0.2, 0.06)
    n = 400
    # Free air at 5 mm/s down to the goal 10 mm below.
    zs = [0.06 - 0.005 * 0.008 * k for k in range(n)]
    ended, t = _watch_until_end(ur_safety.ForceModeWatch(start, 0.05, 8.0, 0.005, 0.0),
                                zs, [0.0] * n)
    assert ended == 'reached' and t == pytest.approx(2.0, abs=0.03)
    # On a rim 2 mm down, pushing with the set force: at rest after the 0.3 s window.
    zs = [max(0.058, z) for z in zs]
    forces = [8.0 if z == 0.058 else 0.0 for z in zs]
    ended, t = _watch_until_end(ur_safety.ForceModeWatch(start, 0.05, 8.0, 0.005, 0.0),
                                zs, forces)
    assert ended == 'at_rest' and t == pytest.approx(0.4 + 0.3, abs=0.03)
    # At rest but hardly pushing (something held it, not the contact): not a rest on a rim.
    ended, _ = _watch_until_end(ur_safety.ForceModeWatch(start, 0.05, 8.0, 0.005, 0.0),
                                zs, [1.0] * n)
    assert ended is None
    # Still at the start (a controller slow to begin) with noisy readings around zero, single
    # samples past half the set force: no rest, the window's mean is what counts.
    rng = np.random.default_rng(0)
    noise = list(rng.normal(0.0, 3.6, n))
    assert max(noise) > 4.0
    ended, _ = _watch_until_end(ur_safety.ForceModeWatch(start, 0.05, 8.0, 0.005, 0.0),
                                [0.06] * n, noise)
    assert ended is None
    # Pushed sideways at 10 mm/s: beyond 3 mm after 0.3 s.
    ended, t = _watch_until_end(ur_safety.ForceModeWatch(start, 0.05, 8.0, 0.005, 0.0),
                                [0.06] * n, [0.0] * n, lateral=0.01)
    assert ended == 'drifted' and t == pytest.approx(0.3, abs=0.02)
    # Stuck with no force: out of time after three times the descent plus 2 s.
    ended, t = _watch_until_end(ur_safety.ForceModeWatch(start, 0.05, 8.0, 0.005, 0.0),
                                [0.06] * 2000, [0.0] * 2000)
    assert ended == 'timeout' and t == pytest.approx(3 * 2.0 + 2.0, abs=0.02)
