"""The tactile calibration routine: the grasps it makes, the fit, the check, and bad input.

The routine runs against a fake arm and a fake tracker here (no ROS): the arm knows where the
vial stands, the tracker maps the vial's true place on the pad to a normalised position as
the left DIGIT image does (one unit spans 20 mm, +x is the pad's -y) and fits with
``vial_tactile.calibration.fit``. The whole routine in the simulated cell, through the nodes,
is ``test_tactile_calibration_in_the_cell`` (marked ros).
"""

import math

import numpy as np
import pytest

from vial_insertion import tactile_calibration as tc
from vial_insertion import workflow
from vial_tactile import calibration

CONFIG = workflow.load_config()
# The calibration grasps as the tactile trials do: the DIGIT grasp (tactile.grasp_raise).
GRASP_Z = CONFIG.for_fingertips('digit').pickup_position[2]


class FakeArm:
    """A top-down arm over a vial standing in a tight slot at the pick-up position."""

    def __init__(self, config=CONFIG, vial_xy=None):
        self.config = config
        self.vial = np.array(config.pickup_position[:2] if vial_xy is None else vial_xy)
        self.T = workflow.pose_matrix((-0.3, 0.0, 0.4), workflow.quaternion_matrix(
            workflow.TOP_DOWN))
        self.closed_on = None
        self.moves, self.references = [], 0

    def move(self, target, speed, acceleration, guarded):
        assert not guarded
        if self.closed_on is not None:
            raise AssertionError('moved with the vial gripped')
        self.moves.append(target[:3, 3].copy())
        self.T = target.copy()
        return workflow.MoveOutcome(error=workflow.MOVE_OK, final_pose=target, message='')

    def gripper(self, command, width, force):
        if command == workflow.GRIPPER_CLOSE:
            near = abs(self.T[2, 3] - GRASP_Z) < 1e-6 and \
                np.linalg.norm(self.T[:2, 3] - self.vial) < 0.009
            self.closed_on = self.pad_offset() if near else None
            return workflow.GripperOutcome(True, 0.015 if near else 0.0, near)
        self.closed_on = None
        return workflow.GripperOutcome(True, 0.085, False)

    def pad_offset(self):
        """The vial's place along the pad (tool y) from the pad centre, as the truth's."""
        return float((np.append(self.vial, 0.0) - np.append(self.T[:2, 3], 0.0)) @
                     self.T[:3, 1])

    def wait(self, seconds):
        pass

    def tactile_reference(self):
        self.references += 1
        return workflow.ServiceOutcome(self.closed_on is None, 'references taken')

    def truth_msg(self):
        class Truth:
            vial_grasp_offset = self.closed_on
        return Truth()


class FakeTracker:
    """The left DIGIT's view of the grasp, and the tracker's OLS fit."""

    def __init__(self, arm, noise=0.0, seed=0):
        self.arm, self.noise = arm, noise
        self.rng = np.random.default_rng(seed)
        self.samples, self.cal = [], None

    def normalized(self):
        assert self.arm.closed_on is not None, 'no contact'
        return 0.5 - self.arm.closed_on / 0.020 + self.rng.normal(0.0, self.noise)

    def clear_samples(self):
        self.samples = []

    def capture_sample(self):
        self.samples.append(self.normalized())
        return f'sample {len(self.samples)}'

    def fit(self, offsets):
        try:
            self.cal = calibration.fit(self.samples, offsets, sensor='left')
        except calibration.CalibrationError as e:
            raise tc.CalibrationError(f'/digit_tracker/calibrate refused: {e}') from None
        return tc.Fit(self.cal.slope, self.cal.intercept, self.cal.r_squared,
                      tuple(self.cal.residuals), 'cal.yaml')

    def contact_position(self):
        return self.cal.to_physical(self.normalized())


def test_grasps_put_the_vial_at_each_known_offset_and_the_fit_recovers_the_mapping():
    arm = FakeArm()
    tracker = FakeTracker(arm)
    offsets = [d / 1000.0 for d in tc.DEFAULT_OFFSETS_MM]
    verify = [d / 1000.0 for d in tc.DEFAULT_VERIFY_MM]
    fit, checks = tc.Routine(arm, tracker, CONFIG, log=lambda line: None).run(offsets, verify)
    # The samples were taken with the vial where the offsets say (the arm's own geometry).
    assert tracker.samples == pytest.approx([0.5 - d / 0.020 for d in offsets])
    # The left image: one unit is 20 mm, against the pad's y.
    assert fit.slope == pytest.approx(-0.020) and fit.intercept == pytest.approx(0.010)
    assert fit.r_squared == pytest.approx(1.0)
    assert [c.offset for c in checks] == verify
    assert [c.true for c in checks] == pytest.approx(verify)
    assert max(abs(c.error) for c in checks) < 1e-9
    assert arm.references == 1 and arm.closed_on is None
    # Every grasp came straight down from above its own point at the DIGIT grasp's height.
    assert GRASP_Z == pytest.approx(CONFIG.pickup_position[2] + CONFIG.tactile_grasp_raise)
    grasps = [p for p in arm.moves if abs(p[2] - GRASP_Z) < 1e-9]
    assert len(grasps) == len(offsets) + len(verify)
    along = [float((p[:2] - arm.vial) @ arm.T[:2, 1]) for p in grasps[:len(offsets)]]
    assert along == pytest.approx([-d for d in offsets])


def test_pixel_noise_at_the_trackers_level_keeps_the_check_within_half_a_millimetre():
    # 0.005 normalised (0.1 mm) of noise per sample: R^2 well above the 0.98.
    arm = FakeArm()
    fit, checks = tc.Routine(arm, FakeTracker(arm, noise=0.005, seed=3), CONFIG,
                             log=lambda line: None).run(
        [d / 1000.0 for d in tc.DEFAULT_OFFSETS_MM], [-0.006, 0.0, 0.006])
    assert fit.r_squared >= 0.98
    assert max(abs(c.error) for c in checks) < tc.POSITION_TOLERANCE


def test_fewer_than_three_distinct_offsets_are_refused_by_the_fit():
    arm = FakeArm()
    with pytest.raises(tc.CalibrationError, match='refused'):
        tc.Routine(arm, FakeTracker(arm), CONFIG, log=lambda line: None).run(
            [0.002, 0.002, -0.002])
    assert arm.closed_on is None     # every grasp was let go


def test_bad_offsets_and_a_missing_vial_are_clear_errors():
    arm = FakeArm()
    with pytest.raises(tc.CalibrationError, match='not within'):
        tc.Routine(arm, FakeTracker(arm), CONFIG).run([0.0, 0.012, -0.003])
    with pytest.raises(tc.CalibrationError, match='not within'):
        tc.Routine(arm, FakeTracker(arm), CONFIG).run([0.0, math.nan, 0.003])
    # No vial in the jig: the gripper closes on nothing and the routine says so.
    empty = FakeArm(vial_xy=(0.3, 0.3))
    with pytest.raises(tc.CalibrationError, match='closed on no vial'):
        tc.Routine(empty, FakeTracker(empty), CONFIG, log=lambda line: None).run(
            [-0.002, 0.0, 0.002])
    with pytest.raises(ValueError, match='millimetres'):
        tc.parse_mm('1,two,3', '--offsets')
    assert tc.main(['--offsets', '0,15,3']) == 2
    assert tc.main(['--real-time-factor', '-1']) == 2
    assert tc.main(['--real-time-factor', 'nan']) == 2


@pytest.mark.ros
# The whole calibration in the cell: 117 s alone, 221-281 s beside the other worker's graphs
# on this 2-core host (2026-12-23/24); one fresh clone's run passed pytest-timeout's 300 s
# default on a host loaded by a third process. Its tool has its own 600 s limit (below).
@pytest.mark.timeout(600)
def test_tactile_calibration_in_the_cell(tmp_path):
    # The bar: after the calibration (R^2 >= 0.98), the tracked position of a vial
    # grasped at -6..+6 mm matches the true offset within 0.5 mm. The tool brings the DIGIT
    # cell up on the calibration jig, runs the routine through the nodes, and takes it down.
    import re
    import subprocess
    from ament_index_python.packages import get_package_prefix
    exe = f"{get_package_prefix('vial_insertion')}/lib/vial_insertion/vial_calibrate_tactile"
    cal_file = tmp_path / 'digit_calibration.yaml'
    # Factor 0: the lockstep keeps the trackers' samples those of a paced run, only sooner
    # (measured by hand: 97 s of wall time against 123 s at factor 1, both inside the bar).
    run = subprocess.run([exe, '--file', str(cal_file), '--log-dir', str(tmp_path / 'logs'),
                          '--real-time-factor', '0'],
                         capture_output=True, text=True, timeout=600)
    out = run.stdout + run.stderr
    assert run.returncode == 0, out
    found = re.search(r'R\^2 ([0-9.]+) over 7 offsets.*worst error ([0-9.]+) mm over 5 grasps',
                      out)
    assert found, out
    assert float(found.group(1)) >= 0.98, out
    assert float(found.group(2)) <= 0.5, out
    saved = calibration.Calibration.load(str(cal_file))
    assert saved.sensor == 'left' and saved.r_squared >= 0.98
