"""The paper's force and visual feedback: a guarded descent stopped by the arm's own wrench.

Before every descent, at rest above the point: disarm the force monitor (its FIFO restarts),
let ``force.settle_time`` pass at rest so the FIFO holds only samples of the arm standing still
(the paper: "a FIFO buffer with length equal to one second of data from the sensor while the
robotic arm is stationary"), then arm it, which zeroes on that FIFO. The static value "varies
with robot pose and payload", so it is taken afresh above every point. The descent runs at
the common speed and the lower ``force.descent_acceleration`` ("low acceleration values reduce
jerk forces lowering extraneous noise in the force sensor"); the rest is ``guarded``'s loop.
"""

from vial_insertion import workflow
from vial_insertion.force_logic import WAIT_AT_REST
from vial_insertion.modalities.base import register
from vial_insertion.modalities.guarded import GuardedModality


# Times arming is asked again after a refusal that more rest cures (WAIT_AT_REST): samples
# lost while the monitor was disarmed on a loaded host (seen: "FIFO has a 0.184 s gap between
# samples" at real-time factor 0 beside nothing but the graph) leave a gap that one more
# settle time at rest takes out of the one-second FIFO.
ARM_RETRIES = 2


def zero_and_arm_force(ctx):
    """Restart the force monitor's FIFO, wait at rest, zero and arm it; abort if refused.

    A refusal that says to wait at rest (the FIFO not full, or with a gap) is asked again
    after a fresh FIFO and settle time, up to ARM_RETRIES times; any other refusal aborts.
    """
    port = ctx.port
    answer = None
    for _ in range(1 + ARM_RETRIES):
        ctx.phase(workflow.PHASE_ZERO,
                  f'zeroing the force monitor on {ctx.config.force_settle_time:g} s at rest'
                  + (f' (again: {answer.message})' if answer is not None else ''))
        port.disarm_force()
        port.wait(ctx.config.force_settle_time)
        ctx.check()
        answer = port.arm_force()
        if answer.success or WAIT_AT_REST not in answer.message:
            break
    if not answer.success:
        ctx.abort(workflow.FAILURE_ERROR, f'the force monitor refused to arm: {answer.message}')
    ctx.armed('force', port.disarm_force)


def force_events(ctx):
    """Return the force monitor's stop event of the last descent, as a list."""
    event = ctx.port.force_event()
    return [event] if event is not None else []


@register
class ForceModality(GuardedModality):
    """Visual and force feedback (the paper's "Visual & Force Feedback")."""

    name = 'force'

    def descent_acceleration(self, ctx):
        """Return the force method's lower acceleration."""
        return ctx.config.force_descent_acceleration

    def prepare_descent(self, ctx):
        """Zero and arm the force monitor at rest."""
        zero_and_arm_force(ctx)

    def read_events(self, ctx):
        """Return the force monitor's event."""
        return force_events(ctx)
