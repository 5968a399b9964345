"""The peak vial-rack force is the same whether or not the contact scan skips the control
periods in which the vial cannot reach the target rack (``Cell._vial_may_touch_target``):
the same scene, grasp and force-mode descent onto a rim, once with the scan on every
substep, once as the cell runs it, give the same peak and the same state, bit for bit."""

import numpy as np
import pytest

import test_force_mode_cell as fm   # the force-mode cell helpers (tests/)
from ur5_driver_sim.cell import Cell
from ur5_driver_sim.scenario import load_scenario

RIM = (0.0025, 0.0)     # 2.5 mm off the slot's centre: the vial rests on the rim


def descend(scan_always):
    cell = Cell(load_scenario('reference', {}), render=False)
    try:
        cell._scan_always = scan_always
        scans = []
        scan = cell._vial_rack_force

        def counted():
            scans.append(cell.time)
            return scan()
        cell._vial_rack_force = counted
        fm.hold_over(cell, fm.SEED, RIM)
        before = len(scans)
        _, outcome, _, _ = fm.compliant_descent(cell, fm.SEED)
        return dict(peak=cell.truth()['peak_contact_force'], qpos=cell.data.qpos.copy(),
                    time=cell.time, outcome=outcome.code, scans=len(scans),
                    carry_scans=before)
    finally:
        cell.close()


@pytest.mark.timeout(300)
def test_skipping_periods_out_of_reach_changes_nothing():
    always, skipping = descend(True), descend(False)
    assert always['peak'] > 5.0                 # the vial pressed on the rim
    assert skipping['peak'] == always['peak']
    assert skipping['time'] == always['time'] and skipping['outcome'] == always['outcome']
    assert np.array_equal(skipping['qpos'], always['qpos'])
    # The carry from the pick-up rack was scanned on every substep with a contact, and
    # far less with the skip.
    assert skipping['carry_scans'] < always['carry_scans'] / 2
