"""The paper's tactile and visual feedback: a guarded descent stopped by the DIGIT contact.

- ``before_pick``: the reference images R, "with the gripper open and not in contact with any
  object" (the workflow has just opened the gripper, at home).
- ``after_grasp``: the neutral contact position, "before we move the vial".
- Before every descent the neutral position is taken again, at rest above the point: a rim
  hit can make the vial slip or turn in the gel's low-friction grasp (the paper), and in the
  simulated cell the vial also creeps 0.4-0.5 mm along the gel per 0.15 m carry move (measured;
  a soft-contact effect), so a deviation measured from the neutral of the grasp would stop the
  descent at once, or the tracker refuses to arm (it must be near neutral when armed).
- The descent is armed on the tactile deviation and runs at the common speed and acceleration
  (the paper lowers the acceleration for the force method only); the rest is ``guarded``'s
  loop, with the same placed test.
- The in-hand correction (the paper: "use the tactile-physical mapping [...] to correct for a
  vial which has not been grasped centrally in the gripper", and for the "cumulative error" of
  failed attempts that twist it): ``place_above_corrected``. At rest above each point the
  tracker's calibrated position of the vial along the pad (``CellPort.tactile_position``, m)
  says where the vial's axis is: that far along the pads' horizontal axis (the TCP's y axis;
  the 2F-85 grips along its x) from the TCP, the calibration's own convention
  (``tactile_calibration.grasp_positions``). The TCP moves so that the vial's axis is above
  the point, and the vial is measured again there (a carry move lets it creep in the gel),
  until the correction left is within ``CORRECTION_TOLERANCE`` or ``CORRECTION_MOVES`` moves
  were made. It is measured at rest, never on a rim: the loaded gel would shift the reading.
  A tracker without a calibration, or an offset past ``tactile.max_in_hand_offset``, ends
  the trial with an error and the vial kept; ``tactile.in_hand_correction: false`` turns the
  correction off (the TCP above the point, as the force method).
"""

import math

import numpy as np

from vial_insertion import workflow
from vial_insertion.modalities.base import register
from vial_insertion.modalities.guarded import GuardedModality


def capture_reference(ctx):
    """Capture the tactile reference images; abort if refused."""
    ctx.phase(workflow.PHASE_REFERENCE, 'tactile reference images, gripper open')
    answer = ctx.port.tactile_reference()
    if not answer.success:
        ctx.abort(workflow.FAILURE_ERROR, f'no tactile reference: {answer.message}')


def set_neutral(ctx):
    """Take the neutral contact position of the vial in the grasp; abort if refused."""
    ctx.phase(workflow.PHASE_NEUTRAL, 'neutral contact position')
    answer = ctx.port.tactile_neutral()
    if not answer.success:
        ctx.abort(workflow.FAILURE_ERROR, f'no tactile neutral position: {answer.message}')


def arm_tactile(ctx):
    """Take the neutral position again at rest above the point, arm; abort if refused."""
    set_neutral(ctx)
    ctx.check()
    answer = ctx.port.arm_tactile()
    if not answer.success:
        ctx.abort(workflow.FAILURE_ERROR, f'the tactile stop refused to arm: {answer.message}')
    ctx.armed('tactile', ctx.port.disarm_tactile)


# [m] a correction left smaller than this is not worth a move: a fifth of the slot's 1 mm
# radial clearance, above the shipped calibration's verification errors (0.08-0.15 mm).
CORRECTION_TOLERANCE = 0.0002
# Short moves at the approach height after the first; each can let the vial creep a little.
CORRECTION_MOVES = 2


def in_hand_offset(ctx):
    """Return the vial's axis off the TCP, ``(dx, dy)`` in base_link (m), from the tracker.

    Aborts the trial (error, the vial kept) when the tracker cannot say, or says an offset
    past ``tactile.max_in_hand_offset``.
    """
    try:
        along = float(ctx.port.tactile_position())
    except workflow.PortError as e:
        ctx.abort(workflow.FAILURE_ERROR, f'no in-hand position for the correction: {e} '
                  '(or set tactile.in_hand_correction false)')
    limit = ctx.config.tactile_max_in_hand_offset
    if not math.isfinite(along) or abs(along) > limit:
        ctx.abort(workflow.FAILURE_ERROR,
                  f'the tracked in-hand offset {1000 * along:+.2f} mm is beyond '
                  f'tactile.max_in_hand_offset ({1000 * limit:.1f} mm): a bad calibration or '
                  'a vial off the gel; the vial is kept')
    pad_axis = np.asarray(ctx.pose(0.0, 0.0, 0.0), dtype=float)[:3, 1]
    return (along * float(pad_axis[0]), along * float(pad_axis[1]))


def place_above_corrected(ctx, point, offset):
    """Bring the vial's axis above ``point`` (module docstring); return (TCP xy, offset).

    ``offset`` is the last known in-hand offset ``(dx, dy)`` (m), where the first move aims.
    """
    if not ctx.config.tactile_in_hand_correction:
        ctx.go_above(point)
        return point, (0.0, 0.0)
    tcp_xy = (point[0] - offset[0], point[1] - offset[1])
    ctx.go_above(tcp_xy)
    for moves in range(CORRECTION_MOVES + 1):
        offset = in_hand_offset(ctx)
        wanted = (point[0] - offset[0], point[1] - offset[1])
        left = math.hypot(wanted[0] - tcp_xy[0], wanted[1] - tcp_xy[1])
        if left <= CORRECTION_TOLERANCE or moves == CORRECTION_MOVES:
            break
        tcp_xy = wanted
        ctx.go_above(tcp_xy)
    ctx.phase(workflow.PHASE_APPROACH,
              f'in-hand correction: the vial {1000 * math.hypot(*offset):.2f} mm off the TCP '
              f'({1000 * offset[0]:+.2f}, {1000 * offset[1]:+.2f}) mm; TCP at '
              f'({tcp_xy[0]:.4f}, {tcp_xy[1]:.4f}) m' +
              (f', {1000 * left:.2f} mm left' if left > CORRECTION_TOLERANCE else ''))
    return tcp_xy, offset


def tactile_events(ctx):
    """Return the tactile stop event of the last descent, as a list."""
    event = ctx.port.tactile_event()
    return [event] if event is not None else []


class DigitGrasp:
    """The DIGIT grasp's part of a modality (a mixin before its GuardedModality base): the
    references with the gripper open, the neutral position before the vial moves, and the
    in-hand correction above every point."""

    fingertips = 'digit'
    offset = (0.0, 0.0)     # the last in-hand offset measured (dx, dy) in base_link [m]

    def before_pick(self, ctx):
        """Capture the reference images with the gripper open."""
        capture_reference(ctx)

    def after_grasp(self, ctx):
        """Take the neutral position before the vial moves."""
        set_neutral(ctx)

    def place_above(self, ctx, point):
        """Bring the vial's axis above the point (the in-hand correction)."""
        tcp_xy, self.offset = place_above_corrected(ctx, point, self.offset)
        return tcp_xy


@register
class TactileModality(DigitGrasp, GuardedModality):
    """Visual and tactile feedback (the paper's "Visual & Tactile")."""

    name = 'tactile'

    def prepare_descent(self, ctx):
        """Arm the tactile stop."""
        arm_tactile(ctx)

    def read_events(self, ctx):
        """Return the tactile stop's event."""
        return tactile_events(ctx)
