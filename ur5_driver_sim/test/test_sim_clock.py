"""Pacing and the lockstep gate, with a fake clock (no ROS, no sleeping)."""

import pytest

from ur5_driver_sim.sim_clock import Advance, LockstepGate, Pacer, TimeHold


class FakeClock:
    def __init__(self):
        self.now = 100.0
        self.slept = []

    def __call__(self):
        return self.now

    def sleep(self, seconds):
        self.slept.append(seconds)
        self.now += seconds


def test_pacer_holds_real_time():
    clock = FakeClock()
    pacer = Pacer(1.0, clock=clock, sleep=clock.sleep)
    pacer.wait(0.0)
    for k in range(1, 126):
        clock.now += 0.001          # the step itself costs 1 ms of wall time
        pacer.wait(k * 0.008)
    assert clock.now == pytest.approx(100.0 + 1.0, abs=1e-9)


def test_pacer_factor_two_and_as_fast_as_possible():
    clock = FakeClock()
    pacer = Pacer(2.0, clock=clock, sleep=clock.sleep)
    pacer.wait(0.0)
    pacer.wait(1.0)
    assert clock.now == pytest.approx(100.5)
    pacer.set_factor(0.0)
    pacer.wait(2.0)
    pacer.wait(50.0)
    assert clock.now == pytest.approx(100.5)


def test_pacer_does_not_sprint_after_falling_behind():
    clock = FakeClock()
    pacer = Pacer(1.0, clock=clock, sleep=clock.sleep)
    pacer.wait(0.0)
    clock.now += 3.0                # a long stall (render, lockstep wait)
    pacer.wait(0.008)               # re-anchors instead of running 3 s flat out
    clock.now += 0.001
    pacer.wait(0.016)
    assert clock.slept[-1] == pytest.approx(0.007)


@pytest.mark.parametrize('factor', [-1.0, float('nan'), float('inf')])
def test_pacer_refuses_bad_factor(factor):
    with pytest.raises(ValueError, match='real_time_factor'):
        Pacer(factor)


def test_gate_blocks_until_the_newest_sample_is_acknowledged():
    clock = FakeClock()
    gate = LockstepGate(timeout=2.0, clock=clock)
    gate.published('/ur5/wrench', 1.000)
    assert gate.blocking() == []                       # nobody armed
    gate.heartbeat('force_monitor', '/ur5/wrench', 0.992, True)
    assert gate.blocking() == [('force_monitor', '/ur5/wrench')]
    gate.heartbeat('force_monitor', '/ur5/wrench', 1.000, True)
    assert gate.blocking() == []
    gate.published('/ur5/wrench', 1.008)
    assert gate.blocking() == [('force_monitor', '/ur5/wrench')]
    # A monitor of another topic is not held by wrench samples.
    gate.heartbeat('digit_tracker', '/digit/left/image_raw', 0.990, True)
    gate.published('/digit/left/image_raw', 0.990)
    assert gate.blocking() == [('force_monitor', '/ur5/wrench')]
    gate.heartbeat('force_monitor', '/ur5/wrench', 1.008, False)
    assert gate.blocking() == []
    assert gate.armed == [('digit_tracker', '/digit/left/image_raw')]


def test_gate_expires_a_silent_monitor():
    clock = FakeClock()
    gate = LockstepGate(timeout=2.0, clock=clock)
    gate.heartbeat('force_monitor', '/ur5/wrench', 0.0, True)
    gate.published('/ur5/wrench', 0.008)
    clock.now += 1.9
    assert gate.expire() == []
    clock.now += 0.2
    assert gate.expire() == [('force_monitor', '/ur5/wrench')]
    assert gate.blocking() == [] and gate.armed == []


@pytest.mark.parametrize('seconds', [0.0, 0.008, 20.999999999, 20.9999999996, 21.0, 1e5 + 0.5])
def test_stamps_round_trip_and_never_go_back(seconds):
    from ur5_driver_sim.bridge_messages import seconds_of, stamp_of
    stamp = stamp_of(seconds)
    assert 0 <= stamp.nanosec < 1_000_000_000
    assert seconds_of(stamp) == pytest.approx(seconds, abs=6e-10)


def test_the_gate_is_read_safely_while_heartbeats_arm_and_disarm():
    # The simulation thread asks what blocks it while executor threads deliver heartbeats; an
    # unguarded dict read beside those writes raised "dictionary changed size during
    # iteration" (or a KeyError) and killed a campaign's simulation thread (2026-12-24). Fifty
    # monitors armed and disarmed in a loop against one reader for 0.5 s, the interpreter
    # switching threads as often as it can: before the gate took a lock this raised dozens
    # of times (60 in 1 s, measured).
    import sys
    import threading
    import time
    gate = LockstepGate()
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    errors, stop = [], time.monotonic() + 0.5

    def churn():
        k = 0
        while time.monotonic() < stop:
            for i in range(50):
                gate.heartbeat(f'm{i}', 't', k, armed=(k + i) % 2 == 0)
            k += 1
    writer = threading.Thread(target=churn)
    writer.start()
    reads = 0
    try:
        while time.monotonic() < stop:
            try:
                gate.published('t', 1e9)
                gate.blocking()
                gate.describe_blocking()
                gate.expire()
                reads += 1
            except (RuntimeError, KeyError) as e:
                errors.append(repr(e))
    finally:
        writer.join()
        sys.setswitchinterval(interval)
    assert errors == [] and reads > 0, errors[:3]


def test_gate_counts_each_release_of_an_armed_topic():
    gate = LockstepGate(timeout=2.0, clock=FakeClock())
    assert not gate.is_armed('digit_tracker') and gate.releases('digit_tracker') == 0
    gate.heartbeat('digit_tracker', '/digit/left/image_raw', 1.0, False)    # never armed
    assert gate.releases('digit_tracker') == 0
    gate.heartbeat('digit_tracker', '/digit/left/image_raw', 1.0, True)
    gate.heartbeat('digit_tracker', '/digit/right/image_raw', 1.0, True)
    assert gate.is_armed('digit_tracker') and not gate.is_armed('force_monitor')
    gate.heartbeat('digit_tracker', '/digit/right/image_raw', 1.016, False)
    assert gate.releases('digit_tracker') == 1 and gate.is_armed('digit_tracker')
    gate.heartbeat('digit_tracker', '/digit/left/image_raw', 1.016, False)
    assert gate.releases('digit_tracker') == 2 and not gate.is_armed('digit_tracker')


def test_time_is_held_between_commands_only_while_enabled():
    clock = FakeClock()
    hold = TimeHold(timeout=30.0, clock=clock)
    assert not hold.held
    hold.started()                  # a move while nobody holds: runs, and nothing holds after
    hold.ended()
    assert not hold.held
    hold.enable(True)               # idle: held at once
    assert hold.held
    hold.started()
    assert not hold.held
    hold.started()                  # a gripper command beside the move
    hold.ended()
    assert not hold.held            # the other one still runs
    hold.ended()
    assert hold.held
    hold.enable(False)
    assert not hold.held
    hold.started()
    hold.enable(True)               # enabled mid-command: held at its end, not before
    assert not hold.held
    hold.ended()
    assert hold.held


def test_an_advance_runs_until_every_condition_is_met():
    hold = TimeHold(clock=FakeClock())
    hold.enable(True)
    advance = Advance(10.0, seconds=0.1, digit_frames=2, monitor='digit_tracker', releases=3)
    assert hold.begin_advance(advance) and not hold.held
    assert not hold.begin_advance(Advance(10.0, seconds=1.0))   # one at a time
    assert hold.check_advance(10.104, releases=4) is None       # frames still due
    advance.frames_left -= 2
    assert hold.check_advance(10.096, releases=4) is None       # not yet 0.1 s
    assert hold.check_advance(10.104, releases=3) is None       # the monitor not released
    assert hold.check_advance(10.104, releases=4) is advance
    assert advance.done.is_set() and advance.stamp == 10.104 and hold.held
    assert hold.advance is None
    # Exactly on the tick (floating point): met.
    advance = Advance(0.1 + 0.2, seconds=0.1)
    hold.begin_advance(advance)
    assert hold.check_advance(0.4, releases=0) is advance


def test_an_abandoned_advance_holds_again_and_a_forgotten_hold_expires():
    clock = FakeClock()
    hold = TimeHold(timeout=5.0, clock=clock)
    hold.enable(True)
    advance = Advance(0.0, seconds=1.0)
    hold.begin_advance(advance)
    assert hold.abandon_advance() is advance and hold.held and not advance.done.is_set()
    assert hold.abandon_advance() is None
    clock.now += 4.9
    assert not hold.expired() and hold.held
    clock.now += 0.2
    assert hold.expired() and not hold.held and not hold.enabled
    assert not hold.expired()
