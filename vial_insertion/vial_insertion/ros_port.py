"""The workflow's CellPort bound to the ROS graph: what the orchestrator node runs a trial on.

``RosCellPort`` implements ``workflow.CellPort`` with the graph's interfaces (DESIGN section 4):

- motion: the ``/ur5/move_linear`` action; ``/ur5/gripper``; the TCP from ``/ur5/tcp_pose``
  and the finger opening from ``/joint_states`` (``finger_width``);
- sensing: ``/rack_detector/detect``, ``/search_planner/plan``;
- monitors: ``/force_monitor/arm`` (SetBool; arming zeroes on the monitor's FIFO) and its
  events on ``/force_monitor/contact``; ``/digit_tracker/{capture_reference,set_neutral,arm}``
  and the tracker's stop events on ``/digit_tracker/contact``; the vial's calibrated in-hand
  position from ``/tactile/contact`` (``tactile_position``);
- truth: ``/sim/truth`` (simulation only; ``truth()`` is None when ``use_truth`` is off), of
  the scene ``scene()`` pinned at the trial's start through ``/sim/scene``;
- time: the node clock (``/clock`` with ``use_sim_time``).

Held time (simulation, ``hold``): from ``begin`` to ``end`` the port holds the simulated cell
(``/sim/hold``), so that simulated time passes only inside a move, a gripper command or a
``/sim/advance``. Whatever needs time to pass is then asked for in simulated terms: ``wait``
advances its seconds; the DIGIT captures advance until the tracker, acknowledging their frames
in lockstep, releases time on the frame that completes them; ``tactile_position`` advances one
DIGIT frame at a time until it has its frames. What the trial does between those steps, and
the middleware's latency, take no simulated time, so a trial lands at the same simulated
times, draws the same noise and meets the same outcome on any host and at any real-time
factor (issue 15). Where ``/sim/hold`` is not served (a real cell) time is the world's.

Every call blocks the calling thread (the trial's, an action or service callback) on futures
that the node's other executor threads complete, so the node must spin in a
multi-threaded executor with its callbacks in reentrant groups. Wall-clock limits turn a graph
that does not answer into ``workflow.PortTimeout``; a missing service, a rejected goal or a
refusal into ``workflow.PortError`` with the reason; the workflow ends the trial with it.

Stop events: a monitor publishes its event after ``/ur5/stop`` has answered, so the move's
result (ERROR_STOPPED) can reach this node before the event. After a stopped guarded move the
port therefore waits up to ``event_timeout`` for the event of each armed monitor before it
answers ``force_event()`` / ``tactile_event()`` with None (a stop nobody explains is assessed
like a contact by the workflow).
"""

import collections
import math
import threading
import time

import numpy as np
from vial_common.action_client import SafeActionClient
from vial_common.polled import PolledSubscription
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy

from geometry_msgs.msg import Point, Pose, PoseStamped
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger
from vial_msgs.action import MoveLinear
from vial_msgs.msg import ContactEvent, SceneTruth, TactileContact
from vial_msgs.srv import AdvanceTime, DetectRack, GetScene, Gripper, PlanSearch

from vial_common import transforms
from vial_insertion import workflow
from vial_insertion.search import SearchPoint

EVENT_NAMES = {
    ContactEvent.REASON_FORCE_DEVIATION: workflow.EVENT_FORCE,
    ContactEvent.REASON_SENSOR_SILENT: workflow.EVENT_SILENT,
    ContactEvent.REASON_SENSOR_INVALID: workflow.EVENT_INVALID,
    ContactEvent.REASON_TACTILE_DEVIATION: workflow.EVENT_TACTILE,
}

# Services every trial needs, and the extra ones of each monitor (for the start-up report and
# the per-goal check).
COMMON_SERVICES = ('/ur5/gripper', '/rack_detector/detect')
FORCE_SERVICES = ('/force_monitor/arm',)
TACTILE_SERVICES = ('/digit_tracker/capture_reference', '/digit_tracker/set_neutral',
                    '/digit_tracker/arm')
PLANNER_SERVICES = ('/search_planner/plan',)
MOVE_ACTION = '/ur5/move_linear'
TRACKER = 'digit_tracker'   # the lockstep monitor that releases held time after a capture
POLL_PERIOD = 0.002         # [s wall] between looks at a polled subscription while waiting
CONTACT_HISTORY = 64        # /tactile/contact messages kept (both sensors, about 0.5 s at 60 Hz)


def _unusable(contact):
    """Say why a TactileContact gives no calibrated in-hand position."""
    if contact.status != TactileContact.STATUS_OK:
        return contact.message or f'status {contact.status}'
    if not contact.in_contact:
        return 'no contact'
    if not contact.calibrated:
        return 'not calibrated (run vial_calibrate_tactile, or load a calibration_file)'
    return f'position {contact.position}'


def in_hand_position(contacts, frames):
    """Return the mean calibrated ``position`` of the first ``frames`` usable contacts, or None.

    ``contacts``: TactileContact messages, taken in order of stamp, then sensor (not of
    arrival: two sensors' frames of one tick come in either order). Usable: status OK, in
    contact, calibrated, a finite position. None while fewer than ``frames`` are usable and
    fewer than ``4 * frames`` messages came; PortError, with each sensor's reason, when that
    many came and none was usable.
    """
    contacts = sorted(contacts, key=lambda m: (seconds_of(m.header.stamp), m.sensor))
    usable = [m for m in contacts if m.status == TactileContact.STATUS_OK
              and m.in_contact and m.calibrated and math.isfinite(m.position)]
    if len(usable) >= frames:
        return sum(m.position for m in usable[:frames]) / frames
    if len(contacts) >= 4 * frames and not usable:
        newest = {m.sensor: m for m in contacts}     # each sensor's newest message
        raise workflow.PortError(
            'no calibrated in-hand position on /tactile/contact: ' +
            '; '.join(f'{name}: {_unusable(m)}' for name, m in sorted(newest.items())))
    return None


def seconds_of(stamp):
    """Return a builtin_interfaces/Time in seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def matrix_of(pose, what='a pose'):
    """Return the 4x4 matrix of a geometry_msgs/Pose; PortError on NaN or a zero quaternion.

    A bad pose from the graph ends the trial with an error, never a move computed from it.
    """
    p = (pose.position.x, pose.position.y, pose.position.z)
    q = np.array([pose.orientation.w, pose.orientation.x, pose.orientation.y,
                  pose.orientation.z], dtype=float)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))) or np.linalg.norm(q) < 1e-6:
        raise workflow.PortError(f'{what} is not a valid pose: position {p}, quaternion '
                                 f'(w, x, y, z) {tuple(q)}')
    return transforms.pose_to_matrix(np.array(p), q / np.linalg.norm(q))


def pose_of(T):
    """Return the geometry_msgs/Pose of a 4x4 matrix."""
    p, q = transforms.matrix_to_pose(np.asarray(T, dtype=float))
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in p)
    o = pose.orientation
    o.w, o.x, o.y, o.z = (float(v) for v in q)
    return pose


def truth_of_scene(msg, now, scene):
    """Whether a SceneTruth may be used at node time ``now`` [s] in a trial on ``scene``.

    ``scene``: (seed, stamp [s]) of the bridge's answer to ``/sim/scene`` at the trial's
    start, or None. True: use it; False: too old, wait for a newer one. A message of another
    seed stamped after the scene was pinned means the scene was reset under the trial:
    ``workflow.PortError``, never a trial judged from another scene's truth.

    Why the pin: under load this node's clock can lag ``/clock``, and a truth published just
    before the reset that began this trial's scene is then "no older than the call" and of the
    previous scene (seen: a trial labelled with the previous seed). The answer to a call made
    after the reset was answered is stamped after it: anything older is of a scene before.
    """
    stamp = seconds_of(msg.header.stamp)
    if scene is None:
        return stamp >= now - 1e-9
    seed, since = scene
    if stamp < max(now, since) - 1e-9:
        return False
    if int(msg.seed) != int(seed):
        raise workflow.PortError(f'/sim/truth is of the scene of seed {msg.seed}, not of '
                                 f"this trial's (seed {seed}): the scene was reset under the "
                                 'trial')
    return True


class _Events:
    """Stop events of one monitor since it was last armed."""

    def __init__(self):
        self.items = []
        self.armed_at = None    # node clock [s] when the port last armed the monitor
        self.armed = False


class RosCellPort:
    """``workflow.CellPort`` over the ROS graph, for one node (see the module docstring)."""

    def __init__(self, node, use_truth=True, service_timeout=30.0, move_timeout=300.0,
                 event_timeout=2.0, state_timeout=10.0, hold=True):
        """Create the clients and subscriptions on ``node``.

        Args:
            node: the rclpy node (spun by a multi-threaded executor elsewhere).
            use_truth: read ``/sim/truth`` (simulation); False on a real robot.
            service_timeout: longest wait for a service answer [s wall].
            move_timeout: longest wait for a linear move's result [s wall].
            event_timeout: after a stopped guarded move, longest wait for a monitor's event
                [s wall].
            state_timeout: longest wait for a fresh TCP pose, finger opening or truth [s wall].
            hold: hold simulated time from ``begin`` to ``end`` where ``/sim/hold`` is served
                (simulation; the module docstring).

        """
        self._node = node
        self._use_truth = use_truth
        self._service_timeout = service_timeout
        self._move_timeout = move_timeout
        self._event_timeout = event_timeout
        self._state_timeout = state_timeout
        self._cond = threading.Condition()
        self._latest = {}
        self._events = {'force': _Events(), 'tactile': _Events()}
        self._last_stopped = False
        self._feedback = None
        self._cancelled = None
        self._scene = None           # (seed, stamp) of this trial's scene, from /sim/scene
        self._hold = bool(hold) and use_truth
        self._holding = False        # this trial holds simulated time
        group = ReentrantCallbackGroup()
        self._move = SafeActionClient(node, MoveLinear, MOVE_ACTION, callback_group=group)
        self._clients = {}
        for name, srv in (('/ur5/gripper', Gripper), ('/rack_detector/detect', DetectRack),
                          ('/search_planner/plan', PlanSearch),
                          ('/force_monitor/arm', SetBool),
                          ('/digit_tracker/capture_reference', Trigger),
                          ('/digit_tracker/set_neutral', Trigger),
                          ('/digit_tracker/arm', SetBool), ('/sim/scene', GetScene),
                          ('/sim/hold', SetBool), ('/sim/advance', AdvanceTime)):
            if name.startswith('/sim/') and not use_truth:
                continue            # the simulated cell's, absent on a real one
            self._clients[name] = node.create_client(srv, name, callback_group=group)
        # The 125 Hz arm state is read when a step asks for it (vial_common.polled) instead
        # of 250 callbacks a simulated second. /joint_states keeps ten: another publisher's
        # samples (without finger_width) may come between the bridge's.
        self._polled = {
            'tcp': (PolledSubscription(node, PoseStamped, '/ur5/tcp_pose', depth=1), None),
            'joints': (PolledSubscription(node, JointState, '/joint_states', depth=10),
                       lambda m: 'finger_width' in m.name),
            # The simulation's truth (25 Hz, latched) likewise.
            'truth': (PolledSubscription(node, SceneTruth, '/sim/truth', depth=1,
                                         durability=QoSDurabilityPolicy.TRANSIENT_LOCAL),
                      None)}
        events = QoSProfile(depth=20, reliability=QoSReliabilityPolicy.RELIABLE)
        node.create_subscription(ContactEvent, '/force_monitor/contact',
                                 lambda m: self._on_event('force', m), events,
                                 callback_group=group)
        node.create_subscription(ContactEvent, '/digit_tracker/contact',
                                 lambda m: self._on_event('tactile', m), events,
                                 callback_group=group)
        # The newest frames' contacts, for tactile_position (only the DIGIT system has them),
        # read when it asks (vial_common.polled): 120 a simulated second, each a callback
        # through the executor, had made this node's CPU twice that of a force trial's.
        self._contacts = collections.deque(maxlen=CONTACT_HISTORY)
        self._contact_sub = PolledSubscription(node, TactileContact, '/tactile/contact',
                                               depth=CONTACT_HISTORY)

    # Graph state -----------------------------------------------------------------------

    def missing(self, services):
        """Return the names among ``services`` (and the move action) not served now."""
        missing = [] if self._move.server_is_ready() else [MOVE_ACTION]
        missing += [name for name in services if not self._clients[name].service_is_ready()]
        with self._cond:
            self._poll('truth')
        if self._use_truth and 'truth' not in self._latest:
            missing.append('/sim/truth (no message yet)')
        return missing

    def begin(self, feedback, cancelled):
        """Start a trial: ``feedback(phase, attempt, message)``, ``cancelled() -> bool``; hold
        simulated time (``hold``, where served; PortError when the bridge refuses)."""
        self._feedback = feedback
        self._cancelled = cancelled
        self._last_stopped = False
        self._scene = None
        for events in self._events.values():
            events.items, events.armed_at, events.armed = [], None, False
        self._holding = False
        if '/sim/hold' not in self._clients:
            return                  # a real cell: time is the world's
        if not self._clients['/sim/hold'].service_is_ready():
            if self._hold:
                self._node.get_logger().warning(
                    '/sim/hold is not served: simulated time runs free during this trial, '
                    'and its outcome may depend on the host')
            return
        # Not holding, time runs free even where a held reset left it held.
        self._set_hold(self._hold)

    def end(self):
        """End a trial: let simulated time run free again (where it was held)."""
        if self._holding:
            self._set_hold(False)

    def _set_hold(self, on):
        response = self._call('/sim/hold', SetBool.Request(data=on))
        if not response.success:
            raise workflow.PortError(f'/sim/hold refused: {response.message}')
        self._holding = on

    def _advance(self, seconds=0.0, digit_frames=0, until_released_by=''):
        """Let held time run on (``/sim/advance``) and return the AdvanceTime answer; a
        refusal or a timeout is a PortError."""
        response = self._call('/sim/advance', AdvanceTime.Request(
            seconds=float(seconds), digit_frames=int(digit_frames),
            until_released_by=until_released_by, timeout=float(self._service_timeout)))
        if not response.success:
            raise workflow.PortError(f'/sim/advance: {response.message}')
        return response

    def _call_advancing(self, name, request):
        """Call a DIGIT tracker service that needs frames while time is held: held time runs
        on until the tracker releases it on the frame that completes the capture."""
        client, future, done = self._send(name, request)
        try:
            # A capture the tracker refuses never arms it: the advance then refuses too,
            # after the bridge's guard_wait, having let no time pass.
            advanced = self._call('/sim/advance', AdvanceTime.Request(
                until_released_by=TRACKER, timeout=float(self._service_timeout)))
        except workflow.PortError:
            client.remove_pending_request(future)
            raise
        response = self._answer(name, client, future, done)
        if response.success and not advanced.success:
            self._node.get_logger().warning(
                f'{name} succeeded but held time did not run for it: {advanced.message}')
        return response

    def scene(self):
        """Pin this trial's scene (simulation): its truth now, from ``/sim/scene``.

        Every later ``truth_msg`` of the trial is of this scene, stamped no earlier than this
        answer (``truth_of_scene``). PortError / PortTimeout when the bridge does not answer.
        """
        msg = self._call('/sim/scene', GetScene.Request()).truth
        self._scene = (int(msg.seed), seconds_of(msg.header.stamp))
        with self._cond:
            self._poll('truth')
            latest = self._latest.get('truth')
            if latest is None or seconds_of(latest.header.stamp) < self._scene[1]:
                self._store('truth', msg)     # no need to wait for the topic's next one
        return msg

    @property
    def use_truth(self):
        """Return True when trials are judged from /sim/truth."""
        return self._use_truth

    def truth_msg(self):
        """Return the SceneTruth message no older than the call, of the trial's scene once
        ``scene`` pinned it (PortTimeout when none comes; PortError from another scene)."""
        return self._fresh('truth', '/sim/truth',
                           lambda msg, now: truth_of_scene(msg, now, self._scene))

    def _store(self, key, msg):
        with self._cond:
            self._latest[key] = msg
            self._cond.notify_all()

    def _poll(self, key):
        """Store the newest usable sample a polled subscription received (if ``key`` is one)."""
        if key not in self._polled:
            return False
        subscription, usable = self._polled[key]
        taken = [m for m in subscription.take() if usable is None or usable(m)]
        if taken:
            self._store(key, taken[-1])
        return True

    def _on_event(self, monitor, msg):
        with self._cond:
            self._events[monitor].items.append(msg)
            self._cond.notify_all()

    def _fresh(self, key, what, accept=None):
        """Return the newest ``key`` message stamped at or after the node clock of the call
        (or that ``accept(msg, now)`` takes)."""
        now = self.now()
        deadline = time.monotonic() + self._state_timeout
        with self._cond:
            while True:
                polled = self._poll(key)
                msg = self._latest.get(key)
                if msg is not None and (
                        accept(msg, now) if accept is not None
                        else seconds_of(msg.header.stamp) >= now - 1e-9):
                    return msg
                left = deadline - time.monotonic()
                if left <= 0.0:
                    raise workflow.PortTimeout(
                        f'no {what} newer than t = {now:.3f} s within {self._state_timeout:g} '
                        's' + ('' if msg is not None else ' (none received at all)'))
                # A polled sample wakes nothing: look again every 2 ms (a quarter tick).
                self._cond.wait(min(left, POLL_PERIOD if polled else 0.05))

    # CellPort: time and state ----------------------------------------------------------

    def now(self):
        """Return the node clock in seconds (simulated time under use_sim_time)."""
        return self._node.get_clock().now().nanoseconds * 1e-9

    def wait(self, seconds):
        """Let ``seconds`` of the node clock pass (the arm is at rest)."""
        if self._holding:
            if seconds > 0.0:       # nothing to pass is no condition to the bridge
                self._advance(seconds=seconds)
            return
        end = self.now() + seconds
        # The clock may run slower than the wall (a loaded host): allow ten times as long.
        deadline = time.monotonic() + 10.0 * seconds + self._state_timeout
        while self.now() < end:
            if time.monotonic() > deadline:
                raise workflow.PortTimeout(f'the clock did not advance {seconds:g} s (is '
                                           '/clock published?)')
            time.sleep(0.002)

    def tcp(self):
        """Return the TCP pose (4x4) of a sample no older than the call."""
        return matrix_of(self._fresh('tcp', '/ur5/tcp_pose sample').pose, '/ur5/tcp_pose')

    def grasp_width(self):
        """Return the finger opening (m) of a /joint_states sample no older than the call."""
        msg = self._fresh('joints', '/joint_states sample with finger_width')
        return float(msg.position[list(msg.name).index('finger_width')])

    def truth(self):
        """Return the simulation's truth no older than the call; None without truth."""
        if not self._use_truth:
            return None
        msg = self.truth_msg()
        names = workflow.VIAL_STATES
        state = names[msg.vial_state] if msg.vial_state < len(names) else \
            f'unknown ({msg.vial_state})'
        return workflow.Truth(
            slot_centres=tuple((p.x, p.y, p.z) for p in msg.slot_centres),
            slot_occupied=tuple(bool(v) for v in msg.slot_occupied),
            vial_state=state, vial_slot=int(msg.vial_slot),
            peak_contact_force=float(msg.peak_contact_force))

    # CellPort: calls -------------------------------------------------------------------

    def _call(self, name, request):
        return self._answer(name, *self._send(name, request))

    def _send(self, name, request):
        """Send a service request; return (client, future, the event its answer sets)."""
        client = self._clients[name]
        if not client.service_is_ready() and not client.wait_for_service(timeout_sec=2.0):
            raise workflow.PortError(f'{name} is not available (is its node running?)')
        done = threading.Event()
        future = client.call_async(request)
        future.add_done_callback(lambda _: done.set())
        return client, future, done

    def _answer(self, name, client, future, done):
        """Wait for the answer of ``_send``; PortTimeout / PortError when none comes."""
        if not done.wait(self._service_timeout):
            client.remove_pending_request(future)
            raise workflow.PortTimeout(f'{name} did not answer within '
                                       f'{self._service_timeout:g} s')
        response = future.result()
        if response is None:
            raise workflow.PortError(f'{name} failed: {future.exception()!r}')
        return response

    def move(self, target, speed, acceleration, guarded, force_mode_force=0.0):
        """Send a MoveLinear goal and wait for its end; cancel it when the trial is cancelled.

        ``force_mode_force`` > 0: the goal is a force-mode descent (MoveLinear's field).
        """
        if not self._move.server_is_ready() and not self._move.wait_for_server(timeout_sec=2.0):
            raise workflow.PortError(f'{MOVE_ACTION} is not available (is ur5_bridge running?)')
        goal = MoveLinear.Goal(target=pose_of(target), speed=float(speed),
                               acceleration=float(acceleration), guarded=bool(guarded),
                               force_mode_force=float(force_mode_force))
        sent = threading.Event()
        future = self._move.send_goal_async(goal)
        future.add_done_callback(lambda _: sent.set())
        if not sent.wait(self._service_timeout):
            raise workflow.PortTimeout(f'{MOVE_ACTION} did not answer the goal within '
                                       f'{self._service_timeout:g} s')
        handle = future.result()
        if handle is None or not handle.accepted:
            raise workflow.PortError(f'{MOVE_ACTION} rejected the goal (another move running?)')
        finished = threading.Event()
        result_future = handle.get_result_async()
        result_future.add_done_callback(lambda _: finished.set())
        deadline = time.monotonic() + self._move_timeout
        cancel_sent = False
        while not finished.wait(0.02):
            if not cancel_sent and self._cancelled is not None and self._cancelled():
                handle.cancel_goal_async()
                cancel_sent = True
            if time.monotonic() > deadline:
                handle.cancel_goal_async()
                raise workflow.PortTimeout(f'the move did not end within '
                                           f'{self._move_timeout:g} s: cancelled')
        result = result_future.result().result
        error = int(result.error_code)
        self._last_stopped = guarded and error == workflow.MOVE_STOPPED
        final = matrix_of(result.final_pose, "the move's final pose")
        return workflow.MoveOutcome(error=error, final_pose=final, message=result.message)

    def gripper(self, command, width, force):
        """Command the gripper through /ur5/gripper."""
        response = self._call('/ur5/gripper', Gripper.Request(
            command=int(command), width=float(width), speed=0.0, force=float(force)))
        return workflow.GripperOutcome(success=response.success, width=float(response.width),
                                       object_detected=response.object_detected,
                                       message=response.message)

    def detect(self, refine):
        """Call /rack_detector/detect (an image taken after the call)."""
        response = self._call('/rack_detector/detect', DetectRack.Request(refine=bool(refine)))
        d = response.detection
        if not response.success:
            return workflow.Detection(success=False, message=response.message)
        return workflow.Detection(
            success=True, message=response.message,
            target=(d.target.x, d.target.y, d.target.z), bound_width=d.bound_width,
            bound_height=d.bound_height, slot_spacing=d.slot_spacing,
            rack_height=d.rack_height)

    def plan_search(self, target, bound_width, bound_height, spacing, strategy, tried,
                    max_points):
        """Call /search_planner/plan; a refusal is a PortError."""
        request = PlanSearch.Request(
            target=Point(x=float(target[0]), y=float(target[1]),
                         z=float(target[2]) if len(target) > 2 else 0.0),
            bound_width=float(bound_width), bound_height=float(bound_height),
            spacing=float(spacing), strategy=strategy,
            tried=[Point(x=float(p[0]), y=float(p[1]), z=0.0) for p in tried],
            max_points=int(max_points))
        response = self._call('/search_planner/plan', request)
        if not response.success:
            raise workflow.PortError(f'/search_planner/plan refused: {response.message}')
        # The planner's answer carries positions and envelopes; the lattice indices are
        # not needed by the workflow.
        return [SearchPoint(x=p.x, y=p.y, e_x=0, e_y=0, envelope=int(e))
                for p, e in zip(response.points, response.envelope)]

    def _set_monitor(self, monitor, name, armed):
        events = self._events[monitor]
        if armed:
            with self._cond:
                events.items = []
                events.armed_at = self.now()
        response = self._call(name, SetBool.Request(data=armed))
        events.armed = armed and response.success
        return workflow.ServiceOutcome(success=response.success, message=response.message)

    def arm_force(self):
        """Arm the force monitor (it zeroes on its FIFO first)."""
        return self._set_monitor('force', '/force_monitor/arm', True)

    def disarm_force(self):
        """Disarm the force monitor."""
        return self._set_monitor('force', '/force_monitor/arm', False)

    def arm_tactile(self):
        """Arm the tactile stop."""
        return self._set_monitor('tactile', '/digit_tracker/arm', True)

    def disarm_tactile(self):
        """Disarm the tactile stop."""
        return self._set_monitor('tactile', '/digit_tracker/arm', False)

    def tactile_reference(self):
        """Capture the DIGIT reference images."""
        name = '/digit_tracker/capture_reference'
        response = (self._call_advancing(name, Trigger.Request()) if self._holding
                    else self._call(name, Trigger.Request()))
        return workflow.ServiceOutcome(success=response.success, message=response.message)

    def tactile_neutral(self):
        """Take the neutral contact position."""
        name = '/digit_tracker/set_neutral'
        if self._holding:
            # The tracker judges contact on a frame stamped at or after the request: one
            # frame on, held on its tick, is that frame for every sensor.
            self._advance(digit_frames=1)
            response = self._call_advancing(name, Trigger.Request())
        else:
            response = self._call(name, Trigger.Request())
        return workflow.ServiceOutcome(success=response.success, message=response.message)

    def tactile_position(self, frames=3):
        """Return the vial's in-hand position along the pad (m), through the calibration.

        The mean ``position`` of the next ``frames`` frames (stamped at or after the node clock
        of the call) of a calibrated sensor in contact, on ``/tactile/contact``
        (``in_hand_position``). PortError when frames come and none of them is calibrated and in
        contact (with each sensor's reason), PortTimeout when none come within
        ``service_timeout``.
        """
        since = self.now() - 1e-9
        deadline = time.monotonic() + self._service_timeout
        if self._holding:
            return self._held_position(since, frames, deadline)
        with self._cond:
            while True:
                self._contacts.extend(self._contact_sub.take())
                fresh = [m for m in self._contacts if seconds_of(m.header.stamp) >= since]
                position = in_hand_position(fresh, frames)
                if position is not None:
                    return position
                left = deadline - time.monotonic()
                if left <= 0.0:
                    raise workflow.PortTimeout(
                        f'no /tactile/contact frame in contact newer than t = {since:.3f} s '
                        f'within {self._service_timeout:g} s')
                self._cond.wait(min(left, 0.002))   # a polled frame wakes nothing

    def _held_position(self, since, frames, deadline):
        """``tactile_position`` in held time: one DIGIT frame on at a time, each read once
        every sensor's contact of it has come, until the frames are in (or it is plain that
        they will not be: ``in_hand_position``)."""
        with self._cond:
            self._contacts.extend(self._contact_sub.take())
            sensors = {m.sensor for m in self._contacts}
        if not sensors:
            raise workflow.PortError('no /tactile/contact received yet: is digit_tracker '
                                     'running with a reference set?')
        for _ in range(4 * frames):
            tick = seconds_of(self._advance(digit_frames=1).stamp)
            with self._cond:
                while True:
                    self._contacts.extend(self._contact_sub.take())
                    fresh = [m for m in self._contacts if seconds_of(m.header.stamp) >= since]
                    seen = {m.sensor for m in fresh if seconds_of(m.header.stamp) >= tick - 1e-9}
                    if seen >= sensors:
                        break
                    left = deadline - time.monotonic()
                    if left <= 0.0:
                        raise workflow.PortTimeout(
                            f'no /tactile/contact of the frame at t = {tick:.3f} s from '
                            f"{', '.join(sorted(sensors - seen))} within "
                            f'{self._service_timeout:g} s')
                    self._cond.wait(min(left, POLL_PERIOD))
                position = in_hand_position(fresh, frames)
            if position is not None:
                return position
        newest = {m.sensor: m for m in fresh}
        raise workflow.PortError(
            f'no {frames} calibrated in-hand positions on /tactile/contact in {4 * frames} '
            'frames: ' + '; '.join(f'{name}: {_unusable(m)}'
                                   for name, m in sorted(newest.items())))

    def _event(self, monitor):
        events = self._events[monitor]
        if events.armed_at is None:
            return None
        # Only after a stopped guarded move is an event due, and only until one monitor has
        # explained the stop (with both armed, the other one saw nothing); it may still be on
        # its way.
        deadline = time.monotonic() + (self._event_timeout if self._last_stopped else 0.0)
        with self._cond:
            while True:
                fresh = self._fresh_events(events)
                explained = any(self._fresh_events(e) for e in self._events.values())
                if fresh or explained or time.monotonic() >= deadline:
                    break
                self._cond.wait(0.01)
        if not fresh:
            return None
        msg = fresh[0]
        return workflow.StopEvent(
            reason=EVENT_NAMES.get(msg.reason, f'unknown ({msg.reason})'), source=msg.source,
            peak_force=float(msg.peak_force), message=msg.message)

    @staticmethod
    def _fresh_events(events):
        if events.armed_at is None:
            return []
        return [m for m in events.items if seconds_of(m.header.stamp) >= events.armed_at - 1e-6]

    def force_event(self):
        """Return the force monitor's stop event since it was last armed, or None."""
        return self._event('force')

    def tactile_event(self):
        """Return the tactile stop event since it was last armed, or None."""
        return self._event('tactile')

    # CellPort: reporting ---------------------------------------------------------------

    def feedback(self, phase, attempt, message):
        """Forward progress to the trial's feedback function."""
        if self._feedback is not None:
            self._feedback(phase, attempt, message)

    def cancelled(self):
        """Return True once the trial was asked to stop."""
        return bool(self._cancelled is not None and self._cancelled())
