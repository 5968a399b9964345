"""vial_calibrate_tactile: the paper's tactile sensor calibration, run with the arm in the cell.

    vial_calibrate_tactile                      # brings the DIGIT cell up on the calibration jig
    vial_calibrate_tactile --offsets -6,-4,-2,0,2,4,6 --verify -6,-3,0,3,6 --file cal.yaml
    vial_calibrate_tactile --no-system          # against a graph already up (vial_system)

The paper ("Tactile Sensor Calibration"): a vial stands in a tight-fitting rack at a known
place; it is grasped at known offsets along the pad and the tactile position of each grasp is
fitted to the offset by ordinary least squares. Here:

1. the gripper opens above the pick-up slot and ``/digit_tracker/capture_reference`` takes the
   reference set R (nothing on the gel), then ``~/clear_calibration_samples``;
2. for each known offset ``d`` (the vial's place along the pad from its centre): the TCP goes
   down to the grasp shifted by ``-d`` along the pad's horizontal axis (the TCP's y axis in
   base_link: moving the pads by ``-d`` puts the vial at ``+d`` on them), closes, waits for the
   gel to settle, ``~/capture_calibration_sample`` records the mean position of the next
   frames in contact, opens (the vial stays in its slot) and lifts;
3. ``/digit_tracker/calibrate`` fits the samples against the offsets (it refuses fewer than 3
   distinct ones), writes the tracker's ``calibration_file`` and uses the fit from then on; its
   R-squared and residuals are printed;
4. ``--verify`` offsets are grasped the same way, and the position the tracker now reports in
   metres (``/tactile/contact``, the calibrated sensor) is compared with the true offset along
   the pad (``/sim/truth`` ``vial_grasp_offset``, simulation only).

The jig is the scenario ``tactile_calibration``: the reference cell with a pick-up slot of
15.2 mm around the 15 mm vial (0.1 mm radial clearance), so the vial stands where the
calibration assumes it; in the reference's loose 20 mm slot it would stand anywhere within
2.5 mm, and the fit would learn that error. The routine (``run``) is plain Python against two
small interfaces (the arm: ``workflow.CellPort``'s move, gripper, tcp, wait, truth and
tactile_reference; the tracker: ``clear_samples``, ``capture_sample``, ``fit``,
``contact_position``); the tool wires them to ROS.
"""

import argparse
import dataclasses
import math
import pathlib
import sys
import threading
import time

import numpy as np

from vial_insertion import workflow

DEFAULT_OFFSETS_MM = (-6.0, -4.0, -2.0, 0.0, 2.0, 4.0, 6.0)
DEFAULT_VERIFY_MM = (-6.0, -3.0, 0.0, 3.0, 6.0)
SCENARIO = 'tactile_calibration'
SETTLE = 0.3            # [s] at rest after the close, before a sample: the gel settles
POSITION_TOLERANCE = 0.0005   # [m] the bar for a calibrated position
DEFAULT_FILE = '~/.ros/vial_tactile/digit_calibration.yaml'   # digit_tracker.yaml's default


class CalibrationError(RuntimeError):
    """The routine could not go on; the message says which step and why."""


@dataclasses.dataclass
class Fit:
    """The tracker's answer to ``~/calibrate``."""

    slope: float
    intercept: float
    r_squared: float
    residuals: tuple
    file: str
    message: str = ''


@dataclasses.dataclass
class Check:
    """One verification grasp: the known offset, the tracked and the true position (m)."""

    offset: float
    tracked: float
    true: float

    @property
    def error(self):
        """Tracked minus true position along the pad (m)."""
        return self.tracked - self.true


def grasp_positions(grasp, pad_axis, offsets):
    """TCP positions that grasp a vial standing at ``grasp`` at each vial offset on the pad.

    ``pad_axis``: the pad's horizontal axis in base_link (unit). The vial at ``+d`` along the
    pad means the pads (the TCP) at ``-d`` from the vial's axis.
    """
    grasp = np.asarray(grasp, dtype=float)
    axis = np.asarray(pad_axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    return [grasp - d * axis for d in offsets]


def check_offsets(offsets, what):
    """Refuse offsets that cannot be calibrated on: non-finite, or beyond the 20 mm pad image."""
    for d in offsets:
        if not math.isfinite(d) or abs(d) > 0.009:
            raise CalibrationError(f'{what}: offset {1000 * d:g} mm is not within +-9 mm (the '
                                   'DIGIT image spans 20 mm of the pad)')


class Routine:
    """The calibration routine on a cell port and a tracker (see the module doc)."""

    def __init__(self, port, tracker, config, log=print):
        """``config``: the orchestrator's TrialConfig (pick-up pose, speeds, grip force)."""
        # The DIGIT grasp of the tactile trials (the paper: "the same top down grasp that will
        # be used in later experiments").
        config = config.for_fingertips('digit')
        self.port, self.tracker, self.config, self.log = port, tracker, config, log
        c = config
        self.grasp = np.asarray(c.pickup_position, dtype=float)
        self.R = workflow.quaternion_matrix(c.pickup_orientation)
        # The pads' horizontal axis: the TCP's y axis (the 2F-85 grips along its x).
        self.pad_axis = self.R[:, 1]

    def _move(self, p, speed=None, acceleration=None, what='move'):
        c = self.config
        outcome = self.port.move(workflow.pose_matrix(p, self.R), speed or c.speed,
                                 acceleration or c.acceleration, False)
        if outcome.error != workflow.MOVE_OK:
            raise CalibrationError(f'{what}: the move failed ({outcome.error}): '
                                   f'{outcome.message}')

    def _open(self):
        opened = self.port.gripper(workflow.GRIPPER_OPEN, 0.0, self.config.grip_force)
        if not opened.success:
            raise CalibrationError(f'the gripper did not open: {opened.message}')

    def _grasp(self, p):
        """Down to ``p``, close on the vial, settle; the caller opens and lifts."""
        c = self.config
        above = p + (0.0, 0.0, c.pickup_approach_height)
        self._move(above, what='above the calibration slot')
        self._move(p, c.pick_speed, c.pick_acceleration, 'down to the grasp')
        closed = self.port.gripper(workflow.GRIPPER_CLOSE, 0.0, c.grip_force)
        if not closed.success or not closed.object_detected:
            raise CalibrationError('the gripper closed on no vial at the calibration slot '
                                   f'(width {1000 * closed.width:.1f} mm) {closed.message}')
        self.port.wait(SETTLE)

    def _let_go(self, p):
        c = self.config
        self._open()
        self._move(p + (0.0, 0.0, c.pickup_approach_height), c.pick_speed,
                   c.pick_acceleration, 'up from the grasp')

    def run(self, offsets, verify=()):
        """Sample every offset, fit, then verify; return (Fit, [Check])."""
        offsets = [float(d) for d in offsets]
        check_offsets(offsets, '--offsets')
        check_offsets(verify, '--verify')
        c = self.config
        self._move(self.grasp + (0.0, 0.0, c.pickup_approach_height + 0.02),
                   what='above the calibration slot')
        self._open()
        answer = self.port.tactile_reference()
        if not answer.success:
            raise CalibrationError(f'no tactile reference: {answer.message}')
        self.tracker.clear_samples()
        for d, p in zip(offsets, grasp_positions(self.grasp, self.pad_axis, offsets)):
            self._grasp(p)
            try:
                message = self.tracker.capture_sample()
            finally:
                self._let_go(p)     # the vial stays in the jig whatever the tracker said
            self.log(f'offset {1000 * d:+.1f} mm: {message}')
        fit = self.tracker.fit(offsets)
        self.log(f'fit: slope {1000 * fit.slope:.3f} mm per unit, intercept '
                 f'{1000 * fit.intercept:+.3f} mm, R^2 {fit.r_squared:.4f}; residuals [mm] ' +
                 ' '.join(f'{1000 * r:+.3f}' for r in fit.residuals) + f'; written to {fit.file}')
        checks = []
        for d, p in zip(verify, grasp_positions(self.grasp, self.pad_axis, verify)):
            self._grasp(p)
            try:
                tracked = self.tracker.contact_position()
                truth = self.port.truth_msg() if hasattr(self.port, 'truth_msg') else None
                true = float(truth.vial_grasp_offset) if truth is not None else float('nan')
            finally:
                self._let_go(p)
            checks.append(Check(offset=float(d), tracked=tracked, true=true))
            self.log(f'verify {1000 * d:+.1f} mm: tracked {1000 * tracked:+.3f} mm, true '
                     f'{1000 * true:+.3f} mm, error {1000 * (tracked - true):+.3f} mm')
        return fit, checks


# --- ROS ------------------------------------------------------------------------------------

class TrackerClient:
    """The digit tracker's calibration services and its calibrated contact positions."""

    def __init__(self, node, sensor='left', timeout=30.0):
        """Create the clients and the /tactile/contact subscription on ``node``."""
        from rclpy.callback_groups import ReentrantCallbackGroup
        from std_srvs.srv import Trigger
        from vial_common.polled import PolledSubscription
        from vial_msgs.msg import TactileContact
        from vial_msgs.srv import CalibrateTactile
        self._node, self._sensor, self._timeout = node, sensor, timeout
        self._trigger, self._calibrate_type = Trigger, CalibrateTactile
        group = ReentrantCallbackGroup()
        self._clients = {
            name: node.create_client(srv, f'/digit_tracker/{name}', callback_group=group)
            for name, srv in (('capture_calibration_sample', Trigger),
                              ('clear_calibration_samples', Trigger),
                              ('calibrate', CalibrateTactile))}
        self._cond = threading.Condition()
        self._contacts = []
        # Read when a sample asks (vial_common.polled), not a callback per frame: 120 frames a
        # simulated second through this process's executor had cost it a third of a core.
        self._contact_sub = PolledSubscription(node, TactileContact, '/tactile/contact',
                                               depth=200)

    def _take_contacts(self):
        """The sensor's frames received since the last look, into ``_contacts``."""
        self._contacts += [m for m in self._contact_sub.take() if m.sensor == self._sensor]
        del self._contacts[:-200]

    def _call(self, name, request):
        client = self._clients[name]
        if not client.wait_for_service(timeout_sec=5.0):
            raise CalibrationError(f'/digit_tracker/{name} is not served (is digit_tracker '
                                   'running, with DIGIT fingertips?)')
        future = client.call_async(request)
        deadline = time.monotonic() + self._timeout
        while not future.done():
            if time.monotonic() > deadline:
                raise CalibrationError(f'/digit_tracker/{name} did not answer within '
                                       f'{self._timeout:g} s')
            time.sleep(0.01)
        return future.result()

    def clear_samples(self):
        """Forget the tracker's recorded samples."""
        self._call('clear_calibration_samples', self._trigger.Request())

    def capture_sample(self):
        """Record one sample; return the tracker's message; CalibrationError if refused.

        The tracker judges it on frames taken after the request (digit_tracker's
        ``_frames_since``), so a lagging tracker's frames from before the close do not count.
        """
        answer = self._call('capture_calibration_sample', self._trigger.Request())
        if not answer.success:
            raise CalibrationError(f'sample refused: {answer.message}')
        return answer.message

    def fit(self, offsets):
        """Fit the samples against ``offsets``; return a Fit; CalibrationError if refused."""
        answer = self._call('calibrate', self._calibrate_type.Request(
            offsets=[float(d) for d in offsets]))
        if not answer.success:
            raise CalibrationError(f'/digit_tracker/calibrate refused: {answer.message}')
        return Fit(slope=answer.slope, intercept=answer.intercept, r_squared=answer.r_squared,
                   residuals=tuple(answer.residuals), file=answer.file, message=answer.message)

    def contact_position(self, frames=5):
        """Mean calibrated position (m) of the next ``frames`` frames in contact."""
        from vial_insertion.ros_port import seconds_of
        now = self._node.get_clock().now().nanoseconds * 1e-9
        deadline = time.monotonic() + self._timeout
        with self._cond:
            while True:
                self._take_contacts()
                fresh = [m for m in self._contacts
                         if seconds_of(m.header.stamp) >= now and m.in_contact and
                         m.calibrated]
                if len(fresh) >= frames:
                    return float(np.mean([m.position for m in fresh[:frames]]))
                if time.monotonic() > deadline:
                    raise CalibrationError(f'fewer than {frames} calibrated frames in contact '
                                           f'from the {self._sensor} DIGIT in '
                                           f'{self._timeout:g} s')
                self._cond.wait(0.002)      # a polled frame wakes nothing


def parse_mm(text, what):
    """Parse a comma-separated list of millimetres into metres; ValueError naming ``what``."""
    try:
        values = [float(v) / 1000.0 for v in text.split(',') if v.strip()]
    except ValueError:
        raise ValueError(f'{what} expects millimetres separated by commas, got {text!r}') \
            from None
    return values


def _parser():
    parser = argparse.ArgumentParser(
        prog='vial_calibrate_tactile', description=__doc__.split('\n\n')[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split('\n\n', 1)[1])
    parser.add_argument('--offsets', default=','.join(f'{d:g}' for d in DEFAULT_OFFSETS_MM),
                        help='known vial offsets along the pad [mm], comma-separated')
    parser.add_argument('--verify', default=','.join(f'{d:g}' for d in DEFAULT_VERIFY_MM),
                        help='offsets [mm] grasped after the fit and compared with the truth '
                             '(empty: none)')
    parser.add_argument('--file', default=DEFAULT_FILE,
                        help='the calibration file the tracker writes (default: %(default)s, '
                             "digit_tracker's own default; vial_system's simulated cell loads "
                             "the shipped vial_tactile/config/digit_calibration_sim.yaml unless "
                             'told --param digit_tracker:calibration_file=...)')
    parser.add_argument('--scenario', default=SCENARIO,
                        help='scenario of the cell brought up (default: the calibration jig)')
    parser.add_argument('--no-system', action='store_true',
                        help='use the graph already up instead of bringing the DIGIT cell up')
    parser.add_argument('--log-dir', default=None, help="the nodes' log folder")
    parser.add_argument('--real-time-factor', type=float, default=1.0,
                        help='pace of the simulated cell brought up (0: as fast as the host '
                             'allows; lockstep keeps the trackers\' samples the same; '
                             'default: %(default)s)')
    return parser


def main(argv=None):
    """Run the calibration; 0 on a fit (and every verification within 0.5 mm), else 1 or 2."""
    args = _parser().parse_args(argv)
    try:
        offsets = parse_mm(args.offsets, '--offsets')
        verify = parse_mm(args.verify, '--verify')
        check_offsets(offsets, '--offsets')
        check_offsets(verify, '--verify')
        if not args.real_time_factor >= 0.0 or not math.isfinite(args.real_time_factor):
            raise ValueError(f'--real-time-factor must be >= 0 and finite, got '
                             f'{args.real_time_factor}')
    except (ValueError, CalibrationError) as e:
        print(f'vial_calibrate_tactile: {e}', file=sys.stderr)
        return 2
    import contextlib
    import rclpy
    from rclpy.parameter import Parameter
    from vial_common.executors import QueueAwareExecutor
    from vial_common.threaded_clock import take_clock_in_a_thread
    from vial_insertion.ros_port import RosCellPort
    from vial_insertion.system import System, SystemStartError
    # Always named, so that the simulated cell's shipped calibration is never rewritten.
    params = {'digit_tracker': {'calibration_file': str(
        pathlib.Path(args.file).expanduser().absolute())}}
    system = contextlib.nullcontext() if args.no_system else System(
        fingertips='digit', scenario=args.scenario, params=params, log_dir=args.log_dir,
        real_time_factor=args.real_time_factor)
    try:
        with system:
            context = rclpy.Context()
            rclpy.init(context=context)
            node = rclpy.create_node('vial_calibrate_tactile', context=context,
                                     parameter_overrides=[Parameter('use_sim_time',
                                                                    value=True)])
            take_clock_in_a_thread(node)
            executor = QueueAwareExecutor(num_threads=3, context=context)
            executor.add_node(node)
            spinner = threading.Thread(target=executor.spin, daemon=True)
            spinner.start()
            try:
                port = RosCellPort(node)
                tracker = TrackerClient(node)
                deadline = time.monotonic() + 30.0
                while port.missing(['/ur5/gripper', '/digit_tracker/capture_reference']):
                    if time.monotonic() > deadline:
                        raise CalibrationError('not served: ' + ', '.join(port.missing(
                            ['/ur5/gripper', '/digit_tracker/capture_reference'])))
                    time.sleep(0.1)
                config = workflow.load_config()
                fit, checks = Routine(port, tracker, config,
                                      log=lambda line: print(line, flush=True)).run(
                                          offsets, verify)
            finally:
                executor.shutdown(timeout_sec=5)
                node.destroy_node()
                context.try_shutdown()
    except (CalibrationError, workflow.PortError, SystemStartError) as e:
        print(f'vial_calibrate_tactile: {e}', file=sys.stderr)
        return 1
    errors = [abs(c.error) for c in checks if math.isfinite(c.error)]
    worst = max(errors) if errors else float('nan')
    print(f'calibration: R^2 {fit.r_squared:.4f} over {len(offsets)} offsets, written to '
          f'{fit.file}' + (f'; verification: worst error {1000 * worst:.3f} mm over '
                           f'{len(errors)} grasps (bar {1000 * POSITION_TOLERANCE:g} mm)'
                           if errors else ''), flush=True)
    return 0 if not errors or worst <= POSITION_TOLERANCE else 1


if __name__ == '__main__':
    sys.exit(main())
