#!/usr/bin/env python3
"""Latency of the tactile stop on a rim: first vial-rack contact to the tracker's threshold.

Issue 4 asks that a vial pressed onto a rim gives a deviation that crosses the tracker's
default threshold within 50 ms of simulated time of the first contact. This measures it in the
simulated cell with the tracker's own pipeline (``vial_tactile.pipeline.ContactTracker``, the
node's defaults, the thresholds read from ``vial_tactile/config/digit_tracker.yaml``), frames at
the DIGIT's 60 Hz, as the node sees them:

- grasp the vial at the pick-up with the DIGIT fingertips in the DIGIT grasp of the tactile
  trials (``tactile.grasp_raise`` of ``orchestrator.yaml`` above the nominal grasp; ``--grasp-raise
  0`` for the rubber grasp's height), carry it over a vacant slot, 3 mm off its centre (beyond
  the 1 mm clearance and the 0.75 mm lead-in), along the pad (tool y) or along the grip axis
  (tool x), either sign, and take the neutral position at rest;
- lower it 14 mm at the descent speed (20 mm/s), reading the truth's contact force every 8 ms
  tick and tracking a frame every 1/60 s;
- report the time from the first tick with a vial-rack force to the first frame that would
  stop the node: ``|deviation|`` past ``deviation_threshold`` (the paper's cue) or ``|slip|``
  past ``slip_threshold`` (the band's end along the sensor, beyond the paper), each cue's own
  time, and the vial's true turn in the grasp.

    . tools/env.sh && python bench/tactile_rim_latency.py --seeds 4 5
"""

import argparse
import math
import os
import pathlib
import sys

os.environ.setdefault('MUJOCO_GL', 'egl')

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / 'tests'), str(ROOT / 'vial_tactile'), str(ROOT / 'ur5_driver_sim')]

import test_digit_cell as cellkit  # noqa: E402  (the DIGIT cell test's motion helpers)

DESCENT_SPEED = cellkit.DESCENT_SPEED
OFFSET = cellkit.RIM_OFFSET


def _ms(value):
    return 'never' if value is None else f'{1000 * value:.0f} ms'


def main():
    """Run every case and print a line each."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seeds', type=int, nargs='+', default=[4, 5])
    parser.add_argument('--grasp-raise', type=float, default=None,
                        help='m above the nominal grasp (default: tactile.grasp_raise)')
    cellkit.add_bench_options(parser)
    args = parser.parse_args()
    cell, thresholds = cellkit.bench_setup(args)
    raise_ = cellkit.default_grasp_raise() if args.grasp_raise is None else args.grasp_raise
    shear = cell.scenario['gripper']['fingertip_kinds']['digit']['shear_stiffness']
    print(f'deviation_threshold {thresholds[0]:g}, slip_threshold {thresholds[1]:g} '
          f'(normalised), grasp {1000 * raise_:g} mm above the nominal one, descent '
          f'{1000 * DESCENT_SPEED:g} mm/s, rim {1000 * OFFSET:g} mm off the slot centre, gel '
          f'shear stiffness {shear:g} N/m')
    pressed, inside = [], 0
    for seed in args.seeds:
        for axis, where in ((1, 'along the pad'), (0, 'along the grip axis')):
            for sign in (1, -1):
                latency, turn, went_in = cellkit.rim_press_latency(
                    cell, seed, axis, sign, thresholds, raise_, OFFSET, DESCENT_SPEED)
                hits = [v for v in latency.values() if v is not None]
                stop = min(hits) if hits else None
                if went_in:
                    inside += 1
                else:
                    pressed.append(math.inf if stop is None else stop)
                print(f'seed {seed}, {where} {"+" if sign > 0 else "-"}: stop {_ms(stop)} '
                      f'(deviation {_ms(latency["deviation"])}, slip {_ms(latency["slip"])}); '
                      f'the vial turned {math.degrees(turn):.2f} deg in the grasp'
                      + ('; the lead-in guided it into the slot (no rim)' if went_in else ''),
                      flush=True)
    within = sum(1 for v in pressed if v <= 0.050)
    print(f'on a rim: {within} of {len(pressed)} stopped within 50 ms, worst '
          f'{_ms(None if math.isinf(max(pressed, default=0.0)) else max(pressed, default=0.0))}'
          f'; {inside} went into the slot')
    cell.close()


if __name__ == '__main__':
    main()
