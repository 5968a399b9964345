#!/usr/bin/env python3
"""Compare the per-trial figures of two ``bench/trial_cpu.py --json`` runs, seed for seed.

Held time (README, "Held time") makes a trial's outcome, runtime and peak force functions of
its seed alone; this says, for each seed both runs hold, whether they are the same (the
runtime to 1 ns, the peak force to the bit) and prints every seed that differs.

    . tools/env.sh && python bench/compare_trials.py out/a_force.json out/b_force.json

Exit status 1 when any seed differs (or the runs share no seed).
"""

import argparse
import json
import sys


def key(row):
    """What must not change from run to run for one seed."""
    return (row['success'], row['attempts'], row['failure'], round(row['runtime'], 9),
            row['peak'])


def compare(first, second):
    """(same seeds, differing (seed, first key, second key) tuples) of two runs' rows."""
    a = {r['seed']: r for r in first}
    b = {r['seed']: r for r in second}
    seeds = sorted(set(a) & set(b))
    differ = [(s, key(a[s]), key(b[s])) for s in seeds if key(a[s]) != key(b[s])]
    return seeds, differ


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('first')
    parser.add_argument('second')
    args = parser.parse_args()
    runs = [json.loads(open(path).read()) for path in (args.first, args.second)]
    seeds, differ = compare(*runs)
    for seed, x, y in differ:
        print(f'seed {seed}: {x} != {y}')
    successes = sum(1 for r in runs[0] if r['seed'] in seeds and r['success'])
    print(f'{len(seeds) - len(differ)} of {len(seeds)} seeds the same '
          f'(success, attempts, failure, runtime, peak force); {successes} successes')
    return 1 if differ or not seeds else 0


if __name__ == '__main__':
    sys.exit(main())
