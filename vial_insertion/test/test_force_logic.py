"""Tests of the force stop condition and the placement tests on synthesised wrench traces."""

import math

import numpy as np
import pytest

from vial_insertion import force_logic
from vial_insertion import placement

RATE = 125.0  # Hz, the CB3's RTDE rate
DT = 1.0 / RATE
STATIC = np.array([4.0, -3.0, 12.0])  # N, a CB3-like pose and payload offset
STATIC_NORM = 13.0  # sqrt(16 + 9 + 144), by hand
NOISE = 3.6  # N per axis, the CB3 estimate's reference noise level
STEP = np.array([0.0, 0.0, 10.0])  # N, the vial pushing on a rim

# Hand-computed stop of the fifo_mean rule for the 10 N step on z: with k of the 125 samples
# in the one-second FIFO on the step, |mean - static| = 10 k / 125 N; the rule trips when that
# exceeds 0.2 * 13 = 2.6 N, i.e. k > 32.5, so on the 33rd step sample: 32 periods after the
# first one.
FIFO_MEAN_DELAY = 32 * DT  # 0.256 s
# With noise the crossing moves: the z deviation also carries the FIFO mean's noise and the
# static estimate's (each 3.6 / sqrt(125) = 0.32 N per axis, 0.46 N together), and the mean
# climbs 10 / 125 = 0.08 N a sample, so the crossing has a standard deviation of about
# 0.46 / 0.08 = 5.7 samples = 46 ms (48 ms measured over 300 seeds). Tolerances: 3 sigma for
# one trace, and 3 sigma of a 20-trace mean.
ONE_TRACE_TOL = 0.15
MEAN_OF_20_TOL = 0.035


def _feed(monitor, t0, seconds, rng=None, offset=STATIC, noise=NOISE):
    """Feed ``seconds`` of samples from ``t0`` at 125 Hz; return the first event and next t."""
    n = int(round(seconds * RATE))
    index0 = int(round(t0 * RATE))
    for i in range(n):
        t = (index0 + i) / RATE
        f = offset + (rng.normal(0.0, noise, 3) if rng is not None else 0.0)
        event = monitor.add_sample(t, f)
        if event is not None:
            return event, t
    return None, (index0 + n) / RATE


def _zeroed(monitor, rng=None, seconds=1.0, t0=0.0):
    """Hold the arm at rest from ``t0`` until the FIFO spans a second, then zero and arm."""
    event, t = _feed(monitor, t0, seconds + DT, rng)
    assert event is None
    monitor.zero()
    monitor.arm()
    return t


def _step_trace(monitor, rng, t_start, t_contact, seconds):
    """Feed samples from t_start, adding STEP from t_contact on; return the first event."""
    event, t = _feed(monitor, t_start, t_contact - t_start, rng)
    assert event is None, event
    return _feed(monitor, t, seconds, rng, offset=STATIC + STEP)[0]


def test_no_false_contact_over_sixty_seconds_armed_with_fifo_mean():
    rng = np.random.default_rng(20240601)
    monitor = force_logic.ForceMonitorLogic()
    t = _zeroed(monitor, rng)
    event, _ = _feed(monitor, t, 60.0, rng)
    assert event is None
    assert monitor.armed
    # The raw samples did stray far from the static value; only the mean stayed close.
    assert monitor.peak > 0.2 * STATIC_NORM


def test_raw_sample_rule_trips_on_noise_alone():
    # The trade-off 'sample' buys its fast reaction with: at 3.6 N per axis a raw sample sits
    # about 5.8 N from the static value on average, far beyond 20 % of 13 N.
    rng = np.random.default_rng(7)
    monitor = force_logic.ForceMonitorLogic(compare='sample')
    t = _zeroed(monitor, rng)
    event, t_event = _feed(monitor, t, 1.0, rng)
    assert event is not None and event.reason == 'contact'
    assert t_event - t < 0.1


def test_fifo_mean_step_is_reported_at_the_hand_computed_time_without_noise():
    monitor = force_logic.ForceMonitorLogic()
    t = _zeroed(monitor)
    t_contact = 2.0
    event = _step_trace(monitor, None, t, t_contact, 1.0)
    assert event.reason == 'contact'
    assert event.time == pytest.approx(t_contact + FIFO_MEAN_DELAY, abs=1e-9)
    assert event.ratio == pytest.approx(10.0 * 33 / 125 / STATIC_NORM, rel=1e-9)
    assert event.static == pytest.approx(tuple(STATIC))
    assert event.mean == pytest.approx((4.0, -3.0, 12.0 + 10.0 * 33 / 125))
    assert event.peak == pytest.approx(10.0)
    assert not monitor.armed


def test_sample_rule_reports_the_step_on_its_first_sample():
    monitor = force_logic.ForceMonitorLogic(compare='sample')
    t = _zeroed(monitor)
    event = _step_trace(monitor, None, t, 2.0, 1.0)
    assert event.reason == 'contact'
    assert event.time == pytest.approx(2.0, abs=1e-9)
    assert event.ratio == pytest.approx(10.0 / STATIC_NORM)


def test_fifo_mean_step_with_cb3_noise_is_reported_near_the_hand_computed_time():
    delays = []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        monitor = force_logic.ForceMonitorLogic()
        t = _zeroed(monitor, rng)
        event = _step_trace(monitor, rng, t, 3.0, 1.0)
        assert event is not None and event.reason == 'contact'
        delays.append(event.time - 3.0)
        assert delays[-1] == pytest.approx(FIFO_MEAN_DELAY, abs=ONE_TRACE_TOL)
    assert np.mean(delays) == pytest.approx(FIFO_MEAN_DELAY, abs=MEAN_OF_20_TOL)


def test_shorter_buffer_stops_sooner():
    # The paper: shorter buffers react faster (and press less). A 0.5 s window (t - 0.5, t]
    # holds 63 samples at 125 Hz; 10 k / 63 > 2.6 N first at k = 17: 16 periods, 0.128 s.
    long_monitor = force_logic.ForceMonitorLogic(buffer_seconds=1.0)
    short_monitor = force_logic.ForceMonitorLogic(buffer_seconds=0.5)
    delays = []
    for monitor in (long_monitor, short_monitor):
        t = _zeroed(monitor, seconds=monitor.buffer_seconds)
        delays.append(_step_trace(monitor, None, t, 2.0, 1.0).time - 2.0)
    assert delays[1] < delays[0]
    assert delays[1] == pytest.approx(16 * DT, abs=1e-9)


# The 'cusum' rule (beyond the paper: issue 13's gentle contact), Page's CUSUM per axis and
# sign in units of the noise (force_logic's docstring).


def test_cusum_step_without_noise_is_reported_at_the_hand_computed_sample():
    # No noise at rest: the measured sigma is 0, so the rule scales by the floor, 1 N here.
    # The 10 N step on z adds 10 - 0.5 = 9.5 sigma a sample to the +z sum: 9.5, then 19 > 18,
    # so the second step sample trips, one period after the step.
    monitor = force_logic.ForceMonitorLogic(compare='cusum', cusum_sigma_floor=1.0)
    t = _zeroed(monitor)
    assert monitor.sigma == (1.0, 1.0, 1.0)
    event = _step_trace(monitor, None, t, 2.0, 1.0)
    assert event.reason == 'contact' and event.time == pytest.approx(2.0 + DT, abs=1e-9)
    assert 'CUSUM +z reached 19.0 sigma' in event.detail
    assert event.ratio == pytest.approx(10.0 / STATIC_NORM)
    assert not monitor.armed
    # A step the other way trips the -z sum the same way: the sign need not be known.
    monitor = force_logic.ForceMonitorLogic(compare='cusum', cusum_sigma_floor=1.0)
    t = _zeroed(monitor)
    event, t_event = _feed(monitor, t, 1.0, offset=STATIC - STEP)
    assert t_event == pytest.approx(t + DT) and 'CUSUM -z' in event.detail


def test_cusum_false_alarm_run_length_is_siegmunds():
    # The known answer of the statistic: with the static value exact and sigma the true 3.6 N,
    # each sum sees N(0, 1) increments less the 0.5 drift. Siegmund's approximation for limit
    # 4: b = 4 + 1.166, ARL = (exp(2 * 0.5 * b) - 2 * 0.5 * b - 1) / (2 * 0.5^2) = 338.1
    # samples a sum; six sums (the +- pairs nearly exclusive) alarm every 338.1 / 6 = 56.3
    # samples (61.6 measured over these 30000 samples, 57.7 over 60000 of another seed).
    monitor = force_logic.ForceMonitorLogic(compare='cusum', cusum_limit=4.0)
    t = _zeroed(monitor)
    assert monitor.sigma == (NOISE, NOISE, NOISE)    # the floor: no noise at rest
    rng = np.random.default_rng(2026)
    samples = STATIC + rng.normal(0.0, NOISE, (30000, 3))
    index0, runs, start = int(round(t * RATE)), [], 0
    for i, f in enumerate(samples):
        if monitor.add_sample((index0 + i) / RATE, f) is not None:
            runs.append(i + 1 - start)
            start = i + 1
            monitor.arm()
    b = 4.0 + 1.166
    expected = (math.exp(b) - b - 1.0) / 0.5 / 6
    assert expected == pytest.approx(56.35, abs=0.01)
    assert len(runs) > 400 and np.mean(runs) == pytest.approx(expected, rel=0.15)


def test_cusum_and_fifo_mean_raise_no_false_contact_over_forty_noisy_descents():
    # The reference noise, the FIFO zeroed on noisy samples before each 5 s descent, as in a
    # trial: the paper's rule and the CUSUM at its defaults both stay silent (200 s armed).
    for compare in ('fifo_mean', 'cusum'):
        rng = np.random.default_rng(4242)
        monitor = force_logic.ForceMonitorLogic(compare=compare)
        t = 0.0
        for _ in range(40):
            monitor.reset()
            t = _zeroed(monitor, rng, t0=t)
            event, t = _feed(monitor, t, 5.0, rng)
            assert event is None, (compare, event)
        if compare == 'cusum':
            assert min(monitor.sigma) >= NOISE and max(monitor.cusum) < 18.0


def test_cusum_reacts_to_a_step_in_a_fraction_of_the_fifo_mean_delay():
    # 10 N on z at the reference noise: Siegmund's approximation gives 8.3 samples (66 ms) for
    # the +z sum (d = 10 / 3.6 - 0.5 = 2.28 sigma a sample); measured 59 ms (at most 80 ms)
    # over these seeds, against 0.244 s for the paper's FIFO mean on the same traces.
    cusum_delays, fifo_delays = [], []
    for seed in range(20):
        for compare, delays in (('cusum', cusum_delays), ('fifo_mean', fifo_delays)):
            rng = np.random.default_rng(seed)
            monitor = force_logic.ForceMonitorLogic(compare=compare)
            t = _zeroed(monitor, rng)
            event = _step_trace(monitor, rng, t, 3.0, 1.0)
            assert event is not None and event.reason == 'contact'
            delays.append(event.time - 3.0)
    assert all(c < f for c, f in zip(cusum_delays, fifo_delays))
    assert max(cusum_delays) <= 0.1
    assert np.mean(cusum_delays) == pytest.approx(0.066, abs=0.015)
    assert np.mean(fifo_delays) == pytest.approx(FIFO_MEAN_DELAY, abs=MEAN_OF_20_TOL)


def test_cusum_tolerates_the_offset_drift_of_a_descent_and_needs_no_large_static():
    # The CB3's offset follows the pose, so it drifts while the arm descends (about 0.2 N over
    # a 5 cm descent in the simulated cell); 1 N over 3 s stays within the 0.5 sigma drift.
    # The rule is absolute: a 2 N static value, which the 20 % rule refuses, arms.
    small = np.array([0.0, 1.2, 1.6])
    for seed in range(10):
        rng = np.random.default_rng(100 + seed)
        monitor = force_logic.ForceMonitorLogic(compare='cusum')
        _, t = _feed(monitor, 0.0, 1.0 + DT, rng, offset=small)
        monitor.zero()
        monitor.arm()
        index0 = int(round(t * RATE))
        for i in range(int(3 * RATE)):
            drift = np.array([0.0, 0.0, i / (3 * RATE)])
            f = small + drift + rng.normal(0.0, NOISE, 3)
            assert monitor.add_sample((index0 + i) / RATE, f) is None, seed
    monitor = force_logic.ForceMonitorLogic()
    _feed(monitor, 0.0, 1.0 + DT, offset=small)
    monitor.zero()
    with pytest.raises(force_logic.RefusedError, match='min_static_norm'):
        monitor.arm()


def test_cusum_refuses_to_arm_on_a_sensor_noisier_than_its_limit():
    # Its reach is in units of the noise: on a 15 N noisy sensor (above the CB3's 10 N
    # precision, cusum_sigma_max) it would stop only on a far larger force, so it refuses,
    # naming the measured noise; the paper's rule is not affected by the setting.
    rng = np.random.default_rng(5)
    monitor = force_logic.ForceMonitorLogic(compare='cusum')
    _feed(monitor, 0.0, 1.0 + DT, rng, noise=15.0)
    estimate = monitor.zero()
    assert min(estimate.std) > 10.0
    with pytest.raises(force_logic.RefusedError, match='above cusum_sigma_max 10.00 N'):
        monitor.arm()
    assert not monitor.armed
    # Re-zeroed on the reference noise it arms.
    monitor.reset()
    _zeroed(monitor, rng, t0=2.0)
    assert monitor.armed
    paper = force_logic.ForceMonitorLogic()
    _feed(paper, 0.0, 1.0 + DT, rng, noise=15.0)
    paper.zero()
    paper.arm()
    assert paper.armed


def test_stop_rule_says_what_is_compared():
    monitor = force_logic.ForceMonitorLogic()
    assert monitor.stop_rule() == 'fifo_mean beyond 20% of |static|'
    _zeroed(monitor)
    assert monitor.stop_rule() == '2.60 N of deviation of the fifo_mean (20% of |static|)'
    monitor = force_logic.ForceMonitorLogic(compare='cusum')
    assert 'sigma not yet measured' in monitor.stop_rule()
    _zeroed(monitor)
    assert monitor.stop_rule() == ('CUSUM of each axis of the deviation beyond 18 sigma '
                                   '(drift 0.5 sigma; sigma 3.60, 3.60, 3.60 N)')


def test_fifo_holds_one_second_of_samples():
    monitor = force_logic.ForceMonitorLogic()
    _feed(monitor, 0.0, 3.0)
    assert monitor.fifo_len == 125
    assert monitor.fifo_mean() == pytest.approx(tuple(STATIC))


def test_silent_sensor_is_reported_after_the_timeout():
    # 0.125 s and t_last = 1.0 are binary fractions, so the boundary is exact in floats.
    monitor = force_logic.ForceMonitorLogic(silence_timeout=0.125)
    _zeroed(monitor)
    t_last = monitor.last_sample_time
    assert t_last == 1.0
    assert monitor.check_silence(t_last + 0.0625) is None
    assert monitor.check_silence(t_last + 0.125) is None  # "longer than" the timeout
    event = monitor.check_silence(t_last + 0.125 + 1e-6)
    assert event.reason == 'silent'
    assert event.time == pytest.approx(t_last + 0.125 + 1e-6)
    assert event.static == pytest.approx(tuple(STATIC))
    assert not monitor.armed
    assert monitor.check_silence(t_last + 5.0) is None  # fires once


def test_silence_is_not_an_event_while_disarmed():
    monitor = force_logic.ForceMonitorLogic()
    assert monitor.check_silence(100.0) is None
    _feed(monitor, 0.0, 0.5)
    assert monitor.check_silence(100.0) is None


@pytest.mark.parametrize('bad', [(math.nan, 0.0, 12.0), (4.0, math.inf, 12.0),
                                 (4.0, -3.0, -math.inf)])
def test_non_finite_sample_is_invalid_at_once(bad):
    monitor = force_logic.ForceMonitorLogic()
    t = _zeroed(monitor)
    event = monitor.add_sample(t, bad)
    assert event.reason == 'invalid'
    assert event.time == t
    assert math.isnan(event.ratio)
    assert not monitor.armed


def test_non_finite_time_and_time_going_back_are_invalid():
    monitor = force_logic.ForceMonitorLogic()
    t = _zeroed(monitor)
    assert monitor.add_sample(math.nan, STATIC).reason == 'invalid'
    monitor.arm()
    back = monitor.add_sample(t - 0.5, STATIC)
    assert back.reason == 'invalid' and 'before the previous' in back.detail


def test_invalid_sample_at_rest_is_reported_and_not_stored():
    monitor = force_logic.ForceMonitorLogic()
    _feed(monitor, 0.0, 0.5)
    n = monitor.fifo_len
    assert monitor.add_sample(0.5, (math.nan, 0.0, 0.0)).reason == 'invalid'
    assert monitor.fifo_len == n
    assert monitor.fifo_mean() == pytest.approx(tuple(STATIC))


@pytest.mark.parametrize('force', [(1.0, 2.0), (1.0, 2.0, 3.0, 4.0), 5.0, ('a', 'b', 'c')])
def test_malformed_sample_raises(force):
    monitor = force_logic.ForceMonitorLogic()
    with pytest.raises(ValueError):
        monitor.add_sample(0.0, force)


def test_zeroing_before_the_fifo_spans_a_second_is_refused():
    monitor = force_logic.ForceMonitorLogic()
    with pytest.raises(force_logic.RefusedError, match='spans 0.000 s'):
        monitor.zero()
    _feed(monitor, 0.0, 1.0)  # t = 0 .. 124/125: spans 0.992 s
    with pytest.raises(force_logic.RefusedError, match='spans 0.992 s'):
        monitor.zero()
    monitor.add_sample(1.0, STATIC)
    estimate = monitor.zero()
    assert estimate.value == pytest.approx(tuple(STATIC))
    assert estimate.norm == pytest.approx(STATIC_NORM)
    assert estimate.samples == 125
    assert estimate.std == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


def test_zeroing_over_a_dropout_is_refused():
    monitor = force_logic.ForceMonitorLogic(silence_timeout=0.1)
    _feed(monitor, 0.0, 0.4)
    _feed(monitor, 0.6, 0.6)  # 0.2 s without samples inside the window
    with pytest.raises(force_logic.RefusedError, match='gap'):
        monitor.zero()
    _feed(monitor, 1.2, 1.0)  # a clean second later it zeroes
    monitor.zero()


def test_zero_while_armed_and_arm_before_zero_are_refused():
    monitor = force_logic.ForceMonitorLogic()
    with pytest.raises(force_logic.RefusedError, match='not zeroed'):
        monitor.arm()
    _zeroed(monitor)
    with pytest.raises(force_logic.RefusedError, match='while armed'):
        monitor.zero()
    monitor.disarm()
    monitor.zero()


def test_small_static_is_refused_with_the_reason():
    monitor = force_logic.ForceMonitorLogic(min_static_norm=5.0)
    _feed(monitor, 0.0, 1.0 + DT, offset=np.array([0.5, 0.5, 1.0]))
    estimate = monitor.zero()
    assert estimate.norm == pytest.approx(math.sqrt(1.5))
    with pytest.raises(force_logic.RefusedError, match='below min_static_norm') as info:
        monitor.arm()
    assert 'min_static_norm' in info.value.reason
    assert not monitor.armed


def test_static_at_the_floor_is_accepted_and_exactly_zero_never():
    monitor = force_logic.ForceMonitorLogic(min_static_norm=5.0)
    _feed(monitor, 0.0, 1.0 + DT, offset=np.array([3.0, 0.0, 4.0]))  # |static| = 5 N
    monitor.zero()
    monitor.arm()
    assert monitor.armed
    no_floor = force_logic.ForceMonitorLogic(min_static_norm=0.0)
    _feed(no_floor, 0.0, 1.0 + DT, offset=np.zeros(3))
    no_floor.zero()
    with pytest.raises(force_logic.RefusedError):
        no_floor.arm()


def test_reset_starts_a_new_guarded_move():
    monitor = force_logic.ForceMonitorLogic()
    t = _zeroed(monitor)
    assert _step_trace(monitor, None, t, 2.0, 1.0).reason == 'contact'
    monitor.reset()
    assert monitor.static is None and monitor.fifo_len == 0 and monitor.peak == 0.0
    t = _feed(monitor, 4.0, 1.0 + DT)[1]
    monitor.zero()
    monitor.arm()
    assert _feed(monitor, t, 1.0)[0] is None


@pytest.mark.parametrize('kwargs', [
    {'buffer_seconds': 0.0}, {'buffer_seconds': -1.0}, {'buffer_seconds': math.nan},
    {'ratio': 0.0}, {'ratio': math.inf}, {'silence_timeout': 0.0},
    {'min_static_norm': -1.0}, {'compare': 'median'}, {'ratio': 'x'},
    {'cusum_drift': -0.1}, {'cusum_limit': 0.0}, {'cusum_limit': math.nan},
    {'cusum_sigma_floor': 0.0}, {'cusum_sigma_max': 3.0},   # below the 3.6 N floor
])
def test_bad_parameters_raise(kwargs):
    with pytest.raises(ValueError):
        force_logic.ForceMonitorLogic(**kwargs)


def test_check_silence_needs_a_finite_time():
    with pytest.raises(ValueError):
        force_logic.ForceMonitorLogic().check_silence(math.nan)


# Placement tests: binary fractions, so the boundary is exact in floats.
RACK_Z = 0.125
V_H = 0.0625


def test_vial_placed_at_the_boundary():
    on_top = RACK_Z + V_H  # 0.1875: the vial's bottom exactly on the rack top
    assert placement.vial_placed(on_top, RACK_Z, V_H) is False  # the paper's >=
    assert placement.vial_placed(math.nextafter(on_top, 0.0), RACK_Z, V_H) is True
    assert placement.vial_placed(on_top + 0.01, RACK_Z, V_H) is False
    assert placement.vial_placed(RACK_Z, RACK_Z, V_H) is True


def test_vial_placed_margin_is_beyond_the_paper_and_off_by_default():
    assert placement.vial_placed(0.1875 - 0.0078125, RACK_Z, V_H) is True
    assert placement.vial_placed(0.1875 - 0.0078125, RACK_Z, V_H, margin=0.0078125) is False
    assert placement.vial_placed(0.1875 - 0.015625, RACK_Z, V_H, margin=0.0078125) is True


def test_below_safety_height_at_the_boundary():
    half = RACK_Z / 2.0  # 0.0625
    assert placement.below_safety_height(half, RACK_Z) is False  # the paper's strict <
    assert placement.below_safety_height(math.nextafter(half, 0.0), RACK_Z) is True
    assert placement.below_safety_height(RACK_Z, RACK_Z) is False
    # A base on a pedestal: the bench at -0.5 m, half-way to the rack top is -0.1875 m.
    assert placement.below_safety_height(-0.1875, RACK_Z, table_z=-0.5) is False
    assert placement.below_safety_height(-0.1875 - 1e-9, RACK_Z, table_z=-0.5) is True


@pytest.mark.parametrize('call', [
    lambda: placement.vial_placed(math.nan, RACK_Z, V_H),
    lambda: placement.vial_placed(0.2, math.inf, V_H),
    lambda: placement.vial_placed(0.2, RACK_Z, -0.01),
    lambda: placement.vial_placed(0.2, RACK_Z, V_H, margin=-0.001),
    lambda: placement.vial_placed(None, RACK_Z, V_H),
    lambda: placement.below_safety_height(math.nan, RACK_Z),
    lambda: placement.below_safety_height(0.1, 0.0),
    lambda: placement.below_safety_height(0.1, RACK_Z, table_z=0.2),
])
def test_placement_bad_input_raises(call):
    with pytest.raises(ValueError):
        call()
