"""The orchestrator on the whole simulated cell: one insertion per modality, bad input, cancel.

The graph is what ``vial_system`` starts (``System``: every node by its installed executable
with its parameter file), once with rubber fingertips (visual, force) and once with the DIGIT
fingertips (tactile, force_tactile), each for the tests of its module. Each trial's result is
checked against ``/sim/truth`` read after it: the orchestrator's verdict must be what the
simulation says happened to the vial, and the targeted slot the true slot nearest the detected
target. Outcomes are not fixed numbers here (the campaign measures rates: docs/results.md);
what a trial claims must be true.
"""

import threading
import time

import numpy as np
import pytest
from vial_common.action_client import SafeActionClient
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy

from geometry_msgs.msg import PoseStamped
from vial_msgs.action import InsertVial
from vial_msgs.msg import SceneTruth, TrialResult
from vial_msgs.srv import ResetScene, TriggerInsertion

from vial_insertion.system import System

pytestmark = pytest.mark.ros

TRIAL_TIMEOUT = 240.0   # [s wall] one trial on a loaded 2-core host (about 20 s when quiet)
SEED = 1001
# Descents a guarded trial may make here: a search that spends all 25 would take minutes on a
# slow CI host; search_exhausted is checked against the truth like any other verdict.
MAX_ATTEMPTS = 6
HELD = (SceneTruth.VIAL_IN_GRASP,)


class Cell:
    """The test's client of one running system: reset, goals, results, truth."""

    def __init__(self, ros):
        self.ros = ros
        node = ros.node
        self.reset_client = node.create_client(ResetScene, '/sim/reset')
        self.trigger = node.create_client(TriggerInsertion, '/trigger_insertion')
        self.action = SafeActionClient(node, InsertVial, '/insert_vial')
        self._lock = threading.Lock()
        self.results = []
        self.truth = None
        node.create_subscription(TrialResult, '/insertion/trial_result', self._on_result,
                                 QoSProfile(depth=50, reliability=QoSReliabilityPolicy.RELIABLE))
        latched = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                             durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(SceneTruth, '/sim/truth', self._on_truth, latched)
        ros.wait_for_service(self.reset_client, timeout=60)
        ros.wait_for_service(self.trigger, timeout=60)
        ros.wait_for_action(self.action, '/insert_vial', timeout=60)

    def _on_result(self, msg):
        with self._lock:
            self.results.append(msg)

    def _on_truth(self, msg):
        with self._lock:
            self.truth = msg

    def reset(self, seed, hold=True):
        """A new scene, its time held until the trial as vial_campaign resets (the trial then
        starts at the same simulated time and noise on any host)."""
        response = self.ros.call(self.reset_client, ResetScene.Request(seed=seed, hold=hold),
                                 timeout=60)
        assert response.success, response.message

    def fresh_truth(self, after):
        """The first /sim/truth stamped after ``after`` (s of simulated time)."""
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with self._lock:
                t = self.truth
            if t is not None and t.header.stamp.sec + t.header.stamp.nanosec * 1e-9 > after:
                return t
            time.sleep(0.02)
        pytest.fail('no fresh /sim/truth')

    def send(self, modality, max_attempts=0, feedback=None):
        goal = InsertVial.Goal(modality=modality, max_attempts=max_attempts)
        future = self.action.send_goal_async(goal, feedback_callback=feedback)
        return self.ros.wait_future(future, 30, 'the goal response')

    def result_of(self, handle):
        return self.ros.wait_future(handle.get_result_async(), TRIAL_TIMEOUT, 'the trial')

    def published(self, count):
        """Wait until ``count`` TrialResult messages arrived; return them."""
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            with self._lock:
                if len(self.results) >= count:
                    return list(self.results)
            time.sleep(0.02)
        pytest.fail(f'fewer than {count} /insertion/trial_result messages')


def _seconds(stamp):
    return stamp.sec + stamp.nanosec * 1e-9


def check_against_truth(result, truth):
    """The trial's claims hold in the simulation's truth."""
    assert result.judged_from_truth
    centres = np.array([(p.x, p.y) for p in truth.slot_centres])
    nearest = int(np.argmin(np.hypot(*(centres - (result.target.x, result.target.y)).T)))
    assert result.target_slot == nearest
    assert not truth.slot_occupied[result.target_slot], 'the target slot was occupied'
    state = truth.vial_state
    if result.success:
        assert result.failure_reason == ''
        assert state == SceneTruth.VIAL_IN_SLOT and truth.vial_slot == result.target_slot
        assert result.inserted_slot == result.target_slot
        assert result.attempts >= 1 and result.runtime > 0.0
        assert result.first_time_success == (result.attempts == 1)
    elif result.failure_reason == TrialResult.FAILURE_WRONG_SLOT:
        assert state == SceneTruth.VIAL_IN_SLOT and truth.vial_slot != result.target_slot
    elif result.failure_reason == TrialResult.FAILURE_RIM:
        # Not fully inside at the release (the paper's test); it may have slid in since.
        slid_in = state == SceneTruth.VIAL_IN_SLOT and 'slid in' in result.message
        assert slid_in or state in (SceneTruth.VIAL_ON_RACK, SceneTruth.VIAL_PARTIAL,
                                    SceneTruth.VIAL_FALLEN), (result.message, state)
    else:
        # Not released (search exhausted, an error): the vial is kept in the grasp.
        assert state in HELD, (result.failure_reason, result.message, state)
    # The truth's peak at the verdict; a released vial settling afterwards may only add to it.
    assert 0.0 <= result.peak_contact_force <= truth.peak_contact_force + 1e-9


def run_and_check(cell, modality, max_attempts=MAX_ATTEMPTS, seed=SEED):
    cell.reset(seed)
    count = len(cell.published(0))
    phases = []
    handle = cell.send(modality, max_attempts, feedback=lambda f: phases.append(
        (f.feedback.phase, f.feedback.attempt)))
    assert handle.accepted
    answer = cell.result_of(handle)
    result = answer.result.result
    assert result.modality == modality and result.seed == seed
    assert answer.result.success == result.success
    ended = _seconds(result.header.stamp)
    check_against_truth(result, cell.fresh_truth(ended + 0.5))
    published = cell.published(count + 1)[count]
    assert published.success == result.success and published.attempts == result.attempts
    assert published.failure_reason == result.failure_reason
    names = [p for p, _ in phases]
    for phase in ('home', 'image', 'detect', 'pick', 'approach', 'descend', 'done'):
        assert phase in names, (phase, names)
    # Attempts in the feedback never go down and end at the result's count.
    attempts = [a for _, a in phases]
    assert attempts == sorted(attempts) and attempts[-1] == result.attempts
    assert result.attempts <= max(max_attempts, 1)
    return result, names


@pytest.fixture(scope='module')
def aim_file(tmp_path_factory):
    """The rubber system's learned aim offset file (never the user's ~/.ros one)."""
    return tmp_path_factory.mktemp('aim') / 'aim_offset.yaml'


@pytest.fixture(scope='module')
def rubber_system(tmp_path_factory, aim_file):
    # As fast as the host allows (lockstep keeps the outcome that of a paced run: the factor
    # test below runs a trial at 1 too); each test that changes the factor puts 0 back.
    system = System(fingertips='rubber', real_time_factor=0.0,
                    params={'orchestrator': {'aim_offset_file': str(aim_file)}},
                    log_dir=tmp_path_factory.mktemp('rubber_system'))
    with system:
        yield system


def test_visual_and_force_trials_are_judged_as_the_truth_says(rubber_system, ros_client):
    cell = Cell(ros_client)
    result, names = run_and_check(cell, 'visual')
    # The baseline: one blind descent after a close-up image, never a search.
    assert result.attempts == 1 and 'close_up' in names and 'search' not in names
    result, names = run_and_check(cell, 'force')
    assert 'zero' in names


def test_bad_goals_busy_and_cancel(rubber_system, ros_client):
    cell = Cell(ros_client)
    handle = cell.send('telepathy')
    assert handle.accepted     # accepted, then aborted with the reason (module docstring)
    answer = cell.result_of(handle).result
    assert not answer.success and 'unknown modality' in answer.message
    handle = cell.send('force', max_attempts=-1)
    answer = cell.result_of(handle).result
    assert not answer.success and 'max_attempts' in answer.message

    # One trial at a time: a second goal is rejected, the service says busy.
    cell.reset(SEED)
    phases = []
    running = cell.send('force', feedback=lambda f: phases.append(f.feedback.phase))
    assert running.accepted
    deadline = time.monotonic() + 60
    while 'pick' not in phases:
        assert time.monotonic() < deadline, phases
        time.sleep(0.05)
    assert not cell.send('visual').accepted
    reply = ros_client.call(cell.trigger, TriggerInsertion.Request(modality='visual'),
                            timeout=30)
    assert not reply.success and 'busy' in reply.message

    # Cancel once the vial is carried: the arm stops, the vial stays gripped, lifted clear.
    while 'approach' not in phases:
        assert time.monotonic() < deadline, phases
        time.sleep(0.02)
    cancel = ros_client.wait_future(running.cancel_goal_async(), 30, 'the cancel')
    assert len(cancel.goals_canceling) == 1
    answer = cell.result_of(running)
    result = answer.result.result
    assert result.failure_reason == TrialResult.FAILURE_CANCELED, result.message
    truth = cell.fresh_truth(_seconds(result.header.stamp) + 0.5)
    assert truth.vial_state == SceneTruth.VIAL_IN_GRASP
    # Lifted to the transit height (vial bottom 0.10 m over the 0.02 m rack, V_h 0.035 m).
    assert truth.vial_pose.position.z > 0.02 + 0.05
    assert 'recover' in phases

    # The service runs the same trial to its end afterwards.
    cell.reset(SEED + 1)
    reply = ros_client.call(cell.trigger, TriggerInsertion.Request(modality='visual'),
                            timeout=TRIAL_TIMEOUT)
    assert reply.result.modality == 'visual' and reply.result.seed == SEED + 1
    ended = _seconds(reply.result.header.stamp)
    check_against_truth(reply.result, cell.fresh_truth(ended + 0.5))


def set_double(ros_client, node, name, number):
    """Set the double parameter ``name`` of ``node`` live, asserting that it was taken."""
    from rcl_interfaces.msg import ParameterType, ParameterValue
    _set(ros_client, node, name,
         ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(number)))


def set_bool(ros_client, node, name, flag):
    """Set the bool parameter ``name`` of ``node`` live, asserting that it was taken."""
    from rcl_interfaces.msg import ParameterType, ParameterValue
    _set(ros_client, node, name,
         ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=bool(flag)))


def set_string(ros_client, node, name, text):
    """Set the string parameter ``name`` of ``node`` live, asserting that it was taken."""
    from rcl_interfaces.msg import ParameterType, ParameterValue
    _set(ros_client, node, name,
         ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=str(text)))


def _set(ros_client, node, name, value):
    from rcl_interfaces.msg import Parameter
    from rcl_interfaces.srv import SetParameters
    client = ros_client.node.create_client(SetParameters, f'/{node}/set_parameters')
    ros_client.wait_for_service(client)
    request = SetParameters.Request(parameters=[Parameter(name=name, value=value)])
    (answer,) = ros_client.call(client, request).results
    assert answer.successful, answer.reason


def set_real_time_factor(ros_client, factor):
    set_double(ros_client, 'ur5_bridge', 'real_time_factor', factor)


# Force scene 1000: on the rim at the first descent, a search step, placed at the second.
# Both stops are the monitor's, in lockstep, and the trial holds time between its steps: what
# it meets, when and how hard, must not depend on how fast the host runs the simulation
# (issue 15: outcomes that do not depend on the real-time factor).
FACTOR_SEED = 1000


def test_a_force_trials_outcome_does_not_change_with_the_real_time_factor(rubber_system,
                                                                          ros_client):
    cell = Cell(ros_client)
    outcomes = {}
    try:
        for factor in (0.0, 1.0):
            set_real_time_factor(ros_client, factor)
            cell.reset(FACTOR_SEED)
            result = cell.result_of(cell.send('force', MAX_ATTEMPTS)).result.result
            assert result.seed == FACTOR_SEED
            check_against_truth(result, cell.fresh_truth(_seconds(result.header.stamp) + 0.5))
            outcomes[factor] = (result.success, result.attempts, result.failure_reason,
                                result.target_slot, round(result.runtime, 9),
                                result.peak_contact_force, result.release_position.x,
                                result.release_position.y)
    finally:
        set_real_time_factor(ros_client, 0.0)
    # To the bit: the same simulated times, noise and contacts at either factor.
    assert outcomes[0.0] == outcomes[1.0], outcomes
    assert outcomes[0.0][1] == 2, outcomes      # the scene still makes one search step


class TcpTrace:
    """Every /ur5/tcp_pose sample (simulated time, z) while recording."""

    def __init__(self, node):
        self._lock = threading.Lock()
        self._samples = None
        node.create_subscription(PoseStamped, '/ur5/tcp_pose', self._on_pose,
                                 QoSProfile(depth=2000,
                                            reliability=QoSReliabilityPolicy.RELIABLE))

    def _on_pose(self, msg):
        with self._lock:
            if self._samples is not None:
                self._samples.append((_seconds(msg.header.stamp), msg.pose.position.z))

    def start(self):
        with self._lock:
            self._samples = []

    def stop(self):
        with self._lock:
            samples, self._samples = self._samples, None
        return np.array(sorted(samples))


def descent_moving_time(samples, height):
    """Seconds the TCP moved down over the last ``height`` m of the trial's last descent.

    The descent is the trace's last valley (the vial's pick goes lower than an insertion).

    Time at rest inside the descent (the orchestrator sending its next goal) does not count:
    at a real-time factor of 1 it is the host's latency, not the motion's.
    """
    t, z = samples[:, 0], samples[:, 1]
    # The last valley over 50 mm deep (the descent's 45 mm, then the approach before it): the
    # lowest sample after the last one 50 mm above everything after it.
    below = np.minimum.accumulate(z[::-1])[::-1]
    start = int(np.flatnonzero(z > below + 0.05)[-1])
    bottom = start + int(np.argmin(z[start:]))
    top = int(np.flatnonzero(z[:bottom] >= z[bottom] + height)[-1])
    step = np.diff(z[top:bottom + 1])
    # 1 um per 8 ms sample: far below the slowest descent's 40 um, above the arm's jitter at rest.
    return float(np.sum(np.diff(t[top:bottom + 1])[step < -1e-6]))


def test_a_slow_approach_slows_the_last_millimetres_of_a_descent(rubber_system, ros_client):
    # Beyond the paper (orchestrator motion.slow_approach_clearance and slow_approach_depth,
    # set live): scene SEED goes in at the first descent, meeting nothing. The paper's
    # descent: 45 mm at 20 mm/s with the force method's 0.1 m/s^2, 0.2 s to speed up and 0.2 s
    # to slow down (2 mm each), 2.45 s. With the last 3 mm above r_z and the 10 mm below at
    # 5 mm/s: 32 mm as before (1.80 s), then 13 mm at 5 mm/s (0.05 s up and down, 2.65 s),
    # 4.45 s: 2.0 s longer in motion. Slow only to 3 mm below r_z: 32 mm (1.80 s), 6 mm at
    # 5 mm/s (1.25 s), 7 mm at 20 mm/s (0.55 s), 3.60 s: 1.15 s longer.
    # Time held between the trial's steps: the runtimes differ by the motion alone (they
    # also held the host's latency between moves before, 1.80 s longer on a loaded CI host at
    # factor 1, 1.99 s on a quiet one). The motion is simulated time whatever the factor: run
    # at 0.
    cell = Cell(ros_client)
    trace = TcpTrace(ros_client.node)
    results, moving = {}, {}
    cases = {'paper': (0.0, 0.0), 'slow': (0.003, 0.0), 'window': (0.003, 0.003)}
    try:
        set_real_time_factor(ros_client, 0.0)
        for name, (clearance, depth) in cases.items():
            set_double(ros_client, 'orchestrator', 'motion.slow_approach_depth', 0.0)
            set_double(ros_client, 'orchestrator', 'motion.slow_approach_clearance', clearance)
            set_double(ros_client, 'orchestrator', 'motion.slow_approach_depth', depth)
            cell.reset(SEED)
            trace.start()
            result = cell.result_of(cell.send('force', MAX_ATTEMPTS)).result.result
            samples = trace.stop()
            check_against_truth(result, cell.fresh_truth(_seconds(result.header.stamp) + 0.5))
            results[name] = result
            # From 0.5 mm below the descent's start (its first 0.1 s, the same in all).
            moving[name] = descent_moving_time(samples, 0.0445)
    finally:
        set_double(ros_client, 'orchestrator', 'motion.slow_approach_depth', 0.0)
        set_double(ros_client, 'orchestrator', 'motion.slow_approach_clearance', 0.0)
        set_real_time_factor(ros_client, 0.0)
    assert all(r.success and r.attempts == 1 for r in results.values()), \
        {name: (r.success, r.attempts, r.message) for name, r in results.items()}
    # Less the first 0.5 mm (0.1 s): 2.35 s, and 2.0 s more (2.344 and 4.344 s measured).
    assert moving['paper'] == pytest.approx(2.35, abs=0.05), moving
    runtimes = {name: r.runtime for name, r in results.items()}
    for name, longer in (('slow', 2.0), ('window', 1.15)):
        assert moving[name] - moving['paper'] == pytest.approx(longer, abs=0.05), moving
        assert runtimes[name] - runtimes['paper'] == pytest.approx(longer, abs=0.05), runtimes


def test_a_learned_offset_is_learned_from_a_search_aimed_with_next_and_reset(
        rubber_system, ros_client, aim_file):
    # Beyond the paper (aim.learn_offset, set live; /insertion/reset_aim_offset): scene
    # FACTOR_SEED goes in at the second descent, one search step from the detection. Learned
    # from it (one pseudo-sample of zero): half that step. The same scene again is aimed that
    # much off the same detection. Run at factor 0: what is checked is the aim, not the pace.
    import yaml
    from std_srvs.srv import Trigger
    cell = Cell(ros_client)
    reset = ros_client.node.create_client(Trigger, '/insertion/reset_aim_offset')
    ros_client.wait_for_service(reset)
    answer = ros_client.call(reset, Trigger.Request())
    assert answer.success and str(aim_file) in answer.message, answer.message
    assert yaml.safe_load(aim_file.read_text())['offsets'] == {}
    results = []
    try:
        set_real_time_factor(ros_client, 0.0)
        set_bool(ros_client, 'orchestrator', 'aim.learn_offset', True)
        for _ in range(2):
            cell.reset(FACTOR_SEED)
            result = cell.result_of(cell.send('force', MAX_ATTEMPTS)).result.result
            check_against_truth(result, cell.fresh_truth(_seconds(result.header.stamp) + 0.5))
            assert result.success, result.message
            results.append(result)
            if len(results) == 1:
                learned = yaml.safe_load(aim_file.read_text())['offsets']['force']
    finally:
        set_bool(ros_client, 'orchestrator', 'aim.learn_offset', False)
        set_real_time_factor(ros_client, 0.0)
    first, second = results
    assert first.attempts == 2, first.message
    # The sample is the search point the vial went in at, less the aim: one lattice step
    # (2.5 mm along an axis), where the TCP released it within the arm's tracking.
    step = np.array([first.release_position.x - first.target.x,
                     first.release_position.y - first.target.y])
    assert learned['samples'] == 1
    assert sorted(abs(v) for v in (learned['x'], learned['y'])) == pytest.approx(
        [0.0, 0.00125], abs=1e-9)
    assert (learned['x'], learned['y']) == pytest.approx(tuple(step / 2), abs=1e-4)
    aimed = np.array([second.target.x - first.target.x, second.target.y - first.target.y])
    # The same detection (within its pixel noise) plus the learned offset.
    assert np.linalg.norm(aimed - (learned['x'], learned['y'])) < 0.0003, (aimed, learned)
    assert yaml.safe_load(aim_file.read_text())['offsets']['force']['samples'] == 2
    answer = ros_client.call(reset, Trigger.Request())
    assert answer.success and yaml.safe_load(aim_file.read_text())['offsets'] == {}


COMPLIANT_ATTEMPTS = 19


def test_the_compliant_modality_inserts_in_force_mode_and_gently(rubber_system, ros_client):
    # Beyond the paper (modality compliant): its descents in the mujoco backend's force mode,
    # no monitor zeroed or armed. Scene FACTOR_SEED: the force method's first descent stops on
    # the rim (test above); the compliant one's rests there at the set force and the search
    # finds the slot. The truth's peak force stays near the set 8 N, where the force method
    # presses about 100 N. At factor 0: what is checked is the outcome, not the pace.
    cell = Cell(ros_client)
    try:
        set_real_time_factor(ros_client, 0.0)
        cell.reset(FACTOR_SEED)
        phases = []
        # Two rings of the hexagonal search (1 + 6 + 12 points). Before held time the vial's
        # place in the rubber grasp followed the host's timing at factor 0, and one fresh
        # clone's trial of this scene met the rim at all six points of the first ring
        # (2026-12-24); held (Cell.reset), the trial is a function of the scene, but the bound
        # stays the method's search, not a count fitted to one run.
        handle = cell.send('compliant', COMPLIANT_ATTEMPTS,
                           feedback=lambda f: phases.append(f.feedback.phase))
        result = cell.result_of(handle).result.result
        check_against_truth(result, cell.fresh_truth(_seconds(result.header.stamp) + 0.5))
    finally:
        set_real_time_factor(ros_client, 0.0)
    assert result.success, result.message
    assert 'zero' not in phases and 'descend' in phases
    assert result.peak_contact_force < 20.0, result.peak_contact_force
    print(f'compliant, scene {FACTOR_SEED}: {result.attempts} descents, peak '
          f'{result.peak_contact_force:.1f} N, {result.runtime:.2f} s')
