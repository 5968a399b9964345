"""The paper's visual baseline: a second, closer image, then one blind descent and release.

From over the target: lower the camera to ``visual.close_up_distance`` above the rack, its
optical centre straight above the first target (the camera sits beside the gripper); image
again with ``refine=True`` (the detector takes "the closest insertion point to the centre of
the new image"); align the vial with the revised point at the approach height; move "directly
down the z axis until it is below the rack height" (unguarded: the baseline has no stop
signal) and release. One attempt, no failure detection: a vial on the rim is released there,
which is the baseline's failure. The one exception is the workflow's release rule: a descent
the arm itself ended above the rack top (a jam, a protective stop) is not released, as the
vial would be dropped, and ends as 'rim' with the vial kept.
"""

from vial_insertion import workflow
from vial_insertion.modalities.base import Modality, register


@register
class VisualModality(Modality):
    """The single-modality visual baseline."""

    name = 'visual'

    def insert(self, ctx):
        """Close-up, refine, one blind descent; return the InsertOutcome."""
        ctx.phase(workflow.PHASE_CLOSE_UP, 'lowering the camera over the target')
        ctx.move_to(ctx.close_up_position(ctx.target[:2]), 'to the close-up')
        ctx.phase(workflow.PHASE_REFINE, 'imaging again, close up')
        detection = ctx.detect(refine=True)
        revised = tuple(float(v) for v in detection.target)
        ctx.refined_target = revised
        ctx.phase(workflow.PHASE_REFINE,
                  f'revised target ({revised[0]:.4f}, {revised[1]:.4f}) m, moved '
                  f'{1000 * _distance(revised, ctx.aim_reference):.1f} mm')
        # A learned offset (zero in the paper) is the close-up's own: measured from it.
        aim = ctx.aimed(revised)
        descent = ctx.descend(aim[:2], guarded=False,
                              acceleration=ctx.config.descent_acceleration)
        if descent.placed:
            return workflow.InsertOutcome(release=True, blind=True,
                                          message='blind release below the rack height')
        name = workflow.MOVE_ERROR_NAMES.get(descent.outcome.error, descent.outcome.error)
        return workflow.InsertOutcome(
            release=False, failure_reason=workflow.FAILURE_RIM,
            message=f'the descent ended ({name}) at GRIP_z {descent.grip_z:.4f} m, above the '
            'rack height: not released where the vial would fall')


def _distance(a, b):
    return ((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2) ** 0.5
