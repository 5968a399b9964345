"""The guarded-contact log: onset, stop and rest of each guarded move, from ticks."""

import pytest

from ur5_driver_sim.contact_log import GuardedContactLog, latencies

DT = 0.008


def descend(log, forces, stop_at, rest_after, speed=0.02, t0=0.0):
    """Ticks of a descent at ``speed`` that meets ``forces[k]`` at tick k, is stopped at tick
    ``stop_at`` and whose motion ends ``rest_after`` ticks later; the TCP is blocked (does not
    move) once a force is felt."""
    z, t = 0.1, t0
    log.begin(t, 1000.0 + t)
    for k, force in enumerate(forces):
        t = t0 + (k + 1) * DT
        if k == stop_at:
            log.stop(t, 1000.0 + t, '/ur5/stop')
        if force == 0.0:
            z -= speed * DT
        log.tick(t, 1000.0 + t, force, (0.0, 0.0, z), moving=k < stop_at + rest_after)
    return log.take()


def test_a_contact_stopped_by_a_monitor_gives_its_onset_stop_and_rest():
    log = GuardedContactLog()
    forces = [0.0] * 10 + [0.5, 3.0, 20.0, 60.0, 90.0, 95.0, 95.0, 95.0, 95.0, 95.0]
    (record,) = descend(log, forces, stop_at=15, rest_after=2)
    assert record['onset']['t'] == pytest.approx(12 * DT)       # the first tick over 1 N
    assert record['onset_force'] == 3.0
    assert record['stop']['t'] == pytest.approx(16 * DT) and record['stop_by'] == '/ur5/stop'
    # Blocked on the rim, the TCP was still long before the motion ended: rest waits for both.
    assert record['rest']['t'] == pytest.approx(18 * DT)
    assert record['peak_force'] == 95.0
    to_stop, to_rest = latencies(record)
    assert to_stop == pytest.approx(4 * DT) and to_rest == pytest.approx(6 * DT)
    assert latencies(record, 'wall') == pytest.approx((4 * DT, 6 * DT))
    assert log.take() == []                  # taken once


def test_a_move_that_touched_nothing_has_no_onset_and_no_latency():
    log = GuardedContactLog()
    (record,) = descend(log, [0.0] * 8 + [0.0] * 4, stop_at=8, rest_after=0, speed=0.0)
    assert record['onset'] is None and record['peak_force'] == 0.0
    assert latencies(record) is None


def test_a_contact_after_the_stop_is_not_a_stop_latency():
    log = GuardedContactLog()
    (record,) = descend(log, [0.0] * 5 + [5.0] * 5, stop_at=3, rest_after=4)
    assert record['onset'] is not None and record['stop']['t'] < record['onset']['t']
    assert latencies(record) is None


def test_only_the_first_stop_counts_and_moves_do_not_mix():
    log = GuardedContactLog()
    log.begin(0.0, 0.0)
    log.tick(DT, DT, 2.0, (0, 0, 0.1), moving=True)
    log.stop(2 * DT, 2 * DT, 'protective stop')
    log.stop(3 * DT, 3 * DT, 'speedStop')
    log.begin(4 * DT, 4 * DT)                 # a new move before rest: the old one is closed
    first, = log.take()
    assert first['stop_by'] == 'protective stop' and first['rest'] is None
    assert latencies(first) is None
    log.tick(5 * DT, 5 * DT, 0.0, (0, 0, 0.1), moving=False)
    second, = log.take()
    assert second['onset'] is None and second['stop'] is None and second['rest'] is not None


def test_ticks_outside_a_guarded_move_record_nothing():
    log = GuardedContactLog()
    for k in range(5):
        log.tick(k * DT, k * DT, 50.0, (0, 0, 0.1 - k * 0.001), moving=True)
    assert not log.active and log.take() == []
