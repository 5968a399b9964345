#!/usr/bin/env python3
"""Searches on the lead-in model: descents to find a slot, without the cell.

A slot's centre is drawn about the target (``--aim-std`` per axis) and the rack top's height
about its nominal one (``--rack-std``); the first descent is at the target, and a descent
``d`` off the centre goes in when ``d < c`` (the rack's capture) and otherwise stops
``clip(c + w - d, 0, w)`` below the flat top (its lead-in ``w``), plus ``--height-noise``:
the stop heights the DIGIT cell gives at the slow approach (``docs/benchmarks.md``, "Tactile
stop at the slow approach's speed"). Each search gets the same scenes and noise; printed: how
many slots it found within ``--limit`` descents, and the mean and largest count of descents.
``--model-capture`` and ``--model-lead-in`` give the ``stop_height`` search other constants
than the rack's (a rack unlike the one its model was measured on).

    . tools/env.sh && python bench/search_model.py
    . tools/env.sh && python bench/search_model.py --capture 0.5 --lead-in 0.55 --aim-std 0.8
    . tools/env.sh && python bench/search_model.py --capture 0.5 --lead-in 0.55 --aim-std 0.8 \\
        --model-capture 1 --model-lead-in 0.8
"""

import argparse
import math
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / 'vial_insertion'))

import numpy as np  # noqa: E402

from vial_insertion.search import SearchState  # noqa: E402
from vial_insertion.stop_height_search import StopHeightModel, StopHeightSearch  # noqa: E402

FLAT = 0.061                    # [m] r_z + V_h of the DIGIT grasp
BOUNDS = (0.025, 0.025)         # [m] the neighbours' centres, 25 mm pitch


def descents(search, slot, rack_z, capture, lead_in, noise, rng, limit):
    """Return the descents until one within ``capture`` of ``slot``; None past ``limit``."""
    point, n = search.target, 1
    while math.dist(point, slot) >= capture:
        if n == limit:
            return None
        depth = min(max(capture + lead_in - math.dist(point, slot), 0.0), lead_in)
        search.mark_stop(point, rack_z - depth + rng.normal(0.0, noise))
        nxt = search.next_point()
        if nxt is None:
            return None
        point, n = (nxt.x, nxt.y), n + 1
    return n


def main():
    """Print a line per search."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--capture', type=float, default=1.0, help="the rack's c, mm")
    parser.add_argument('--lead-in', type=float, default=0.8, help="the rack's w, mm")
    parser.add_argument('--model-capture', type=float, default=None,
                        help='the stop_height model\'s c, mm (default: the rack\'s)')
    parser.add_argument('--model-lead-in', type=float, default=None,
                        help='the stop_height model\'s w, mm (default: the rack\'s)')
    parser.add_argument('--aim-std', type=float, default=1.2, help='mm per axis')
    parser.add_argument('--rack-std', type=float, default=1.0, help='mm')
    parser.add_argument('--height-noise', type=float, default=0.05, help='mm')
    parser.add_argument('--scenes', type=int, default=30)
    parser.add_argument('--limit', type=int, default=25, help='descents a trial')
    parser.add_argument('--seed', type=int, default=3)
    args = parser.parse_args()
    c, w = 1e-3 * args.capture, 1e-3 * args.lead_in
    model = StopHeightModel(
        capture_radius=1e-3 * (args.model_capture or args.capture),
        lead_in=1e-3 * (args.lead_in if args.model_lead_in is None else args.model_lead_in))
    rng = np.random.default_rng(args.seed)
    scenes = [(tuple(rng.normal(0.0, 1e-3 * args.aim_std, 2)),
               FLAT + rng.normal(0.0, 1e-3 * args.rack_std)) for _ in range(args.scenes)]
    searches = {
        f'stop_height (c {1e3 * model.capture_radius:g} mm, w {1e3 * model.lead_in:g} mm)':
            lambda: StopHeightSearch((0.0, 0.0), BOUNDS, FLAT, model),
        f'hexagonal at sqrt(3) c = {math.sqrt(3) * args.capture:.2f} mm':
            lambda: SearchState((0.0, 0.0), math.sqrt(3.0) * c, BOUNDS, strategy='hexagonal'),
        'envelope at 1.25 mm (tactile.search_spacing)':
            lambda: SearchState((0.0, 0.0), 0.00125, BOUNDS),
    }
    print(f'rack c {args.capture:g} mm, w {args.lead_in:g} mm; aim {args.aim_std:g} mm per '
          f'axis, rack {args.rack_std:g} mm, heights {args.height_noise:g} mm; '
          f'{args.scenes} scenes, seed {args.seed}, at most {args.limit} descents')
    for name, make in searches.items():
        noise = np.random.default_rng(args.seed + 2)
        counts = [descents(make(), slot, rack_z, c, w, 1e-3 * args.height_noise, noise,
                           args.limit) for slot, rack_z in scenes]
        found = [n for n in counts if n is not None]
        print(f'{name}: found {len(found)} of {len(counts)}, '
              f'{np.mean(found):.2f} descents a found slot, at most {max(found)}', flush=True)


if __name__ == '__main__':
    main()
