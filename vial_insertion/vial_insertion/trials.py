"""vial_trials: bring the cell up, run insertion trials per modality, print a line per trial.

    vial_trials --modalities visual,force,tactile,force_tactile --trials 1 --seed 1000

For each modality, trial ``k`` (0-based) resets the scene with seed ``seed + k`` (the same
scenes for every modality: a paired comparison) and sends one ``/insert_vial`` goal; the
orchestrator judges it (``/sim/truth``) and the line printed is its TrialResult. The paper
ran the visual and force methods with rubber fingertips and the tactile ones with the DIGITs
(a different gripper set-up), so the modalities are grouped by fingertip kind and the system
(``vial_system``'s ``System``) is brought up once per kind. ``--output FILE`` appends every
result as a JSON line. The summary at the end gives, per modality: success rate, first-time
success rate, mean attempts and runtime (over all trials), and the failure reasons.

The full campaign tool with recording and resume is ``vial_campaign`` (issue 6); this is the
thin end-to-end path it grows from, and what ``make demo`` runs.
"""

import argparse
import collections
import json
import math
import signal
import sys
import threading
import time

import rclpy
from vial_common.action_client import SafeActionClient

from vial_msgs.action import InsertVial
from vial_msgs.srv import ResetScene

from vial_common.executors import QueueAwareExecutor
from vial_insertion import modalities
from vial_insertion.system import parse_assignment, parse_node_params, System
from vial_insertion.system import SystemStartError

# The fingertips each modality runs with (the paper: rubber pads for visual and force, the
# DIGIT fingertips for the tactile method): each modality's own ``fingertips``.
FINGERTIPS = {name: modalities.REGISTRY[name].fingertips for name in modalities.names()}
TRIAL_TIMEOUT = 900.0   # [s wall] one trial, at most


class TrialClient:
    """/sim/reset and /insert_vial from a node of its own (own rclpy Context)."""

    def __init__(self):
        """Create the node and spin it in a background thread."""
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('vial_trials', context=self.context)
        self._reset = self.node.create_client(ResetScene, '/sim/reset')
        self._insert = SafeActionClient(self.node, InsertVial, '/insert_vial')
        self._executor = QueueAwareExecutor(num_threads=2, context=self.context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._executor.spin, daemon=True)
        self._thread.start()

    def wait_ready(self, timeout=60.0):
        """Wait for /sim/reset and /insert_vial; RuntimeError naming the missing one."""
        if not self._reset.wait_for_service(timeout_sec=timeout):
            raise RuntimeError('/sim/reset is not served')
        if not self._insert.wait_for_server(timeout_sec=timeout):
            raise RuntimeError('/insert_vial is not served')

    @staticmethod
    def _wait(future, timeout, what):
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                raise RuntimeError(f'{what} did not finish within {timeout:g} s')
            time.sleep(0.01)
        return future.result()

    def reset(self, seed):
        """Reset the scene, its time held until the trial (a trial then starts at the same
        simulated time and noise on any host: ur5_bridge, /sim/hold); RuntimeError when
        refused."""
        response = self._wait(self._reset.call_async(ResetScene.Request(seed=seed, hold=True)),
                              60.0, '/sim/reset')
        if not response.success:
            raise RuntimeError(f'/sim/reset refused: {response.message}')
        return response.truth

    def insert(self, modality, max_attempts=0):
        """Run one trial through /insert_vial; return its InsertVial result."""
        goal = InsertVial.Goal(modality=modality, max_attempts=max_attempts)
        handle = self._wait(self._insert.send_goal_async(goal), 30.0, '/insert_vial goal')
        if not handle.accepted:
            raise RuntimeError(f'/insert_vial rejected the {modality} goal')
        return self._wait(handle.get_result_async(), TRIAL_TIMEOUT, 'the trial').result

    def close(self):
        """Stop spinning and shut the context down."""
        self._executor.shutdown(timeout_sec=5)
        self._thread.join(timeout=5)
        self._insert.destroy()
        self.node.destroy_node()
        self.context.try_shutdown()


def result_record(result, seed, wall):
    """Return a JSON-ready dict of a TrialResult."""
    def point(p):
        return [p.x, p.y, p.z] if all(math.isfinite(v) for v in (p.x, p.y, p.z)) else None
    return {
        'modality': result.modality, 'seed': seed, 'success': result.success,
        'first_time_success': result.first_time_success, 'attempts': result.attempts,
        'runtime': result.runtime, 'peak_contact_force': result.peak_contact_force,
        'failure_reason': result.failure_reason, 'message': result.message,
        'target': point(result.target), 'release_position': point(result.release_position),
        'target_slot': result.target_slot, 'inserted_slot': result.inserted_slot,
        'judged_from_truth': result.judged_from_truth, 'wall_time': wall,
    }


def trial_line(index, total, record):
    """Return the one-line report of a trial."""
    outcome = 'SUCCESS' if record['success'] else f"FAILED ({record['failure_reason']})"
    return (f"[{record['modality']} {index + 1}/{total}] seed {record['seed']}: {outcome}, "
            f"{record['attempts']} attempt(s), {record['runtime']:.2f} s simulated, peak "
            f"{record['peak_contact_force']:.1f} N, {record['wall_time']:.0f} s wall: "
            f"{record['message']}")


def summary(records):
    """Return the per-modality summary table (text) of trial records."""
    rows = ['modality        trials  success  first-time  attempts  runtime [s]  failures',
            '--------------  ------  -------  ----------  --------  -----------  --------']
    by_modality = collections.OrderedDict()
    for r in records:
        by_modality.setdefault(r['modality'], []).append(r)
    for name, rs in by_modality.items():
        n = len(rs)
        success = sum(r['success'] for r in rs)
        first = sum(r['first_time_success'] for r in rs)
        attempts = sum(r['attempts'] for r in rs) / n
        runtime = sum(r['runtime'] for r in rs) / n
        failures = collections.Counter(r['failure_reason'] for r in rs if not r['success'])
        text = ', '.join(f'{k} {v}' for k, v in sorted(failures.items())) or '-'
        rows.append(f'{name:<14}  {n:>6}  {100 * success / n:>6.1f}%  {100 * first / n:>9.1f}%'
                    f'  {attempts:>8.2f}  {runtime:>11.2f}  {text}')
    return '\n'.join(rows)


def run(modality_names, trials, seed, output=None, scenario='reference', log_dir=None,
        real_time_factor=1.0, overrides=None, out=print, params=None):
    """Run the trials (module docstring); return the list of result records."""
    records = []
    groups = collections.OrderedDict()
    for name in modality_names:
        groups.setdefault(FINGERTIPS[name], []).append(name)
    sink = open(output, 'a') if output else None
    try:
        for fingertips, names in groups.items():
            out(f'bringing the cell up with {fingertips} fingertips for {", ".join(names)}')
            system = System(fingertips=fingertips, scenario=scenario, seed=seed,
                            overrides=overrides, real_time_factor=real_time_factor,
                            log_dir=log_dir, params=params)
            with system:     # started on entry, stopped on exit
                out(f'system up (logs in {system.log_dir})')
                client = TrialClient()
                try:
                    client.wait_ready()
                    for name in names:
                        for k in range(trials):
                            client.reset(seed + k)
                            started = time.monotonic()
                            result = client.insert(name)
                            record = result_record(result.result, seed + k,
                                                   time.monotonic() - started)
                            records.append(record)
                            out(trial_line(k, trials, record))
                            if sink is not None:
                                sink.write(json.dumps(record) + '\n')
                                sink.flush()
                finally:
                    client.close()
    finally:
        if sink is not None:
            sink.close()
    return records


def add_trial_arguments(parser, modalities, trials, seed):
    """Add the options vial_trials and vial_campaign share, with their defaults."""
    parser.add_argument('--modalities', default=modalities,
                        help=f'comma-separated modalities (default: {modalities})')
    parser.add_argument('--trials', type=int, default=trials,
                        help=f'trials per modality (default {trials})')
    parser.add_argument('--seed', type=int, default=seed,
                        help='scene seed of the first trial (trial k uses seed + k)')
    parser.add_argument('--scenario', default='reference', help='scenario name or YAML path')
    parser.add_argument('--param', dest='params', action='append', default=[],
                        metavar='NODE:NAME=VALUE',
                        help='extra ROS parameter of one node, as vial_system takes it, e.g. '
                             'rack_detector:camera_calibration_file=/abs/hand_eye.yaml '
                             '(repeatable)')


def _parser():
    parser = argparse.ArgumentParser(
        prog='vial_trials', description=__doc__.split('\n\n')[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    add_trial_arguments(parser, 'visual,force,tactile,force_tactile', 1, 1000)
    parser.add_argument('--real-time-factor', type=float, default=1.0,
                        help='simulated s per wall s (default 1: paced, so that the DIGIT '
                        'tracker keeps up while disarmed); 0 = as fast as the host allows')
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                        help='override a scenario value (repeatable), e.g. '
                        'errors.hand_eye_translation_std=0.0016')
    parser.add_argument('--output', help='append each result as a JSON line to this file')
    parser.add_argument('--log-dir', help="the nodes' log folder (default: a temp folder)")
    return parser


def main(argv=None):
    """Run the CLI; exit 0 when every trial ran (whatever their results), 1 otherwise."""
    args = _parser().parse_args(argv)
    names = [m.strip() for m in args.modalities.split(',') if m.strip()]
    unknown = [m for m in names if m not in modalities.names()]
    if unknown or not names:
        print(f'vial_trials: unknown modality {unknown}; known: {modalities.names()}',
              file=sys.stderr)
        return 2
    if args.trials < 1:
        print('vial_trials: --trials must be >= 1', file=sys.stderr)
        return 2
    # Ctrl-C and SIGTERM stop the trials and take the system down, even when this process was
    # started with SIGINT ignored (a background job of a non-interactive shell).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        overrides = dict(parse_assignment(text) for text in args.set)
        params = parse_node_params(args.params)
        records = run(names, args.trials, args.seed, args.output, args.scenario, args.log_dir,
                      args.real_time_factor, overrides,
                      out=lambda line: print(line, flush=True), params=params)
    except (SystemStartError, RuntimeError, ValueError) as e:
        print(f'vial_trials: {e}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('vial_trials: interrupted; the system was taken down', file=sys.stderr)
        return 130
    print(summary(records), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
