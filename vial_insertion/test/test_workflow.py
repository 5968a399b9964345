"""Tests of the trial workflow (workflow.run_trial) against a fake cell (pure Python, no ROS).

``FakeCell`` is a CellPort that simulates just enough geometry: a rack of slots, each taking
the vial when its axis comes within a capture radius of the centre; rims that stop a guarded
descent (with the arm's elastic overtravel) and raise the armed monitors' events, or, pushed
by an unguarded move, make the vial slide up in the grasp; the vial's offset in the grasp; a
camera detection with a configurable error; a force monitor that refuses to zero unless the
arm has rested for its FIFO's second; a clock that moves with the moves. It records every
call, and every breach of the rules a real cell would punish as a ``violation``.
"""

import dataclasses
import math

import numpy as np
import pytest
import yaml

from vial_insertion import search, workflow
from vial_insertion.workflow import (GRIPPER_CLOSE, GRIPPER_MOVE, GRIPPER_OPEN, MOVE_CANCELED,
                                     MOVE_NO_MONITOR, MOVE_OK, MOVE_STOPPED, MOVE_UNREACHABLE)

CONFIG = workflow.TrialConfig()
R_Z = CONFIG.rack_height
V_H = CONFIG.vial_grip_height
S = 0.0025             # the paper's spacing, typed again
PITCH = 0.025
CAPTURE = 0.00175      # the reference rack's measured capture radius
SLOT_DEPTH = 0.016     # 20 mm rack, 4 mm floor
VIAL_D = 0.015
VIAL_LENGTH = 0.045
BORDER = 0.008
FIFO_SECONDS = 1.0     # the force monitor's buffer: zeroing needs this much rest
MODALITIES = ['visual', 'force', 'tactile', 'force_tactile']
GUARDED = ['force', 'tactile', 'force_tactile']


class FakeCell:
    """A CellPort over a few lines of geometry (see the module docstring)."""

    def __init__(self, config=CONFIG, *, rows=3, columns=4, rack_centre=(-0.50, -0.10),
                 occupied=(), target_slot=5, detection_error=(0.0, 0.0),
                 refine_error=(0.0, 0.0), refine_slot=None, grasp_offset=(0.0, 0.0),
                 bounds=(2 * PITCH, 2 * PITCH), rack_height_error=0.0, overtravel=0.0003,
                 with_truth=True, with_width=True, vial_at_pickup=True, detect_fail=False,
                 no_target=False, refine_fail=False, detect_timeout=False, drop_on_move=None,
                 cancel_on_move=None, cancel_on_phase=None, fault_on_descent=None,
                 no_monitor=False, overshoot=0.0, tips_in=False, tactile_calibrated=True,
                 stop_at_rest_on=None):
        self.config = config
        # A vial let go on the rim tips into the slot it overhangs (a pushed, released vial).
        self.tips_in = tips_in
        self.rows, self.columns = rows, columns
        xs = (np.arange(columns) - (columns - 1) / 2.0) * PITCH + rack_centre[0]
        ys = (np.arange(rows) - (rows - 1) / 2.0) * PITCH + rack_centre[1]
        self.rack_top = R_Z + rack_height_error
        self.slots = np.array([(x, y, self.rack_top) for y in ys for x in xs])
        self.occupied = [i in occupied for i in range(len(self.slots))]
        assert not self.occupied[target_slot]
        self.footprint = (xs.min() - PITCH / 2 - BORDER, xs.max() + PITCH / 2 + BORDER,
                          ys.min() - PITCH / 2 - BORDER, ys.max() + PITCH / 2 + BORDER)
        self.target_slot = target_slot
        self.detection_error = detection_error
        self.refine_error = refine_error
        self.refine_slot = target_slot if refine_slot is None else refine_slot
        self.grasp_offset = np.array(grasp_offset, dtype=float)
        self.tactile_calibrated = tactile_calibrated
        self.bounds = bounds
        self.overtravel = overtravel
        self.with_truth, self.with_width = with_truth, with_width
        self.detect_fail, self.no_target, self.refine_fail = detect_fail, no_target, refine_fail
        self.detect_timeout = detect_timeout
        self.drop_on_move, self.cancel_on_move = drop_on_move, cancel_on_move
        self.cancel_on_phase = cancel_on_phase
        self.fault_on_descent, self.no_monitor, self.overshoot = \
            fault_on_descent, no_monitor, overshoot
        # The guarded move of this count that the monitors stop as it comes to rest: its
        # goal reached, both monitors fire and disarm (a contact on its last millimetre).
        self.stop_at_rest_on = stop_at_rest_on
        # State.
        self.t = 0.0
        self.T = workflow.pose_matrix((-0.30, 0.0, 0.40), workflow.quaternion_matrix(
            workflow.TOP_DOWN))
        self.width = 0.0
        self.grasped = False
        self.slide = 0.0          # how far the vial slid up in the grasp (m)
        self.v_h = V_H            # TCP to the vial's bottom in the grasp (m), set at the grasp
        self.elastic = 0.0        # the arm's overtravel after a stop, recovered on the next move
        pickup = np.array(config.pickup_position)
        bottom = pickup[2] - V_H
        self.vial = np.array([pickup[0] + 0.0005, pickup[1] - 0.0004, bottom]) \
            if vial_at_pickup else None
        self.vial_state = workflow.VIAL_AT_PICKUP if vial_at_pickup else workflow.VIAL_FALLEN
        self.vial_slot = -1
        self.force_armed = self.tactile_armed = False
        self.neutral = self.reference = False
        self.force_ev = self.tactile_ev = None
        self.last_motion_end = 0.0
        self.fifo_reset = 0.0
        self.peak = 0.0
        self._cancelled = False
        # Records.
        self.moves = []           # dicts: target, speed, acceleration, guarded, error, final
        self.calls = []           # (name, time) of every non-move call
        self.feedbacks = []       # (phase, attempt, message)
        self.violations = []
        self.detections = []      # refine flags
        self.plan_calls = []
        self.plan_spacings = []
        self.grip_commands = []   # (command, width)
        self.descents = 0

    # Geometry --------------------------------------------------------------------------

    def vial_xy(self):
        """Return the vial axis position (the grasped vial follows the TCP with its offset)."""
        if self.grasped:
            return self.T[:2, 3] + self.grasp_offset
        return self.vial[:2]

    def vial_bottom(self):
        """Return the vial's bottom height."""
        if self.grasped:
            return self.T[2, 3] - self.v_h + self.slide + self.elastic
        return self.vial[2]

    def surface(self, xy):
        """Return (height, kind, slot) of what stops the vial's bottom at ``xy``."""
        d = np.linalg.norm(self.slots[:, :2] - np.asarray(xy), axis=1)
        i = int(np.argmin(d))
        if d[i] <= CAPTURE and not self.occupied[i]:
            return self.rack_top - SLOT_DEPTH, 'slot', i
        if self.occupied[i] and d[i] < VIAL_D:
            return self.rack_top - SLOT_DEPTH + VIAL_LENGTH, 'vial', i
        x0, x1, y0, y1 = self.footprint
        if x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1:
            return self.rack_top, 'rim', i
        return 0.0, 'bench', -1

    def camera_position(self):
        """Return the true camera position (= the nominal hand-eye here)."""
        return self.T[:3, 3] + self.T[:3, :3] @ np.array(self.config.camera_offset)

    # CellPort --------------------------------------------------------------------------

    def now(self):
        return self.t

    def wait(self, seconds):
        self.calls.append(('wait', self.t))
        self.t += seconds

    def tcp(self):
        return self.T.copy()

    def move(self, target, speed, acceleration, guarded, force_mode_force=0.0):
        target = np.array(target, dtype=float)
        start = self.T[:3, 3].copy()
        goal = target[:3, 3].copy()
        record = dict(target=target, start=start, speed=speed, acceleration=acceleration,
                      guarded=guarded, grasped=self.grasped, force=force_mode_force)
        self.moves.append(record)
        n = len(self.moves)
        if not (0 < speed <= 1.0 and 0 < acceleration <= 2.5):
            self.violations.append(f'move {n}: speed {speed} / acceleration {acceleration}')
        if not np.allclose(target[:3, :3], self.T[:3, :3], atol=1e-6) and self.grasped:
            self.violations.append(f'move {n}: the wrist turned with the vial in the grasp')
        if not guarded and (self.force_armed or self.tactile_armed):
            self.violations.append(f'move {n}: unguarded with a monitor armed')
        if guarded and (self.no_monitor or not (self.force_armed or self.tactile_armed)):
            return self._end(record, MOVE_NO_MONITOR, start, 0.0)
        self.elastic = 0.0
        if self.cancel_on_move == n:
            self._cancelled = True
            return self._end(record, MOVE_CANCELED, (start + goal) / 2.0, speed, acceleration)
        if self.drop_on_move == n and self.grasped:
            self._drop()
        vertical = np.linalg.norm(goal[:2] - start[:2]) < 1e-9
        if self.grasped and not vertical:
            low = min(start[2], goal[2]) - self.v_h + self.slide
            if low < self.rack_top + 0.03 and (self._over_rack(start) or self._over_rack(goal)):
                self.violations.append(f'move {n}: sideways with the vial bottom at {low:.4f}')
        if guarded:
            self.descents += 1
        if force_mode_force > 0.0:
            if not vertical or goal[2] >= start[2]:
                # As the mujoco backend: force mode goes straight down only.
                return self._end(record, MOVE_UNREACHABLE, start, speed, acceleration)
            return self._force_mode_descent(record, start, goal, speed, acceleration,
                                            force_mode_force)
        if self.grasped and vertical and goal[2] < start[2]:
            return self._descend(record, start, goal, speed, acceleration, guarded)
        if guarded and self.overshoot:
            goal = goal - (0.0, 0.0, self.overshoot)
        return self._end(record, MOVE_OK, goal, speed, acceleration)

    def _descend(self, record, start, goal, speed, acceleration, guarded):
        height, kind, slot = self.surface(self.vial_xy())
        b_goal = goal[2] - self.v_h + self.slide
        if guarded and self.fault_on_descent == self.descents:
            self.force_ev = workflow.StopEvent(workflow.EVENT_SILENT, 'force_monitor', 0.0,
                                               'no wrench sample')
            self.force_armed = self.tactile_armed = False
            return self._end(record, MOVE_STOPPED, (start + goal) / 2.0, speed, acceleration)
        if b_goal >= height:
            if guarded and self.overshoot:
                goal = goal - (0.0, 0.0, self.overshoot)
            if guarded and self.stop_at_rest_on == self.descents:
                self.tactile_ev = workflow.StopEvent(workflow.EVENT_TACTILE, 'digit_tracker',
                                                     0.0, 'slip at rest')
                self.force_ev = workflow.StopEvent(workflow.EVENT_FORCE, 'force_monitor',
                                                   10.0, 'contact at rest')
                self.force_armed = self.tactile_armed = False
            return self._end(record, MOVE_OK, goal, speed, acceleration)
        contact_z = height + self.v_h - self.slide
        if guarded:
            force = 25.0
            self.peak = max(self.peak, force)
            if self.force_armed:
                self.force_ev = workflow.StopEvent(workflow.EVENT_FORCE, 'force_monitor',
                                                   force + 3.0, f'{kind} contact')
            if self.tactile_armed:
                self.tactile_ev = workflow.StopEvent(workflow.EVENT_TACTILE, 'digit_tracker',
                                                     0.0, f'{kind} contact')
            self.force_armed = self.tactile_armed = False  # each monitor fires once
            final = np.array([goal[0], goal[1], contact_z - self.overtravel])
            result = self._end(record, MOVE_STOPPED, final, speed, acceleration)
            self.elastic = self.overtravel
            return result
        # Unguarded: the arm goes on, the vial slides up in the grasp (rubber, > 110 N).
        self.peak = max(self.peak, 110.0)
        self.slide += height - b_goal
        return self._end(record, MOVE_OK, goal, speed, acceleration)

    def _force_mode_descent(self, record, start, goal, speed, acceleration, force):
        """The controller's force mode: down to the goal, or at rest on what it meets, pushing
        with the set force plus an overshoot (here 1.8 times it); no monitor is involved."""
        if not self.grasped:
            return self._end(record, MOVE_OK, goal, speed, acceleration)
        height, kind, slot = self.surface(self.vial_xy())
        if goal[2] - self.v_h + self.slide >= height:
            return self._end(record, MOVE_OK, goal, speed, acceleration)
        self.peak = max(self.peak, 1.8 * force)
        final = np.array([goal[0], goal[1], height + self.v_h - self.slide])
        return self._end(record, MOVE_STOPPED, final, speed, acceleration)

    def _end(self, record, error, final, speed, acceleration=1.0):
        final = np.asarray(final, dtype=float)
        distance = float(np.linalg.norm(final - self.T[:3, 3]))
        if error != MOVE_NO_MONITOR:
            self.t += distance / speed + speed / acceleration
        self.T[:3, 3] = final
        self.last_motion_end = self.t
        record.update(error=error, final=final.copy(), t_end=self.t)
        return workflow.MoveOutcome(error=error, final_pose=self.T.copy(),
                                    message=workflow.MOVE_ERROR_NAMES[error])

    def _over_rack(self, p):
        x0, x1, y0, y1 = self.footprint
        return x0 - VIAL_D <= p[0] <= x1 + VIAL_D and y0 - VIAL_D <= p[1] <= y1 + VIAL_D

    def _drop(self):
        xy = self.vial_xy()
        self.grasped = False
        self.width = 0.0  # the fingers close on nothing
        self.vial = np.array([xy[0], xy[1], 0.0])
        self.vial_state, self.vial_slot = workflow.VIAL_FALLEN, -1

    def gripper(self, command, width, force):
        self.calls.append(('gripper', self.t))
        self.grip_commands.append((command, width))
        if force != 0.0 and not 20.0 <= force <= 235.0:
            self.violations.append(f'grip force {force}')
        self.t += 0.5
        if command == GRIPPER_CLOSE:
            if self.width < 0.05:
                self.violations.append('closed without opening first')
            if self.vial is not None and not self.grasped and \
                    self.vial_state == workflow.VIAL_AT_PICKUP and \
                    np.linalg.norm(self.T[:2, 3] - self.vial[:2]) < 0.003 and \
                    0.002 < self.vial[2] + VIAL_LENGTH - self.T[2, 3] < 0.020:
                # Pads on the vial's upper 2-20 mm: held, V_h where it was grasped.
                self.grasped = True
                self.v_h = self.T[2, 3] - self.vial[2]
                self.width = VIAL_D
                self.slide = 0.0
                self.vial_state = workflow.VIAL_IN_GRASP
                return workflow.GripperOutcome(True, self.width, True)
            self.width = 0.0
            return workflow.GripperOutcome(True, 0.0, False)
        target = 0.085 if command == GRIPPER_OPEN else width
        if command == GRIPPER_MOVE and not 0.0 <= width <= 0.085:
            return workflow.GripperOutcome(False, self.width, False, 'bad width')
        if self.grasped and target > VIAL_D:
            self._release()
        self.width = target if not self.grasped else VIAL_D
        return workflow.GripperOutcome(True, self.width, self.grasped)

    def _release(self):
        xy = self.vial_xy()
        bottom = self.vial_bottom()
        self.grasped = False
        height, kind, slot = self.surface(xy)
        self.vial = np.array([xy[0], xy[1], min(bottom, max(height, 0.0))])
        if kind == 'slot' or (kind == 'rim' and self.tips_in):
            self.vial[2] = height if kind == 'slot' else self.rack_top - 0.016
            self.vial_state, self.vial_slot = workflow.VIAL_IN_SLOT, slot
        elif kind == 'rim':
            self.vial_state, self.vial_slot = workflow.VIAL_ON_RACK, slot
        else:
            self.vial_state, self.vial_slot = workflow.VIAL_FALLEN, -1

    def grasp_width(self):
        return self.width if self.with_width else None

    def detect(self, refine):
        self.calls.append(('detect', self.t))
        self.detections.append(refine)
        self.t += 0.3
        if self.detect_timeout:
            raise workflow.PortTimeout('rack_detector did not answer within 2 s')
        camera = self.camera_position()
        if refine:
            if self.refine_fail:
                return workflow.Detection(False, 'no rack in the close-up')
            slot, error = self.refine_slot, self.refine_error
            # The close-up must look straight down at the first target from close by.
            first = self.slots[self.target_slot, :2] + self.detection_error
            if np.linalg.norm(camera[:2] - first) > 0.003 or \
                    abs(camera[2] - R_Z - self.config.close_up_distance) > 0.003:
                self.violations.append(f'close-up camera at {camera}, not over {first}')
        else:
            if self.detect_fail:
                return workflow.Detection(False, 'no rack in view')
            if self.no_target:
                return workflow.Detection(True, 'chosen', None, *self.bounds, PITCH, R_Z)
            slot, error = self.target_slot, self.detection_error
        x, y = self.slots[slot, :2] + error
        return workflow.Detection(True, '', (float(x), float(y), R_Z), self.bounds[0],
                                  self.bounds[1], PITCH, R_Z)

    def plan_search(self, target, bound_width, bound_height, spacing, strategy, tried,
                    max_points):
        self.plan_calls.append((target, tried))
        self.plan_spacings.append(spacing)
        return search.envelope_points(target, spacing, (bound_width, bound_height),
                                      tried=tried, max_points=max_points, strategy=strategy)

    def arm_force(self):
        self.calls.append(('arm_force', self.t))
        rested = self.t - max(self.last_motion_end, self.fifo_reset)
        if rested < FIFO_SECONDS - 1e-9:
            self.violations.append(f'arm_force after {rested:.3f} s at rest')
            return workflow.ServiceOutcome(False, 'the FIFO does not span 1 s at rest')
        self.force_armed = True
        self.force_ev = None
        return workflow.ServiceOutcome(True, 'armed')

    def disarm_force(self):
        self.calls.append(('disarm_force', self.t))
        self.force_armed = False
        self.fifo_reset = self.t
        return workflow.ServiceOutcome(True, 'disarmed')

    def force_event(self):
        return self.force_ev

    def tactile_reference(self):
        self.calls.append(('tactile_reference', self.t))
        if self.width < 0.08 or self.grasped:
            self.violations.append('tactile reference with the gripper not open and empty')
            return workflow.ServiceOutcome(False, 'gripper not open')
        self.reference = True
        self.neutral = False
        return workflow.ServiceOutcome(True)

    def tactile_neutral(self):
        self.calls.append(('tactile_neutral', self.t))
        if not (self.reference and self.grasped):
            self.violations.append('tactile neutral without reference or vial')
            return workflow.ServiceOutcome(False, 'no contact')
        self.neutral = True
        return workflow.ServiceOutcome(True)

    def tactile_position(self):
        """The vial's offset along the pads' horizontal axis (the TCP's y), as calibrated."""
        self.calls.append(('tactile_position', self.t))
        if not (self.reference and self.grasped):
            self.violations.append('tactile position without reference or vial')
            raise workflow.PortError('no contact')
        if not self.tactile_calibrated:
            raise workflow.PortError('left not calibrated: run vial_calibrate_tactile')
        return float(np.dot(self.grasp_offset, self.T[:2, 1]))

    def arm_tactile(self):
        self.calls.append(('arm_tactile', self.t))
        if not self.neutral:
            self.violations.append('tactile armed without a neutral')
            return workflow.ServiceOutcome(False, 'no neutral')
        self.tactile_armed = True
        self.tactile_ev = None
        return workflow.ServiceOutcome(True)

    def disarm_tactile(self):
        self.calls.append(('disarm_tactile', self.t))
        self.tactile_armed = False
        return workflow.ServiceOutcome(True)

    def tactile_event(self):
        return self.tactile_ev

    def truth(self):
        if not self.with_truth:
            return None
        state, slot = self.vial_state, self.vial_slot
        if self.grasped:
            height, kind, i = self.surface(self.vial_xy())
            bottom = self.vial_bottom()
            # As the cell's truth: a held vial in a hole is fully inside 5 mm deep (or seated).
            if kind == 'slot' and bottom < self.rack_top - 0.002:
                inside = bottom <= height + 0.0005 or bottom <= self.rack_top - 0.005
                state = workflow.VIAL_IN_SLOT if inside else workflow.VIAL_PARTIAL
                slot = i
            else:
                state, slot = workflow.VIAL_IN_GRASP, -1
        return workflow.Truth(tuple(map(tuple, self.slots)), tuple(self.occupied), state, slot,
                              self.peak)

    def feedback(self, phase, attempt, message):
        self.feedbacks.append((phase, attempt, message))
        if self.cancel_on_phase == phase:
            self._cancelled = True

    def cancelled(self):
        return self._cancelled

    # Views for the tests ---------------------------------------------------------------

    def phases(self):
        """Return the feedback phases with consecutive repeats collapsed."""
        out = []
        for phase, _, _ in self.feedbacks:
            if not out or out[-1] != phase:
                out.append(phase)
        return out

    @property
    def held_config(self):
        """The TrialConfig's heights for the grasp made: V_h as grasped (the DIGIT grasp sits
        higher, TrialConfig.for_fingertips)."""
        return dataclasses.replace(CONFIG, vial_grip_height=self.v_h)

    def descent_moves(self):
        """Return the moves that made a descent (guarded, or the visual's down to below r_z)."""
        held = self.held_config
        return [m for m in self.moves
                if m['target'][2, 3] < held.approach_z - 1e-6 and m['grasped'] and
                m['start'][2] > m['target'][2, 3] and
                np.allclose(m['start'][:2], m['target'][:2, 3]) and
                abs(m['target'][2, 3] - held.descent_z) < 1e-9]


def run(cell, modality, config=CONFIG, max_attempts=0):
    """Run a trial and check the rules every trial must keep, whatever its outcome."""
    outcome = workflow.run_trial(cell, config, modality, max_attempts)
    assert cell.violations == []
    safety = config.safety_z
    for m in cell.moves:
        assert m['target'][2, 3] >= safety, 'a move targeted below the safety height'
    assert not cell.force_armed and not cell.tactile_armed, 'a monitor left armed'
    if not outcome.released:
        opens = [c for c, w in cell.grip_commands[1:] if c != GRIPPER_CLOSE]
        assert opens == [], 'the gripper opened without a release'
    assert outcome.vial_held == cell.grasped
    return outcome


def slot_xy(cell, i):
    return tuple(cell.slots[i, :2])


# Configuration ---------------------------------------------------------------------------


def test_the_shipped_yaml_loads_and_validates():
    config = workflow.load_config()
    assert config.search_spacing == pytest.approx(S)
    assert config.search_strategy == 'envelope'
    assert config.rack_height == pytest.approx(0.020)
    assert config.vial_grip_height == pytest.approx(0.035)
    # The paper: the same target velocity for every modality, only the force method lowers
    # the acceleration.
    assert config.force_descent_acceleration < config.descent_acceleration
    assert config.descent_z > config.safety_z


def test_yaml_round_trip_and_layouts(tmp_path):
    mapping = CONFIG.to_mapping()
    assert workflow.TrialConfig.from_mapping(mapping) == CONFIG
    wrapped = {'orchestrator': {'ros__parameters': mapping}}
    assert workflow.TrialConfig.from_mapping(wrapped) == CONFIG
    path = tmp_path / 'o.yaml'
    path.write_text(yaml.safe_dump({'orchestrator': {'ros__parameters': {
        'motion': {'speed': 0.3}, 'trial': {'max_attempts': 7}}}}))
    config = workflow.load_config(str(path))
    assert config.speed == 0.3 and config.max_attempts == 7
    assert config.acceleration == CONFIG.acceleration


@pytest.mark.parametrize('key, value', [
    ('motion.speed', 0.0),
    ('motion.speed', 1.5),
    ('motion.acceleration', -1.0),
    ('force.descent_acceleration', 3.0),
    ('motion.descent_speed', float('nan')),
    ('motion.descent_speed', 'fast'),
    ('home.position', [0.0, 0.0]),
    ('home.orientation', [0.0, 0.0, 0.0, 1.0]),       # tool z up: not top-down
    ('pickup.orientation', [1.0, 1.0, 0.0, 0.0]),     # not a unit quaternion
    ('vial.grip_height', 0.0),
    ('rack.placed_margin', -0.001),
    ('rack.placed_margin', 0.010),                    # not below the descent depth
    ('heights.descent_depth', 0.05),                  # target below r_z / 2
    ('heights.approach_clearance', 0.2),              # above the transit clearance
    ('gripper.release_width', 0.015),                 # not wider than the vial
    ('gripper.force', 10.0),
    ('visual.close_up_distance', 0.12),               # the vial would come too close
    ('search.strategy', 'spiral'),
    ('search.use_planner', 'yes'),
    ('trial.max_attempts', 0),
    ('trial.max_attempts', 2.5),
    ('trial.timeout', -1.0),
    ('pickup.position', [-0.2, -0.4, 0.005]),         # below the safety height
    ('motion.slow_approach_clearance', 0.035),        # the whole descent: not below approach
    ('motion.slow_approach_clearance', -0.001),
    ('motion.slow_approach_depth', -0.001),
    ('motion.slow_approach_depth', 0.003),            # without a slow approach to end
    ('motion.slow_descent_speed', 0.03),              # faster than the descent
    ('motion.slow_descent_speed', 0.0),
])
def test_a_bad_value_is_refused_naming_its_key(key, value):
    group, name = key.split('.')
    with pytest.raises(ValueError, match=key.replace('.', r'\.')):
        workflow.TrialConfig.from_mapping({group: {name: value}})


def test_unknown_keys_and_bad_files_are_refused(tmp_path):
    with pytest.raises(ValueError, match='motion.sped'):
        workflow.TrialConfig.from_mapping({'motion': {'sped': 0.2}})
    with pytest.raises(ValueError, match='extra'):
        workflow.TrialConfig.from_mapping({'o': {'ros__parameters': {}, 'extra': 1}})
    bad = tmp_path / 'bad.yaml'
    bad.write_text('motion: [unclosed\n')
    with pytest.raises(ValueError, match='not valid YAML'):
        workflow.load_config(str(bad))
    with pytest.raises(ValueError, match='rack.height'):
        workflow.TrialConfig(rack_height=-0.1)


def test_run_trial_refuses_bad_goals_before_anything_moves():
    cell = FakeCell()
    with pytest.raises(ValueError, match='unknown modality'):
        workflow.run_trial(cell, CONFIG, 'telepathy')
    with pytest.raises(ValueError, match='max_attempts'):
        workflow.run_trial(cell, CONFIG, 'force', -1)
    assert cell.moves == [] and cell.feedbacks == []


# Each modality on a perfect detection ------------------------------------------------------


@pytest.mark.parametrize('modality', MODALITIES)
def test_every_modality_succeeds_first_time_on_a_perfect_detection(modality):
    cell = FakeCell()
    outcome = run(cell, modality)
    assert outcome.success and outcome.first_time_success, outcome.message
    assert outcome.failure_reason == ''
    assert outcome.attempts == 1 and len(cell.descent_moves()) == 1
    assert outcome.modality == modality
    assert outcome.judged_from_truth
    assert outcome.target_slot == outcome.inserted_slot == cell.target_slot
    assert cell.vial_state == workflow.VIAL_IN_SLOT and not cell.grasped
    assert outcome.target == pytest.approx((*slot_xy(cell, 5), R_Z))
    assert outcome.released and outcome.release_position is not None
    assert outcome.release_position[2] == pytest.approx(cell.held_config.descent_z)
    # The DIGIT modalities grasp higher on the vial (tactile.grasp_raise).
    raised = CONFIG.tactile_grasp_raise if modality in ('tactile', 'force_tactile') else 0.0
    assert cell.v_h == pytest.approx(V_H + raised, abs=1e-9)
    # The trial ends at home.
    assert cell.T[:3, 3] == pytest.approx(CONFIG.home_position)
    assert outcome.runtime > 0.0


def test_runtime_runs_from_home_to_the_release_command():
    cell = FakeCell()
    outcome = run(cell, 'force')
    home = cell.moves[0]
    assert np.allclose(home['final'], CONFIG.home_position)
    # The gripper's calls: open, close, release; the release is timed as it is sent.
    assert [c for c, _ in cell.grip_commands] == [GRIPPER_OPEN, GRIPPER_CLOSE, GRIPPER_MOVE]
    t_release = [t for name, t in cell.calls if name == 'gripper'][2]
    assert outcome.runtime == pytest.approx(t_release - home['t_end'])
    assert cell.grip_commands[2][1] == CONFIG.release_width


# The force method with a detection error: rim, search, success -----------------------------


def test_force_with_a_3_mm_error_hits_the_rim_searches_and_succeeds_later():
    cell = FakeCell(detection_error=(0.003, 0.0))
    outcome = run(cell, 'force')
    assert outcome.success and not outcome.first_time_success, outcome.message
    # The paper's envelope from r: (+1, 0), (0, +1), (-1, 0) is 0.5 mm from the slot centre.
    r = np.array(slot_xy(cell, 5)) + (0.003, 0.0)
    expected = [r, r + (S, 0.0), r + (0.0, S), r + (-S, 0.0)]
    assert outcome.attempts == 4
    assert np.allclose(outcome.descent_points, expected)
    assert outcome.inserted_slot == outcome.target_slot == 5
    phases = cell.phases()
    assert phases.count('search') == 3 and phases.count('descend') == 4
    # Each rim stop lifted straight up before moving sideways.
    for i, m in enumerate(cell.moves[:-1]):
        if m['error'] == MOVE_STOPPED:
            lift = cell.moves[i + 1]
            assert np.allclose(lift['target'][:2, 3], m['final'][:2])
            assert lift['target'][2, 3] == pytest.approx(CONFIG.approach_z)
            assert not lift['guarded']
    assert outcome.peak_contact_force == pytest.approx(25.0)


SLOW = dataclasses.replace(CONFIG, slow_approach_clearance=0.003, slow_descent_speed=0.005)


@pytest.mark.parametrize('modality', ['force', 'tactile', 'force_tactile'])
def test_a_slow_approach_descends_in_two_guarded_moves_counted_as_one_attempt(modality):
    # Beyond the paper: down to 3 mm above r_z at the descent speed, the rest at 5 mm/s, the
    # monitors armed through both; one attempt, one descent point, placed as before.
    cell = FakeCell()
    outcome = run(cell, modality, SLOW)
    assert outcome.success and outcome.attempts == 1, outcome.message
    guarded = [m for m in cell.moves if m['guarded']]
    held = dataclasses.replace(SLOW, vial_grip_height=cell.v_h)
    assert [m['target'][2, 3] for m in guarded] == pytest.approx(
        [held.grip_z_for_clearance(0.003), held.descent_z])
    assert [m['speed'] for m in guarded] == [SLOW.descent_speed, 0.005]
    assert all(m['error'] == MOVE_OK for m in guarded)
    assert outcome.release_position[2] == pytest.approx(held.descent_z)


@pytest.mark.parametrize('modality', ['force', 'tactile', 'force_tactile'])
def test_a_slow_approach_with_a_depth_speeds_up_again_below_the_rim(modality):
    # Beyond the paper: slow only from 3 mm above r_z to 3 mm below it, where a rim or a
    # lead-in is met; on at the descent speed to the target. Still one attempt.
    config = dataclasses.replace(SLOW, slow_approach_depth=0.003)
    cell = FakeCell()
    outcome = run(cell, modality, config)
    assert outcome.success and outcome.attempts == 1, outcome.message
    guarded = [m for m in cell.moves if m['guarded']]
    held = dataclasses.replace(config, vial_grip_height=cell.v_h)
    assert [m['target'][2, 3] for m in guarded] == pytest.approx(
        [held.grip_z_for_clearance(0.003), held.grip_z_for_clearance(-0.003), held.descent_z])
    assert [m['speed'] for m in guarded] == [SLOW.descent_speed, 0.005, SLOW.descent_speed]
    assert outcome.release_position[2] == pytest.approx(held.descent_z)
    # A rim met in the slow move ends the descent there: no fast move after a stop.
    cell = FakeCell(detection_error=(0.003, 0.0))
    outcome = run(cell, 'force', dataclasses.replace(config, max_attempts=2))
    stops = [i for i, m in enumerate(cell.moves) if m['error'] == MOVE_STOPPED]
    assert len(stops) == 2 and all(cell.moves[i]['speed'] == 0.005 for i in stops)
    assert not any(cell.moves[i + 1]['guarded'] for i in stops)


@pytest.mark.parametrize('modality', ['tactile', 'force'])
def test_a_stop_as_a_descents_first_move_comes_to_rest_ends_the_descent_there(modality):
    # Seen in the cell (a tactile trial of the gentle descent): the monitor stopped the arm
    # on the frame after the first move of a descent had ended, disarmed, and the next move
    # was refused for want of an armed monitor, which ended the trial in an error. It is a
    # stop where the arm is: assessed as one (on the rim, 3 mm above r_z), and the search
    # goes on.
    config = dataclasses.replace(SLOW, slow_approach_depth=0.003)
    cell = FakeCell(detection_error=(0.003, 0.0), stop_at_rest_on=1)
    outcome = run(cell, modality, config)
    # The paper's envelope at 2.5 mm reaches the slot at its 4th point, the DIGIT modalities'
    # 1.25 mm one at its 12th, as without the stop at rest.
    assert outcome.success and outcome.attempts == {'force': 4, 'tactile': 12}[modality], \
        outcome.message
    refused = [m for m in cell.moves if m['error'] == MOVE_NO_MONITOR]
    assert len(refused) == 1
    assessed = [m for phase, _, m in cell.feedbacks if phase == 'assess']
    assert 'on the rim' in assessed[0] and 'stopped' in assessed[0], assessed


def test_a_slow_approach_meets_the_rim_at_the_slow_speed_and_searches_as_before():
    # The 3 mm error of the test above: the same points, the same outcome; every rim stop came
    # in a slow move, and a rack 4 mm higher than nominal is met in the fast one, which ends
    # the descent there (no slow move after a stop).
    paper = run(FakeCell(detection_error=(0.003, 0.0)), 'force')
    cell = FakeCell(detection_error=(0.003, 0.0))
    slow = run(cell, 'force', SLOW)
    assert slow.success and slow.attempts == paper.attempts == 4
    assert np.allclose(slow.descent_points, paper.descent_points)
    stops = [m for m in cell.moves if m['error'] == MOVE_STOPPED]
    assert len(stops) == 3 and all(m['speed'] == 0.005 for m in stops)
    high = FakeCell(detection_error=(0.003, 0.0), rack_height_error=0.004)
    outcome = run(high, 'force', dataclasses.replace(SLOW, max_attempts=2))
    assert not outcome.success and outcome.attempts == 2
    guarded = [m for m in high.moves if m['guarded']]
    assert [m['speed'] for m in guarded] == [SLOW.descent_speed] * 2
    assert all(m['error'] == MOVE_STOPPED for m in guarded)


@pytest.mark.parametrize('modality', ['force', 'tactile'])
def test_the_stop_height_search_reads_each_stop_and_finds_the_slot(modality):
    # Beyond the paper (search.strategy stop_height): no lattice. This cell's rims stop every
    # descent at the same height (no lead-in), so the search has "not here" alone: every
    # point clears the failed ones by most of the model's capture radius, and the slot is
    # found, from a 2.5 mm error, inside the bounds.
    config = dataclasses.replace(CONFIG, search_strategy='stop_height')
    cell = FakeCell(detection_error=(0.0025, 0.0))
    outcome = run(cell, modality, config)
    assert outcome.success and not outcome.first_time_success, outcome.message
    assert outcome.inserted_slot == outcome.target_slot == 5
    points = [np.asarray(p) for p in outcome.descent_points]
    assert 2 <= len(points) <= 8, points
    for i, p in enumerate(points[1:], start=1):
        assert min(np.linalg.norm(p - q) for q in points[:i]) >= 0.75 * \
            config.search_capture_radius
    r = np.array(slot_xy(cell, 5)) + (0.0025, 0.0)
    assert np.allclose(points[0], r)
    assert all(np.all(np.abs(p - r) < np.asarray(cell.bounds) / 2) for p in points)
    searched = [m for phase, _, m in cell.feedbacks if phase == 'search']
    assert len(searched) == len(points) - 1 and all('next point' in m for m in searched)
    # Its points, not a lattice's: the same cell under the configured lattice goes elsewhere.
    lattice = run(FakeCell(detection_error=(0.0025, 0.0)), modality, CONFIG)
    assert lattice.success
    assert not np.allclose(points[1], lattice.descent_points[1]), (points, lattice)


def test_the_stop_height_search_is_refused_with_the_planner_or_a_bad_model():
    with pytest.raises(ValueError, match='use_planner'):
        workflow.TrialConfig.from_mapping({'search': {'strategy': 'stop_height',
                                                      'use_planner': True}})
    with pytest.raises(ValueError, match=r'search\.capture_radius .* twice the grid step'):
        workflow.TrialConfig.from_mapping({'search': {'strategy': 'stop_height',
                                                      'capture_radius': 0.0001}})
    with pytest.raises(ValueError, match=r'search\.rack_height_std must be at most'):
        workflow.TrialConfig.from_mapping({'search': {'strategy': 'stop_height',
                                                      'rack_height_std': 1.0}})
    with pytest.raises(ValueError, match='compliant.search_strategy'):
        workflow.TrialConfig.from_mapping({'compliant': {'search_strategy': 'stop_height'}})


def test_the_search_can_come_from_the_planner_node_with_the_same_points():
    local = run(FakeCell(detection_error=(0.003, 0.0)), 'force')
    cell = FakeCell(detection_error=(0.003, 0.0))
    planned = run(cell, 'force', dataclasses.replace(CONFIG, search_use_planner=True))
    assert planned.success
    assert np.allclose(planned.descent_points, local.descent_points)
    assert len(cell.plan_calls) == 3
    # Every call passes r and every point tried so far (the paper's V).
    target, tried = cell.plan_calls[-1]
    assert np.allclose(tried, local.descent_points[:3])


def test_search_exhausted_keeps_the_vial_and_comes_home():
    # A 6 mm error with bounds admitting only the first envelope: no point within capture.
    cell = FakeCell(detection_error=(0.006, 0.0), bounds=(3 * S, 3 * S))
    outcome = run(cell, 'force')
    assert not outcome.success
    assert outcome.failure_reason == 'search_exhausted'
    assert outcome.attempts == 9       # r and the 8 points of E = 1
    assert 'left its bounds' in outcome.message
    assert outcome.vial_held and cell.grasped and not outcome.released
    assert cell.T[:3, 3] == pytest.approx(CONFIG.home_position)
    assert outcome.runtime > 0.0


def test_the_attempt_limit_ends_the_search():
    cell = FakeCell(detection_error=(0.006, 0.0))
    outcome = run(cell, 'force', max_attempts=3)
    assert outcome.failure_reason == 'search_exhausted'
    assert outcome.attempts == 3 and 'attempt limit' in outcome.message
    assert cell.grasped
    outcome = run(FakeCell(detection_error=(0.006, 0.0)),
                  'force', dataclasses.replace(CONFIG, max_attempts=2))
    assert outcome.attempts == 2


def test_a_search_that_strays_into_a_neighbouring_slot_is_a_wrong_slot():
    # 12 mm toward slot 6 (25 mm away): slot 5 is the targeted (nearest) slot; the ring
    # E = 5 first tries +12.5 mm, which lands 0.5 mm from slot 6's centre.
    cell = FakeCell(detection_error=(0.012, 0.0))
    outcome = run(cell, 'force', max_attempts=200)
    assert not outcome.success
    assert outcome.failure_reason == 'wrong_slot'
    assert outcome.target_slot == 5 and outcome.inserted_slot == 6
    assert outcome.attempts == 1 + 8 + 16 + 24 + 32 + 1


# Detection and grasp failures ---------------------------------------------------------------


def test_a_detection_failure_ends_the_trial_before_the_pick():
    cell = FakeCell(detect_fail=True)
    outcome = run(cell, 'force')
    assert outcome.failure_reason == 'detection_failed'
    assert 'no rack in view' in outcome.message
    assert outcome.attempts == 0 and not outcome.released
    assert cell.grip_commands == [] and len(cell.moves) == 1   # only home
    assert cell.phases() == ['home', 'image', 'recover', 'done']


@pytest.mark.parametrize('held_width', [VIAL_D, 0.0131])     # rubber, DIGIT in the sim
def test_a_pick_with_a_vial_still_in_the_fingers_is_refused_not_dropped(held_width):
    # A failed trial kept its vial and went home with it; the next trial must not open there.
    cell = FakeCell()
    cell.grasped, cell.width = True, held_width
    outcome = run(cell, 'force')
    assert outcome.failure_reason == 'error' and outcome.vial_held
    assert 'the gripper seems to hold a vial' in outcome.message
    assert '/sim/reset' in outcome.message
    assert cell.grip_commands == [], 'the gripper was commanded'
    assert 'pick' not in cell.phases()


@pytest.mark.parametrize('empty_width', [0.0, 0.022, 0.085])   # closed, released, open
def test_an_empty_gripper_is_not_taken_for_a_held_vial(empty_width):
    cell = FakeCell()
    cell.width = empty_width
    assert run(cell, 'force').success


def test_a_detection_with_no_target_point_is_a_detection_failure():
    outcome = run(FakeCell(no_target=True), 'visual')
    assert outcome.failure_reason == 'detection_failed'
    assert 'no target point' in outcome.message


def test_a_failed_close_up_detection_keeps_the_vial():
    cell = FakeCell(refine_fail=True)
    outcome = run(cell, 'visual')
    assert outcome.failure_reason == 'detection_failed'
    assert cell.grasped and outcome.attempts == 0
    assert cell.T[:3, 3] == pytest.approx(CONFIG.home_position)


def test_no_object_in_the_grasp_is_an_error():
    cell = FakeCell(vial_at_pickup=False)
    outcome = run(cell, 'force')
    assert outcome.failure_reason == 'error'
    assert 'closed on no vial' in outcome.message
    assert outcome.attempts == 0 and not cell.grasped
    # Lifted clear of the pick-up rack, then home.
    assert cell.moves[-2]['target'][2, 3] == pytest.approx(CONFIG.transit_z)
    assert cell.T[:3, 3] == pytest.approx(CONFIG.home_position)


def test_a_port_timeout_is_a_timeout_and_so_is_a_trial_past_its_limit():
    outcome = run(FakeCell(detect_timeout=True), 'force')
    assert outcome.failure_reason == 'timeout'
    assert 'did not answer' in outcome.message
    cell = FakeCell(detection_error=(0.006, 0.0))
    outcome = run(cell, 'force', dataclasses.replace(CONFIG, trial_timeout=30.0))
    assert outcome.failure_reason == 'timeout'
    assert cell.grasped


# Drops ------------------------------------------------------------------------------------


def _move_index(config, what):
    """Return the 1-based index of a move of a force trial without errors (by a probe run)."""
    cell = FakeCell()
    run(cell, 'force', config)
    for i, m in enumerate(cell.moves, 1):
        if what(m):
            return i
    raise AssertionError('no such move')


@pytest.mark.parametrize('with_truth, with_width', [(True, True), (False, True), (True, False)])
def test_a_vial_dropped_mid_move_is_detected(with_truth, with_width):
    # The move over the target, at the transit height, with the vial in the grasp.
    n = _move_index(CONFIG, lambda m: m['grasped'] and
                    abs(m['target'][2, 3] - CONFIG.transit_z) < 1e-9 and
                    not np.allclose(m['start'][:2], m['target'][:2, 3]))
    cell = FakeCell(drop_on_move=n, with_truth=with_truth, with_width=with_width)
    outcome = run(cell, 'force')
    assert outcome.failure_reason == 'dropped'
    assert 'left the grasp' in outcome.message
    assert outcome.attempts == 0 and not outcome.released and not outcome.success
    assert outcome.judged_from_truth == with_truth
    assert cell.T[:3, 3] == pytest.approx(CONFIG.home_position)


def test_a_vial_dropped_during_the_search_is_detected():
    probe = FakeCell(detection_error=(0.003, 0.0))
    run(probe, 'force')
    lifts = [i for i, m in enumerate(probe.moves, 1) if i > 1 and
             probe.moves[i - 2]['error'] == MOVE_STOPPED]
    cell = FakeCell(detection_error=(0.003, 0.0), drop_on_move=lifts[1])
    outcome = run(cell, 'force')
    assert outcome.failure_reason == 'dropped' and outcome.attempts == 2


# Cancel ------------------------------------------------------------------------------------


def test_cancel_during_a_descent_keeps_the_vial_and_lifts_clear():
    n = _move_index(CONFIG, lambda m: m['guarded'])
    cell = FakeCell(cancel_on_move=n)
    outcome = run(cell, 'force')
    assert outcome.failure_reason == 'canceled'
    assert cell.grasped and outcome.vial_held and not outcome.released
    # Stopped part way, lifted straight up to the transit height, and stayed there.
    cancelled = cell.moves[n - 1]
    assert cancelled['error'] == MOVE_CANCELED
    assert len(cell.moves) == n + 1
    lift = cell.moves[-1]
    assert np.allclose(lift['target'][:2, 3], cancelled['final'][:2])
    assert lift['target'][2, 3] == pytest.approx(CONFIG.transit_z)
    assert not lift['guarded']
    assert [name for name, _ in cell.calls][-1] == 'disarm_force'


@pytest.mark.parametrize('modality', MODALITIES)
@pytest.mark.parametrize('phase', ['pick', 'approach', 'descend'])
def test_cancel_between_steps_keeps_the_vial_gripped(modality, phase):
    cell = FakeCell(cancel_on_phase=phase)
    outcome = run(cell, modality)
    assert outcome.failure_reason == 'canceled'
    assert not outcome.released and outcome.attempts == 0
    assert cell.T[2, 3] >= CONFIG.transit_z - 1e-9
    assert 'return' not in cell.phases()


def test_cancel_after_the_release_keeps_the_result_and_skips_home():
    cell = FakeCell(cancel_on_phase='retreat')
    outcome = run(cell, 'force')
    assert outcome.success and outcome.failure_reason == ''
    assert 'after the release: canceled' in outcome.message
    assert cell.T[2, 3] == pytest.approx(CONFIG.transit_z)


# Safety ------------------------------------------------------------------------------------


@pytest.mark.parametrize('modality', MODALITIES)
@pytest.mark.parametrize('error', [(0.0, 0.0), (0.003, 0.0), (-0.002, 0.004), (0.006, 0.0)])
def test_the_safety_height_is_never_violated(modality, error):
    cell = FakeCell(detection_error=error, refine_error=error)
    run(cell, modality)    # run() checks every target against r_z / 2
    finals = [m['final'][2] for m in cell.moves]
    assert min(finals) >= CONFIG.safety_z
    for m in cell.moves:
        if m['guarded']:
            assert m['target'][2, 3] == pytest.approx(cell.held_config.descent_z)


def test_a_descent_that_runs_below_the_safety_height_is_a_safety_stop():
    cell = FakeCell(overshoot=0.04)
    outcome = run(cell, 'force')
    assert outcome.failure_reason == 'safety_stop'
    assert cell.grasped and not outcome.released
    assert cell.T[:3, 3] == pytest.approx(CONFIG.home_position)


def test_a_sensor_fault_stop_is_an_error_not_a_search():
    cell = FakeCell(fault_on_descent=1)
    outcome = run(cell, 'force')
    assert outcome.failure_reason == 'error'
    assert 'sensor fault' in outcome.message and 'sensor_silent' in outcome.message
    assert outcome.attempts == 1 and 'search' not in cell.phases()
    assert cell.grasped


def test_a_guarded_move_without_a_monitor_is_an_error():
    outcome = run(FakeCell(no_monitor=True), 'force')
    assert outcome.failure_reason == 'error' and 'no_monitor' in outcome.message


# Judging -----------------------------------------------------------------------------------


def test_the_papers_margin_free_test_releases_on_the_rim_and_the_truth_says_so():
    # With the paper's GRIP_z >= r_z + V_h (margin 0), 0.3 mm of overtravel after the stop
    # reads as placed: the vial is released on the rim. The truth catches it.
    paper = dataclasses.replace(CONFIG, placed_margin=0.0)
    cell = FakeCell(detection_error=(0.003, 0.0))
    outcome = run(cell, 'force', paper)
    assert outcome.released and outcome.attempts == 1
    assert not outcome.success and outcome.failure_reason == 'rim'
    assert 'rim' in outcome.message
    # On a real robot the paper's own test is all there is: it is fooled the same way.
    robot = run(FakeCell(detection_error=(0.003, 0.0), with_truth=False), 'force', paper)
    assert robot.success and not robot.judged_from_truth
    # The margin (beyond the paper) searches instead, and succeeds.
    assert run(FakeCell(detection_error=(0.003, 0.0)), 'force').success


def test_a_vial_that_slides_in_only_after_the_release_is_no_success():
    # The paper: "successful if the vial is fully inserted into the rack before being
    # released". The visual baseline pushes a vial 3 mm off onto the rim and lets it go; here
    # it then tips into the slot. The truth at the release (still held, on the rim) decides.
    cell = FakeCell(refine_error=(0.003, 0.0), tips_in=True)
    outcome = run(cell, 'visual')
    assert outcome.released and cell.vial_state == workflow.VIAL_IN_SLOT
    assert not outcome.success and outcome.failure_reason == 'rim'
    assert 'on the rim' in outcome.message and 'slid in' in outcome.message
    assert outcome.inserted_slot == cell.target_slot
    # Lowered on centre it is inside before the release: success, the same cell.
    assert run(FakeCell(tips_in=True), 'visual').success


def test_a_rack_lower_than_nominal_needs_the_margin():
    # The rack 1 mm below its nominal height (the reference scenario's error std).
    paper = dataclasses.replace(CONFIG, placed_margin=0.0)
    outcome = run(FakeCell(detection_error=(0.003, 0.0), rack_height_error=-0.001,
                           overtravel=0.0), 'force', paper)
    assert outcome.failure_reason == 'rim'
    outcome = run(FakeCell(detection_error=(0.003, 0.0), rack_height_error=-0.001,
                           overtravel=0.0), 'force')
    assert outcome.success


def test_on_a_real_robot_the_trial_is_judged_by_the_papers_test():
    cell = FakeCell(detection_error=(0.003, 0.0), with_truth=False)
    outcome = run(cell, 'force')
    assert outcome.success and not outcome.judged_from_truth
    assert outcome.attempts == 4
    assert outcome.target_slot == -1 and outcome.inserted_slot == -1
    assert outcome.peak_contact_force == pytest.approx(28.0)   # the monitor's peak_force
    failed = run(FakeCell(detection_error=(0.006, 0.0), bounds=(3 * S, 3 * S),
                          with_truth=False), 'force')
    assert not failed.success and failed.failure_reason == 'search_exhausted'


def test_the_targeted_slot_is_the_true_slot_nearest_the_detection():
    cell = FakeCell(target_slot=2, detection_error=(0.0, 0.011))
    outcome = run(cell, 'visual')
    assert outcome.target_slot == 2


# Feedback phases ---------------------------------------------------------------------------


def test_force_phases_follow_figure_3():
    cell = FakeCell(detection_error=(0.003, 0.0))
    run(cell, 'force')
    trial = ['home', 'image', 'detect', 'pick', 'approach']
    attempt = ['zero', 'descend', 'assess']
    assert cell.phases() == (trial + (attempt + ['search']) * 3 + attempt +
                             ['release', 'retreat', 'return', 'done'])
    # The attempt counter in the feedback counts descents.
    attempts = [a for p, a, _ in cell.feedbacks if p == 'assess']
    assert attempts == [1, 2, 3, 4]


@pytest.mark.parametrize('modality, insertion', [
    ('visual', ['approach', 'close_up', 'refine', 'descend']),
    ('force', ['approach', 'zero', 'descend', 'assess']),
    ('tactile', ['reference', 'pick', 'neutral', 'approach', 'neutral', 'descend', 'assess']),
    ('force_tactile', ['reference', 'pick', 'neutral', 'approach', 'zero', 'neutral', 'descend',
                       'assess']),
])
def test_the_phases_of_a_first_time_success(modality, insertion):
    cell = FakeCell()
    outcome = run(cell, modality)
    expected = ['home', 'image', 'detect', 'pick'] + insertion + \
        ['release', 'retreat', 'return', 'done']
    assert cell.phases() == expected
    # The outcome lists the same phases, uncollapsed.
    assert [p for i, p in enumerate(outcome.phases) if i == 0 or outcome.phases[i - 1] != p] \
        == expected


def test_failure_phases_end_with_recovery():
    cell = FakeCell(detection_error=(0.006, 0.0), bounds=(3 * S, 3 * S))
    outcome = run(cell, 'force')
    assert cell.phases()[-2:] == ['recover', 'done']
    assert outcome.phases[-1] == 'done' and 'release' not in outcome.phases
    assert cell.feedbacks[-1][2] == 'failed: search_exhausted'


def test_every_move_after_the_grasp_keeps_the_grasp_orientation():
    cell = FakeCell(detection_error=(0.003, 0.0))
    run(cell, 'force')   # the fake flags a wrist turn with the vial held as a violation
    assert all(np.allclose(m['target'][:3, :3], CONFIG.grasp_rotation) for m in cell.moves)


def test_descents_run_at_the_common_speed():
    for modality in MODALITIES:
        cell = FakeCell()
        run(cell, modality)
        (descent,) = cell.descent_moves()
        assert descent['speed'] == CONFIG.descent_speed


def test_the_digit_trials_grasp_higher_and_search_finer_and_nothing_else_changes():
    digit = CONFIG.for_fingertips('digit')
    assert CONFIG.for_fingertips('rubber') is CONFIG
    # The DIGIT modalities' own S (tactile.search_spacing), half the paper's; 0 = the common S.
    assert CONFIG.search_spacing == pytest.approx(S)
    assert digit.search_spacing == pytest.approx(0.00125)
    assert workflow.TrialConfig(tactile_search_spacing=0.0).for_fingertips(
        'digit').search_spacing == pytest.approx(S)
    assert dataclasses.replace(digit, pickup_position=CONFIG.pickup_position,
                               vial_grip_height=V_H, search_spacing=S) == CONFIG
    assert digit.pickup_position[2] == pytest.approx(CONFIG.pickup_position[2] + 0.006)
    assert digit.pickup_position[:2] == CONFIG.pickup_position[:2]
    assert digit.vial_grip_height == pytest.approx(V_H + 0.006)
    # Every height derived from V_h keeps the vial's bottom where it was.
    assert digit.descent_z - digit.vial_grip_height == pytest.approx(CONFIG.descent_z - V_H)
    assert digit.placed(CONFIG.descent_z + 0.006) and not digit.placed(R_Z + V_H + 0.006)
    with pytest.raises(ValueError, match='fingertips'):
        CONFIG.for_fingertips('gecko')
    assert workflow.TrialConfig(tactile_grasp_raise=0.0).for_fingertips('digit').vial_grip_height \
        == pytest.approx(V_H)
    with pytest.raises(ValueError, match='tactile.search_spacing'):
        workflow.TrialConfig.from_mapping({'tactile': {'search_spacing': -0.001}})


def test_math_sanity_of_the_default_heights():
    # The descent starts above the vials standing in neighbouring slots, ends inside the slot.
    assert CONFIG.approach_z - V_H - R_Z > VIAL_LENGTH - SLOT_DEPTH
    assert -SLOT_DEPTH < CONFIG.descent_z - V_H - R_Z < -CONFIG.placed_margin
    assert math.isclose(CONFIG.safety_z, R_Z / 2)


def test_a_vial_released_where_no_rack_is_is_named_so_not_rim():
    # A camera believed where it is not (a tilted mount the detector was not told of) aims
    # 80 mm beside the rack: the blind descent releases over the bench.
    cell = FakeCell(detection_error=(0.08, 0.0), refine_error=(0.08, 0.0))
    outcome = run(cell, 'visual')
    assert outcome.released and cell.vial_state == workflow.VIAL_FALLEN
    assert not outcome.success and outcome.failure_reason == workflow.FAILURE_MISSED_RACK
    assert 'released where no rack is (' in outcome.message
    assert 'mm from the nearest slot centre' in outcome.message
    # Released on the rim the reason stays 'rim'.
    assert run(FakeCell(refine_error=(0.003, 0.0)), 'visual').failure_reason == 'rim'


def test_a_tilted_camera_is_aimed_so_that_its_axis_meets_the_target():
    target = (-0.48, -0.07)
    # Looking along the tool axis: straight above the target, the old formula to the bit.
    straight = CONFIG.close_up_tcp(target)
    assert np.array_equal(straight, np.array([target[0], target[1], CONFIG.rack_height +
                                              CONFIG.close_up_distance]) -
                          CONFIG.grasp_rotation @ np.array(CONFIG.camera_offset))
    tilted = dataclasses.replace(CONFIG, camera_rpy=(0.0, 0.2618, 0.0))
    tcp = tilted.close_up_tcp(target)
    R = tilted.grasp_rotation
    camera = tcp + R @ np.array(tilted.camera_offset)
    axis = R @ workflow.matrix_from_rpy(tilted.camera_rpy)[:, 2]
    assert camera[2] == pytest.approx(tilted.rack_height + tilted.close_up_distance)
    # The optical axis from the camera passes through the target on the rack top.
    s = (tilted.rack_height - camera[2]) / axis[2]
    assert camera + s * axis == pytest.approx([target[0], target[1], tilted.rack_height])
    assert np.hypot(*(camera[:2] - target)) == pytest.approx(0.2 * math.tan(0.2618), rel=1e-6)
    with pytest.raises(ValueError, match='looks less than 30 deg below the horizon'):
        dataclasses.replace(CONFIG, camera_rpy=(0.0, 1.2, 0.0))


# The learned aim offset (beyond the paper) -------------------------------------------------

LEARN = dataclasses.replace(CONFIG, learn_aim_offset=True)


def test_an_offset_is_refused_unless_learning_is_on_and_must_be_two_finite_numbers():
    cell = FakeCell()
    with pytest.raises(ValueError, match='aim.learn_offset is false'):
        workflow.run_trial(cell, CONFIG, 'force', 0, (0.001, 0.0))
    for bad in ((0.001,), (float('nan'), 0.0), 'xy', None):
        with pytest.raises(ValueError, match='aim_offset'):
            workflow.run_trial(cell, LEARN, 'force', 0, bad)
    assert cell.moves == [] and cell.feedbacks == []


@pytest.mark.parametrize('modality', GUARDED)
def test_a_guarded_trial_aims_and_searches_from_the_detection_plus_the_offset(modality):
    # The detection is 3 mm off (+x); an offset of -3 mm puts the first descent on the slot.
    cell = FakeCell(detection_error=(0.003, 0.0))
    outcome = workflow.run_trial(cell, LEARN, modality, 0, (-0.003, 0.0))
    assert cell.violations == []
    assert outcome.success and outcome.first_time_success, outcome.message
    detected = np.array(slot_xy(cell, 5)) + (0.003, 0.0)
    assert outcome.aim_reference[:2] == pytest.approx(tuple(detected))
    assert outcome.aim_offset == (-0.003, 0.0)
    assert outcome.target[:2] == pytest.approx(slot_xy(cell, 5))
    assert np.allclose(outcome.descent_points[0], slot_xy(cell, 5))
    assert any('learned offset (-3.00, +0.00) mm' in m for _, _, m in cell.feedbacks)


def test_a_wrong_offset_is_searched_around_as_the_detection_was():
    # The same 3 mm error, made by the offset: the paper's envelope around the aimed point.
    cell = FakeCell()
    outcome = workflow.run_trial(cell, LEARN, 'force', 0, (0.003, 0.0))
    assert cell.violations == []
    r = np.array(slot_xy(cell, 5)) + (0.003, 0.0)
    assert np.allclose(outcome.descent_points, [r, r + (S, 0.0), r + (0.0, S), r + (-S, 0.0)])
    assert outcome.success and outcome.aim_reference[:2] == pytest.approx(slot_xy(cell, 5))


def test_the_visual_baseline_adds_the_offset_to_its_close_up_target():
    cell = FakeCell(refine_error=(0.0025, 0.0), refine_slot=5)
    paper = run(FakeCell(refine_error=(0.0025, 0.0), refine_slot=5), 'visual')
    assert not paper.success                      # 2.5 mm off: on the rim, not released
    outcome = workflow.run_trial(cell, LEARN, 'visual', 0, (-0.0025, 0.0))
    assert cell.violations == [] and outcome.success, outcome.message
    refined = np.array(slot_xy(cell, 5)) + (0.0025, 0.0)
    assert outcome.refined_target[:2] == pytest.approx(tuple(refined))
    assert outcome.aim_reference == outcome.refined_target     # learned from the close-up's
    assert np.allclose(outcome.descent_points, [slot_xy(cell, 5)])


def test_learned_across_trials_the_offset_takes_out_a_fixed_detection_error():
    # The same fixed 4 mm error (+x) in every trial, learned with the node's defaults (one
    # pseudo-sample of zero). By hand: trial 1 aims 4 mm off and goes in at the envelope's
    # (-1, 0), 1.5 mm off: sample -2.5 mm, offset -1.25 mm; trial 2 aims 2.75 mm off, in at
    # 0.25 mm: sample -3.75, offset -1.25 + (-3.75 + 1.25) / 3 = -2.083; trial 3 aims 1.917 mm
    # off (beyond the 1.75 mm capture), in at -0.583 mm: sample -4.583, offset -2.083 +
    # (-4.583 + 2.083) / 4 = -2.708; trial 4 aims 1.29 mm off: in at the first descent, and
    # its sample, the aim itself, keeps the offset.
    from vial_insertion import aim_offset
    learner = aim_offset.AimOffset()
    attempts, offsets = [], []
    for _ in range(5):
        cell = FakeCell(detection_error=(0.004, 0.0))
        outcome = workflow.run_trial(cell, LEARN, 'force', 0, learner.offset('force'))
        assert outcome.success, outcome.message
        accepted, message = aim_offset.learn(learner, outcome)
        assert accepted, message
        attempts.append(outcome.attempts)
        offsets.append(1000 * learner.offset('force')[0])
    assert attempts == [4, 4, 4, 1, 1]
    assert offsets == pytest.approx([-1.25, -2.0833, -2.7083, -2.7083, -2.7083], abs=1e-3)
    assert learner.offset('force')[1] == pytest.approx(0.0, abs=1e-12)
    # The paper's method, on the same scenes, searches every time.
    assert [run(FakeCell(detection_error=(0.004, 0.0)), 'force').attempts
            for _ in range(2)] == [4, 4]


def test_the_hexagonal_search_descends_on_the_triangular_lattice_around_the_aim():
    # Beyond the paper (search.strategy hexagonal): a 3 mm error (+x) at S = 3 mm. Ring 1 from
    # (+1, 0): 6 mm off, then (0, 1) at (1.5, 2.6) mm from r, 5.2 mm off, then (-1, 1), 3 mm
    # off, then (-1, 0): on the slot.
    config = dataclasses.replace(CONFIG, search_strategy='hexagonal', search_spacing=0.003)
    cell = FakeCell(config, detection_error=(0.003, 0.0))
    outcome = run(cell, 'force', config)
    assert outcome.success and outcome.attempts == 5, outcome.message
    r = np.array(slot_xy(cell, 5)) + (0.003, 0.0)
    h = 0.003 * math.sqrt(3.0) / 2.0
    expected = [r, r + (0.003, 0.0), r + (0.0015, h), r + (-0.0015, h), r + (-0.003, 0.0)]
    assert np.allclose(outcome.descent_points, expected)


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_the_posterior_learns_a_fixed_error_closer_than_the_mean(seed):
    # 30 force trials, each detection off by a fixed (+1.4, +1.0) mm (the calibration's) plus
    # 0.5 mm of its own per axis; the fake rack's 1.75 mm capture. The mean stops moving once
    # trials go in at their first descent; the posterior keeps narrowing where the slot is.
    # Measured (2026-12-24): the mean ends 0.59, 0.87, 0.83 mm off the fixed error, the
    # posterior 0.15, 0.50, 0.28 mm, with as many first-time successes (16-19 of the last 20).
    from vial_insertion import aim_offset
    ends = {}
    for method in ('mean', 'posterior'):
        rng = np.random.default_rng(seed)
        learner = aim_offset.AimOffset(method=method, capture_radius=CAPTURE,
                                       residual_std=0.0005, prior_std=0.0015)
        first = 0
        for k in range(30):
            error = np.array([0.0014, 0.0010]) + rng.normal(0.0, 0.0005, 2)
            cell = FakeCell(detection_error=tuple(error))
            outcome = workflow.run_trial(cell, LEARN, 'force', 0, learner.offset('force'))
            assert outcome.success, outcome.message
            aim_offset.learn(learner, outcome)
            first += outcome.first_time_success and k >= 10
        ends[method] = (np.hypot(*(np.array(learner.offset('force')) + (0.0014, 0.0010))), first)
    assert ends['posterior'][0] < 0.6 * ends['mean'][0], ends
    assert ends['posterior'][0] < 0.0006 and ends['posterior'][1] >= 16, ends


# --- compliant: force-mode descents (beyond the paper) -------------------------------------

def test_compliant_descends_in_force_mode_in_three_moves_with_no_monitor():
    # Down to compliant.slow_clearance at the descent speed, at compliant.speed to
    # compliant.slow_depth below r_z, on at the descent speed, all in force mode at the set
    # force; nothing armed, one attempt, placed and released.
    cell = FakeCell()
    outcome = run(cell, 'compliant')
    assert outcome.success and outcome.first_time_success and outcome.attempts == 1, \
        outcome.message
    held = dataclasses.replace(CONFIG, vial_grip_height=cell.v_h)
    forced = [m for m in cell.moves if m['force'] > 0.0]
    assert [m['force'] for m in forced] == [CONFIG.compliant_set_force] * 3
    assert [m['target'][2, 3] for m in forced] == pytest.approx(
        [held.grip_z_for_clearance(CONFIG.compliant_slow_clearance),
         held.grip_z_for_clearance(-CONFIG.compliant_slow_depth), held.descent_z])
    assert [m['speed'] for m in forced] == [CONFIG.descent_speed, CONFIG.compliant_speed,
                                            CONFIG.descent_speed]
    assert not any(m['guarded'] for m in cell.moves)
    assert not [name for name, _ in cell.calls if name.startswith('arm_')]
    # Only force-mode moves went below the approach height with the vial.
    assert all(m['force'] > 0.0 for m in cell.moves if m['grasped'] and
               m['target'][2, 3] < held.approach_z - 1e-6 and m['start'][2] >
               m['target'][2, 3] + 1e-6)
    assert outcome.peak_contact_force == 0.0


def test_compliant_searches_the_hexagonal_lattice_at_its_own_spacing_after_a_rim_hit():
    # A 3 mm error (+x): the first descent rests on the rim, the search then walks ring 1 of
    # the triangular lattice at compliant.search_spacing (2.5 mm), not search.spacing.
    config = dataclasses.replace(CONFIG, search_spacing=0.004)
    cell = FakeCell(config, detection_error=(0.003, 0.0))
    outcome = run(cell, 'compliant', config)
    assert outcome.success and not outcome.first_time_success, outcome.message
    r = np.array(slot_xy(cell, 5)) + (0.003, 0.0)
    expected = [r] + [np.array((p.x, p.y)) for p in _first_points(
        search.SearchState(tuple(r), CONFIG.compliant_search_spacing, (2 * PITCH, 2 * PITCH),
                           strategy='hexagonal'), outcome.attempts - 1)]
    assert np.allclose(outcome.descent_points, expected)
    # Each rim hit was a force-mode move at rest (MOVE_STOPPED), pushing at the set force.
    assert outcome.peak_contact_force == pytest.approx(1.8 * CONFIG.compliant_set_force)
    stopped = [m for m in cell.moves if m['error'] == MOVE_STOPPED]
    assert len(stopped) == outcome.attempts - 1 and all(m['force'] > 0 for m in stopped)


def _first_points(state, n):
    state.mark_tried(state.target)
    points = []
    for _ in range(n):
        points.append(state.next_point())
    return points


@pytest.mark.parametrize('key, value, words', [
    ('compliant.set_force', 60.0, 'compliant.set_force'),
    ('compliant.set_force', 0.0, 'compliant.set_force'),
    ('compliant.speed', 0.03, 'compliant.speed'),
    ('compliant.slow_clearance', 0.04, 'compliant.slow_clearance'),
    ('compliant.slow_depth', 0.01, 'compliant.slow_depth'),
    ('compliant.search_strategy', 'spiral', 'compliant.search_strategy'),
])
def test_bad_compliant_settings_are_refused_naming_the_key(key, value, words):
    mapping = CONFIG.to_mapping()
    group, name = key.split('.')
    mapping[group][name] = value
    with pytest.raises(ValueError, match=words):
        workflow.TrialConfig.from_mapping(mapping)


@pytest.mark.parametrize('clearance, depth, legs', [
    (0.0, 0.003, 2), (0.003, 0.0, 2), (0.0, 0.0, 1)])
def test_compliant_drops_a_zero_slow_boundary(clearance, depth, legs):
    config = dataclasses.replace(CONFIG, compliant_slow_clearance=clearance,
                                 compliant_slow_depth=depth)
    cell = FakeCell(config)
    outcome = run(cell, 'compliant', config)
    assert outcome.success, outcome.message
    forced = [m for m in cell.moves if m['force'] > 0.0]
    assert len(forced) == legs
    # The slow speed is kept where the lead-in is met, whichever boundary went.
    assert CONFIG.compliant_speed in [m['speed'] for m in forced]
    assert forced[-1]['target'][2, 3] == pytest.approx(
        dataclasses.replace(config, vial_grip_height=cell.v_h).descent_z)


def test_compliant_tactile_aims_the_vials_axis_by_touch_and_descends_in_force_mode():
    # The DIGIT grasp holds the vial 2 mm off the TCP along the pad (the TCP's y, base x
    # here): past the fake slot's 1.75 mm capture if the TCP were aimed. The in-hand
    # correction moves the TCP so the vial's axis is over the target; the descents are force
    # mode, no monitor is armed.
    cell = FakeCell(grasp_offset=(0.002, 0.0))
    outcome = run(cell, 'compliant_tactile')
    assert outcome.success and outcome.first_time_success, outcome.message
    names = [name for name, _ in cell.calls]
    assert 'tactile_reference' in names and 'tactile_neutral' in names
    assert not [name for name in names if name.startswith('arm_')]
    forced = [m for m in cell.moves if m['force'] > 0.0]
    assert len(forced) == 3 and not any(m['guarded'] for m in cell.moves)
    assert forced[0]['target'][0, 3] == pytest.approx(slot_xy(cell, 5)[0] - 0.002, abs=2e-4)
    # Without the correction the same grasp misses the slot at the first descent.
    config = dataclasses.replace(CONFIG, tactile_in_hand_correction=False)
    cell = FakeCell(config, grasp_offset=(0.002, 0.0))
    outcome = run(cell, 'compliant_tactile', config)
    assert not outcome.first_time_success
