"""What the guarded methods share: descend until a monitor stops the arm, assess, search.

The paper's force and tactile methods differ only in their stop signal ("the position is
assessed using the same method as the previous force feedback modality"), so the loop is
written once, here, and each method supplies its monitors::

    point = r, the detected target
    repeat:
        no attempt left                     -> 'search_exhausted', the vial kept
        above point (straight up first, then over; ``place_above``), arm the monitor(s) at rest
        guarded descent to the descent target, at the common descent speed and the method's
            acceleration; then disarm and read the stop events
        reached the target, nothing stopped -> nothing resisted below the rack top: release
        stopped by a sensor fault only     -> 'error', the vial kept (no contact: no search)
        stopped, placed test passes        -> release (the paper: "thus must be in the slot")
        stopped, placed test fails         -> on the rim: the search's next point
                                              (none left: 'search_exhausted', the vial kept)
        blocked (the arm could not go on)   -> assessed as a stop
        ended otherwise (unreachable, ...)  -> 'error', the vial kept

A stop with no event at all (the arm was stopped by someone else) is assessed like a contact:
either outcome of the placed test is safe (a release below the rack top, or a search). So is
a descent the arm could not finish (``MOVE_TRACKING``: blocked short of its goal, as the UR's
own protective stop): measured in the DIGIT cell, a vial that went into the slot but rubs its
wall at 10 N, too little to slip in the gel, held the arm 0.1 mm short of the descent target;
it is inside the slot, and the placed test says so.

The search (``InsertContext.new_search``) is the paper's envelope around ``r`` within the
detection's bounds; every descent's point counts as tried, and its stop height goes with
it (``mark_stop``: the ``stop_height`` search reads it, a lattice does not).
``place_above`` is the hook for correcting a descent for where the vial sits in the grasp:
it brings the TCP above the point and returns the TCP's ``(x, y)`` for the descent; by
default the point itself. The tactile methods (``tactile.place_above_corrected``) measure the
vial there and move the TCP so that the vial's axis, not the TCP, is above the point.
"""

from vial_insertion import workflow
from vial_insertion.modalities.base import Modality


class GuardedModality(Modality):
    """The descend, assess, search loop; subclasses arm their monitors and read their events."""

    def descent_acceleration(self, ctx):
        """Return the descents' acceleration (m/s^2): the common one by default."""
        return ctx.config.descent_acceleration

    def prepare_descent(self, ctx):
        """Arm the monitor(s) with the arm at rest above the next point (``ctx.armed``)."""
        raise NotImplementedError

    def read_events(self, ctx):
        """Return the stop events of the descent just made (a list of workflow.StopEvent)."""
        raise NotImplementedError

    def descend(self, ctx, tcp_xy, point):
        """Make the descent (an attempt) onto ``point`` with the TCP above ``tcp_xy``; return
        the ``workflow.Descent``. A guarded descent by default, with the monitors armed."""
        return ctx.descend(tcp_xy, guarded=True, acceleration=self.descent_acceleration(ctx),
                           point=point)

    def new_search(self, ctx):
        """Return the search after the first rim hit: ``ctx.new_search()`` by default."""
        return ctx.new_search()

    def place_above(self, ctx, point):
        """Bring the TCP to the approach height for a descent onto ``point``; return its xy.

        The hook for the paper's in-hand correction; no correction by default: the TCP goes
        above the point.
        """
        ctx.go_above(point)
        return point

    def insert(self, ctx):
        """Run the loop of the module docstring; return the InsertOutcome."""
        point = (ctx.target[0], ctx.target[1])
        search = None
        while True:
            if ctx.attempts >= ctx.max_attempts:
                return workflow.InsertOutcome(
                    release=False, failure_reason=workflow.FAILURE_SEARCH_EXHAUSTED,
                    message=f'on the rim after {ctx.attempts} attempts, the attempt limit')
            tcp_xy = self.place_above(ctx, point)
            self.prepare_descent(ctx)
            descent = self.descend(ctx, tcp_xy, point)
            ctx.disarm_all()
            events = list(self.read_events(ctx))
            ctx.note_events(events)
            verdict = self._assess(ctx, descent, events)
            if verdict is not None:
                return verdict
            if search is None:
                search = self.new_search(ctx)
            search.mark_stop(point, descent.grip_z)
            nxt = search.next_point()
            if nxt is None:
                return workflow.InsertOutcome(
                    release=False, failure_reason=workflow.FAILURE_SEARCH_EXHAUSTED,
                    message=f'on the rim after {ctx.attempts} attempts: the search left its '
                    'bounds')
            point = (nxt.x, nxt.y)
            ctx.phase(workflow.PHASE_SEARCH,
                      f'on the rim at GRIP_z {descent.grip_z:.4f} m; next point '
                      f'({point[0]:.4f}, {point[1]:.4f}) m, envelope {nxt.envelope}')

    def _assess(self, ctx, descent, events):
        """Return the InsertOutcome of a placed or failed descent, None on the rim."""
        # With no monitor's event, the move's own account (a force-mode descent at rest says
        # how far above its goal and how far it gave sideways).
        reasons = ', '.join(sorted({e.reason for e in events})) or \
            (descent.outcome.message if descent.stopped and descent.outcome.message
             else 'no event')
        if descent.reached:
            ctx.phase(workflow.PHASE_ASSESS, 'reached the descent target: placed')
            return workflow.InsertOutcome(release=True,
                                          message='placed: nothing stopped the descent')
        if descent.blocked:
            reasons = f'{reasons}; arm blocked: {descent.outcome.message}'
        elif not descent.stopped:
            name = workflow.MOVE_ERROR_NAMES.get(descent.outcome.error, descent.outcome.error)
            ctx.abort(workflow.FAILURE_ERROR, f'the guarded descent ended with {name}: '
                      f'{descent.outcome.message}')
        if events and not any(e.reason in workflow.CONTACT_EVENTS for e in events):
            ctx.abort(workflow.FAILURE_ERROR,
                      f'a monitor stopped the descent on a sensor fault ({reasons}): '
                      + '; '.join(e.message for e in events if e.message))
        placed = descent.placed
        ctx.phase(workflow.PHASE_ASSESS, f'stopped ({reasons}) at GRIP_z {descent.grip_z:.4f} '
                  f'm: {"placed" if placed else "on the rim"}')
        if placed:
            return workflow.InsertOutcome(
                release=True, message=f'placed: stopped ({reasons}) below the rack top')
        return None
