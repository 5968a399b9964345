#!/usr/bin/env python3
"""Shares of a py-spy raw profile: by thread root, by own time, by inclusive time, and what
calls ``Publisher.publish``.

py-spy is not a project dependency: install it in a scratch venv and record a node of a
running graph (``bench/trial_cpu.py`` in another shell), then summarise here:

    python3 -m venv /tmp/prof && /tmp/prof/bin/pip install py-spy==0.4.3
    /tmp/prof/bin/py-spy record -p <pid> -d 40 -r 200 --gil --nonblocking -f raw -o bridge.txt
    python bench/profile_summary.py bridge.txt --top 30

``--gil`` keeps only samples of a thread holding the GIL (Python's own CPU time; MuJoCo's
step and the renderer release it). Each line of the raw format is ``frame;frame;... count``.

Where one loop's wall time goes, waits included (record with ``--idle --threads``, not
``--gil``): ``--below Ur5Bridge._run`` shares the samples under that function by the call
it made (two frames deep), of the samples under it:

    /tmp/prof/bin/py-spy record -p <bridge pid> -d 30 -r 100 --idle --threads --nonblocking \
        -f raw -o bridge.txt
    python bench/profile_summary.py bridge.txt --below Ur5Bridge._run
"""

import argparse
import collections
import sys


def summarise(lines):
    """(total samples, Counter by thread root, by own frame, by inclusive frame, by caller
    of Publisher.publish) of raw py-spy lines; malformed lines are skipped and counted."""
    roots, own, inclusive, publish = (collections.Counter() for _ in range(4))
    total = bad = 0
    for line in lines:
        stack, _, count = line.rstrip('\n').rpartition(' ')
        if not stack or not count.isdigit():
            bad += 1
            continue
        n = int(count)
        frames = stack.split(';')
        total += n
        roots[frames[0]] += n
        own[frames[-1]] += n
        for frame in set(frames):
            inclusive[frame] += n
        for i, frame in enumerate(frames[1:], start=1):
            if frame.startswith('Publisher.publish'):
                publish[frames[i - 1]] += n
                break
    return total, roots, own, inclusive, publish, bad


def below(lines, function, depth=2):
    """(samples under ``function``, Counter of the ``depth`` calls below it, by name)."""
    calls = collections.Counter()
    total = 0
    for line in lines:
        stack, _, count = line.rstrip('\n').rpartition(' ')
        if not stack or not count.isdigit():
            continue
        frames = stack.split(';')
        for i, frame in enumerate(frames):
            if frame.split(' (')[0] == function:
                n = int(count)
                total += n
                path = [f.split(' (')[0] for f in frames[i + 1:i + 1 + depth]]
                calls[' > '.join(path) or '(its own lines)'] += n
                break
    return total, calls


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('profile', help='a py-spy record -f raw output file')
    parser.add_argument('--top', type=int, default=25, help='rows per table (default 25)')
    parser.add_argument('--below', metavar='FUNCTION',
                        help='only: the calls under FUNCTION (Class.method), two deep')
    args = parser.parse_args()
    if args.top < 1:
        parser.error('--top must be >= 1')
    if args.below:
        try:
            with open(args.profile) as f:
                total, calls = below(f, args.below)
        except OSError as e:
            parser.error(f'cannot read {args.profile}: {e}')
        if total == 0:
            print(f'{args.profile}: no samples under {args.below}', file=sys.stderr)
            return 1
        print(f'-- under {args.below} ({total} samples)')
        for path, n in calls.most_common(args.top):
            print(f'{100.0 * n / total:6.1f} %  {path[:140]}')
        return 0
    try:
        with open(args.profile) as f:
            total, roots, own, inclusive, publish, bad = summarise(f)
    except OSError as e:
        parser.error(f'cannot read {args.profile}: {e}')
    if total == 0:
        print(f'{args.profile}: no samples ({bad} malformed lines)', file=sys.stderr)
        return 1
    for title, counter in (('thread roots', roots), ('own time', own),
                           ('inclusive', inclusive), ('callers of Publisher.publish', publish)):
        print(f'-- {title} (of {total} samples)')
        for frame, n in counter.most_common(args.top):
            print(f'{100.0 * n / total:6.1f} %  {frame[:140]}')
    if bad:
        print(f'({bad} malformed lines skipped)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
