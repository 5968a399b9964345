"""The cell's contact sums: batched, they equal the scalar loop they replaced, bit for bit;
and the peak vial-rack force is the same whether or not the contact scan skips the control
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


def scalar_forces(cell, vial_rack):
    """The contact sums as the cell computed them before the batched version: one contact
    at a time, f = frame.T @ mj_contactForce[:3], added in contact order."""
    import mujoco
    d, m = cell.data, cell.model
    pairs = d.contact.geom[:d.ncon]

    def world(i):
        f = np.zeros(6)
        mujoco.mj_contactForce(m, d, i, f)
        return d.contact.frame[i].reshape(3, 3).T @ f[:3]
    if vial_rack:
        vial, total, found = cell._vial_geom, np.zeros(3), False
        for i in np.nonzero(((pairs[:, 0] == vial) & cell._is_target[pairs[:, 1]])
                            | ((pairs[:, 1] == vial) & cell._is_target[pairs[:, 0]]))[0]:
            f = world(i)
            total += f if pairs[i, 1] == vial else -f
            found = True
        return float(np.linalg.norm(total)) if found else 0.0
    group = cell._is_gripper.copy()
    if cell._grasped:
        group[cell._vial_geom] = True
    force, torque = np.zeros(3), np.zeros(3)
    in1, in2 = group[pairs[:, 0]], group[pairs[:, 1]]
    tcp = d.site_xpos[cell._tcp_site]
    for i in np.nonzero(in1 != in2)[0]:
        f = world(i)
        if in1[i]:
            f = -f
        force += f
        torque += np.cross(d.contact.pos[i] - tcp, f)
    return force, torque


@pytest.mark.timeout(300)
def test_the_batched_contact_forces_equal_the_scalar_loop():
    # Bit for bit, on every tick of a grasp, a carry and a descent onto a rim (the wrench
    # feeds the monitors: a last-bit difference could move a stop).
    cell = Cell(load_scenario('reference', {}), render=False)
    try:
        checked = {'rack': 0, 'wrench': 0}
        step = cell.control_step

        def checked_step():
            step()
            expected = scalar_forces(cell, vial_rack=True)
            assert cell._vial_rack_force() == expected
            checked['rack'] += expected > 0.0
            force, torque = cell.external_wrench()
            want_force, want_torque = scalar_forces(cell, vial_rack=False)
            assert np.array_equal(force, want_force) and np.array_equal(torque, want_torque)
            checked['wrench'] += bool(np.any(want_force))
        cell.control_step = checked_step
        fm.hold_over(cell, fm.SEED, RIM)
        fm.compliant_descent(cell, fm.SEED)
    finally:
        cell.close()
    assert checked['rack'] > 20 and checked['wrench'] > 40, checked
