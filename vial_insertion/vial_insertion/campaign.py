"""vial_campaign: N recorded insertion trials per modality, resumable, evaluated at the end.

    vial_campaign --modalities visual,force,tactile --trials 30 --seed 3000 --output out/ref
    vial_campaign ... --output out/ref --resume        # after a crash or a Ctrl-C

For each modality, trial ``k`` (0-based) resets the scene with seed ``seed + k`` (/sim/reset:
the rack moved to a new pose, new occupancy, the vial back at the pick-up; the same scenes for
every modality, a paired comparison) and runs one ``/insert_vial`` goal. As in ``vial_trials``
the modalities are grouped by fingertip kind (rubber: visual, force; DIGIT: tactile,
force_tactile, as in the paper) and the system is brought up once per kind.

The output directory holds:

- ``campaign.json``: what the campaign is (modalities, trials, seed, scenario, overrides...);
  ``--resume`` refuses to continue a campaign given different ones;
- ``results.jsonl``: one JSON line per finished trial, appended and flushed at once, so that a
  crashed campaign resumes after its last finished trial (an interrupted trial is run again).
  A trial is listed only once the recorder holds its result on disk
  (``/vial_recorder/trial_results``), so the list never names a trial the bag lacks;
- ``bag/``: the rosbag2 bag (MCAP) of every topic of the interface contract (raw images with
  ``--record-images``), written by ``vial_recorder``; a resumed campaign adds ``bag_resume<N>/``
  (a bag is never appended to). ``vial_evaluate <dir>/bag*`` reads them all;
- ``evaluation/``: the table (Markdown, CSV) and the figures of ``vial_evaluate``, made from the
  bags at the end;
- ``logs/``: every node's log.

Shards: ``--shard K/N`` runs scenes k with ``k % N == K - 1`` only (same seeds, every modality
on each), into its own output; ``vial_evaluate`` given the shards' directories makes the table
of the whole campaign. ``--shards N --jobs J`` runs the N shards here, J at once, each system
on a ROS domain of its own, into ``OUTPUT/shard_K_of_N`` and evaluates them together.

``--learn-offset`` (beyond the paper) runs every trial with the orchestrator's learned aim
offset (``aim.learn_offset``), learned from this campaign's trials alone: its file is
``aim_offset.yaml`` in the output directory (new with the campaign, kept by ``--resume``; each
shard learns its own), one estimate per modality, in trial order.

``--set KEY=VALUE`` overrides a scenario value (repeatable); an unknown key or a bad value is
refused before anything starts. A campaign started while another system of the cell is up on
the same ROS domain is refused (``vial_system``). Ctrl-C or SIGTERM stops the trial, takes the
system and the recorder down (the bag closed and readable) and exits 130; run again with
``--resume``. The recorder gets SIGINT when the runner dies, even by SIGKILL, and closes its bag.
"""

import argparse
import collections
import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

import yaml

from vial_insertion import modalities
from vial_insertion.system import FINGERTIPS_KEY, parent_death_signal, parse_assignment
from vial_insertion.system import parse_node_params
from vial_insertion.system import System, SystemStartError
from vial_insertion.trials import add_trial_arguments, FINGERTIPS, result_record, TrialClient

CAMPAIGN_FILE = 'campaign.json'
RESULTS_FILE = 'results.jsonl'
BAG_NAME = 'bag'
# Keys of campaign.json that a resumed campaign must share with the one it continues.
IDENTITY_KEYS = ('modalities', 'trials', 'seed', 'scenario', 'overrides', 'params',
                 'record_images', 'real_time_factor', 'shard', 'learn_offset')
# What an identity key means when a campaign.json lacks it (written before the key existed).
IDENTITY_DEFAULTS = {'params': {}, 'learn_offset': False}
# --learn-offset: the orchestrator's learned aim offset file, in the campaign's directory.
AIM_OFFSET_FILE = 'aim_offset.yaml'
MAX_DOMAIN = 101
RECORDER_READY_TIMEOUT = 30.0   # [s wall] for vial_recorder to subscribe
# [s wall] for vial_recorder to write a trial result the orchestrator published before it
# answered the goal: milliseconds on a quiet host, a few hundred on a loaded 2-core one.
RECORDED_TIMEOUT = 20.0
# Published by every system of the cell (rubber or DIGIT fingertips): a trial starts only once
# the recorder has matched a publisher of each (a trial result it missed would be lost).
EXPECTED_TOPICS = ('/clock', '/joint_states', '/ur5/tcp_pose', '/ur5/wrench', '/sim/truth',
                   '/rack_detector/detection', '/force_monitor/contact',
                   '/insertion/trial_result')


class CampaignError(RuntimeError):
    """A campaign that cannot start or go on; the message says why."""


def validate_overrides(scenario, overrides):
    """Refuse an unknown scenario key or a bad value, as the bridge would, before any start."""
    from ur5_driver_sim.scenario import load_scenario, ScenarioError
    try:
        load_scenario(scenario, {k: yaml.safe_load(v) for k, v in overrides.items()})
    except (ScenarioError, yaml.YAMLError) as e:
        raise CampaignError(f'--set: {e}') from None
    except FileNotFoundError as e:
        raise CampaignError(f'--scenario: {e}') from None


def read_results(path):
    """Return the trial records of a results file (a torn last line, from a kill, is dropped)."""
    records = []
    if not path.exists():
        return records
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if i != len(lines) - 1:
                raise CampaignError(f'{path}: line {i + 1} is not JSON') from None
    return records


def parse_shard(text):
    """'K/N' (1 <= K <= N) -> (K, N); ValueError saying what is wrong."""
    head, slash, tail = str(text).partition('/')
    try:
        k, n = int(head), int(tail)
    except ValueError:
        k = n = None
    if not slash or k is None or not 1 <= k <= n:
        raise ValueError(f'--shard {text!r}: give K/N with 1 <= K <= N, e.g. 2/8')
    return k, n


def shard_scenes(trials, shard=None):
    """The scene indices k (seed + k) of a shard (K, N): every N-th from K - 1; all for None.

    Interleaved, not in blocks: each shard gets scenes from the whole seed range, and the
    shards' run times stay alike (scenes near each other are not alike in cost anyway).
    The N shards' scenes are disjoint and together the whole campaign's.
    """
    if shard is None:
        return list(range(trials))
    k, n = shard
    return list(range(k - 1, trials, n))


def plan(names, trials, shard=None):
    """Return the campaign's (or its shard's) trials in run order: (fingertips, modality, k)."""
    groups = collections.OrderedDict()
    for name in names:
        groups.setdefault(FINGERTIPS[name], []).append(name)
    scenes = shard_scenes(trials, shard)
    return [(tips, name, k) for tips, group in groups.items() for name in group
            for k in scenes]


def bag_paths(output):
    """The campaign's bags in the order they were written."""
    output = pathlib.Path(output)
    first = output / BAG_NAME
    resumed = sorted(output.glob(f'{BAG_NAME}_resume*'),
                     key=lambda p: int(p.name[len(BAG_NAME) + len('_resume'):] or 0))
    return [p for p in [first] + resumed if p.is_dir()]


class Campaign:
    """One campaign directory: its identity, its finished trials, its bags."""

    def __init__(self, output, identity, resume=False):
        """Create (or, with ``resume``, reopen) the campaign in ``output``; CampaignError."""
        self.output = pathlib.Path(output)
        self.identity = identity
        meta = self.output / CAMPAIGN_FILE
        if resume:
            if not meta.exists():
                raise CampaignError(f'--resume: {meta} does not exist (no campaign to resume)')
            old = json.loads(meta.read_text())
            old = {k: old.get(k, IDENTITY_DEFAULTS.get(k)) for k in IDENTITY_KEYS}
            differ = [k for k in IDENTITY_KEYS if old[k] != identity.get(k)]
            if differ:
                raise CampaignError(
                    '--resume: the campaign in {} was started with other {}: {}'.format(
                        self.output, ', '.join(differ),
                        '; '.join(f'{k} {old[k]!r} (now {identity.get(k)!r})'
                                  for k in differ)))
        else:
            # A directory where a campaign only failed to start (campaign.json and logs,
            # no result and no bag) may be used again; anything else is never overwritten.
            found = sorted(p.name for p in self.output.iterdir()) if self.output.exists() \
                else []
            if set(found) - {CAMPAIGN_FILE, 'logs'}:
                raise CampaignError(f'{self.output} is not empty ({", ".join(found)}): choose '
                                    'a new --output, or add --resume to continue that campaign')
            self.output.mkdir(parents=True, exist_ok=True)
            meta.write_text(json.dumps(dict(identity, started=time.strftime(
                '%Y-%m-%dT%H:%M:%S%z')), indent=2) + '\n')
        self.results_path = self.output / RESULTS_FILE
        self.records = read_results(self.results_path)

    def done(self):
        """The (modality, k) pairs already finished."""
        return {(r['modality'], r['index']) for r in self.records}

    def next_bag(self):
        """The path of the bag this run writes (a new one: bags are never appended to)."""
        existing = bag_paths(self.output)
        if not existing and not (self.output / BAG_NAME).exists():
            return self.output / BAG_NAME
        return self.output / f'{BAG_NAME}_resume{len(existing)}'

    def append(self, record):
        """Append one finished trial to results.jsonl, flushed to disk at once."""
        with open(self.results_path, 'a') as f:
            f.write(json.dumps(record) + '\n')
            f.flush()
            os.fsync(f.fileno())
        self.records.append(record)


class RecorderProcess:
    """``vial_recorder`` as a child process that closes its bag when this process dies."""

    def __init__(self, bag, record_images, log_path):
        """Start the recorder writing ``bag``."""
        from ament_index_python.packages import get_package_prefix
        exe = pathlib.Path(get_package_prefix('vial_insertion')) / 'lib' / 'vial_insertion' / \
            'vial_recorder'
        expect = '[' + ', '.join(f"'{t}'" for t in EXPECTED_TOPICS) + ']'
        cmd = [str(exe), '--ros-args', '-p', f'output:={bag}',
               '-p', f'record_images:={"true" if record_images else "false"}',
               '-p', f'expect:={expect}']
        self.log = open(log_path, 'w')
        self.bag = bag
        self._recorded = None     # trial results on disk, from /vial_recorder/trial_results
        self._recorded_changed = threading.Condition()
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=self.log,
                                     stderr=subprocess.STDOUT, start_new_session=True,
                                     preexec_fn=parent_death_signal(signal.SIGINT),
                                     env=dict(os.environ, PYTHONUNBUFFERED='1'))

    def wait_matched(self, client, timeout=RECORDER_READY_TIMEOUT):
        """Wait until the recorder matched every publisher; return its status message.

        CampaignError when it does not within ``timeout``.

        Asked through ``/vial_recorder/status``: a trial started before would lose its first
        messages (a detection published while discovery still matches the detector).
        """
        from std_srvs.srv import Trigger
        status = client.node.create_client(Trigger, '/vial_recorder/status')
        deadline = time.monotonic() + timeout
        message = 'no answer'
        try:
            while True:
                if self.proc.poll() is not None:
                    raise CampaignError(f'vial_recorder exited with code '
                                        f'{self.proc.returncode} (log {self.log.name})')
                if time.monotonic() > deadline:
                    raise CampaignError(f'vial_recorder not ready within {timeout:g} s: '
                                        f'{message} (log {self.log.name})')
                if status.wait_for_service(timeout_sec=0.5):
                    future = status.call_async(Trigger.Request())
                    end = time.monotonic() + 5.0
                    while not future.done() and time.monotonic() < end:
                        time.sleep(0.02)
                    if future.done():
                        message = future.result().message
                        if future.result().success:
                            return message
                time.sleep(0.2)
        finally:
            client.node.destroy_client(status)

    def follow(self, client):
        """Follow ``/vial_recorder/trial_results`` from the client's node (the latched count
        of trial results the bag holds on disk); undone by the client's close."""
        from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
        from std_msgs.msg import UInt32
        latched = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                             durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)

        def on_count(msg):
            with self._recorded_changed:
                self._recorded = msg.data
                self._recorded_changed.notify_all()
        client.node.create_subscription(UInt32, '/vial_recorder/trial_results', on_count,
                                        latched)

    def wait_recorded(self, count, timeout=RECORDED_TIMEOUT):
        """Wait until the bag holds ``count`` trial results on disk; RuntimeError if not.

        A trial counts as finished (results.jsonl) only once its result is in the bag: a
        campaign killed right after a trial then never lists a trial its bag lacks.
        """
        deadline = time.monotonic() + timeout
        with self._recorded_changed:
            while self._recorded is None or self._recorded < count:
                if self.proc.poll() is not None:
                    raise RuntimeError(f'vial_recorder exited with code '
                                       f'{self.proc.returncode} (log {self.log.name})')
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RuntimeError(
                        f'vial_recorder holds {self._recorded} trial results in {self.bag}, '
                        f'expected {count}: it did not record the last one within '
                        f'{timeout:g} s (log {self.log.name})')
                self._recorded_changed.wait(min(left, 0.5))

    def stop(self, timeout=30.0):
        """SIGINT, wait for the bag to be closed, SIGKILL as the last resort; the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        return self.proc.returncode


def _progress(total, initial):
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, unit='trial', dynamic_ncols=True,
                file=sys.stderr, smoothing=0.1)


def run(identity, output, resume=False, log=print, progress=True):
    """Run (or resume) the campaign; return the Campaign with every finished record."""
    campaign = Campaign(output, identity, resume)
    shard = tuple(identity['shard']) if identity.get('shard') else None
    whole = plan(identity['modalities'], identity['trials'], shard)
    todo = [t for t in whole if (t[1], t[2]) not in campaign.done()]
    total = len(whole)
    if not todo:
        log(f'campaign {campaign.output}: all {total} trials are done')
        return campaign
    log(f'campaign {campaign.output}: {len(todo)} of {total} trials to run')
    bar = _progress(total, total - len(todo)) if progress else None
    logs = campaign.output / 'logs'
    logs.mkdir(exist_ok=True)
    bag = campaign.next_bag()
    recorder = None
    in_bag = 0      # trials of this run, each a result in its bag
    try:
        groups = collections.OrderedDict()
        for tips, name, k in todo:
            groups.setdefault(tips, []).append((name, k))
        for tips, trials in groups.items():
            log(f'bringing the cell up with {tips} fingertips')
            system = System(fingertips=tips, scenario=identity['scenario'],
                            seed=identity['seed'], overrides=identity['overrides'],
                            real_time_factor=identity['real_time_factor'],
                            params=node_params(identity, campaign.output),
                            log_dir=logs / tips)
            with system:
                client = TrialClient()
                try:
                    if recorder is None:
                        # After the system's start: it refuses a domain with another cell up,
                        # whose topics this campaign must not record.
                        recorder = RecorderProcess(bag, identity['record_images'],
                                                   logs / 'vial_recorder.log')
                        log(f'recording to {bag}')
                    log(f'recorder ready: {recorder.wait_matched(client)}')
                    recorder.follow(client)
                    client.wait_ready()
                    for name, k in trials:
                        seed = identity['seed'] + k
                        if bar is not None:
                            bar.set_description(f'{name} {k + 1}/{identity["trials"]}')
                        client.reset(seed)
                        started = time.monotonic()
                        result = client.insert(name)
                        if not result.result.header.frame_id:
                            # Refused before it started (TrialResult.msg): no trial ran, none
                            # is recorded; the system is not whole, so the campaign stops.
                            raise RuntimeError(
                                f'the orchestrator refused the {name} trial {k + 1} (seed '
                                f'{seed}) before it started: {result.message}; fix it and '
                                f'continue with --resume --output {output}')
                        record = result_record(result.result, seed, time.monotonic() - started)
                        record.update(index=k, fingertips=tips, bag=bag.name)
                        in_bag += 1
                        recorder.wait_recorded(in_bag)
                        campaign.append(record)
                        if bar is not None:
                            bar.update(1)
                            bar.set_postfix_str(_rates(campaign.records))
                        log(_line(record, identity['trials']))
                finally:
                    client.close()
    finally:
        if bar is not None:
            bar.close()
        if recorder is not None:
            rc = recorder.stop()
            log(f'bag {bag} closed (recorder exit {rc})')
    return campaign


def node_params(identity, output):
    """The nodes' extra parameters of a campaign: its --param ones, and --learn-offset's."""
    params = {node: dict(values) for node, values in (identity.get('params') or {}).items()}
    if identity.get('learn_offset'):
        orchestrator = params.setdefault('orchestrator', {})
        orchestrator['aim.learn_offset'] = True
        orchestrator['aim_offset_file'] = str(pathlib.Path(output).resolve() / AIM_OFFSET_FILE)
    return params


def _rates(records):
    by = collections.OrderedDict()
    for r in records:
        by.setdefault(r['modality'], []).append(r['success'])
    return ' '.join(f'{m} {100 * sum(v) / len(v):.0f}%' for m, v in by.items())


def _line(record, trials):
    outcome = 'SUCCESS' if record['success'] else f"FAILED ({record['failure_reason']})"
    return (f"[{record['modality']} {record['index'] + 1}/{trials}] seed {record['seed']}: "
            f"{outcome}, {record['attempts']} attempt(s), {record['runtime']:.1f} s simulated, "
            f"peak {record['peak_contact_force']:.0f} N, {record['wall_time']:.0f} s wall")


def _parser():
    parser = argparse.ArgumentParser(
        prog='vial_campaign', description=__doc__.split('\n\n')[0],
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split('\n\n', 1)[1])
    add_trial_arguments(parser, 'visual,force,tactile', 30, 3000)
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                        help='override a scenario value (repeatable)')
    parser.add_argument('--output', required=True, help='the campaign directory')
    parser.add_argument('--resume', action='store_true',
                        help='continue the campaign in --output after its last finished trial')
    parser.add_argument('--learn-offset', action='store_true',
                        help="beyond the paper: aim with the orchestrator's learned aim offset, "
                             'learned from this campaign\'s trials (its file in --output)')
    parser.add_argument('--record-images', action='store_true',
                        help='also record the raw camera, DIGIT and debug images')
    parser.add_argument('--real-time-factor', type=float, default=1.0,
                        help='simulated s per wall s (default 1)')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')
    parser.add_argument('--runs-of', type=int, default=10,
                        help='the evaluation at the end splits each modality\'s trials into '
                             'runs of this many for Table I\'s mean and std (default 10)')
    parser.add_argument('--paper', action='store_true',
                        help="print the paper's Table I beside the campaign's")
    parser.add_argument('--shard', metavar='K/N',
                        help='run only the K-th of N disjoint slices of the scenes (every N-th '
                             'scene from K - 1, the seeds the whole campaign would use), e.g. '
                             'one task of a Slurm job array; merge with vial_evaluate')
    parser.add_argument('--shards', type=int, metavar='N',
                        help='run the campaign as N shards on this machine, --jobs at once, '
                             'into --output/shard_K_of_N, and evaluate them together')
    parser.add_argument('--jobs', type=int, default=1, metavar='J',
                        help='with --shards: shards run at once, each system on a ROS domain '
                             'of its own (default 1)')
    parser.add_argument('--domain-base', type=int, metavar='D',
                        help='with --shards: the J running shards use ROS domains D..D+J-1 '
                             "(default: those after ROS_DOMAIN_ID's, round within 1..101)")
    return parser


def main(argv=None):
    """Run the CLI: 0 when every trial ran, 1 on a failure, 2 on bad input, 130 on Ctrl-C."""
    args = _parser().parse_args(argv)
    names = [m.strip() for m in args.modalities.split(',') if m.strip()]
    unknown = [m for m in names if m not in modalities.names()]
    if unknown or not names or len(set(names)) != len(names):
        print(f'vial_campaign: bad --modalities {args.modalities!r}; known: '
              f'{modalities.names()}', file=sys.stderr)
        return 2
    if args.trials < 1 or args.runs_of < 1:
        print('vial_campaign: --trials and --runs-of must be >= 1', file=sys.stderr)
        return 2
    shard = None
    try:
        if args.shard is not None:
            if args.shards is not None:
                raise ValueError('--shard K/N runs one shard, --shards N all of them: not both')
            shard = parse_shard(args.shard)
        elif args.shards is not None:
            domains = shard_domains(args.shards, args.jobs, args.domain_base)
        elif args.jobs != 1 or args.domain_base is not None:
            raise ValueError('--jobs and --domain-base go with --shards N')
    except ValueError as e:
        print(f'vial_campaign: {e}', file=sys.stderr)
        return 2
    try:
        overrides = dict(parse_assignment(text) for text in args.set)
        if FINGERTIPS_KEY in overrides:
            # Found late, System would refuse it with a ValueError after the output exists.
            raise CampaignError(f'--set {FINGERTIPS_KEY} is not a campaign option: the '
                                'fingertips follow the modality (rubber for visual and force, '
                                'DIGIT for tactile and force_tactile, as in the paper)')
        validate_overrides(args.scenario, overrides)
        params = parse_node_params(args.params)
        clash = sorted(k for k in params.get('orchestrator', {})
                       if k in ('aim.learn_offset', 'aim_offset_file'))
        if args.learn_offset and clash:
            # --learn-offset sets both; a --param would be overridden in silence.
            raise CampaignError(f"--learn-offset sets the orchestrator's {' and '.join(clash)} "
                                'itself (its file in --output): drop the --param')
    except (ValueError, CampaignError) as e:
        print(f'vial_campaign: {e}', file=sys.stderr)
        return 2
    identity = {'modalities': names, 'trials': args.trials, 'seed': args.seed,
                'scenario': args.scenario, 'overrides': overrides, 'params': params,
                'record_images': args.record_images, 'real_time_factor': args.real_time_factor,
                'shard': list(shard) if shard else None, 'learn_offset': args.learn_offset}

    def on_signal(signum, frame):
        raise KeyboardInterrupt
    # Both set explicitly: a process started with SIGINT ignored (a background job of a
    # non-interactive shell, as CI may start it) would otherwise never see a Ctrl-C.
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    out = (lambda line: print(line, flush=True))
    if args.shards is not None:
        return run_shards(args, domains, out)
    try:
        campaign = run(identity, args.output, args.resume, out, progress=not args.no_progress)
    except CampaignError as e:
        print(f'vial_campaign: {e}', file=sys.stderr)
        return 2
    except (SystemStartError, RuntimeError) as e:
        print(f'vial_campaign: {e}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f'vial_campaign: interrupted; the system and the recorder were taken down; '
              f'continue with --resume --output {args.output}', file=sys.stderr)
        return 130
    return report(campaign.output, args.runs_of, paper=args.paper, out=out)


def is_campaign(path):
    """Whether ``path`` is a campaign directory (it has campaign.json)."""
    return (pathlib.Path(path) / CAMPAIGN_FILE).is_file()


def campaign_trials(output):
    """(bags, listed) of a campaign directory: its bags in order, and the set of
    (absolute bag path, modality, seed) of the trials its results.jsonl lists.

    A bag can hold one trial more than the list: a campaign killed between the recorder's
    write and the record's runs that trial again on --resume, into the next bag, and it must
    not count twice; ``listed`` is what a table keeps.
    """
    output = pathlib.Path(output)
    bags = bag_paths(output)
    listed = {(str((output / r['bag']).resolve()), r['modality'], r['seed'])
              for r in read_results(output / RESULTS_FILE)}
    return bags, listed


def report(outputs, runs_of, paper=False, out=print, evaluation=None):
    """Evaluate campaigns' bags together (one campaign, or the shards of one): print the
    table, write it and the figures into ``evaluation`` (default: the first campaign's
    evaluation/); return the exit code."""
    from vial_insertion import evaluate
    outputs = [outputs] if isinstance(outputs, (str, pathlib.Path)) else list(outputs)
    bags = [str(p) for output in outputs for p in bag_paths(output)]
    folder = pathlib.Path(evaluation or pathlib.Path(outputs[0]) / 'evaluation')
    try:
        bags, keep = evaluate.campaign_inputs(outputs)
        evaluate.evaluate(bags, runs_of, folder, paper, keep=keep)
        code = 0
    except (evaluate.bagio.BagError, OSError) as err:
        print(f'vial_campaign: cannot evaluate the campaign: {err}', file=sys.stderr)
        code = 2
    sys.stdout.flush()
    results = ', '.join(str(pathlib.Path(o) / RESULTS_FILE) for o in outputs)
    out(f'bags: {", ".join(bags)}; results: {results}')
    return code


def shard_domains(shards, jobs, base=None):
    """The ROS domains of the ``jobs`` shards that run at once; ValueError when impossible.

    One a job slot, not one a shard: a shard that ends frees its domain for the next. They
    stay in 0..101, the domains Fast DDS gives ports to on every host (ROS 2 docs, "The
    ROS_DOMAIN_ID"). ``base`` given: ``base``, ``base + 1``, ...; by default the ones after
    this shell's ROS_DOMAIN_ID, wrapping round within 1..101 (0, everyone's default, and the
    shell's own domain are never taken).
    """
    if shards < 1 or jobs < 1:
        raise ValueError('--shards and --jobs must be >= 1')
    own = int(os.environ.get('ROS_DOMAIN_ID', '0') or 0)
    count = min(jobs, shards)
    if base is None:
        if count > MAX_DOMAIN - (1 if 1 <= own <= MAX_DOMAIN else 0):
            raise ValueError(f'--jobs {jobs}: there are not that many ROS domains')
        domains = [d for d in (1 + (own + i - 1) % MAX_DOMAIN for i in range(1, MAX_DOMAIN + 1))
                   if d != own][:count]
        return domains
    base = int(base)
    domains = list(range(base, base + count))
    if base < 0 or domains[-1] > MAX_DOMAIN:
        raise ValueError(f'--jobs {jobs} from domain {base} needs domains {domains[0]}..'
                         f'{domains[-1]}: ROS domains go up to {MAX_DOMAIN} (choose '
                         '--domain-base)')
    if own in domains:
        raise ValueError(f'domain {own} is this shell\'s own ROS_DOMAIN_ID: choose another '
                         '--domain-base')
    return domains


def shard_command(args, k, n, output, resume):
    """The vial_campaign command line of shard ``k`` of ``n``, from this run's parsed options.

    Built from the options, not by filtering argv: an abbreviated option (argparse takes
    ``--job 2``) would otherwise reach the shard, which refuses it.
    """
    command = [sys.executable, '-m', 'vial_insertion.campaign',
               '--modalities', args.modalities, '--trials', str(args.trials),
               '--seed', str(args.seed), '--scenario', args.scenario,
               '--real-time-factor', repr(args.real_time_factor),
               '--runs-of', str(args.runs_of)]
    for assignment in args.set:
        command += ['--set', assignment]
    for assignment in args.params:
        command += ['--param', assignment]
    command += ['--record-images'] * bool(args.record_images) + ['--paper'] * bool(args.paper)
    command += ['--learn-offset'] * bool(args.learn_offset)
    command += ['--shard', f'{k}/{n}', '--output', str(output), '--no-progress']
    return command + (['--resume'] if resume else [])


def run_shards(args, domains, out=print):
    """``--shards N --jobs J``: N shard campaigns, J at once, then one table of them all."""
    root = pathlib.Path(args.output)
    n = args.shards
    outputs = [root / f'shard_{k}_of_{n}' for k in range(1, n + 1)]
    if not args.resume and root.exists() and any(root.iterdir()):
        print(f'vial_campaign: {root} is not empty: choose a new --output, or add --resume',
              file=sys.stderr)
        return 2
    (root / 'logs').mkdir(parents=True, exist_ok=True)
    waiting = list(range(1, n + 1))
    running = {}                                  # domain -> (k, process, log)
    codes = {}
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    out(f'campaign {root}: {n} shards, {len(domains)} at once on ROS domains '
        f'{domains[0]}..{domains[-1]}')
    try:
        while waiting or running:
            for domain in [d for d in domains if d not in running]:
                if not waiting:
                    break
                k = waiting.pop(0)
                resume = args.resume and is_campaign(outputs[k - 1])
                log = open(root / 'logs' / f'shard_{k}_of_{n}.log', 'a')
                proc = subprocess.Popen(
                    shard_command(args, k, n, outputs[k - 1], resume), stdout=log,
                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                    env=dict(env, ROS_DOMAIN_ID=str(domain)), start_new_session=True,
                    preexec_fn=parent_death_signal(signal.SIGINT))
                running[domain] = (k, proc, log)
                out(f'shard {k}/{n} started on ROS domain {domain} (log {log.name})')
            time.sleep(0.5)
            for domain, (k, proc, log) in list(running.items()):
                if proc.poll() is not None:
                    log.close()
                    codes[k] = proc.returncode
                    del running[domain]
                    out(f'shard {k}/{n} ended with exit status {proc.returncode}')
    except KeyboardInterrupt:
        for k, proc, log in running.values():
            proc.send_signal(signal.SIGINT)
        for k, proc, log in running.values():
            proc.wait()
            log.close()
        print(f'vial_campaign: interrupted; continue with --resume --output {root}',
              file=sys.stderr)
        return 130
    failed = sorted(k for k, code in codes.items() if code != 0)
    if failed:
        print(f'vial_campaign: shard(s) {", ".join(map(str, failed))} failed: see '
              f'{root / "logs"}; fix and continue with --resume --output {root}',
              file=sys.stderr)
    done = [o for o in outputs if is_campaign(o)]
    code = report(done, args.runs_of, paper=args.paper, out=out,
                  evaluation=root / 'evaluation') if done else 2
    return 1 if failed else code


if __name__ == '__main__':
    sys.exit(main())
