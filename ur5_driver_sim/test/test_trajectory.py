"""Tests of the trapezoidal profile and the movel-like linear moves (pure numpy, no ROS)."""

import math

import numpy as np
import pytest

from vial_common import transforms
from ur5_driver_sim.trajectory import LinearMove
from ur5_driver_sim.trajectory import TrapezoidProfile

# Relative slack on the limits for float rounding only: a real violation is far larger.
LIMIT_SLACK = 1e-9


def _sample_times(duration, n=4001):
    return np.linspace(0.0, duration, n)


def _numeric_derivative(values, times):
    return np.diff(values) / np.diff(times)


def _pose(p, axis=(0.0, 0.0, 1.0), angle=0.0):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    quat = np.concatenate(([math.cos(angle / 2)], math.sin(angle / 2) * axis))
    return transforms.pose_to_matrix(p, quat)


def _distance_to_line(p, a, b):
    u = (b - a) / np.linalg.norm(b - a)
    return float(np.linalg.norm(np.cross(p - a, u)))


# TrapezoidProfile ---------------------------------------------------------------------

def test_trapezoid_phases_and_duration():
    prof = TrapezoidProfile(1.0, 0.5, 1.0)
    assert not prof.is_triangular
    assert prof.t_acc == pytest.approx(0.5)
    assert prof.t_cruise == pytest.approx(1.5)
    assert prof.duration == pytest.approx(2.5)
    assert prof.v_peak == 0.5
    assert prof.position(prof.duration) == 1.0
    assert prof.position(prof.t_acc) == pytest.approx(0.125)
    assert prof.velocity(1.2) == 0.5


def test_profile_is_continuous_at_phase_boundaries():
    for prof in (TrapezoidProfile(1.0, 0.5, 1.0), TrapezoidProfile(0.1, 1.0, 2.0)):
        for t in (0.0, prof.t_acc, prof.t_acc + prof.t_cruise, prof.duration):
            eps = 1e-10
            assert prof.position(t - eps) == pytest.approx(prof.position(t + eps), abs=1e-9)
            assert prof.velocity(t - eps) == pytest.approx(prof.velocity(t + eps), abs=1e-9)


@pytest.mark.parametrize('distance, v_max, a_max', [
    (1.0, 0.5, 1.0), (0.1, 1.0, 2.0), (0.25, 0.5, 1.0), (3.0, 0.25, 0.1), (1e-6, 0.1, 1.0)])
def test_profile_respects_limits_when_sampled_densely(distance, v_max, a_max):
    prof = TrapezoidProfile(distance, v_max, a_max)
    t = _sample_times(prof.duration)
    pos = np.array([prof.position(ti) for ti in t])
    vel = np.array([prof.velocity(ti) for ti in t])
    assert np.all(vel <= v_max * (1 + LIMIT_SLACK))
    assert np.all(vel >= 0.0)
    assert np.all(np.diff(pos) >= 0.0)
    acc = _numeric_derivative(vel, t)
    assert np.all(np.abs(acc) <= a_max * (1 + 1e-6))
    # Velocity is the derivative of position (midpoint rule on the samples).
    np.testing.assert_allclose(_numeric_derivative(pos, t), 0.5 * (vel[1:] + vel[:-1]),
                               atol=a_max * (t[1] - t[0]))
    assert pos[0] == 0.0 and pos[-1] == distance
    # The covered distance is also the integral of the velocity.
    assert np.trapezoid(vel, t) == pytest.approx(distance, rel=1e-5)
    for ti in (0.25 * prof.duration, 0.5 * prof.duration):
        assert abs(prof.acceleration(ti)) in (0.0, a_max)


def test_triangular_profile_when_too_short_for_v_max():
    prof = TrapezoidProfile(0.1, 1.0, 1.0)
    assert prof.is_triangular
    assert prof.t_cruise == 0.0
    assert prof.v_peak == pytest.approx(math.sqrt(0.1))
    assert prof.duration == pytest.approx(2.0 * math.sqrt(0.1))
    assert prof.velocity(prof.duration / 2) == pytest.approx(math.sqrt(0.1))
    assert prof.position(prof.duration / 2) == pytest.approx(0.05)
    # Exactly at the boundary distance = v^2 / a the triangle just touches v_max.
    edge = TrapezoidProfile(1.0, 1.0, 1.0)
    assert edge.v_peak == pytest.approx(1.0) and edge.duration == pytest.approx(2.0)


def test_profile_is_clamped_outside_its_time_span():
    prof = TrapezoidProfile(0.4, 0.3, 0.6)
    assert prof.position(-1.0) == 0.0 and prof.velocity(-1.0) == 0.0
    assert prof.position(prof.duration + 5) == 0.4 and prof.velocity(prof.duration + 5) == 0.0
    assert prof.acceleration(-1.0) == 0.0 and prof.acceleration(prof.duration + 1) == 0.0


def test_zero_distance_profile():
    prof = TrapezoidProfile(0.0, 1.0, 1.0)
    assert prof.duration == 0.0
    assert prof.position(0.0) == 0.0 and prof.velocity(0.0) == 0.0


@pytest.mark.parametrize('distance, v_max, a_max, match', [
    (-0.1, 1.0, 1.0, 'distance'), (float('nan'), 1.0, 1.0, 'distance'),
    (1.0, 0.0, 1.0, 'v_max'), (1.0, -1.0, 1.0, 'v_max'), (1.0, float('inf'), 1.0, 'v_max'),
    (1.0, float('nan'), 1.0, 'v_max'), (1.0, 1.0, 0.0, 'a_max'), (1.0, 1.0, -2.0, 'a_max'),
    (1.0, 1.0, float('inf'), 'a_max'), (1.0, 1.0, float('nan'), 'a_max'),
    (1.0, 'fast', 1.0, 'v_max')])
def test_profile_rejects_bad_input(distance, v_max, a_max, match):
    with pytest.raises(ValueError, match=match):
        TrapezoidProfile(distance, v_max, a_max)


def test_profile_rejects_nan_time():
    with pytest.raises(ValueError, match='finite'):
        TrapezoidProfile(1.0, 1.0, 1.0).position(float('nan'))


# LinearMove ---------------------------------------------------------------------------

START = _pose((0.3, -0.2, 0.4), axis=(1, 0, 0), angle=math.pi)
GOAL = _pose((0.1, 0.25, 0.2), axis=(1, 0.2, 0.1), angle=2.9)


def _sample_move(move, n=4001):
    t = _sample_times(move.duration, n)
    poses = [move.pose(ti) for ti in t]
    return t, np.array([T[:3, 3] for T in poses]), poses


def test_move_starts_and_ends_exactly_at_its_poses():
    move = LinearMove(START, GOAL, speed=0.25, acceleration=1.2)
    np.testing.assert_array_equal(move.pose(0.0), START)
    np.testing.assert_array_equal(move.pose(move.duration), GOAL)
    np.testing.assert_array_equal(move.pose(move.duration + 3.0), GOAL)
    np.testing.assert_array_equal(move.pose(-1.0), START)
    assert move.progress(move.duration) == 1.0
    assert move.is_finished(move.duration) and not move.is_finished(0.5 * move.duration)
    assert move.length == pytest.approx(np.linalg.norm(GOAL[:3, 3] - START[:3, 3]))


def test_move_stays_on_the_line_and_follows_the_slerp():
    move = LinearMove(START, GOAL, speed=0.25, acceleration=1.2)
    t, positions, poses = _sample_move(move)
    a, b = START[:3, 3], GOAL[:3, 3]
    assert max(_distance_to_line(p, a, b) for p in positions) < 1e-9
    s = np.array([move.progress(ti) for ti in t])
    assert np.all(np.diff(s) >= 0.0)
    np.testing.assert_allclose(positions, a + s[:, None] * (b - a), atol=1e-12)
    # The orientation turns about one axis by s times the total angle.
    for si, T in zip(s[::200], poses[::200]):
        angle = transforms.rotation_angle_between(START[:3, :3], T[:3, :3])
        assert angle == pytest.approx(si * move.angle, abs=1e-9)


def test_tool_speed_never_exceeds_the_commanded_speed():
    speed, accel = 0.25, 1.2
    move = LinearMove(START, GOAL, speed=speed, acceleration=accel)
    t, positions, _ = _sample_move(move)
    v = np.array([move.tool_speed(ti) for ti in t])
    assert np.all(v <= speed * (1 + LIMIT_SLACK))
    assert v.max() == pytest.approx(speed)  # long enough to cruise
    # The speed reported is the speed of the sampled positions.
    v_numeric = np.linalg.norm(np.diff(positions, axis=0), axis=1) / np.diff(t)
    assert np.all(v_numeric <= speed * (1 + 1e-6))
    np.testing.assert_allclose(v_numeric, 0.5 * (v[1:] + v[:-1]), atol=accel * (t[1] - t[0]))
    assert np.all(np.abs(_numeric_derivative(v, t)) <= accel * (1 + 1e-6))
    omega = np.array([move.tool_angular_speed(ti) for ti in t])
    assert np.all(omega <= move.angular_speed * (1 + LIMIT_SLACK))


def test_rotation_limited_move():
    # 5 mm of travel but a 2.5 rad turn: the rotational limits set the pace.
    start = _pose((0.4, 0.0, 0.3))
    goal = _pose((0.4, 0.005, 0.3), axis=(0, 0, 1), angle=2.5)
    move = LinearMove(start, goal, speed=0.25, acceleration=1.2, angular_speed=0.5,
                      angular_acceleration=1.0)
    expected = TrapezoidProfile(2.5, 0.5, 1.0).duration
    assert move.duration == pytest.approx(expected)
    t, positions, poses = _sample_move(move)
    omega = np.array([move.tool_angular_speed(ti) for ti in t])
    assert np.all(omega <= 0.5 * (1 + LIMIT_SLACK))
    assert omega.max() == pytest.approx(0.5)
    assert np.all(np.abs(_numeric_derivative(omega, t)) <= 1.0 * (1 + 1e-6))
    v = np.array([move.tool_speed(ti) for ti in t])
    assert v.max() < 0.25 * 0.01  # translation scaled down to share the rotation's s(t)
    angles = [transforms.rotation_angle_between(start[:3, :3], T[:3, :3]) for T in poses]
    omega_numeric = np.diff(angles) / np.diff(t)
    assert np.all(omega_numeric <= 0.5 * (1 + 1e-6))
    np.testing.assert_array_equal(move.pose(move.duration), goal)


def test_both_limits_hold_when_their_profiles_differ_in_shape():
    # Translation alone: triangular, 1.0 s (peak 0.1 m/s). Rotation alone: trapezoid of
    # nearly the same duration but a lower peak rate relative to its angle. Taking the longer
    # profile and time-scaling the other would break the rotation's speed limit.
    start = _pose((0.0, 0.0, 0.0))
    goal = _pose((0.05, 0.0, 0.0), axis=(0, 0, 1), angle=0.5)
    move = LinearMove(start, goal, speed=1.0, acceleration=0.2, angular_speed=0.55,
                      angular_acceleration=100.0)
    t = _sample_times(move.duration)
    v = np.array([move.tool_speed(ti) for ti in t])
    omega = np.array([move.tool_angular_speed(ti) for ti in t])
    assert np.all(v <= 1.0 * (1 + LIMIT_SLACK))
    assert np.all(omega <= 0.55 * (1 + LIMIT_SLACK))
    assert np.all(np.abs(_numeric_derivative(v, t)) <= 0.2 * (1 + 1e-6))
    assert np.all(np.abs(_numeric_derivative(omega, t)) <= 100.0 * (1 + 1e-6))


def test_tool_twist_matches_finite_differences():
    move = LinearMove(START, GOAL, speed=0.25, acceleration=1.2, angular_speed=0.8)
    h = 1e-6
    for t in np.linspace(0.1, move.duration - 0.1, 7):
        twist = move.tool_twist(t)
        Tp, Tm, T = move.pose(t + h), move.pose(t - h), move.pose(t)
        np.testing.assert_allclose(twist[:3], (Tp[:3, 3] - Tm[:3, 3]) / (2 * h), atol=1e-7)
        W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ T[:3, :3].T
        np.testing.assert_allclose(twist[3:], (W[2, 1], W[0, 2], W[1, 0]), atol=1e-7)


def test_zero_length_move_has_zero_duration():
    move = LinearMove(START, START.copy(), speed=0.25, acceleration=1.2)
    assert move.duration == 0.0
    assert move.is_finished(0.0)
    np.testing.assert_array_equal(move.pose(0.0), START)
    np.testing.assert_array_equal(move.pose(1.0), START)
    assert move.tool_speed(0.0) == 0.0 and move.progress(0.0) == 1.0
    move.stop(0.0, 1.0)  # stopping a finished move is harmless
    assert move.duration == 0.0


def test_pure_rotation_move():
    goal = START.copy()
    goal[:3, :3] = goal[:3, :3] @ _pose((0, 0, 0), axis=(0, 1, 0), angle=1.0)[:3, :3]
    move = LinearMove(START, goal, speed=0.25, acceleration=1.2, angular_speed=0.5,
                      angular_acceleration=1.0)
    assert move.length == 0.0
    assert move.duration == pytest.approx(TrapezoidProfile(1.0, 0.5, 1.0).duration)
    for t in np.linspace(0.0, move.duration, 50):
        np.testing.assert_array_equal(move.pose(t)[:3, 3], START[:3, 3])
    np.testing.assert_array_equal(move.pose(move.duration), goal)


# Stopping -----------------------------------------------------------------------------

def _check_stop(move, t_stop, decel, expect_decel=True):
    """Stop ``move`` at t_stop and check the stop; return the speed at the stop."""
    a, b = move.T_start[:3, 3], move.T_goal[:3, 3]
    v0 = move.tool_speed(t_stop)
    s0 = move.progress(t_stop)
    p0 = move.pose(t_stop)[:3, 3]
    planned_end = move.duration
    move.stop(t_stop, decel)
    assert move.stopped
    t = np.linspace(t_stop, move.duration, 2001)
    v = np.array([move.tool_speed(ti) for ti in t])
    assert v[0] == pytest.approx(v0, abs=1e-12)
    assert np.all(np.diff(v) <= 1e-12)  # monotonic decrease
    assert v[-1] == 0.0 and move.tool_speed(move.duration + 1.0) == 0.0
    if expect_decel:
        np.testing.assert_allclose(_numeric_derivative(v, t), -decel, rtol=1e-6)
        assert move.duration == pytest.approx(t_stop + v0 / decel)
        final = move.pose(move.duration)[:3, 3]
        assert np.linalg.norm(final - p0) == pytest.approx(v0 ** 2 / (2 * decel), abs=1e-12)
        assert move.duration <= planned_end + 1e-12
    final = move.pose(move.duration)[:3, 3]
    assert _distance_to_line(final, a, b) < 1e-9
    # Before the goal, past where the stop began, and the pose no longer changes.
    assert s0 <= move.progress(move.duration) <= 1.0
    assert np.dot(b - final, b - a) >= -1e-12
    np.testing.assert_array_equal(move.pose(move.duration + 2.0), move.pose(move.duration))
    assert move.is_finished(move.duration)
    return v0


def test_stop_during_cruise_decelerates_like_stopl():
    move = LinearMove(START, GOAL, speed=0.25, acceleration=1.2)
    t_stop = 0.5 * move.duration
    v0 = _check_stop(move, t_stop, decel=2.0)
    assert v0 == pytest.approx(0.25)
    assert move.progress(move.duration) < 1.0


def test_stop_during_acceleration():
    move = LinearMove(START, GOAL, speed=0.25, acceleration=1.2)
    t_stop = 0.1  # t_acc = 0.25 / 1.2 s
    v0 = _check_stop(move, t_stop, decel=0.8)
    assert v0 == pytest.approx(1.2 * 0.1)


def test_gentle_stop_never_runs_past_the_goal():
    # Near the end the requested deceleration is too gentle to stop before the goal: the
    # move brakes just hard enough to end on the goal instead of overshooting it.
    move = LinearMove(START, GOAL, speed=0.25, acceleration=1.2)
    t_stop = move.duration - 0.3
    _check_stop(move, t_stop, decel=0.05, expect_decel=False)
    np.testing.assert_array_equal(move.pose(move.duration), GOAL)


def test_stop_after_the_end_or_at_the_start():
    move = LinearMove(START, GOAL, speed=0.25, acceleration=1.2)
    duration = move.duration
    move.stop(duration + 1.0, 2.0)
    assert move.duration == duration and not move.stopped
    move.stop(0.0, 2.0)
    assert move.duration == 0.0
    np.testing.assert_array_equal(move.pose(5.0), START)


def test_second_stop_never_softens_the_first():
    move = LinearMove(START, GOAL, speed=0.25, acceleration=1.2)
    t_stop = 0.5 * move.duration
    move.stop(t_stop, 2.0)
    end = move.duration
    move.stop(t_stop + 0.02, 0.1)
    assert move.duration == pytest.approx(end)
    move.stop(t_stop + 0.02, 10.0)  # a harder one takes over
    assert move.duration < end


def test_stop_of_a_rotation_bound_move_keeps_the_angular_ratio():
    start = _pose((0.4, 0.0, 0.3))
    goal = _pose((0.4, 0.005, 0.3), axis=(0, 0, 1), angle=2.5)
    move = LinearMove(start, goal, speed=0.25, acceleration=1.2, angular_speed=0.5,
                      angular_acceleration=1.0)
    t_stop = 0.5 * move.duration
    omega0 = move.tool_angular_speed(t_stop)
    # stopl(2.4) is twice the move's linear acceleration: rotation brakes at 2 x 1.0 rad/s^2.
    move.stop(t_stop, 2.4)
    assert move.duration == pytest.approx(t_stop + omega0 / 2.0)
    move2 = LinearMove(start, goal, speed=0.25, acceleration=1.2, angular_speed=0.5,
                       angular_acceleration=1.0)
    move2.stop(t_stop, 2.4, angular_deceleration=5.0)
    assert move2.duration == pytest.approx(t_stop + omega0 / 5.0)


# Bad input ----------------------------------------------------------------------------

@pytest.mark.parametrize('kwargs, match', [
    ({'speed': 0.0}, 'speed'), ({'speed': -0.1}, 'speed'), ({'speed': float('nan')}, 'speed'),
    ({'acceleration': 0.0}, 'acceleration'), ({'acceleration': float('inf')}, 'acceleration'),
    ({'angular_speed': -1.0}, 'angular_speed'),
    ({'angular_acceleration': float('nan')}, 'angular_acceleration')])
def test_move_rejects_bad_limits(kwargs, match):
    args = {'speed': 0.25, 'acceleration': 1.2}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        LinearMove(START, GOAL, **args)


def test_move_rejects_bad_poses():
    bad = GOAL.copy()
    bad[1, 3] = float('nan')
    with pytest.raises(ValueError, match='T_goal.*finite'):
        LinearMove(START, bad, 0.25, 1.2)
    sheared = START.copy()
    sheared[0, 1] += 0.1
    with pytest.raises(ValueError, match='T_start.*rotation'):
        LinearMove(sheared, GOAL, 0.25, 1.2)
    with pytest.raises(ValueError, match='shape'):
        LinearMove(np.eye(3), GOAL, 0.25, 1.2)


def test_stop_and_queries_reject_bad_input():
    move = LinearMove(START, GOAL, 0.25, 1.2)
    with pytest.raises(ValueError, match='deceleration'):
        move.stop(0.5, 0.0)
    with pytest.raises(ValueError, match='deceleration'):
        move.stop(0.5, float('nan'))
    with pytest.raises(ValueError, match='t_now'):
        move.stop(float('nan'), 1.0)
    with pytest.raises(ValueError, match='angular_deceleration'):
        move.stop(0.5, 1.0, angular_deceleration=-1.0)
    with pytest.raises(ValueError, match='finite'):
        move.pose(float('inf'))
    assert not move.stopped
