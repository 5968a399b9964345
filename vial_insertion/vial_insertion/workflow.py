"""The orchestrator's trial workflow: the paper's Figure 3 as a pure state machine.

``run_trial(port, config, modality)`` runs one insertion trial (DESIGN section 6) against a
``CellPort``: everything the workflow needs from the ROS graph, as plain Python. The
orchestrator node binds the port to the graph's services, actions and topics; the tests bind it
to a fake cell. The modality-specific parts sit behind ``modalities.Modality`` (one module per
modality, registered by name), so a new modality is a new module, not a new branch here.

The trial, step by step (the feedback phase in brackets):

1. [home] move to the home pose; the runtime clock starts once it is reached (the paper: "each
   experiment begins with the robot in a home pose ... and a timestamp is recorded").
2. [image], [detect] image the bench and detect the rack (``refine=False``); no target ends the
   trial with 'detection_failed' before anything else moves. In simulation the targeted slot
   is the true slot nearest the detected target.
3. [pick] open the gripper; the modality's ``before_pick`` hook (tactile: the reference images,
   which the paper takes "with the gripper open and not in contact with any object"); move
   above the known pick-up pose, down, close: the fingers must stop on an object, else 'error';
   the modality's ``after_grasp`` hook (tactile: the neutral position, "before we move the
   vial"); lift.
4. [approach] rise to the transit height and move over the detected target.
5. the modality's ``insert`` (see ``modalities/``): it makes the descents and asks for a
   release, or reports why not.
6. [release] open to ``release_width`` only where the vial cannot fall (below).
7. [retreat] straight up to the transit height; [return] home; then the result is judged.

Decisions documented here:

- ``GRIP`` is the TCP (``/ur5/tcp_pose``: the pad centre) and ``V_h`` (``vial.grip_height``) the
  distance from it down to the vial's bottom, so the vial's bottom is at ``GRIP_z - V_h``. The
  paper's "vial placed?" test is ``placement.vial_placed``; ``r_z`` is the configured nominal
  rack height (the one the detector projects onto), never a value read from the scene.
- THE RELEASE RULE, enforced here and not left to the modalities: the gripper opens only while
  the placed test passes at the TCP pose of the moment, i.e. the vial's bottom is (by the arm's
  own pose) below the rack's top and so inside a slot. For the force and tactile methods that
  is the paper's test after a stop; for the visual baseline it is its blind release "below the
  rack height" (a descent that did not get there is not released: the vial would be dropped on
  the rim). Everything else ends with the vial still gripped.
- ``rack.placed_margin`` is BEYOND THE PAPER (0 is the paper's test): the vial's bottom must be
  that far below ``r_z`` to count as placed. With the paper's equality test, a rack a little
  lower than its nominal height (the reference scenario draws the error with 1 mm std, so half
  the racks are lower) or the arm's overtravel after a stop makes a rim hit read as placed and
  the vial is released on the rim. The margin must stay below ``heights.descent_depth`` so that
  a descent that met nothing counts as placed.
- The paper's safety stop ``GRIP_z < r_z / 2`` (``placement.below_safety_height``) is never a
  target: every commanded TCP height is checked against it before the move is sent (the
  configuration refuses heights that would break it), and every final pose after it; a pose
  below it ends the trial with 'safety_stop', the vial kept.
- Heights over the rack are clearances of the vial's bottom above ``r_z``: transit (moves over
  the bench), approach (start of every descent; it must clear the vials standing in
  neighbouring slots, as the lateral search moves are made there) and the descent target
  (``descent_depth`` below ``r_z``).
- Speeds: the paper keeps the target velocity constant across modalities; only the force method
  lowers the acceleration of its descents (``force.descent_acceleration``).
- Monitors are armed only for guarded descents. Every other move first disarms every armed
  monitor: a lift after a rim stop unloads the contact, and an armed force monitor would take
  the change for a contact and stop the lift.
- A vial lost from the grasp is detected after every move that carries it: the fingers closed
  more than ``gripper.drop_tolerance`` past the width they stopped at on the vial
  (``CellPort.grasp_width``), or, in simulation, the truth says it is neither in the grasp nor
  in a slot. It ends the trial with 'dropped'.
- A pick starts only from empty fingers: fingers at about the vial's width (a failed trial
  kept its vial, and no /sim/reset or hand took it out) end the trial with 'error' before the
  gripper opens, instead of dropping that vial at the home pose.
- Attempts count descents. A guarded method that reaches ``max_attempts`` on the rim ends with
  'search_exhausted' (its search budget is spent), as does a search that left its bounds; the
  vial is kept either way.
- A guarded stop the monitors explain only as a sensor fault (silent, invalid) is no contact:
  the trial ends with 'error', the vial kept, and no search is made on it.
- Cancel (``CellPort.cancelled``, checked between steps, or a move that ended cancelled): the
  arm has stopped; every monitor is disarmed, the vial stays gripped, the arm lifts straight up
  to the transit height and stays there: 'canceled'. A cancel after the release only skips the
  way home; the trial's result stands.
- Any other failure disarms, lifts clear the same way and returns home, the vial kept.
- Runtime runs in ``CellPort.now`` seconds (simulated time in simulation) from reaching home to
  the release command; for a trial that did not release, to the moment it failed.
- Peak contact force: in simulation the truth's peak vial-rack force; on a real robot the
  largest ``peak_force`` the stop events reported (the monitor's own estimate).
- Judging, in simulation, as the paper defines success ("fully inserted into the rack before
  being released"): from the truth read at the release, before the fingers open, with the vial
  still held. Fully inside the targeted slot is success; inside another slot 'wrong_slot'; on
  the rim or jammed part way 'rim'. The truth read after the retreat must agree (a vial pulled
  out with the fingers is judged by where it settled); a vial that was on the rim and slid in
  after the release is no success (the message says so). On a real robot (``truth()`` is
  None) a released vial is judged by the paper's own test at the release.
- Port errors: ``PortTimeout`` ends the trial with 'timeout', ``PortError`` with 'error' (after
  the same recovery); any other exception is a bug and propagates.

Pure Python (numpy, PyYAML): no rclpy.
"""

import dataclasses
import math
import os
import typing

import numpy as np
import yaml

from vial_common.transforms import matrix_from_rpy
from vial_insertion import placement
from vial_insertion.search import PAPER_SPACING, SearchPoint, SearchState, STRATEGIES
from vial_insertion import stop_height_search

# MoveLinear result codes (vial_msgs/action/MoveLinear ERROR_*, same values).
MOVE_OK = 0
MOVE_STOPPED = 1
MOVE_CANCELED = 2
MOVE_UNREACHABLE = 3
MOVE_TRACKING = 4
MOVE_NO_MONITOR = 5
MOVE_ERROR_NAMES = {MOVE_OK: 'none', MOVE_STOPPED: 'stopped', MOVE_CANCELED: 'canceled',
                    MOVE_UNREACHABLE: 'unreachable', MOVE_TRACKING: 'tracking',
                    MOVE_NO_MONITOR: 'no_monitor'}

# Gripper commands (vial_msgs/srv/Gripper COMMAND_*, same values).
GRIPPER_MOVE = 0
GRIPPER_OPEN = 1
GRIPPER_CLOSE = 2
# [m] finger openings counted as holding a vial at the start of a pick: measured on the
# simulated cell, the rubber pads close on the 15 mm vial at 14.7 mm and the DIGIT gels at
# 13.1 mm; an empty gripper is open (85 mm, or the 22 mm release opening) or closed (0 mm).
HELD_WIDTH_BELOW = 0.003
HELD_WIDTH_ABOVE = 0.001

# Failure reasons (vial_msgs/msg/TrialResult FAILURE_*, same strings).
FAILURE_NONE = ''
FAILURE_RIM = 'rim'
FAILURE_WRONG_SLOT = 'wrong_slot'
FAILURE_DROPPED = 'dropped'
FAILURE_SEARCH_EXHAUSTED = 'search_exhausted'
FAILURE_DETECTION = 'detection_failed'
FAILURE_TIMEOUT = 'timeout'
FAILURE_SAFETY_STOP = 'safety_stop'
FAILURE_CANCELED = 'canceled'
FAILURE_ERROR = 'error'
FAILURE_MISSED_RACK = 'missed_rack'

# Vial states of the simulation's truth (vial_msgs/msg/SceneTruth VIAL_*: the index is the
# message's value).
VIAL_STATES = ('at_pickup', 'in_grasp', 'in_slot', 'partial', 'on_rack', 'fallen')
VIAL_AT_PICKUP, VIAL_IN_GRASP, VIAL_IN_SLOT, VIAL_PARTIAL, VIAL_ON_RACK, VIAL_FALLEN = \
    VIAL_STATES
# States a vial the fingers still hold can be in: the truth classifies a vial in a slot as in
# the slot whether or not it is gripped.
HELD_STATES = frozenset((VIAL_IN_GRASP, VIAL_IN_SLOT, VIAL_PARTIAL))

# Why a monitor stopped a guarded move (vial_msgs/msg/ContactEvent REASON_*, as names).
EVENT_FORCE = 'force_deviation'
EVENT_TACTILE = 'tactile_deviation'
EVENT_SILENT = 'sensor_silent'
EVENT_INVALID = 'sensor_invalid'
CONTACT_EVENTS = frozenset((EVENT_FORCE, EVENT_TACTILE))

# Feedback phases (InsertVial feedback ``phase``).
PHASE_HOME = 'home'
PHASE_IMAGE = 'image'
PHASE_DETECT = 'detect'
PHASE_PICK = 'pick'
PHASE_APPROACH = 'approach'
PHASE_CLOSE_UP = 'close_up'
PHASE_REFINE = 'refine'
PHASE_REFERENCE = 'reference'
PHASE_NEUTRAL = 'neutral'
PHASE_ZERO = 'zero'
PHASE_DESCEND = 'descend'
PHASE_ASSESS = 'assess'
PHASE_SEARCH = 'search'
PHASE_RELEASE = 'release'
PHASE_RETREAT = 'retreat'
PHASE_RETURN = 'return'
PHASE_RECOVER = 'recover'
PHASE_DONE = 'done'

# Top-down TCP (tool z along base -z, tool x along base y), the reference scenario's home.
TOP_DOWN = (0.7071067811865476, 0.7071067811865476, 0.0, 0.0)

# The tool axis may lean this far from vertical in a configured pose (rad): the descents run
# along base -z and the placed test reads the TCP height as the vial's.
MAX_TILT = math.radians(5.0)

# Positions closer than this (m) count as the same (a move shorter than the arm's
# repeatability is not sent).
POSITION_TOL = 1e-4

# A guarded descent starts where the monitors were armed: within this of the approach point
# (m; well above the arm's end-of-move error, well below the search spacing).
APPROACH_TOL = 0.002

# The UR5's limits as MoveLinear accepts them.
MAX_SPEED = 1.0
MAX_ACCELERATION = 2.5
MAX_GRIPPER_WIDTH = 0.085
MIN_GRIP_FORCE = 20.0
MAX_GRIP_FORCE = 235.0
# The largest force-mode set force the mujoco backend accepts (force_mode.ForceModeSettings).
MAX_SET_FORCE = 50.0

# The source tree's copy; an installed package finds its share/ copy (default_config_path).
SOURCE_CONFIG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                             'config', 'orchestrator.yaml')


class PortError(RuntimeError):
    """A step of the graph failed: a service refused, is missing, or answered nonsense."""


class PortTimeout(PortError):
    """A step of the graph did not finish in time."""


@dataclasses.dataclass(frozen=True)
class MoveOutcome:
    """The end of a linear move (MoveLinear's result).

    Attributes:
        error: one of ``MOVE_*``.
        final_pose: 4x4 TCP pose in base_link when the move ended.
        message: detail.

    """

    error: int
    final_pose: np.ndarray
    message: str = ''

    @property
    def reached(self):
        """Return True when the goal pose was reached."""
        return self.error == MOVE_OK


@dataclasses.dataclass(frozen=True)
class GripperOutcome:
    """A gripper command's answer (Gripper's response)."""

    success: bool
    width: float
    object_detected: bool = False
    message: str = ''


@dataclasses.dataclass(frozen=True)
class ServiceOutcome:
    """A plain service answer (std_srvs Trigger / SetBool)."""

    success: bool
    message: str = ''


@dataclasses.dataclass(frozen=True)
class Detection:
    """A rack detection (DetectRack's response, the parts the workflow uses).

    Attributes:
        success: a target was chosen.
        message: reason on failure.
        target: ``(x, y, z)`` slot centre on the rack plane, base_link (m); None without one.
        bound_width, bound_height: the search bounds ``r_w``, ``r_h`` (m).
        slot_spacing: median centre distance to the neighbours (m).
        rack_height: the ``r_z`` the detector projected onto (m).

    """

    success: bool
    message: str = ''
    target: typing.Optional[tuple] = None
    bound_width: float = 0.0
    bound_height: float = 0.0
    slot_spacing: float = 0.0
    rack_height: float = 0.0


@dataclasses.dataclass(frozen=True)
class StopEvent:
    """Why a monitor stopped a guarded move (ContactEvent, or the tactile tracker's stop).

    Attributes:
        reason: one of ``EVENT_*``.
        source: the monitor, e.g. 'force_monitor', 'digit_tracker'.
        peak_force: the monitor's peak force estimate while armed (N); 0 when it has none.
        message: detail.

    """

    reason: str
    source: str = ''
    peak_force: float = 0.0
    message: str = ''


@dataclasses.dataclass(frozen=True)
class Truth:
    """The simulation's ground truth (SceneTruth, the parts the workflow uses).

    Attributes:
        slot_centres: ``(x, y, z)`` of every slot of the target rack (m).
        slot_occupied: occupancy, same order.
        vial_state: one of ``VIAL_STATES``.
        vial_slot: the slot the vial is in or over, -1 none.
        peak_contact_force: largest vial-rack contact force since the scene's reset (N).

    """

    slot_centres: tuple
    slot_occupied: tuple
    vial_state: str
    vial_slot: int = -1
    peak_contact_force: float = 0.0


class CellPort(typing.Protocol):
    """Everything the workflow needs from the graph, as plain Python.

    Calls block until done. A step that failed raises ``PortError`` (``PortTimeout`` when it
    did not finish in time); a move that ends early is not an error but a ``MoveOutcome``.
    Once ``cancelled()`` is true the port must still carry out what the workflow asks next:
    only the disarms and the lift clear of a cancelled trial.
    """

    def now(self) -> float:
        """Return the clock (s): simulated time in simulation."""

    def wait(self, seconds: float) -> None:
        """Let ``seconds`` of ``now()`` pass with the arm at rest."""

    def tcp(self) -> np.ndarray:
        """Return the TCP pose now, 4x4 in base_link."""

    def move(self, target: np.ndarray, speed: float, acceleration: float,
             guarded: bool, force_mode_force: float = 0.0) -> MoveOutcome:
        """Move the TCP linearly to ``target`` (4x4); on cancel, stop and end MOVE_CANCELED.

        ``force_mode_force`` > 0: a force-mode descent straight down to the target's height,
        pushing with at most that force (N); it may end MOVE_STOPPED at rest against it.
        """

    def gripper(self, command: int, width: float, force: float) -> GripperOutcome:
        """Command the gripper (``GRIPPER_*``; width m for GRIPPER_MOVE; force N, 0 default)."""

    def grasp_width(self) -> typing.Optional[float]:
        """Return the finger opening now (m; the measure ``gripper``'s width uses), or None."""

    def detect(self, refine: bool) -> Detection:
        """Detect the rack in an image taken after the call (a failure is success False)."""

    def plan_search(self, target: tuple, bound_width: float, bound_height: float,
                    spacing: float, strategy: str, tried: tuple,
                    max_points: int) -> typing.Sequence[SearchPoint]:
        """Return the search planner's next trial points (``/search_planner/plan``).

        Each point needs ``x``, ``y`` (m) and ``envelope``, as a SearchPoint has.
        """

    def arm_force(self) -> ServiceOutcome:
        """Zero the force monitor on the last second of samples and arm it."""

    def disarm_force(self) -> ServiceOutcome:
        """Disarm the force monitor; its FIFO restarts."""

    def force_event(self) -> typing.Optional[StopEvent]:
        """Return the force monitor's stop event since it was last armed, None if none."""

    def tactile_reference(self) -> ServiceOutcome:
        """Capture the tactile reference images (gripper open, nothing touching)."""

    def tactile_neutral(self) -> ServiceOutcome:
        """Take the neutral contact position of the vial in the grasp."""

    def tactile_position(self) -> float:
        """Return the vial's in-hand position along the pad (m) through the calibration.

        The vial's axis sits that far along the pads' horizontal axis (the TCP's y axis) from
        the TCP, from the next tactile frames. PortError when the tracker has no calibration
        or no contact, PortTimeout when no frame comes.
        """

    def arm_tactile(self) -> ServiceOutcome:
        """Arm the tactile stop."""

    def disarm_tactile(self) -> ServiceOutcome:
        """Disarm the tactile stop."""

    def tactile_event(self) -> typing.Optional[StopEvent]:
        """Return the tactile stop event since it was last armed, None if none."""

    def truth(self) -> typing.Optional[Truth]:
        """Return the simulation's truth no older than the call; None on a real robot."""

    def feedback(self, phase: str, attempt: int, message: str) -> None:
        """Report progress (the action's feedback)."""

    def cancelled(self) -> bool:
        """Return True once the trial was asked to stop."""


@dataclasses.dataclass(frozen=True)
class InsertOutcome:
    """What a modality's ``insert`` decided.

    Attributes:
        release: release the vial here (the workflow still applies the release rule).
        failure_reason: one of ``FAILURE_*`` when not releasing.
        message: detail.
        blind: the release is the visual baseline's, without a test of its own.

    """

    release: bool
    failure_reason: str = FAILURE_NONE
    message: str = ''
    blind: bool = False


@dataclasses.dataclass(frozen=True)
class TrialOutcome:
    """One finished trial: the fields of vial_msgs/msg/TrialResult, and a few more.

    Points are ``(x, y, z)`` tuples in base_link (m), None where there is none.
    ``refined_target`` (the visual baseline's close-up target), ``descent_points`` (the
    intended vial position of every descent), ``phases`` (every feedback phase in order),
    ``released`` and ``vial_held`` (at the end) are beyond the message, for logs and tests.
    ``target`` is where the trial aimed: ``aim_reference`` (the detected target its first
    descent aimed from: the close-up's for the visual baseline, else the home image's; None
    when nothing was detected) plus ``aim_offset`` (x, y; zero unless learned).
    ``ended_at`` is ``CellPort.now()`` at the release (or when the trial failed): the
    message's header stamp.
    """

    modality: str
    success: bool
    first_time_success: bool
    attempts: int
    runtime: float
    peak_contact_force: float
    failure_reason: str
    message: str
    target: typing.Optional[tuple]
    release_position: typing.Optional[tuple]
    target_slot: int
    inserted_slot: int
    judged_from_truth: bool
    refined_target: typing.Optional[tuple] = None
    descent_points: tuple = ()
    phases: tuple = ()
    released: bool = False
    vial_held: bool = False
    ended_at: typing.Optional[float] = None
    aim_reference: typing.Optional[tuple] = None
    aim_offset: tuple = (0.0, 0.0)


# Configuration ---------------------------------------------------------------------------


def _number(value, key):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f'{key} must be a number, got {value!r}')
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f'{key} must be finite, got {value!r}')
    return value


def _vector(value, key, size):
    if isinstance(value, (str, bytes)) or not hasattr(value, '__len__') or \
            len(value) != size:
        raise ValueError(f'{key} must be a list of {size} numbers, got {value!r}')
    return tuple(_number(v, f'{key}[{i}]') for i, v in enumerate(value))


def _positive(value, key, upper=None):
    value = _number(value, key)
    if value <= 0.0 or (upper is not None and value > upper):
        limit = f' and <= {upper}' if upper is not None else ''
        raise ValueError(f'{key} must be > 0{limit}, got {value}')
    return value


def _non_negative(value, key):
    value = _number(value, key)
    if value < 0.0:
        raise ValueError(f'{key} must be >= 0, got {value}')
    return value


def _quaternion(value, key):
    q = _vector(value, key, 4)
    norm = math.sqrt(sum(c * c for c in q))
    if abs(norm - 1.0) > 1e-3:
        raise ValueError(f'{key} must be a unit quaternion (x, y, z, w), norm {norm:.6f}')
    q = tuple(c / norm for c in q)
    tool_z = quaternion_matrix(q)[:, 2]
    if tool_z[2] > -math.cos(MAX_TILT):
        raise ValueError(f'{key} must point the tool down (tool z within '
                         f'{math.degrees(MAX_TILT):g} deg of base -z), got tool z {tool_z}')
    return q


def _grip_force(value, key):
    value = _number(value, key)
    if value != 0.0 and not MIN_GRIP_FORCE <= value <= MAX_GRIP_FORCE:
        raise ValueError(f'{key} must be 0 (the default) or in [{MIN_GRIP_FORCE:g}, '
                         f'{MAX_GRIP_FORCE:g}] N, got {value}')
    return value


def _integer(value, key, lowest):
    if isinstance(value, bool) or not isinstance(value, int) or value < lowest:
        raise ValueError(f'{key} must be an integer >= {lowest}, got {value!r}')
    return value


def _boolean(value, key):
    if not isinstance(value, bool):
        raise ValueError(f'{key} must be true or false, got {value!r}')
    return value


def _strategy(value, key):
    if not isinstance(value, str) or value not in STRATEGIES:
        raise ValueError(f'{key} must be one of {sorted(STRATEGIES)}, got {value!r}')
    return value


# Searches that are not a lattice order: they read each failed descent's evidence.
EVIDENCE_STRATEGIES = (stop_height_search.NAME,)


def _any_strategy(value, key):
    known = sorted(STRATEGIES) + list(EVIDENCE_STRATEGIES)
    if not isinstance(value, str) or value not in known:
        raise ValueError(f'{key} must be one of {known}, got {value!r}')
    return value


# YAML key -> (TrialConfig field, parser). The YAML groups keys for readers; the dataclass is
# flat for the code.
CONFIG_KEYS = {
    'home.position': ('home_position', lambda v, k: _vector(v, k, 3)),
    'home.orientation': ('home_orientation', _quaternion),
    'pickup.position': ('pickup_position', lambda v, k: _vector(v, k, 3)),
    'pickup.orientation': ('pickup_orientation', _quaternion),
    'pickup.approach_height': ('pickup_approach_height', _positive),
    'vial.grip_height': ('vial_grip_height', _positive),
    'vial.diameter': ('vial_diameter', _positive),
    'rack.height': ('rack_height', _number),
    'rack.table_z': ('table_z', _number),
    'rack.placed_margin': ('placed_margin', _non_negative),
    'heights.transit_clearance': ('transit_clearance', _positive),
    'heights.approach_clearance': ('approach_clearance', _positive),
    'heights.descent_depth': ('descent_depth', _positive),
    'motion.speed': ('speed', lambda v, k: _positive(v, k, MAX_SPEED)),
    'motion.acceleration': ('acceleration', lambda v, k: _positive(v, k, MAX_ACCELERATION)),
    'motion.pick_speed': ('pick_speed', lambda v, k: _positive(v, k, MAX_SPEED)),
    'motion.pick_acceleration': ('pick_acceleration',
                                 lambda v, k: _positive(v, k, MAX_ACCELERATION)),
    'motion.descent_speed': ('descent_speed', lambda v, k: _positive(v, k, MAX_SPEED)),
    'motion.descent_acceleration': ('descent_acceleration',
                                    lambda v, k: _positive(v, k, MAX_ACCELERATION)),
    'motion.slow_approach_clearance': ('slow_approach_clearance', _non_negative),
    'motion.slow_approach_depth': ('slow_approach_depth', _non_negative),
    'motion.slow_descent_speed': ('slow_descent_speed', lambda v, k: _positive(v, k, MAX_SPEED)),
    'gripper.force': ('grip_force', _grip_force),
    'gripper.release_width': ('release_width',
                              lambda v, k: _positive(v, k, MAX_GRIPPER_WIDTH)),
    'gripper.drop_tolerance': ('drop_tolerance', _positive),
    'force.descent_acceleration': ('force_descent_acceleration',
                                   lambda v, k: _positive(v, k, MAX_ACCELERATION)),
    'force.settle_time': ('force_settle_time', _positive),
    'compliant.set_force': ('compliant_set_force', lambda v, k: _positive(v, k, MAX_SET_FORCE)),
    'compliant.speed': ('compliant_speed', lambda v, k: _positive(v, k, MAX_SPEED)),
    'compliant.slow_clearance': ('compliant_slow_clearance', _non_negative),
    'compliant.slow_depth': ('compliant_slow_depth', _non_negative),
    'compliant.search_spacing': ('compliant_search_spacing', _positive),
    'compliant.search_strategy': ('compliant_search_strategy', _strategy),
    'tactile.grasp_raise': ('tactile_grasp_raise', _non_negative),
    'tactile.in_hand_correction': ('tactile_in_hand_correction', _boolean),
    'tactile.max_in_hand_offset': ('tactile_max_in_hand_offset', _positive),
    'tactile.search_spacing': ('tactile_search_spacing', _non_negative),
    'visual.close_up_distance': ('close_up_distance', _positive),
    'visual.camera_offset': ('camera_offset', lambda v, k: _vector(v, k, 3)),
    'visual.camera_rpy': ('camera_rpy', lambda v, k: _vector(v, k, 3)),
    'search.spacing': ('search_spacing', _positive),
    'search.strategy': ('search_strategy', _any_strategy),
    'search.capture_radius': ('search_capture_radius', _positive),
    'search.lead_in': ('search_lead_in', _non_negative),
    'search.target_std': ('search_target_std', _positive),
    'search.rack_height_std': ('search_rack_height_std', _positive),
    'search.height_noise': ('search_height_noise', _positive),
    'search.use_planner': ('search_use_planner', _boolean),
    'aim.learn_offset': ('learn_aim_offset', _boolean),
    'trial.max_attempts': ('max_attempts', lambda v, k: _integer(v, k, 1)),
    'trial.timeout': ('trial_timeout', _non_negative),
}
_FIELD_KEYS = {field: key for key, (field, _) in CONFIG_KEYS.items()}


@dataclasses.dataclass(frozen=True)
class TrialConfig:
    """Everything a trial is told; the defaults are the reference cell's (orchestrator.yaml).

    Poses are TCP poses in base_link: position (m), orientation as a quaternion ``(x, y, z, w)``
    (top-down). Heights over the rack are clearances of the vial's bottom above ``r_z`` (m).
    Each field's YAML key is in ``CONFIG_KEYS``; a bad value raises ValueError naming it.

    Attributes:
        home_position, home_orientation: the home pose (the home image is taken there).
        pickup_position, pickup_orientation: the TCP grasping the vial at the pick-up rack;
            every later move keeps this orientation, so the grasp and the camera stay put.
        pickup_approach_height: how far above the grasp the pick approaches and lifts (m).
        vial_grip_height: ``V_h``, TCP to the vial's bottom in the grasp (m).
        vial_diameter: the vial's diameter (m); the release opening must exceed it.
        rack_height: ``r_z``, the nominal rack top height (m).
        table_z: the bench height (m) for the safety height (0: the paper's ``r_z / 2``).
        placed_margin: BEYOND THE PAPER (0 = the paper): margin of the placed test (m).
        transit_clearance: vial bottom above ``r_z`` while moving over the bench (m).
        approach_clearance: vial bottom above ``r_z`` where each descent starts (m).
        descent_depth: vial bottom below ``r_z`` that a descent targets (m).
        speed, acceleration: every move's (m/s, m/s^2) but the pick's and the descents'.
        pick_speed, pick_acceleration: down to and up from the grasp.
        descent_speed, descent_acceleration: the insertion descents (the speed is the same for
            every modality, as in the paper).
        slow_approach_clearance: BEYOND THE PAPER (0 = the paper's one-speed descent): vial
            bottom above ``r_z`` where a guarded descent slows to ``slow_descent_speed`` for
            the rest of its way (m). A rim met at 20 mm/s loads the vial by tens of newtons
            within one 125 Hz wrench sample, faster than any stop rule can answer; met slower,
            the load rises that much slower. It must cover the rack-height error.
        slow_descent_speed: the guarded descents' speed below ``slow_approach_clearance``.
        force_descent_acceleration: the force method's lower descent acceleration.
        force_settle_time: rest before zeroing the force monitor (s); at least the monitor's
            FIFO length (one second in the paper), which this module cannot see.
        compliant_set_force, compliant_speed: BEYOND THE PAPER, the ``compliant`` modality:
            its descents run in the controller's force mode (``MoveLinear.force_mode_force``),
            pushing down with at most ``compliant_set_force`` (N) and giving way sideways, at
            up to ``descent_speed`` down to ``compliant_slow_clearance`` and ``compliant_speed``
            (m/s) below it.
        compliant_slow_clearance, compliant_slow_depth: vial bottom above and below ``r_z``
            between which its descents go slow (m), the rest at ``descent_speed``; both must
            cover the rack-height error (0: slow from the approach height, or to the descent
            target). A vial that went that deep is in the hole, past every lead-in.
        compliant_search_spacing, compliant_search_strategy: its search's ``S`` (m) and order;
            ``S`` from the capture radius of a force-mode descent
            (``bench/force_mode_capture.py``).
        grip_force: grip force (N), 0 = the gripper's default.
        release_width: opening that releases the vial (m): wider than the vial, narrow enough
            for the fingers to miss the vials in neighbouring slots.
        drop_tolerance: the fingers closing this far past the grasp width is a drop (m).
        tactile_grasp_raise: BEYOND THE PAPER: how much higher the DIGIT modalities grasp (m).
        tactile_in_hand_correction: the paper's in-hand correction of the DIGIT modalities: the
            TCP goes where the vial's axis, tracked through the tactile calibration, lands on
            the point (``CellPort.tactile_position``); false: the TCP goes to the point.
        tactile_max_in_hand_offset: a tracked in-hand offset beyond this (m) is refused (a bad
            calibration or a vial off the gel): the trial ends with an error, the vial kept.
        tactile_search_spacing: BEYOND THE PAPER: the search's ``S`` (m) in the DIGIT
            modalities, 0 = ``search_spacing``. Their tactile stop comes before the lead-in can
            guide the vial in, so a slot takes only descents within about its radial
            clearance, and a lattice leaves holes unless ``S`` is within ``sqrt(2)`` times that.
        close_up_distance: the visual baseline's camera height above ``r_z`` for its second
            image (m).
        camera_offset: the camera's optical centre in the TCP frame (m), the nominal hand-eye
            calibration (tool0 -> camera minus tool0 -> TCP).
        camera_rpy: the optical frame's roll, pitch, yaw in the TCP frame (rad, R = Rz Ry Rx,
            as rack_detector's ``camera_mount_rpy``): 0 for a camera looking along the tool
            axis; a tilted camera is aimed so that its optical axis meets the target.
        search_spacing, search_strategy: the search's ``S`` (m) and order (``search.STRATEGIES``),
            or BEYOND THE PAPER ``'stop_height'`` (``stop_height_search``): no lattice, each
            next point from where and how high the failed descents stopped.
        search_capture_radius, search_lead_in, search_target_std, search_rack_height_std,
            search_height_noise: the ``'stop_height'`` search's model (m;
            ``stop_height_search.StopHeightModel``): the slot's capture radius under the stop
            in use and its lead-in's width (both measured, ``bench/tactile_capture.py``), the
            aim's error, the rack top's height tolerance, the stop height's noise.
        search_use_planner: ask ``CellPort.plan_search`` (the search_planner node) for the
            points instead of this process's ``SearchState``; the same points either way.
        learn_aim_offset: BEYOND THE PAPER (false = the paper): add the offset learned from
            earlier trials (``aim_offset``; ``run_trial``'s ``aim_offset``) to the detected
            target, and learn from this trial. The workflow only applies what it is given.
        max_attempts: descents a guarded method may make (``run_trial`` may override).
        trial_timeout: longest trial in ``now()`` seconds, 0 = no limit.

    """

    home_position: tuple = (-0.40, -0.10, 0.45)
    home_orientation: tuple = TOP_DOWN
    pickup_position: tuple = (-0.228, -0.40, 0.039)
    pickup_orientation: tuple = TOP_DOWN
    pickup_approach_height: float = 0.08
    vial_grip_height: float = 0.035
    vial_diameter: float = 0.015
    rack_height: float = 0.020
    table_z: float = 0.0
    placed_margin: float = 0.005
    transit_clearance: float = 0.10
    approach_clearance: float = 0.035
    descent_depth: float = 0.010
    speed: float = 0.25
    acceleration: float = 1.2
    pick_speed: float = 0.05
    pick_acceleration: float = 0.5
    descent_speed: float = 0.02
    descent_acceleration: float = 0.5
    slow_approach_clearance: float = 0.0
    slow_approach_depth: float = 0.0
    slow_descent_speed: float = 0.005
    force_descent_acceleration: float = 0.1
    force_settle_time: float = 1.2
    grip_force: float = 60.0
    release_width: float = 0.022
    drop_tolerance: float = 0.002
    compliant_set_force: float = 8.0
    compliant_speed: float = 0.004
    compliant_slow_clearance: float = 0.003
    compliant_slow_depth: float = 0.003
    compliant_search_spacing: float = 0.00225
    compliant_search_strategy: str = 'hexagonal'
    tactile_grasp_raise: float = 0.006
    tactile_in_hand_correction: bool = True
    tactile_max_in_hand_offset: float = 0.008
    tactile_search_spacing: float = 0.00125
    close_up_distance: float = 0.20
    camera_offset: tuple = (0.0, -0.09, -0.11)
    camera_rpy: tuple = (0.0, 0.0, 0.0)
    search_spacing: float = PAPER_SPACING
    search_strategy: str = 'envelope'
    # the stop_height model's own defaults (orchestrator.yaml says where each comes from)
    search_capture_radius: float = stop_height_search.StopHeightModel.capture_radius
    search_lead_in: float = stop_height_search.StopHeightModel.lead_in
    search_target_std: float = stop_height_search.StopHeightModel.target_std
    search_rack_height_std: float = stop_height_search.StopHeightModel.rack_height_std
    search_height_noise: float = stop_height_search.StopHeightModel.height_noise
    search_use_planner: bool = False
    learn_aim_offset: bool = False
    max_attempts: int = 25
    trial_timeout: float = 600.0

    def __post_init__(self):
        """Validate every field (ValueError naming its YAML key) and the relations between."""
        for key, (field, parse) in CONFIG_KEYS.items():
            object.__setattr__(self, field, parse(getattr(self, field), key))
        if self.rack_height <= self.table_z:
            raise ValueError(f'rack.height ({self.rack_height}) must be above rack.table_z '
                             f'({self.table_z})')
        if self.placed_margin >= self.descent_depth:
            raise ValueError(
                f'rack.placed_margin ({self.placed_margin}) must be below heights.descent_depth '
                f'({self.descent_depth}): a descent that met nothing must count as placed')
        if self.approach_clearance > self.transit_clearance:
            raise ValueError(f'heights.approach_clearance ({self.approach_clearance}) must not '
                             f'exceed heights.transit_clearance ({self.transit_clearance})')
        if self.slow_approach_clearance >= self.approach_clearance:
            raise ValueError(
                f'motion.slow_approach_clearance ({self.slow_approach_clearance}) must be below '
                f'heights.approach_clearance ({self.approach_clearance}), where descents start')
        if self.slow_approach_depth > 0.0 and self.slow_approach_clearance == 0.0:
            raise ValueError(
                f'motion.slow_approach_depth ({self.slow_approach_depth}) needs '
                'motion.slow_approach_clearance above 0: a descent that does not slow has no '
                'depth to speed up at')
        if self.slow_approach_depth >= self.descent_depth:
            raise ValueError(
                f'motion.slow_approach_depth ({self.slow_approach_depth}) must be above '
                f'heights.descent_depth ({self.descent_depth}), the descent target')
        if self.slow_descent_speed > self.descent_speed:
            raise ValueError(f'motion.slow_descent_speed ({self.slow_descent_speed}) must not '
                             f'exceed motion.descent_speed ({self.descent_speed})')
        if self.compliant_slow_clearance >= self.approach_clearance:
            raise ValueError(
                f'compliant.slow_clearance ({self.compliant_slow_clearance}) must be below '
                f'heights.approach_clearance ({self.approach_clearance}), where descents start')
        if self.compliant_slow_depth >= self.descent_depth:
            raise ValueError(
                f'compliant.slow_depth ({self.compliant_slow_depth}) must be above '
                f'heights.descent_depth ({self.descent_depth}), the descent target')
        if self.compliant_speed > self.descent_speed:
            raise ValueError(f'compliant.speed ({self.compliant_speed}) must not exceed '
                             f'motion.descent_speed ({self.descent_speed})')
        if self.search_use_planner and self.search_strategy in EVIDENCE_STRATEGIES:
            raise ValueError(
                f'search.strategy {self.search_strategy!r} reads each descent\'s stop, which the '
                'planner node does not take: set search.use_planner false')
        if self.search_strategy in EVIDENCE_STRATEGIES:
            self.stop_height_model()        # its own checks, named by its keys
        if self.release_width <= self.vial_diameter:
            raise ValueError(f'gripper.release_width ({self.release_width}) must exceed '
                             f'vial.diameter ({self.vial_diameter})')
        if self.below_safety(self.descent_z):
            raise ValueError(
                f'heights.descent_depth ({self.descent_depth}) puts the descent target GRIP_z '
                f'{self.descent_z:.4f} m below the safety height {self.safety_z:.4f} m')
        pickup_z = self.pickup_position[2]
        if self.below_safety(pickup_z):
            raise ValueError(f'pickup.position z ({pickup_z}) is below the safety height '
                             f'{self.safety_z:.4f} m')
        if self.below_safety(self.home_position[2]):
            raise ValueError(f'home.position z ({self.home_position[2]}) is below the safety '
                             f'height {self.safety_z:.4f} m')
        close_up_clearance = self.close_up_tcp((0.0, 0.0))[2] - self.vial_grip_height - \
            self.rack_height
        if close_up_clearance < self.approach_clearance:
            raise ValueError(
                f'visual.close_up_distance ({self.close_up_distance}) brings the vial within '
                f'{close_up_clearance:.4f} m of the rack top, less than '
                f'heights.approach_clearance ({self.approach_clearance})')

    def for_fingertips(self, fingertips):
        """Return the config of a trial with ``fingertips`` ('rubber' or 'digit').

        The DIGIT grasp (``tactile.grasp_raise``, beyond the paper) holds the vial that much
        higher than the rubber one, its top edge inside the sensor's image: a vial pushed up
        the gel by a rim then shows its slide (digit_tracker's slip). The pick goes that much
        higher and V_h grows by as much. The search takes ``tactile.search_spacing`` (beyond
        the paper) when it is set.
        """
        if fingertips == 'rubber':
            return self
        if fingertips != 'digit':
            raise ValueError(f"fingertips must be 'rubber' or 'digit', got {fingertips!r}")
        x, y, z = self.pickup_position
        return dataclasses.replace(
            self, pickup_position=(x, y, z + self.tactile_grasp_raise),
            vial_grip_height=self.vial_grip_height + self.tactile_grasp_raise,
            search_spacing=self.tactile_search_spacing or self.search_spacing)

    @property
    def safety_z(self):
        """Return the paper's safety height for GRIP_z (m): ``r_z / 2`` above the bench."""
        return self.table_z + (self.rack_height - self.table_z) / 2.0

    def below_safety(self, grip_z):
        """Return True when ``grip_z`` is below the paper's safety height."""
        return placement.below_safety_height(grip_z, self.rack_height, self.table_z)

    def placed(self, grip_z):
        """Return the paper's "vial placed?" test (with ``placed_margin``) at ``grip_z``."""
        return placement.vial_placed(grip_z, self.rack_height, self.vial_grip_height,
                                     self.placed_margin)

    def stop_height_model(self):
        """Return the ``'stop_height'`` search's model (ValueError naming a bad key)."""
        try:
            return stop_height_search.StopHeightModel(
                capture_radius=self.search_capture_radius, lead_in=self.search_lead_in,
                target_std=self.search_target_std,
                rack_height_std=self.search_rack_height_std,
                height_noise=self.search_height_noise)
        except ValueError as e:
            # Its messages begin with the field's name, the key's last part.
            raise ValueError(f'search.{e}') from None

    def grip_z_for_clearance(self, clearance):
        """Return the TCP height that puts the vial's bottom ``clearance`` above ``r_z``."""
        return self.rack_height + self.vial_grip_height + clearance

    @property
    def transit_z(self):
        """Return the TCP height of moves over the bench (m)."""
        return self.grip_z_for_clearance(self.transit_clearance)

    @property
    def approach_z(self):
        """Return the TCP height where every descent starts (m)."""
        return self.grip_z_for_clearance(self.approach_clearance)

    @property
    def descent_z(self):
        """Return the TCP height every descent targets (m)."""
        return self.grip_z_for_clearance(-self.descent_depth)

    @property
    def grasp_rotation(self):
        """Return the 3x3 rotation of the grasp, kept by every move after the pick."""
        return quaternion_matrix(self.pickup_orientation)

    def close_up_tcp(self, target_xy):
        """Return the TCP position that puts the camera ``close_up_distance`` above the target.

        The camera sits beside the gripper (``camera_offset``): the TCP goes where the camera's
        optical axis meets the target, so the target is at the image centre, where the refined
        detection looks for it. A camera looking along the tool axis (``camera_rpy`` 0) is
        then straight above it; a tilted one sits ``close_up_distance`` above the rack top
        and off to the side along its axis.
        """
        offset = self.grasp_rotation @ np.array(self.camera_offset)
        if not any(self.camera_rpy):
            camera = np.array([target_xy[0], target_xy[1],
                               self.rack_height + self.close_up_distance])
            return camera - offset
        axis = self.grasp_rotation @ matrix_from_rpy(self.camera_rpy)[:, 2]
        if axis[2] > -0.5:
            raise ValueError(f'visual.camera_rpy {list(self.camera_rpy)}: with the grasp\'s '
                             'orientation the camera looks less than 30 deg below the horizon')
        target = np.array([target_xy[0], target_xy[1], self.rack_height])
        return target - (self.close_up_distance / -axis[2]) * axis - offset

    @classmethod
    def from_mapping(cls, mapping):
        """Return a config from a (nested) mapping of YAML keys; unknown keys raise ValueError.

        Accepts the ROS 2 parameter-file layout (``<node>: ros__parameters: ...``) or the bare
        parameter mapping. Missing keys keep their defaults.
        """
        if not isinstance(mapping, dict):
            raise ValueError(f'the configuration must be a mapping, got {type(mapping).__name__}')
        if len(mapping) == 1:
            (only,) = mapping.values()
            if isinstance(only, dict) and 'ros__parameters' in only:
                if len(only) != 1:
                    extra = sorted(k for k in only if k != 'ros__parameters')
                    raise ValueError(f'unknown key {extra[0]!r} beside ros__parameters')
                mapping = only['ros__parameters']
                if not isinstance(mapping, dict):
                    raise ValueError('ros__parameters must be a mapping')
        values = {}
        for key, value in _flatten(mapping):
            if key not in CONFIG_KEYS:
                raise ValueError(f'unknown configuration key {key!r}; known: '
                                 f'{", ".join(sorted(CONFIG_KEYS))}')
            values[CONFIG_KEYS[key][0]] = value
        return cls(**values)

    def to_mapping(self):
        """Return the config as a nested mapping of YAML keys (lists for vectors)."""
        nested = {}
        for field in dataclasses.fields(self):
            group, name = _FIELD_KEYS[field.name].split('.')
            value = getattr(self, field.name)
            nested.setdefault(group, {})[name] = list(value) if isinstance(value, tuple) \
                else value
        return nested


def _flatten(mapping, prefix=''):
    for key, value in mapping.items():
        dotted = f'{prefix}{key}'
        if isinstance(value, dict):
            yield from _flatten(value, dotted + '.')
        else:
            yield dotted, value


def default_config_path():
    """Return the shipped ``orchestrator.yaml``: the source tree's, else the installed one."""
    if os.path.isfile(SOURCE_CONFIG):
        return SOURCE_CONFIG
    try:
        from ament_index_python.packages import get_package_share_directory
        share = get_package_share_directory('vial_insertion')
    except (ImportError, LookupError):
        return SOURCE_CONFIG   # open() then names the path it could not read
    return os.path.join(share, 'config', 'orchestrator.yaml')


def load_config(path=None):
    """Return the TrialConfig of a YAML file (``default_config_path()`` when None).

    Raises:
        ValueError: on unparsable YAML, an unknown key or a bad value (naming the key).
        OSError: when the file cannot be read.

    """
    path = default_config_path() if path is None else path
    with open(path) as stream:
        try:
            data = yaml.safe_load(stream)
        except yaml.YAMLError as e:
            raise ValueError(f'{path}: not valid YAML: {e}') from None
    try:
        return TrialConfig.from_mapping(data if data is not None else {})
    except ValueError as e:
        raise ValueError(f'{path}: {e}') from None


def quaternion_matrix(q):
    """Return the 3x3 rotation of a unit quaternion ``(x, y, z, w)`` (ROS order)."""
    x, y, z, w = q
    return np.array([
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ])


def pose_matrix(position, rotation):
    """Return the 4x4 pose of a position and a 3x3 rotation."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = position
    return T


# The trial ---------------------------------------------------------------------------------


class TrialAbort(Exception):
    """Ends a trial early with a failure reason (raised by the workflow and the modalities)."""

    def __init__(self, reason, message):
        """Keep the failure reason and the message."""
        super().__init__(f'{reason}: {message}')
        self.reason = reason
        self.message = message


@dataclasses.dataclass(frozen=True)
class Descent:
    """One descent's end.

    Attributes:
        outcome: the move's MoveOutcome.
        grip_z: GRIP_z at the end (m).
        placed: the placed test at the end (with ``placed_margin``).
        point: the intended vial position ``(x, y)`` of the descent (m).

    """

    outcome: MoveOutcome
    grip_z: float
    placed: bool
    point: tuple

    @property
    def reached(self):
        """Return True when the descent reached its target without a stop."""
        return self.outcome.error == MOVE_OK

    @property
    def stopped(self):
        """Return True when a stop (a monitor's, through ``/ur5/stop``) ended it."""
        return self.outcome.error == MOVE_STOPPED

    @property
    def blocked(self):
        """Return True when the arm was held short of the target (``MOVE_TRACKING``)."""
        return self.outcome.error == MOVE_TRACKING


class _PortSearch:
    """The search's points from ``CellPort.plan_search``, one at a time (the planner node)."""

    def __init__(self, port, target_xy, bounds, spacing, strategy):
        self._port = port
        self._target = tuple(target_xy)
        self._bounds = bounds
        self._spacing = spacing
        self._strategy = strategy
        self._tried = [self._target]
        self.exhausted = False

    def mark_tried(self, xy):
        """Record a tried position ``(x, y)`` (m); the planner never hands it out again."""
        xy = (float(xy[0]), float(xy[1]))
        if xy not in self._tried:
            self._tried.append(xy)

    def mark_stop(self, xy, grip_z):
        """Record a failed descent at ``xy``; a lattice order reads only where it was."""
        self.mark_tried(xy)

    def next_point(self):
        """Return the planner's next untried SearchPoint, None once it has none."""
        if self.exhausted:
            return None
        points = self._port.plan_search(self._target, self._bounds[0], self._bounds[1],
                                        self._spacing, self._strategy, tuple(self._tried), 1)
        if not points:
            self.exhausted = True
            return None
        point = points[0]
        self.mark_tried((point.x, point.y))
        return point


class InsertContext:
    """One trial's state and the steps a modality builds its insertion from.

    Attributes a modality reads:
        port, config: the CellPort and the TrialConfig.
        modality: the modality's name.
        max_attempts: descents allowed.
        attempts: descents made so far.
        detection: the home image's Detection; ``target`` its ``(x, y, z)``.
        refined_target: the visual baseline's revised point, None otherwise.
        state: a dict for the modality's own per-trial state.

    """

    def __init__(self, port, config, modality, max_attempts, aim_offset=(0.0, 0.0)):
        """Start a trial's state; nothing is sent to the port."""
        self.port = port
        self.config = config
        self.modality = modality
        self.max_attempts = max_attempts
        self.aim_offset = (float(aim_offset[0]), float(aim_offset[1]))
        self.attempts = 0
        self.detection = None
        self.target = None
        self.aim_reference = None
        self.refined_target = None
        self.state = {}
        self.holding = False
        self.released = False
        self.placed_at_release = False
        self.truth_at_release = None
        self.release_position = None
        self.descent_points = []
        self.phases = []
        self.target_slot = -1
        self.event_peak = 0.0
        self._closed_width = None
        self._armed = {}
        self._t_begin = None
        self._t_home = None
        self._t_end = None

    # Reporting and checks --------------------------------------------------------------

    def phase(self, phase, message=''):
        """Report a phase (and the attempts so far) as feedback."""
        self.phases.append(phase)
        self.port.feedback(phase, self.attempts, message)

    def abort(self, reason, message):
        """End the trial with ``reason`` (one of ``FAILURE_*``)."""
        raise TrialAbort(reason, message)

    def check(self):
        """Abort on a cancel or a trial past its timeout."""
        if self.port.cancelled():
            self.abort(FAILURE_CANCELED, 'the trial was cancelled')
        timeout = self.config.trial_timeout
        if timeout > 0.0 and self._t_begin is not None and \
                self.port.now() - self._t_begin > timeout:
            self.abort(FAILURE_TIMEOUT, f'the trial ran past its {timeout:g} s timeout')

    def ensure_held(self, where):
        """Abort with 'dropped' when the vial is no longer in the grasp."""
        if not self.holding:
            return
        width = self.port.grasp_width()
        if width is not None and self._closed_width is not None and \
                width < self._closed_width - self.config.drop_tolerance:
            self.holding = False
            self.abort(FAILURE_DROPPED,
                       f'the vial left the grasp {where}: the fingers closed to '
                       f'{1000 * width:.1f} mm from {1000 * self._closed_width:.1f} mm')
        truth = self.port.truth()
        if truth is not None and truth.vial_state not in HELD_STATES:
            self.holding = False
            self.abort(FAILURE_DROPPED, f'the vial left the grasp {where}: the truth says '
                       f'{truth.vial_state}')

    # Monitors --------------------------------------------------------------------------

    def armed(self, name, disarm):
        """Record that monitor ``name`` is armed; ``disarm()`` disarms it."""
        self._armed[name] = disarm

    def disarm_all(self):
        """Disarm every monitor armed through ``armed``."""
        while self._armed:
            name, disarm = self._armed.popitem()
            answer = disarm()
            if answer is not None and not answer.success:
                raise PortError(f'disarming {name} failed: {answer.message}')

    def note_events(self, events):
        """Record the peak force of stop events (the real robot's peak contact force)."""
        for event in events:
            if math.isfinite(event.peak_force):
                self.event_peak = max(self.event_peak, event.peak_force)

    # Motion ----------------------------------------------------------------------------

    def tcp_position(self):
        """Return the TCP position now (3,)."""
        return np.asarray(self.port.tcp(), dtype=float)[:3, 3].copy()

    def pose(self, x, y, z):
        """Return the 4x4 TCP pose at ``(x, y, z)`` in the grasp orientation."""
        return pose_matrix((x, y, z), self.config.grasp_rotation)

    def move(self, target, speed, acceleration, what, guarded=False, allow_early=False,
             force_mode_force=0.0, allow_no_monitor=False):
        """Send one linear move and check what it left behind.

        Refuses a target below the safety height (before sending); disarms every monitor
        before an unguarded move; aborts on a cancel ('canceled'), on an unreachable target
        or a missing monitor ('error'), on a move that ended early unless ``allow_early``
        ('error'), on a final pose below the safety height ('safety_stop') and on a vial lost
        from the grasp ('dropped').
        """
        self.check()
        target = np.asarray(target, dtype=float)
        if self.config.below_safety(target[2, 3]):
            self.abort(FAILURE_SAFETY_STOP,
                       f'refused to move {what}: GRIP_z {target[2, 3]:.4f} m is below the '
                       f'safety height {self.config.safety_z:.4f} m')
        if not guarded:
            self.disarm_all()
        if force_mode_force > 0.0:
            outcome = self.port.move(target, speed, acceleration, guarded,
                                     force_mode_force=force_mode_force)
        else:
            outcome = self.port.move(target, speed, acceleration, guarded)
        if outcome.error == MOVE_CANCELED:
            self.abort(FAILURE_CANCELED, f'cancelled while moving {what}')
        if outcome.error == MOVE_NO_MONITOR and allow_no_monitor:
            return outcome
        if outcome.error in (MOVE_UNREACHABLE, MOVE_NO_MONITOR) or \
                (outcome.error != MOVE_OK and not allow_early):
            name = MOVE_ERROR_NAMES.get(outcome.error, str(outcome.error))
            self.abort(FAILURE_ERROR, f'the move {what} failed ({name}): {outcome.message}')
        grip_z = float(np.asarray(outcome.final_pose)[2, 3])
        if self.config.below_safety(grip_z):
            self.abort(FAILURE_SAFETY_STOP,
                       f'GRIP_z {grip_z:.4f} m fell below the safety height '
                       f'{self.config.safety_z:.4f} m moving {what}')
        self.ensure_held(f'moving {what}')
        return outcome

    def move_to(self, xyz, what, speed=None, acceleration=None):
        """Move (unguarded) to ``xyz`` in the grasp orientation, unless already there."""
        if np.linalg.norm(self.tcp_position() - np.asarray(xyz)) <= POSITION_TOL:
            return None
        return self.move(self.pose(*xyz), speed or self.config.speed,
                         acceleration or self.config.acceleration, what)

    def lift_to(self, z, what):
        """Move straight up to TCP height ``z`` (nothing when already at or above it)."""
        p = self.tcp_position()
        if p[2] < z - POSITION_TOL:
            self.move_to((p[0], p[1], z), what)

    def go_above(self, xy):
        """Bring the TCP to the approach height above ``xy``: straight up first, then over."""
        self.lift_to(self.config.approach_z, 'up to the approach height')
        self.move_to((xy[0], xy[1], self.config.approach_z), 'to the approach point')

    def descend(self, xy, guarded, acceleration, point=None, force_mode_force=0.0):
        """Make one descent (an attempt) at TCP ``xy`` from the approach height.

        ``point`` is the intended vial position when it differs from the TCP's (an in-hand
        correction); it is what the search counts as tried. A stop or a jam is returned, not
        aborted on: judging it is the modality's part. With ``slow_approach_clearance`` set, a
        guarded descent is two guarded moves, the monitors armed through both: down to that
        clearance at ``descent_speed`` and on at ``slow_descent_speed``; a stop in the first
        ends the descent there. With ``slow_approach_depth`` set too it is three: the slow
        one ends that far below ``r_z`` and the last goes on at ``descent_speed``. With
        ``force_mode_force`` > 0 (the ``compliant`` modality) it is up to three force-mode
        moves, at ``descent_speed`` down to
        ``compliant_slow_clearance``, at ``compliant_speed`` to ``compliant_slow_depth`` below
        ``r_z`` and at ``descent_speed`` on to the target, each ended by the controller itself:
        at its goal, or at rest on what it met (which ends the descent).
        """
        if self.attempts >= self.max_attempts:
            self.abort(FAILURE_SEARCH_EXHAUSTED,
                       f'no descent left: {self.max_attempts} attempts made')
        if guarded:
            # The monitors were armed at rest above the point: a move now would disarm them
            # (every unguarded move does), and the real arm ends a move up to about 0.5 mm
            # from its goal, more than POSITION_TOL, so go_above could send one. The descent's
            # own target is the point itself, so a start a little off it is corrected on the
            # way down.
            start = self.tcp_position()
            off = np.linalg.norm(start[:2] - np.asarray(xy, dtype=float)[:2])
            if off > APPROACH_TOL or abs(start[2] - self.config.approach_z) > APPROACH_TOL:
                self.abort(FAILURE_ERROR,
                           f'a guarded descent must start at rest above its point: the TCP '
                           f'is {1000 * off:.1f} mm off it at z {start[2]:.4f} m')
        else:
            self.go_above(xy)
        point = tuple(point) if point is not None else (float(xy[0]), float(xy[1]))
        # The feedback's attempt counts descents made, so this one counts once it is sent.
        self.phase(PHASE_DESCEND, f'attempt {self.attempts + 1} at ({point[0]:.4f}, '
                   f'{point[1]:.4f}) m, {"guarded" if guarded else "unguarded"}')
        self.check()
        self.attempts += 1
        self.descent_points.append(point)
        for leg, (z, speed, what) in enumerate(self._descent_legs(guarded, force_mode_force)):
            outcome = self.move(self.pose(xy[0], xy[1], z), speed, acceleration,
                                f'{what} (attempt {self.attempts})', guarded=guarded,
                                allow_early=True, force_mode_force=force_mode_force,
                                allow_no_monitor=leg > 0)
            if outcome.error == MOVE_NO_MONITOR:
                # The monitors were armed through every leg: one that is not any more stopped
                # the arm (and disarmed) as the previous leg came to rest, met on its last
                # millimetre (seen in the cell: a slip seen on the frame after that leg
                # ended, the next leg refused). That is a stop where the arm is: assessed as
                # one, the events read as after any stop.
                outcome = MoveOutcome(
                    MOVE_STOPPED, outcome.final_pose,
                    f'stopped at the end of the previous move: {outcome.message}')
                break
            if outcome.error != MOVE_OK:
                break
            # A force-mode move's sideways give carries on into the next one.
            xy = self.tcp_position()[:2] if force_mode_force > 0.0 else xy
        grip_z = float(np.asarray(outcome.final_pose)[2, 3])
        return Descent(outcome=outcome, grip_z=grip_z, placed=self.config.placed(grip_z),
                       point=point)

    def _descent_legs(self, guarded, force_mode_force):
        """Return the descent's moves as (TCP z, speed, what), top to bottom."""
        c = self.config
        if force_mode_force > 0.0:
            legs = [(c.grip_z_for_clearance(c.compliant_slow_clearance), c.descent_speed,
                     'down to the slow approach'),
                    (c.grip_z_for_clearance(-c.compliant_slow_depth), c.compliant_speed,
                     'slowly past the rim'),
                    (c.descent_z, c.descent_speed, 'down')]
            # A zero clearance or depth drops that boundary (the slow part reaches it).
            if c.compliant_slow_clearance == 0.0:
                legs = legs[1:]
            if c.compliant_slow_depth == 0.0:
                legs = legs[:-2] + [(c.descent_z, c.compliant_speed, 'down')]
            return legs
        if guarded and c.slow_approach_clearance > 0.0:
            legs = [(c.grip_z_for_clearance(c.slow_approach_clearance), c.descent_speed,
                     'down to the slow approach')]
            if c.slow_approach_depth > 0.0:
                return legs + [(c.grip_z_for_clearance(-c.slow_approach_depth),
                                c.slow_descent_speed, 'slowly past the rim'),
                               (c.descent_z, c.descent_speed, 'down')]
            return legs + [(c.descent_z, c.slow_descent_speed, 'down')]
        return [(c.descent_z, c.descent_speed, 'down')]

    # Sensing ---------------------------------------------------------------------------

    def detect(self, refine):
        """Return a usable Detection, or abort with 'detection_failed'."""
        self.check()
        detection = self.port.detect(refine)
        what = 'the close-up image' if refine else 'the home image'
        if not detection.success:
            self.abort(FAILURE_DETECTION, f'no target in {what}: {detection.message}')
        target = detection.target
        if target is None or len(target) != 3 or \
                not all(math.isfinite(float(c)) for c in target):
            self.abort(FAILURE_DETECTION, f'the detection of {what} has no target point')
        bounds = (detection.bound_width, detection.bound_height)
        if not all(math.isfinite(float(b)) and b >= 0.0 for b in bounds):
            self.abort(FAILURE_DETECTION, f'the detection of {what} has no search bounds: '
                       f'{bounds}')
        return detection

    def aimed(self, detected):
        """Return the point to aim at for a ``detected`` target (x, y, z): plus the offset.

        ``detected`` becomes the trial's ``aim_reference``, what a learned offset is measured
        from.
        """
        self.aim_reference = tuple(float(v) for v in detected)
        ox, oy = self.aim_offset
        return (self.aim_reference[0] + ox, self.aim_reference[1] + oy) + \
            self.aim_reference[2:]

    def close_up_position(self, xy):
        """Return the TCP position that puts the camera straight above ``xy`` for a close-up."""
        return tuple(float(c) for c in self.config.close_up_tcp(xy))

    def new_search(self, spacing=None, strategy=None):
        """Return the search around the detected target, bounded by the detection's bounds.

        Its ``next_point()`` returns the next SearchPoint (None when the search left its
        bounds); the configuration chooses this process's SearchState or the planner node.
        ``spacing`` and ``strategy`` default to ``search.spacing`` and ``search.strategy``.
        """
        c = self.config
        spacing = c.search_spacing if spacing is None else spacing
        strategy = c.search_strategy if strategy is None else strategy
        xy = (self.target[0], self.target[1])
        bounds = (self.detection.bound_width, self.detection.bound_height)
        if strategy in EVIDENCE_STRATEGIES:
            # The flat rack top's stop height: the vial's bottom on r_z, V_h of this grasp.
            return stop_height_search.StopHeightSearch(
                xy, bounds, c.grip_z_for_clearance(0.0), c.stop_height_model())
        if c.search_use_planner:
            return _PortSearch(self.port, xy, bounds, spacing, strategy)
        return SearchState(xy, spacing, bounds, strategy=strategy)

    # Steps of the trial ----------------------------------------------------------------

    def _home(self):
        self._t_begin = self.port.now()
        self.phase(PHASE_HOME, 'moving to the home pose')
        c = self.config
        home = pose_matrix(c.home_position, quaternion_matrix(c.home_orientation))
        self.move(home, c.speed, c.acceleration, 'home')
        self._t_home = self.port.now()

    def _detect(self):
        self.phase(PHASE_IMAGE, 'imaging the bench')
        detection = self.detect(refine=False)
        self.detection = detection
        self.target = self.aimed(detection.target)
        truth = self.port.truth()
        if truth is not None and truth.slot_centres:
            centres = np.asarray(truth.slot_centres, dtype=float)[:, :2]
            distance = np.linalg.norm(centres - np.asarray(self.target[:2]), axis=1)
            self.target_slot = int(np.argmin(distance))
        offset = ''
        if any(self.aim_offset):
            offset = (f' (the detection plus the learned offset ({1000 * self.aim_offset[0]:+.2f}'
                      f', {1000 * self.aim_offset[1]:+.2f}) mm)')
        self.phase(PHASE_DETECT, f'target ({self.target[0]:.4f}, {self.target[1]:.4f}) m'
                   f'{offset}, bounds {detection.bound_width:.4f} x '
                   f'{detection.bound_height:.4f} m')

    def _pick(self, modality):
        c = self.config
        # A trial that failed keeps its vial and goes home with it; opening the gripper for
        # the next pick would drop it there. Fingers at a vial's width refuse the pick instead.
        width = self.port.grasp_width()
        if width is not None and \
                c.vial_diameter - HELD_WIDTH_BELOW <= width <= c.vial_diameter + HELD_WIDTH_ABOVE:
            self.holding = True
            self.abort(FAILURE_ERROR, f'the fingers are at {1000 * width:.1f} mm, about the '
                       f"vial's {1000 * c.vial_diameter:g} mm: the gripper seems to hold a vial "
                       '(one a failed trial kept?); take it out (in simulation: /sim/reset) '
                       'before the next trial. The gripper was not opened')
        self.phase(PHASE_PICK, 'opening the gripper')
        self.check()
        opened = self.port.gripper(GRIPPER_OPEN, 0.0, c.grip_force)
        if not opened.success:
            self.abort(FAILURE_ERROR, f'the gripper did not open: {opened.message}')
        modality.before_pick(self)
        grasp = np.array(c.pickup_position)
        above = grasp + (0.0, 0.0, c.pickup_approach_height)
        self.phase(PHASE_PICK, 'to the pick-up pose')
        self.move_to(above, 'above the pick-up')
        self.move_to(grasp, 'down to the grasp', c.pick_speed, c.pick_acceleration)
        self.check()
        closed = self.port.gripper(GRIPPER_CLOSE, 0.0, c.grip_force)
        if not closed.success or not closed.object_detected:
            self.abort(FAILURE_ERROR, 'the gripper closed on no vial at the pick-up pose '
                       f'(width {1000 * closed.width:.1f} mm) {closed.message}'.rstrip())
        self.holding = True
        self._closed_width = float(closed.width)
        self.phase(PHASE_PICK, f'vial grasped at {1000 * closed.width:.1f} mm')
        modality.after_grasp(self)
        self.move_to(above, 'up from the grasp', c.pick_speed, c.pick_acceleration)

    def _approach(self):
        c = self.config
        self.phase(PHASE_APPROACH, 'over the target')
        self.lift_to(c.transit_z, 'up to the transit height')
        z = max(c.transit_z, self.tcp_position()[2])
        self.move_to((self.target[0], self.target[1], z), 'over the target')

    def _release(self, result):
        c = self.config
        grip_z = self.tcp_position()[2]
        if not c.placed(grip_z):
            # The release rule: never open where the vial would fall.
            self.abort(FAILURE_ERROR, f'{self.modality} asked to release with GRIP_z '
                       f'{grip_z:.4f} m, above the placed height: the vial is kept')
        self.disarm_all()
        self.check()
        self.phase(PHASE_RELEASE, ('blind release' if result.blind else 'vial placed') +
                   f' at GRIP_z {grip_z:.4f} m')
        self._t_end = self.port.now()
        self.release_position = tuple(float(v) for v in self.tcp_position())
        # The paper judges the vial before it is let go (None on a real robot). A truth that
        # cannot be read is no reason to keep the vial: the verdict then says so.
        try:
            self.truth_at_release = self.port.truth()
        except PortError:
            self.truth_at_release = None
        opened = self.port.gripper(GRIPPER_MOVE, c.release_width, c.grip_force)
        if not opened.success:
            self.abort(FAILURE_ERROR, f'the gripper did not release: {opened.message}')
        self.holding = False
        self.released = True
        self.placed_at_release = True

    def _leave(self):
        c = self.config
        self.phase(PHASE_RETREAT, 'up to the transit height')
        self.lift_to(c.transit_z, 'up from the rack')
        self.phase(PHASE_RETURN, 'home')
        home = pose_matrix(c.home_position, quaternion_matrix(c.home_orientation))
        self.move(home, c.speed, c.acceleration, 'home')

    def _recover(self, reason):
        """Disarm, lift clear and (unless cancelled) go home; return notes of what failed."""
        c = self.config
        notes = []
        self.phases.append(PHASE_RECOVER)
        try:
            self.port.feedback(PHASE_RECOVER, self.attempts,
                               'lifting clear' + ('' if reason == FAILURE_CANCELED
                                                  else ' and going home'))
            self.disarm_all()
        except PortError as e:
            notes.append(f'recovery: {e}')
        try:
            p = self.tcp_position()
            if p[2] < c.transit_z - POSITION_TOL:
                self._raw_move(self.pose(p[0], p[1], c.transit_z), notes, 'lift clear')
            if reason != FAILURE_CANCELED and not notes:
                home = pose_matrix(c.home_position, quaternion_matrix(c.home_orientation))
                if np.linalg.norm(self.tcp_position() - home[:3, 3]) > POSITION_TOL:
                    self._raw_move(home, notes, 'home')
        except PortError as e:
            notes.append(f'recovery: {e}')
        return notes

    def _raw_move(self, target, notes, what):
        # No cancel or timeout check here: recovery must run after either.
        outcome = self.port.move(target, self.config.speed, self.config.acceleration, False)
        if outcome.error != MOVE_OK:
            name = MOVE_ERROR_NAMES.get(outcome.error, str(outcome.error))
            notes.append(f'recovery move {what} failed ({name}): {outcome.message}')

    def run(self, modality):
        """Run the trial with ``modality`` and return its TrialOutcome."""
        failure, message, notes = FAILURE_NONE, '', []
        try:
            self._home()
            self._detect()
            self._pick(modality)
            self._approach()
            result = modality.insert(self)
            if result.release:
                self._release(result)
                message = result.message
            else:
                failure = result.failure_reason or FAILURE_ERROR
                message = result.message
                self._t_end = self.port.now()
                notes = self._recover(failure)
            if self.released:
                self._leave()
        except (TrialAbort, PortError) as e:
            if isinstance(e, TrialAbort):
                reason, detail = e.reason, e.message
            elif isinstance(e, PortTimeout):
                reason, detail = FAILURE_TIMEOUT, str(e)
            else:
                reason, detail = FAILURE_ERROR, str(e)
            if self.released:
                # The trial ended at the release; what goes wrong after only adds a note.
                notes.append(f'after the release: {reason}: {detail}')
                notes += self._recover(reason)
            else:
                failure, message = reason, detail
                if self._t_end is None:
                    self._t_end = self.port.now()
                notes += self._recover(reason)
        self.phases.append(PHASE_DONE)
        return self._judge(failure, '; '.join([m for m in [message] + notes if m]))

    def _judge(self, failure, message):
        truth = None
        try:
            truth = self.port.truth()
        except PortError as e:
            message = '; '.join(m for m in (message, f'no truth to judge from: {e}') if m)
        success = False
        inserted = -1
        if truth is not None:
            if truth.vial_state == VIAL_IN_SLOT:
                inserted = int(truth.vial_slot)
            if self.released:
                success, failure, verdict = self._verdict(self.truth_at_release, truth)
                message = '; '.join(m for m in (verdict, message) if m)
            peak = float(truth.peak_contact_force)
        else:
            success = self.released and self.placed_at_release
            peak = self.event_peak
        runtime = 0.0
        if self._t_home is not None and self._t_end is not None:
            runtime = max(0.0, self._t_end - self._t_home)
        try:
            self.port.feedback(PHASE_DONE, self.attempts,
                               'success' if success else f'failed: {failure}')
        except PortError:
            pass
        return TrialOutcome(
            modality=self.modality, success=bool(success),
            first_time_success=bool(success and self.attempts == 1),
            attempts=self.attempts, runtime=runtime, peak_contact_force=peak,
            failure_reason=FAILURE_NONE if success else failure, message=message,
            target=self.target, release_position=self.release_position,
            target_slot=self.target_slot, inserted_slot=inserted,
            judged_from_truth=truth is not None, refined_target=self.refined_target,
            descent_points=tuple(self.descent_points),
            phases=tuple(self.phases), released=self.released, vial_held=self.holding,
            ended_at=self._t_end, aim_reference=self.aim_reference,
            aim_offset=self.aim_offset)

    def _verdict(self, held, settled):
        """Return (success, failure reason, message) of a released vial.

        ``held``: the truth at the release (the vial in the fingers; None when it could not be
        read); ``settled``: the truth after the retreat.
        """
        after_ok, after_failure, after = self._settled_verdict(settled)
        if held is None:
            return after_ok, after_failure, f'{after} (no truth at the release)'
        state, slot = held.vial_state, held.vial_slot
        if state == VIAL_IN_SLOT and self.target_slot >= 0 and slot == self.target_slot:
            if after_ok:
                return True, FAILURE_NONE, f'fully inside the targeted slot {slot} at the release'
            return False, after_failure, (f'inside the targeted slot {slot} at the release, '
                                          f'but {after}')
        if state == VIAL_IN_SLOT:
            return False, FAILURE_WRONG_SLOT, (f'inside slot {slot} at the release, not the '
                                               f'targeted slot {self.target_slot}; {after}')
        if state == VIAL_IN_GRASP and slot < 0 and settled.vial_state == VIAL_FALLEN:
            return False, FAILURE_MISSED_RACK, (
                f'released where no rack is{self._nearest_slot_note(held)}: over no slot at '
                'the release, on the bench after it')
        if state == VIAL_PARTIAL:
            before = 'jammed part way into a slot at the release'
        elif state in (VIAL_IN_GRASP, VIAL_ON_RACK):
            before = 'on the rim (not inside a slot) at the release'
        else:
            return False, FAILURE_ERROR, f'at the release the truth says {state}; {after}'
        if after_ok:
            after = (f'{after} after it was let go (slid in: no success, the paper counts a '
                     'vial fully inside before the release)')
        return False, FAILURE_RIM, f'{before}; {after}'

    def _nearest_slot_note(self, truth):
        """' (N mm from the nearest slot centre)' of the release position, or ''."""
        if self.release_position is None or not truth.slot_centres:
            return ''
        centres = np.asarray(truth.slot_centres, dtype=float)[:, :2]
        d = np.min(np.hypot(*(centres - self.release_position[:2]).T))
        return f' ({1000 * d:.0f} mm from the nearest slot centre)'

    def _settled_verdict(self, truth):
        """Return (success, failure reason, message) from the truth after the retreat."""
        state = truth.vial_state
        if state == VIAL_IN_SLOT:
            if self.target_slot >= 0 and truth.vial_slot == self.target_slot:
                return True, FAILURE_NONE, f'in the targeted slot {self.target_slot}'
            return False, FAILURE_WRONG_SLOT, (f'in slot {truth.vial_slot}, not the targeted '
                                               f'slot {self.target_slot}')
        if state in (VIAL_ON_RACK, VIAL_PARTIAL, VIAL_FALLEN):
            what = {VIAL_ON_RACK: 'released on the rack top (rim)',
                    VIAL_PARTIAL: 'released jammed part way into a slot',
                    VIAL_FALLEN: 'fell off the rack after the release'}[state]
            return False, FAILURE_RIM, what
        return False, FAILURE_ERROR, f'after the release the truth says {state}'


def run_trial(port, config, modality, max_attempts=0, aim_offset=(0.0, 0.0)):
    """Run one insertion trial and return its TrialOutcome.

    Args:
        port: a CellPort.
        config: a TrialConfig.
        modality: a registered modality name (``modalities.names()``).
        max_attempts: descents a guarded method may make; 0 = ``config.max_attempts``. The
            visual baseline always makes one.
        aim_offset: (x, y) m added to the detected target (a learned offset,
            ``aim_offset.AimOffset``); it must be zero unless ``config.learn_aim_offset``.

    Raises:
        ValueError: on an unknown modality, a negative ``max_attempts`` or a bad
            ``aim_offset`` (before anything moves: the node rejects such a goal).

    """
    # The modalities import this module, so they are imported only once it is complete.
    from vial_insertion import modalities
    if not isinstance(config, TrialConfig):
        raise TypeError(f'config must be a TrialConfig, got {type(config).__name__}')
    if isinstance(max_attempts, bool) or not isinstance(max_attempts, int) or max_attempts < 0:
        raise ValueError(f'max_attempts must be an integer >= 0 (0: the default), got '
                         f'{max_attempts!r}')
    try:
        offset = tuple(float(v) for v in aim_offset)
    except (TypeError, ValueError):
        offset = ()
    if len(offset) != 2 or not all(math.isfinite(v) for v in offset):
        raise ValueError(f'aim_offset must be two finite numbers (m), got {aim_offset!r}')
    if any(offset) and not config.learn_aim_offset:
        raise ValueError('an aim_offset is given but aim.learn_offset is false: the paper\'s '
                         'methods aim at the detection itself')
    impl = modalities.create(modality)
    limit = max_attempts or config.max_attempts
    return InsertContext(port, config.for_fingertips(impl.fingertips), impl.name,
                         limit, offset).run(impl)
