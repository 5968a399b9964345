#!/usr/bin/env python3
"""Where a trial's time goes: each node's CPU, the wall time and the simulated time.

Brings the whole graph up (``vial_system``'s ``System``, the modality's fingertips), then for
each seed resets the scene (``/sim/reset``) and runs one trial (``/insert_vial``), reading
every node process's CPU time (user + system, all threads, ``/proc/<pid>/stat``) and the
bridge's simulated time (``/sim/scene``'s stamp) just before and after it. Prints per trial
and in total: simulated seconds, wall seconds, their ratio, and each process's CPU seconds
and share of the wall time (on this 2-core host, 200 % is both cores).

    . tools/env.sh && python bench/trial_cpu.py --modality force --seeds 1000-1004
    . tools/env.sh && python bench/trial_cpu.py --modality tactile --seeds 1000-1004
    . tools/env.sh && python bench/trial_cpu.py --modality force --seeds 1000-1004 \
        --real-time-factor 1
    . tools/env.sh && python bench/trial_cpu.py --modality force --seeds 1000-1002 \
        --clock-rate 25
    . tools/env.sh && python bench/trial_cpu.py --modality visual --seeds 1000-1004 \
        --set target_rack.rows=6 --set target_rack.columns=8
    . tools/env.sh && python bench/trial_cpu.py --modality force --seeds 1000-1002 \
        --param orchestrator:hold_simulation=false

``ROS_DOMAIN_ID`` (89 unless set) picks the graph's domain: two runs at once need two.
"""

import argparse
import json
import os
import pathlib
import tempfile
import time

os.environ.setdefault('ROS_DOMAIN_ID', '89')
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

from stop_latency import seed_list  # noqa: E402  (bench/ is on the path: run as a script)
from vial_insertion.system import parse_assignment, parse_node_params, System  # noqa: E402
from vial_insertion.trials import FINGERTIPS, TrialClient  # noqa: E402
from vial_msgs.srv import GetScene  # noqa: E402

TICK = os.sysconf('SC_CLK_TCK')


def cpu_seconds(pid):
    """User + system CPU time of a process, all its threads [s]; None once it is gone."""
    try:
        fields = pathlib.Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / TICK     # utime, stime (fields 14, 15)


class SimClock:
    """The bridge's simulated time now, through /sim/scene (its answer's stamp)."""

    def __init__(self, client):
        self._client = client.node.create_client(GetScene, '/sim/scene')
        self._wait = client._wait

    def now(self):
        truth = self._wait(self._client.call_async(GetScene.Request()), 30.0,
                           '/sim/scene').truth
        return truth.header.stamp.sec + truth.header.stamp.nanosec * 1e-9


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--modality', default='force')
    parser.add_argument('--seeds', type=seed_list, default=seed_list('1000-1004'))
    parser.add_argument('--real-time-factor', type=float, default=0.0)
    parser.add_argument('--clock-rate', type=float,
                        help="the bridge's /clock rate [Hz of simulated time] (default: its own)")
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                        help='a scenario override, as vial_campaign --set (repeatable): '
                             'target_rack.rows=6')
    parser.add_argument('--param', dest='params', action='append', default=[],
                        metavar='NODE:NAME=VALUE',
                        help='a ROS parameter of one node, as vial_system --param (repeatable)')
    parser.add_argument('--json', help='also write the per-trial figures to this file')
    args = parser.parse_args()
    if args.modality not in FINGERTIPS:
        parser.error(f'--modality must be one of {sorted(FINGERTIPS)}, got {args.modality!r}')
    logs = pathlib.Path(tempfile.mkdtemp(prefix='trial_cpu_'))
    try:
        params = parse_node_params(args.params)
        if args.clock_rate:
            params.setdefault('ur5_bridge', {})['clock_rate'] = args.clock_rate
        overrides = dict(parse_assignment(text) for text in args.set)
        system = System(fingertips=FINGERTIPS[args.modality], seed=args.seeds[0],
                        real_time_factor=args.real_time_factor, log_dir=logs,
                        params=params or None,
                        overrides=overrides)
    except ValueError as e:          # a bad --set, the fingertips set through --set, ...
        parser.error(str(e))
    rows = []
    with system:
        client = TrialClient()
        try:
            client.wait_ready()
            clock = SimClock(client)
            pids = {name: proc.pid for name, proc in system.processes.items()}
            for seed in args.seeds:
                client.reset(seed)
                cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
                sim0, wall0 = clock.now(), time.monotonic()
                result = client.insert(args.modality)
                wall = time.monotonic() - wall0
                sim = clock.now() - sim0
                cpu1 = {name: cpu_seconds(pid) for name, pid in pids.items()}
                cpu = {name: cpu1[name] - cpu0[name] for name in pids
                       if cpu0[name] is not None and cpu1[name] is not None}
                r = result.result
                rows.append(dict(seed=seed, sim=sim, wall=wall, cpu=cpu, success=r.success,
                                 attempts=r.attempts, failure=r.failure_reason,
                                 runtime=r.runtime, peak=r.peak_contact_force))
                print(f'seed {seed}: {"inserted" if r.success else r.failure_reason}, '
                      f'{r.attempts} descents, runtime {r.runtime:.3f} s, peak '
                      f'{r.peak_contact_force:.1f} N; {sim:.1f} s simulated in {wall:.1f} s wall '
                      f'({sim / wall:.2f}x); CPU ' + ', '.join(
                          f'{n} {c:.1f} s' for n, c in sorted(cpu.items(),
                                                              key=lambda kv: -kv[1])),
                      flush=True)
        finally:
            client.close()
    sim = sum(r['sim'] for r in rows)
    wall = sum(r['wall'] for r in rows)
    print(f'\n{args.modality}, {len(rows)} trials, real-time factor '
          f'{args.real_time_factor:g}: {sim:.1f} s simulated in {wall:.1f} s wall, '
          f'{sim / wall:.2f}x real time; logs in {logs}')
    total = {}
    for r in rows:
        for name, c in r['cpu'].items():
            total[name] = total.get(name, 0.0) + c
    print('| process | CPU s | share of wall |\n|---|---|---|')
    for name, c in sorted(total.items(), key=lambda kv: -kv[1]):
        print(f'| {name} | {c:.1f} | {100 * c / wall:.0f} % |')
    print(f'| all | {sum(total.values()):.1f} | {100 * sum(total.values()) / wall:.0f} % |')
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == '__main__':
    main()
