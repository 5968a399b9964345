"""The controller's force mode (ur5_driver_sim.force_mode): its law against known answers,
then in the simulated cell through ArmController with the CB3's noisy estimate."""

import math

import numpy as np
import pytest

from ur5_driver_sim.force_mode import ForceModeDescent, ForceModeSettings

DT = 0.008      # the cell's 125 Hz control period
START_Z = 0.060


def start_pose(x=0.0, y=0.0, z=START_Z):
    pose = np.eye(4)
    pose[:3, 3] = (x, y, z)
    return pose


def run(descent, force_at, seconds=10.0, offset=(0.0, 0.0, 0.0)):
    """Step ``descent`` with a commanded pose fully followed and the force
    ``force_at(pose) + offset``; return (ended, time, the largest true upward force, poses)."""
    t, peak, poses = 0.0, 0.0, []
    while t < seconds:
        pose = descent.target(DT)
        poses.append(pose)
        f = np.asarray(force_at(pose), dtype=float)
        peak = max(peak, float(f[2]))
        t += DT
        if descent.update(f + np.asarray(offset), DT) is not None:
            return descent.ended, t, peak, poses
    return None, t, peak, poses


def nothing(pose):
    return np.zeros(3)


def spring(height, stiffness=3e5):
    """A surface at ``height`` pushing up with ``stiffness`` (N/m) once the TCP is below it."""
    return lambda pose: np.array([0.0, 0.0, stiffness * max(0.0, height - pose[2, 3])])


def test_in_free_space_it_holds_still_to_zero_then_goes_down_at_the_speed_limit():
    # 5 mm/s with 8 N set: the gain rises to speed / force, as a UR moves at its limit.
    descent = ForceModeDescent(start_pose(), START_Z - 0.010, 8.0, 0.005, 0.1)
    ended, t, _, poses = run(descent, nothing)
    assert ended == 'reached'
    zero_ticks = int(round(0.25 / DT))
    assert all(p[2, 3] == START_Z for p in poses[:zero_ticks])
    # 10 mm at 5 mm/s after a 50 ms ramp at 0.1 m/s^2: 2.025 s, plus the 0.25 s zeroing.
    assert t == pytest.approx(0.25 + 0.010 / 0.005 + 0.005 / 0.1 / 2, abs=2 * DT)
    steps = np.diff([p[2, 3] for p in poses[zero_ticks:]])
    assert -steps.min() == pytest.approx(0.005 * DT, rel=1e-6)


def test_on_a_stiff_surface_it_comes_to_rest_at_the_set_force_and_says_so():
    surface = START_Z - 0.003
    descent = ForceModeDescent(start_pose(), START_Z - 0.013, 8.0, 0.004, 0.1)
    ended, t, peak, poses = run(descent, spring(surface))
    assert ended == 'at_rest'
    assert descent.sensed[2] == pytest.approx(8.0, abs=0.5)
    # The overshoot: one period's travel at the speed limit into 3e5 N/m is 9.6 N, less the
    # slowing the force already rising bought.
    assert 8.0 < peak < 8.0 + 9.6
    assert poses[-1][2, 3] == pytest.approx(surface - 8.0 / 3e5, abs=2e-6)


def test_the_static_offset_is_zeroed_at_rest_and_does_not_change_where_it_stops():
    surface = START_Z - 0.003
    plain = ForceModeDescent(start_pose(), START_Z - 0.013, 8.0, 0.005, 0.1)
    run(plain, spring(surface))
    offset = ForceModeDescent(start_pose(), START_Z - 0.013, 8.0, 0.005, 0.1)
    ended, *_ = run(offset, spring(surface), offset=(6.0, -4.0, 14.0))
    assert ended == 'at_rest'
    assert offset.target(DT)[2, 3] == pytest.approx(plain.target(DT)[2, 3], abs=1e-9)
    assert offset.lateral_travel == 0.0


def test_a_sideways_push_moves_it_with_the_push_and_one_under_the_dead_band_does_not():
    def push(newtons):
        return lambda pose: np.array([newtons, 0.0, 0.0]) if pose[2, 3] < START_Z - 0.002 \
            else np.zeros(3)
    for newtons, moved in ((1.5, False), (5.0, True), (-5.0, True)):
        descent = ForceModeDescent(start_pose(), START_Z - 0.004, 8.0, 0.005, 0.1)
        ended, _, _, poses = run(descent, push(newtons))
        assert ended == 'reached'
        dx = poses[-1][0, 3]
        if moved:
            assert np.sign(dx) == np.sign(newtons) and abs(dx) > 1e-4, (newtons, dx)
        else:
            assert dx == 0.0


def test_stiff_sideways_with_no_lateral_gain():
    settings = ForceModeSettings(lateral_gain=0.0)
    descent = ForceModeDescent(start_pose(), START_Z - 0.004, 8.0, 0.005, 0.1, settings)
    ended, _, _, poses = run(descent, lambda pose: np.array([20.0, 20.0, 0.0]))
    assert ended == 'reached' and poses[-1][0, 3] == 0.0 and poses[-1][1, 3] == 0.0


def test_a_steady_sideways_pull_beyond_the_limit_ends_it_as_drifted():
    descent = ForceModeDescent(start_pose(), START_Z - 0.020, 8.0, 0.005, 0.1)
    ended, _, _, _ = run(descent, lambda pose: np.array([12.0, 0.0, 0.0])
                         if pose[2, 3] < START_Z - 0.001 else np.zeros(3))
    assert ended == 'drifted'
    assert descent.lateral_travel > descent.settings.lateral_limit


@pytest.mark.parametrize('kwargs, words', [
    (dict(force=0.0), 'set force'),
    (dict(force=60.0), 'set force'),
    (dict(force=math.nan), 'finite'),
    (dict(speed=0.0), 'speed'),
    (dict(goal_z=START_Z + 0.001), 'goes down'),
])
def test_bad_requests_are_refused_naming_what_is_wrong(kwargs, words):
    args = dict(start=start_pose(), goal_z=START_Z - 0.01, force=8.0, speed=0.005,
                acceleration=0.1)
    args.update(kwargs)
    with pytest.raises(ValueError, match=words):
        ForceModeDescent(**args)


def test_bad_settings_and_a_non_finite_force_sample_are_refused():
    with pytest.raises(ValueError, match='gain'):
        ForceModeDescent(start_pose(), START_Z - 0.01, 8.0, 0.005, 0.1,
                         ForceModeSettings(gain=-1.0))
    descent = ForceModeDescent(start_pose(), START_Z - 0.01, 8.0, 0.005, 0.1)
    with pytest.raises(ValueError, match='not finite'):
        descent.update((0.0, math.nan, 0.0), DT)


def test_a_kept_zero_skips_the_hold_and_is_used_as_given():
    descent = ForceModeDescent(start_pose(), START_Z - 0.004, 8.0, 0.005, 0.1,
                               zero=(1.0, 2.0, 3.0))
    assert descent.zeroed and list(descent.zero_value) == [1.0, 2.0, 3.0]
    first = descent.target(DT)
    assert first[2, 3] < START_Z      # moving from the first period
    ended, *_ = run(descent, nothing, offset=(1.0, 2.0, 3.0))
    assert ended == 'reached' and descent.lateral_travel == 0.0
    with pytest.raises(ValueError, match='zero'):
        ForceModeDescent(start_pose(), START_Z - 0.004, 8.0, 0.005, 0.1, zero=(0, math.inf, 0))
