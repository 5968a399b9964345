"""The bridge's periodic /sim/truth reuses the scene's fixed fields and never outlives its
scene (unit tests on the message building, no graph)."""

import types

import numpy as np

from builtin_interfaces.msg import Time
from ur5_driver_sim.ur5_bridge import Ur5Bridge


def scene_truth(seed, rows, vial_x=0.0, force=0.0):
    n = rows * 2
    return dict(seed=seed, rack_pose=np.eye(4), rows=rows, columns=2, pitch=0.025,
                slot_diameter=0.017, rack_height=0.02,
                slot_centres=np.arange(3 * n, dtype=float).reshape(n, 3) + seed,
                slot_occupied=np.arange(n) % 2 == 0, vial_state='in_grasp', vial_slot=-1,
                vial_pose=np.eye(4) + _shift(vial_x),
                vial_grasp_offset=0.001, vial_tilt=0.0, contact_force=force,
                peak_contact_force=force, camera_pose=np.eye(4),
                hand_eye_error=np.zeros(3), camera_mount=np.eye(4), rack_height_error=0.0)


def _shift(x):
    m = np.zeros((4, 4))
    m[0, 3] = x
    return m


class FakeCell:
    def __init__(self):
        self.now = None

    def truth(self):
        return self.now


def bridge():
    fake = types.SimpleNamespace(cell=FakeCell(), _truth_template=None,
                                 _fill_dynamic_truth=Ur5Bridge._fill_dynamic_truth)
    fake._truth_msg = lambda truth, stamp: Ur5Bridge._truth_msg(fake, truth, stamp)
    return fake


def test_within_a_scene_only_the_changing_fields_are_refreshed():
    fake = bridge()
    fake.cell.now = scene_truth(7, rows=2)
    first = Ur5Bridge._periodic_truth(fake, Time(sec=1))
    fake.cell.now = scene_truth(7, rows=2, vial_x=0.25, force=3.5)
    second = Ur5Bridge._periodic_truth(fake, Time(sec=2))
    assert second is first                  # the same message, refreshed
    assert second.header.stamp == Time(sec=2)
    assert second.vial_pose.position.x == 0.25 and second.contact_force == 3.5
    assert len(second.slot_centres) == 4 and second.slot_centres[0].x == 7.0
    # Every field equals the message built afresh from the same truth.
    fresh = Ur5Bridge._truth_msg(fake, fake.cell.now, Time(sec=2))
    assert second == fresh


def test_a_new_scene_gets_a_message_of_its_own():
    fake = bridge()
    fake.cell.now = scene_truth(7, rows=2)
    old = Ur5Bridge._periodic_truth(fake, Time(sec=1))
    # A reset drops the template (what _reset_locked does); a new seed rebuilds it anyway.
    fake.cell.now = scene_truth(8, rows=3)
    new = Ur5Bridge._periodic_truth(fake, Time(sec=2))
    assert new is not old and new.seed == 8
    assert len(new.slot_centres) == 6 and new.slot_centres[0].x == 8.0
    assert list(new.slot_occupied) == [True, False] * 3
