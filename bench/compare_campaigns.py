#!/usr/bin/env python3
"""Two campaigns of the same scenes, seed for seed: what the second gained and lost.

Per modality in both campaigns' ``results.jsonl``: the scene seeds the second campaign
succeeded on and the first did not (gained) and the reverse (lost), first-time successes in
each, and the 95th percentile of the peak contact force (nearest rank).

    . tools/env.sh && python bench/compare_campaigns.py out/reference_uncalibrated \\
        out/reference_calibrated
"""

import argparse
import math
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'vial_insertion'))

from vial_insertion.campaign import read_results  # noqa: E402


def by_scene(campaign):
    """{(modality, seed): record} of a campaign directory."""
    return {(r['modality'], r['seed']): r
            for r in read_results(pathlib.Path(campaign) / 'results.jsonl')}


def p95(values):
    values = sorted(values)
    return values[max(0, math.ceil(0.95 * len(values)) - 1)]


def compare(first, second):
    """Yield one line per modality both campaigns ran."""
    a, b = by_scene(first), by_scene(second)
    for modality in dict.fromkeys(m for m, _ in a):
        seeds = sorted(s for m, s in a if m == modality and (m, s) in b)
        if not seeds:
            continue
        ok = {k: {s for s in seeds if run[(modality, s)]['success']} for k, run in
              (('a', a), ('b', b))}
        first_time = [sum(run[(modality, s)]['success'] and run[(modality, s)]['attempts'] == 1
                          for s in seeds) for run in (a, b)]
        peaks = [p95([run[(modality, s)]['peak_contact_force'] for s in seeds])
                 for run in (a, b)]
        yield (f'{modality}: {len(seeds)} scenes; gained {sorted(ok["b"] - ok["a"])}, lost '
               f'{sorted(ok["a"] - ok["b"])}; first-time {first_time[0]} -> {first_time[1]}; '
               f'peak force p95 {peaks[0]:.1f} -> {peaks[1]:.1f} N')


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('first', help='campaign directory (the baseline)')
    parser.add_argument('second', help='campaign directory (compared with the first)')
    args = parser.parse_args(argv)
    for line in compare(args.first, args.second):
        print(line)
    return 0


if __name__ == '__main__':
    sys.exit(main())
