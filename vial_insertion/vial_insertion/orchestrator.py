"""orchestrator: runs insertion trials (``workflow.run_trial``) on the ROS graph.

Interfaces (DESIGN section 4):
    ``/insert_vial`` (vial_msgs/action/InsertVial): one trial; feedback names the phase and
    the descents made so far; cancellable (the arm stops, the vial stays gripped and the arm
    lifts clear to the transit height, result ``canceled``).
    ``/trigger_insertion`` (vial_msgs/srv/TriggerInsertion): the same trial for a plain
    ``ros2 service call``.
    ``/insertion/trial_result`` (vial_msgs/msg/TrialResult): one message per finished trial
    (not for a request refused before anything moved).
    ``/insertion/reset_aim_offset`` (std_srvs/srv/Trigger): forget the learned aim offset
    (``aim_offset``; beyond the paper, used with ``aim.learn_offset`` true) and write the
    empty file; the remedy for a file that cannot be read.

One trial at a time: a goal or request while a trial runs is REJECTED (the running trial is
never aborted by a newcomer; the arm may be carrying a vial) and logged; the service answers
``success: false`` with the reason. A goal with an unknown modality or a negative
``max_attempts``, or one that needs a node of the graph that is not up (the orchestrator names
the service it waits for), is accepted and ABORTED with the reason in its result before
anything moves, so that ``ros2 action send_goal`` shows why.

Parameters: every key of ``config/orchestrator.yaml`` (``workflow.CONFIG_KEYS``, e.g.
``motion.descent_speed``) with the same defaults, checked as ``workflow.TrialConfig`` checks
them (a bad value stops the start, or is refused on a live change, naming the key); each trial
uses the values of its start. Besides: ``use_truth`` (judge from ``/sim/truth``; false on a
real robot: judged by the paper's own test at the release) and the wall-clock limits of the
port (``ros_port.RosCellPort``), and the learned aim offset's file and update
(``aim_offset_*``). With ``aim.learn_offset`` true, a trial aims at the detection plus its
modality's learned offset and, once it released the vial as placed, updates it; while the file
cannot be read such a trial is refused with the reason, never run with a silent zero.
"""

import math
import threading
import time
import traceback

from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.qos import QoSProfile, QoSReliabilityPolicy

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from vial_msgs.action import InsertVial
from vial_msgs.msg import TrialResult
from std_srvs.srv import Trigger
from vial_msgs.srv import TriggerInsertion
from vial_common.node_main import run_node
from vial_common.threaded_clock import take_clock_in_a_thread

from vial_insertion import aim_offset, modalities, ros_port, workflow

# Node parameters beyond the trial configuration: name -> (default, description).
NODE_PARAMETERS = {
    'use_truth': (True, 'judge trials from /sim/truth (simulation); false on a real robot'),
    'hold_simulation': (True, 'hold simulated time between the trial\'s steps (/sim/hold, '
                              'where served): outcomes then do not depend on the host'),
    'service_timeout': (30.0, 'longest wait for a service answer [s wall]'),
    'move_timeout': (300.0, 'longest wait for one linear move [s wall]'),
    'event_timeout': (2.0, 'after a stopped guarded move, longest wait for the stop event '
                           '[s wall]'),
    'state_timeout': (10.0, 'longest wait for a fresh TCP pose, finger opening or truth '
                            '[s wall]'),
    'aim_offset_file': (aim_offset.DEFAULT_FILE, 'the learned aim offset file (aim.learn_offset'
                        '; beside the hand-eye calibration); empty: kept in memory only'),
    'aim_offset_window': (aim_offset.DEFAULT_WINDOW, 'samples after which the learned offset '
                          'becomes an exponentially weighted mean'),
    'aim_offset_prior': (aim_offset.DEFAULT_PRIOR, 'pseudo-samples of zero offset the learned '
                         'mean starts from'),
    'aim_offset_max_sample': (aim_offset.DEFAULT_MAX_SAMPLE, 'a sample farther from the aim is '
                              'refused [m]'),
    'aim_offset_method': ('mean', 'how the offset is learned: mean (of where vials went in) '
                          'or posterior (from where they went in and where descents met the '
                          'rim; vial_insertion.aim_offset)'),
    'aim_offset_capture_radius': (aim_offset.DEFAULT_CAPTURE_RADIUS, 'posterior: the slot\'s '
                                  'capture radius with this modality [m]'),
    'aim_offset_residual_std': (aim_offset.DEFAULT_RESIDUAL_STD, 'posterior: a trial\'s own '
                                'random aim error, per axis [m]'),
    'aim_offset_prior_std': (aim_offset.DEFAULT_PRIOR_STD, 'posterior: the calibration error '
                             'expected, per axis [m]'),
}
# How often the start-up report names the services still missing [s wall].
REPORT_PERIOD = 5.0
# [s wall] a service the graph serves may not be matched by this node's clients yet (a system
# just up, a loaded host): how long a goal waits for that before it is refused.
DISCOVERY_GRACE = 3.0


def _stamp(seconds):
    sec = int(math.floor(seconds))
    nanosec = int(round((seconds - sec) * 1e9))
    if nanosec >= 1_000_000_000:   # round() carried: 20.9999999996 s is 21 s, not 20 s
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return Time(sec=sec, nanosec=nanosec)


def _point(xyz):
    if xyz is None:
        nan = float('nan')
        return Point(x=nan, y=nan, z=nan)
    return Point(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))


def required_services(modality, config):
    """Return the services a trial of ``modality`` calls (the move action aside)."""
    services = list(ros_port.COMMON_SERVICES)
    if modality in ('force', 'force_tactile'):
        services += ros_port.FORCE_SERVICES
    if modality in ('tactile', 'force_tactile', 'compliant_tactile'):
        services += ros_port.TACTILE_SERVICES
    if config.search_use_planner and modality != 'visual':
        services += ros_port.PLANNER_SERVICES
    return services


class Orchestrator(Node):
    """Serves /insert_vial and /trigger_insertion; one trial at a time."""

    def __init__(self):
        """Declare and check the parameters, bind the port, serve.

        Raises:
            ValueError: on a bad parameter, naming it.

        """
        super().__init__('orchestrator')
        take_clock_in_a_thread(self)    # /clock without an executor round a message
        try:
            self._declare_parameters()
        except ParameterException as e:
            raise ValueError(e.args[0] if e.args else str(e)) from None
        self._config = self._config_from(self._parameter_values())
        p = {name: self.get_parameter(name).value for name in NODE_PARAMETERS}
        for name in ('service_timeout', 'move_timeout', 'event_timeout', 'state_timeout'):
            if not float(p[name]) > 0.0:
                raise ValueError(f'{name} must be > 0 s, got {p[name]!r}')
        self._lock = threading.Lock()
        self._busy = None               # the running trial's modality
        self._shutting_down = False
        self.port = ros_port.RosCellPort(
            self, use_truth=bool(p['use_truth']), service_timeout=float(p['service_timeout']),
            move_timeout=float(p['move_timeout']), event_timeout=float(p['event_timeout']),
            state_timeout=float(p['state_timeout']), hold=bool(p['hold_simulation']))
        self._aim, self._aim_error = None, None
        self._aim_args = dict(
            path=p['aim_offset_file'] or None, window=p['aim_offset_window'],
            prior=float(p['aim_offset_prior']), max_sample=float(p['aim_offset_max_sample']),
            method=p['aim_offset_method'],
            capture_radius=float(p['aim_offset_capture_radius']),
            residual_std=float(p['aim_offset_residual_std']),
            prior_std=float(p['aim_offset_prior_std']))
        # A bad parameter stops the start. A file that cannot be read does not: trials with
        # aim.learn_offset are refused (with the reason) until a reset replaces it.
        try:
            learner = aim_offset.AimOffset(**self._aim_args, load=False)
        except ValueError as e:
            raise ValueError(f'aim_offset_{e}') from None     # e: 'window must be ...'
        try:
            learner.load()
            self._aim = learner
        except ValueError as e:
            self._aim_error = f'{e}; /insertion/reset_aim_offset replaces it'
            self.get_logger().error(f'{self._aim_error}: trials with aim.learn_offset are '
                                    'refused until then')
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._pub_result = self.create_publisher(
            TrialResult, '/insertion/trial_result',
            QoSProfile(depth=50, reliability=QoSReliabilityPolicy.RELIABLE))
        serving = ReentrantCallbackGroup()
        self._action = ActionServer(
            self, InsertVial, '/insert_vial', execute_callback=self._execute,
            goal_callback=self._on_goal, cancel_callback=self._on_cancel,
            callback_group=serving)
        self.create_service(TriggerInsertion, '/trigger_insertion', self._on_trigger,
                            callback_group=serving)
        self.create_service(Trigger, '/insertion/reset_aim_offset', self._on_reset_aim,
                            callback_group=serving)
        self._reported = None
        self.create_timer(REPORT_PERIOD, self._report_missing,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(
            f"serving /insert_vial and /trigger_insertion: modalities "
            f"{', '.join(modalities.names())}; judged from "
            f"{'/sim/truth' if p['use_truth'] else 'the paper test (no truth)'}")

    # Parameters ------------------------------------------------------------------------

    def _declare_parameters(self):
        defaults = workflow.TrialConfig()
        for key, (field, _) in workflow.CONFIG_KEYS.items():
            value = getattr(defaults, field)
            if isinstance(value, tuple):
                value = [float(v) for v in value]
            self.declare_parameter(key, value, ParameterDescriptor(
                description=f'trial configuration {key} (see config/orchestrator.yaml)'))
        for name, (default, description) in NODE_PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(
                description=description, read_only=True))

    def _parameter_values(self, changes=()):
        values = {key: self.get_parameter(key).value for key in workflow.CONFIG_KEYS}
        values.update({p.name: p.value for p in changes if p.name in workflow.CONFIG_KEYS})
        return values

    @staticmethod
    def _config_from(values):
        mapping = {key: list(v) if isinstance(v, (list, tuple)) or hasattr(v, 'tolist')
                   else v for key, v in values.items()}
        return workflow.TrialConfig.from_mapping(mapping)

    def _on_set_parameters(self, params):
        try:
            config = self._config_from(self._parameter_values(params))
        except ValueError as e:
            self.get_logger().warn(f'parameter change refused: {e}')
            return SetParametersResult(successful=False, reason=str(e))
        with self._lock:
            self._config = config
        return SetParametersResult(successful=True)

    # The learned aim offset -----------------------------------------------------------

    def _on_reset_aim(self, request, response):
        with self._lock:
            try:
                # With a file that cannot be read, the reset is what replaces it.
                learner = self._aim or aim_offset.AimOffset(**self._aim_args, load=False)
                learner.reset()
            except OSError as e:
                response.success = False
                response.message = f'the aim offset file could not be written: {e}'
                self.get_logger().error(response.message)
                return response
            self._aim, self._aim_error = learner, None
        where = learner.path if learner.path is not None else 'memory only'
        response.success, response.message = True, f'learned aim offset reset ({where})'
        self.get_logger().info(response.message)
        return response

    def _aim_offset_for(self, modality, config):
        """Return (offset, None), or (None, the reason a learning trial cannot start)."""
        if not config.learn_aim_offset:
            return (0.0, 0.0), None
        with self._lock:
            if self._aim is None:
                return None, f'aim.learn_offset is true but {self._aim_error}'
            return self._aim.offset(modality), None

    def _learn_from(self, outcome, config):
        if not config.learn_aim_offset:
            return
        log = self.get_logger()
        with self._lock:
            learner = self._aim
            if learner is None:
                return
            try:
                accepted, message = aim_offset.learn(learner, outcome)
            except (OSError, ValueError) as e:
                log.error(f'learned aim offset not saved: {e}')
                return
        log.info(f'learned aim offset: {message}' if accepted
                 else f'learned aim offset unchanged: {message}')

    # Start-up report -------------------------------------------------------------------

    def _report_missing(self):
        services = set(ros_port.COMMON_SERVICES + ros_port.FORCE_SERVICES
                       + ros_port.TACTILE_SERVICES + ros_port.PLANNER_SERVICES)
        missing = self.port.missing(sorted(services))
        if missing == self._reported:
            return
        self._reported = missing
        if missing:
            self.get_logger().warn(f"waiting for {', '.join(missing)} (trials that need them "
                                   'are refused until they are up)')
        else:
            self.get_logger().info('every service of the graph is up')

    # Requests --------------------------------------------------------------------------

    def _claim(self, modality):
        """Mark a trial as running; return None, or the reason it cannot start now."""
        with self._lock:
            if self._shutting_down:
                return 'the orchestrator is shutting down'
            if self._busy is not None:
                return f'busy: a {self._busy} trial is running (one trial at a time)'
            self._busy = modality or '?'
            return None

    def _release(self):
        with self._lock:
            self._busy = None

    def _on_goal(self, goal):
        reason = self._claim(goal.modality)
        if reason is not None:
            self.get_logger().warn(f'/insert_vial goal {goal.modality!r} rejected: {reason}')
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def _on_cancel(self, goal_handle):
        self.get_logger().info('/insert_vial: cancel requested; stopping the trial')
        return CancelResponse.ACCEPT

    def _execute(self, goal_handle):
        goal = goal_handle.request
        try:
            def feedback(phase, attempt, message):
                goal_handle.publish_feedback(
                    InsertVial.Feedback(phase=phase, attempt=attempt, message=message))

            success, message, result = self._run(
                goal.modality, goal.max_attempts, feedback,
                lambda: goal_handle.is_cancel_requested or self._shutting_down)
        finally:
            self._release()
        if goal_handle.is_cancel_requested and \
                result.failure_reason == workflow.FAILURE_CANCELED:
            goal_handle.canceled()
        elif success:
            goal_handle.succeed()
        else:
            goal_handle.abort()
        return InsertVial.Result(success=success, message=message, result=result)

    def _on_trigger(self, request, response):
        reason = self._claim(request.modality)
        if reason is not None:
            self.get_logger().warn(f'/trigger_insertion {request.modality!r} refused: {reason}')
            response.success, response.message = False, reason
            response.result = TrialResult(modality=request.modality,
                                          failure_reason=TrialResult.FAILURE_ERROR,
                                          message=reason)
            return response
        try:
            success, message, result = self._run(
                request.modality, request.max_attempts, None, lambda: self._shutting_down)
        finally:
            self._release()
        response.success, response.message, response.result = success, message, result
        return response

    # The trial -------------------------------------------------------------------------

    def _refused(self, modality, reason):
        self.get_logger().error(f'trial refused before it started: {reason}')
        result = TrialResult(modality=modality, failure_reason=TrialResult.FAILURE_ERROR,
                             message=reason, target=_point(None),
                             release_position=_point(None), target_slot=-1, inserted_slot=-1)
        return False, reason, result

    def _run(self, modality, max_attempts, feedback, cancelled):
        """Run one trial; return (success, message, TrialResult)."""
        if modality not in modalities.names():
            return self._refused(modality, f'unknown modality {modality!r}; known: '
                                 f"{', '.join(modalities.names())}")
        if max_attempts < 0:
            return self._refused(modality, f'max_attempts must be >= 0 (0: the default '
                                 f'{self._config.max_attempts}), got {max_attempts}')
        with self._lock:
            config = self._config
        offset, reason = self._aim_offset_for(modality, config)
        if reason is not None:
            return self._refused(modality, reason)
        required = required_services(modality, config)
        missing = self.port.missing(required)
        deadline = time.monotonic() + DISCOVERY_GRACE
        while missing and time.monotonic() < deadline and not cancelled():
            # Served in the graph is not yet matched by our clients: give discovery a moment.
            time.sleep(0.05)
            missing = self.port.missing(required)
        if missing:
            return self._refused(modality, f"a {modality} trial needs {', '.join(missing)}, "
                                 'not available: is every node of the graph running?')
        log = self.get_logger()

        def on_feedback(phase, attempt, message):
            log.info(f'[{modality}] {phase} (attempts {attempt}): {message}')
            if feedback is not None:
                feedback(phase, attempt, message)

        try:
            self.port.begin(on_feedback, cancelled)
        except workflow.PortError as e:
            return self._refused(modality, f'cannot hold simulated time: {e}')
        try:
            return self._run_begun(modality, max_attempts, config, offset, log)
        finally:
            try:
                self.port.end()
            except workflow.PortError as e:
                log.error(f'after the trial: {e}')

    def _run_begun(self, modality, max_attempts, config, offset, log):
        """The trial once the port has begun it."""
        seed = 0
        if self.port.use_truth:
            try:
                # The scene this trial runs on, pinned: no truth of another one is used.
                seed = int(self.port.scene().seed)
            except workflow.PortError as e:
                return self._refused(modality, f'no scene truth: {e}')
        log.info(f'{modality} trial starting (scene seed {seed}, max_attempts '
                 f'{max_attempts or config.max_attempts}'
                 + (f', learned aim offset ({1000 * offset[0]:+.2f}, {1000 * offset[1]:+.2f}) mm'
                    if config.learn_aim_offset else '') + ')')
        try:
            outcome = workflow.run_trial(self.port, config, modality, max_attempts, offset)
        except Exception as e:  # noqa: B902 - a bug must not take the node down mid-cell
            log.error(f'trial crashed: {e!r}\n{traceback.format_exc()}')
            # The trial started: its crash is a failed trial of the record, published as one.
            _, reason, result = self._refused(modality, f'internal error: {e!r}')
            result.seed = seed
            result.header.frame_id = 'base_link'
            self._pub_result.publish(result)
            return False, reason, result
        self._learn_from(outcome, config)
        result = self._result_msg(outcome, seed)
        self._pub_result.publish(result)
        line = (f'{modality} trial: {"SUCCESS" if outcome.success else "FAILED"}'
                f'{"" if outcome.success else " (" + outcome.failure_reason + ")"}, '
                f'{outcome.attempts} attempt(s), {outcome.runtime:.2f} s, peak '
                f'{outcome.peak_contact_force:.1f} N: {outcome.message}')
        # Two call sites: rclpy refuses one call site logging at two severities.
        if outcome.success:
            log.info(line)
        else:
            log.warning(line)
        return outcome.success, outcome.message, result

    @staticmethod
    def _result_msg(outcome, seed):
        msg = TrialResult(
            modality=outcome.modality, success=outcome.success,
            first_time_success=outcome.first_time_success, attempts=outcome.attempts,
            runtime=float(outcome.runtime), peak_contact_force=float(outcome.peak_contact_force),
            failure_reason=outcome.failure_reason, message=outcome.message,
            target=_point(outcome.target), release_position=_point(outcome.release_position),
            target_slot=int(outcome.target_slot), inserted_slot=int(outcome.inserted_slot),
            judged_from_truth=outcome.judged_from_truth, seed=seed)
        if outcome.ended_at is not None:
            msg.header.stamp = _stamp(outcome.ended_at)
        msg.header.frame_id = 'base_link'
        return msg

    def request_shutdown(self):
        """Make a running trial see a cancel (it stops the arm and lifts clear)."""
        with self._lock:
            self._shutting_down = True


def main(args=None):
    """Run the orchestrator until Ctrl-C."""
    # The trial blocks one thread for minutes on futures the others complete.
    run_node(Orchestrator, 'orchestrator', ValueError,
             num_threads=6, close=lambda node: node.request_shutdown(), args=args)


if __name__ == '__main__':
    main()
