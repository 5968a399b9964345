"""BEYOND THE PAPER: compliant descents in the controller's force mode (issue 13, item 1).

The paper's force method descends in position mode at 20 mm/s and stops when its one-second
FIFO mean says contact: by then a glass vial on a rim carries about 100 N (docs/results.md).
A UR controller has a force mode (URScript ``force_mode``): along the compliant axes the arm
moves so that the sensed force approaches a set one. This modality descends in it, with the
rubber fingertips of the force method and no monitor in the loop:

- above each point, straight down in force mode (``MoveLinear.force_mode_force`` =
  ``compliant.set_force``, 8 N) at the common descent speed to ``compliant.slow_clearance``
  above ``r_z``, then on at ``compliant.speed`` (4 mm/s) to the descent target; the
  controller zeroes its force estimate at rest before each (``zero_ftsensor``), pushes with at
  most the set force, gives way sideways (a vial on a slot's lead-in is pushed into the hole)
  and ends the move itself: at the target (placed), or at rest against the set force
  (``MOVE_STOPPED``: the guarded loop's placed test then says rim or slot);
- the rest is ``guarded``'s loop: the placed test, the search on a rim hit. The search is
  ``compliant.search_strategy`` (hexagonal) at ``compliant.search_spacing`` (2.25 mm): a
  force-mode descent took the vial in from 1.5 mm off a slot's centre 8 times in 8 and from
  1.75 mm 4 in 8 (``bench/force_mode_capture.py``, docs/benchmarks.md), and a triangular lattice
  of 2.25 mm leaves no point farther than 1.30 mm from a slot.

Peak contact force: the set force plus what the last periods' motion adds (12-15 N at 8 N set
and 4 mm/s on the reference rack, measured). The stop is the controller's own, inside its
control loop, so no lockstep with a monitor is needed. On a real UR the urscript backend runs
the controller's ``forceMode`` and ends it from the RTDE samples (README, "Real robot").
"""

from vial_insertion.modalities import tactile
from vial_insertion.modalities.base import register
from vial_insertion.modalities.guarded import GuardedModality


@register
class CompliantModality(GuardedModality):
    """Force-mode descents with the rubber fingertips; the guarded loop's assessment."""

    name = 'compliant'

    def prepare_descent(self, ctx):
        """Nothing to arm: the controller zeroes its own estimate before each descent."""

    def read_events(self, ctx):
        """No monitor stops the descent: no events."""
        return []

    def descend(self, ctx, tcp_xy, point):
        """A force-mode descent (``InsertContext.descend`` with the set force)."""
        c = ctx.config
        return ctx.descend(tcp_xy, guarded=False, acceleration=c.force_descent_acceleration,
                           point=point, force_mode_force=c.compliant_set_force)

    def new_search(self, ctx):
        """The search at the compliant spacing and strategy."""
        c = ctx.config
        return ctx.new_search(spacing=c.compliant_search_spacing,
                              strategy=c.compliant_search_strategy)


@register
class CompliantTactileModality(tactile.DigitGrasp, CompliantModality):
    """BEYOND THE PAPER: force-mode descents with the DIGIT fingertips and their in-hand
    correction (issue 13, item 4: both signals).

    Touch says where the vial sits in the grasp: the tactile references with the gripper open,
    the neutral position before the vial moves, and at rest above each point the paper's
    in-hand correction (``tactile.place_above_corrected``), so the vial's axis, not the TCP,
    is aimed at the point. Force says where it stops: the descent is the compliant one, the
    controller pushing with at most ``compliant.set_force`` and giving way sideways. No stop
    monitor is armed: the gel's own compliance and the force mode's set force bound the load.
    """

    name = 'compliant_tactile'
