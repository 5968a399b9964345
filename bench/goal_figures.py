#!/usr/bin/env python3
"""Issue 13's goal figures of campaigns, from their results.jsonl, as a Markdown table.

Per campaign directory and modality: trials, success rate, first-time success, attempts and
runtime over the successful trials (as the paper's Table I), the 95th percentile (nearest
rank) and median of the peak contact force over every trial, and the failures. ``--from-index
K`` keeps the trials of index K on (0-based: 10 is "trials 11 on", the issue's figure once a
learned offset has had ten trials to learn from).

    . tools/env.sh && python bench/goal_figures.py out/learn/tactile_paper \\
        out/learn/tactile_learn --from-index 10
"""

import argparse
import collections
import math
import pathlib
import statistics
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'vial_insertion'))

from vial_insertion.campaign import read_results  # noqa: E402

HEADER = ('| campaign | modality | trials | success (%) | first-time (%) | attempts | '
          'runtime (s) | peak force p95 (N) | peak force median (N) | failures |\n'
          '|---|---|---:|---:|---:|---:|---:|---:|---:|---|')


def p95(values):
    """The 95th percentile, nearest rank."""
    values = sorted(values)
    return values[max(0, math.ceil(0.95 * len(values)) - 1)]


def rows(campaign, from_index=0):
    """Yield one table row per modality of a campaign directory."""
    records = [r for r in read_results(pathlib.Path(campaign) / 'results.jsonl')
               if r['index'] >= from_index]
    by = collections.OrderedDict()
    for r in records:
        by.setdefault(r['modality'], []).append(r)
    for modality, rs in by.items():
        wins = [r for r in rs if r['success']]
        n = len(rs)
        failures = collections.Counter(r['failure_reason'] for r in rs if not r['success'])
        attempts = statistics.mean(r['attempts'] for r in wins) if wins else float('nan')
        runtime = statistics.mean(r['runtime'] for r in wins) if wins else float('nan')
        peaks = [r['peak_contact_force'] for r in rs]
        yield (f'| {pathlib.Path(campaign).name} | {modality} | {n} | '
               f'{100 * len(wins) / n:.1f} | '
               f'{100 * sum(r["first_time_success"] for r in rs) / n:.1f} | {attempts:.2f} | '
               f'{runtime:.2f} | {p95(peaks):.1f} | {statistics.median(peaks):.1f} | '
               + (', '.join(f'{k} {v}' for k, v in sorted(failures.items())) or 'none')
               + ' |')


def main(argv=None):
    """Print the table of the campaigns given."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('campaigns', nargs='+', help='campaign directories')
    parser.add_argument('--from-index', type=int, default=0,
                        help='keep the trials of this index on (0-based; default 0: all)')
    args = parser.parse_args(argv)
    print(HEADER)
    for campaign in args.campaigns:
        for row in rows(campaign, args.from_index):
            print(row)
    return 0


if __name__ == '__main__':
    sys.exit(main())
