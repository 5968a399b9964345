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
- In-hand correction ("correct the next trial for in-hand offset through the calibration"):
  ``in_hand_offset`` is the hook and returns no offset here. The tracker reports the contact
  position along the pad in metres through its calibration (``TactileContact.position``); a
  correction maps the change of it since the first neutral onto the pad's horizontal axis in
  base_link (the TCP's y axis for the 2F-85's grip along its x) and returns that, so the TCP
  goes where the vial's axis lands on the point.
"""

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


def tactile_events(ctx):
    """Return the tactile stop event of the last descent, as a list."""
    event = ctx.port.tactile_event()
    return [event] if event is not None else []


@register
class TactileModality(GuardedModality):
    """Visual and tactile feedback (the paper's "Visual & Tactile")."""

    name = 'tactile'
    fingertips = 'digit'

    def before_pick(self, ctx):
        """Capture the reference images with the gripper open."""
        capture_reference(ctx)

    def after_grasp(self, ctx):
        """Take the neutral position before the vial moves."""
        set_neutral(ctx)

    def prepare_descent(self, ctx):
        """Arm the tactile stop."""
        arm_tactile(ctx)

    def read_events(self, ctx):
        """Return the tactile stop's event."""
        return tactile_events(ctx)
