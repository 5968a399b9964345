"""Both stop signals at once: BEYOND THE PAPER (its proposed future work).

The tactile set-up (references before the pick, neutral after the grasp and before every later
descent, the in-hand correction above every point) and the force zeroing at rest both run
before each descent; both monitors are armed,
and whichever sees the contact first stops the arm. The descent uses the force method's lower
acceleration, as the force monitor is watching it. The assessment and the search are
``guarded``'s, unchanged. (A later issue deepens the fusion; this is the plain union.)
"""

from vial_insertion.modalities import force, tactile
from vial_insertion.modalities.base import register
from vial_insertion.modalities.guarded import GuardedModality


@register
class ForceTactileModality(tactile.DigitGrasp, GuardedModality):
    """Force and tactile stops armed together."""

    name = 'force_tactile'

    def descent_acceleration(self, ctx):
        """Return the force method's lower acceleration."""
        return ctx.config.force_descent_acceleration

    def prepare_descent(self, ctx):
        """Zero and arm the force monitor, then arm the tactile stop."""
        force.zero_and_arm_force(ctx)
        tactile.arm_tactile(ctx)

    def read_events(self, ctx):
        """Return the events of both monitors."""
        return force.force_events(ctx) + tactile.tactile_events(ctx)
