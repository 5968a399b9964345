#!/usr/bin/env python3
"""Capture radius of a slot under the controller's force mode, and the contact force it makes.

The compliant descent (``ur5_driver_sim.force_mode``, the mujoco backend's force mode, run by
its own ``ArmController`` on the simulated cell, sensing the CB3's force estimate of
``wrench_model`` with its noise and offset) pushes the held vial down with a set force and
gives sideways. How far off a slot's centre it still takes the vial in sets the search's
spacing; the peak contact force is what the glass sees. In the reference cell, rubber
fingertips (the force method's):

- grasp the vial at the pick-up (the nominal grasp), carry it over the vacant slot nearest the
  rack centre and aim the vial's own axis (the simulation truth, so that neither the camera
  nor the grasp adds an error) ``r`` off the slot's centre in each of ``--directions``
  directions, its bottom ``--start-clearance`` above the true rack top;
- descend in force mode to ``--depth`` below the rack top at ``--speed`` with ``--force``;
- count it in when the vial's bottom ends more than 2 mm below the rack top; report the move's
  end, the peak vial-rack force (truth) and the descent's simulated time.

    . tools/env.sh && python bench/force_mode_capture.py
    . tools/env.sh && python bench/force_mode_capture.py --force 8 --radii 0 1 1.5 1.75 2 3

The figures come from the truth, which the robot does not see: this is for analysis only.
"""

import argparse
import math
import os
import pathlib
import sys

os.environ.setdefault('MUJOCO_GL', 'egl')

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / 'tests'), str(ROOT / 'vial_tactile'), str(ROOT / 'ur5_driver_sim'),
                str(ROOT / 'vial_common')]

import numpy as np  # noqa: E402

import test_digit_cell as cellkit  # noqa: E402  (the DIGIT cell test's motion helpers)
import test_force_mode_cell as fmcell  # noqa: E402  (the force mode cell test's: aim, descend)
from ur5_driver_sim import arm_controller  # noqa: E402
from ur5_driver_sim.cell import Cell  # noqa: E402
from ur5_driver_sim.scenario import load_scenario  # noqa: E402

INSIDE = 0.002             # [m] the vial's bottom this far below the rack top: in the slot


def main():
    """Print a line per descent and the share that went in at each radius."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--radii', type=float, nargs='+', default=[0.0, 1.0, 1.5, 1.75, 2.0, 3.0],
                        help='mm off the slot centre')
    parser.add_argument('--directions', type=int, default=4)
    parser.add_argument('--seed', type=int, default=4)
    parser.add_argument('--force', type=float, default=8.0, help='set force [N]')
    parser.add_argument('--speed', type=float, default=0.004, help='speed limit [m/s]')
    parser.add_argument('--start-clearance', type=float, default=0.003,
                        help='vial bottom above the rack top at the start [m]')
    parser.add_argument('--depth', type=float, default=0.010,
                        help='goal: vial bottom this far below the rack top [m]')
    parser.add_argument('--lateral-gain', type=float, default=None,
                        help='force mode lateral_gain [m/s per N] (default: the module\'s)')
    args = parser.parse_args()
    settings = arm_controller.ForceModeSettings()
    if args.lateral_gain is not None:
        settings.lateral_gain = args.lateral_gain
    cell = Cell(load_scenario('reference', {}), render=False)
    print(f'set force {args.force:g} N, speed {1000 * args.speed:g} mm/s, lateral gain '
          f'{settings.lateral_gain:g} m/s/N, seed {args.seed}, start '
          f'{1000 * args.start_clearance:g} mm above the rack top')
    for radius in args.radii:
        inside, peaks = 0, []
        for k in range(args.directions):
            angle = 2.0 * math.pi * k / args.directions + 0.3
            offset = 1e-3 * radius * np.array([math.cos(angle), math.sin(angle)])
            rack_top = fmcell.hold_over(cell, args.seed, offset, args.start_clearance)
            _, outcome, peak, seconds = fmcell.compliant_descent(
                cell, args.seed + 7919, args.force, args.speed, args.depth, settings)
            cellkit._step(cell, 0.1)
            went_in = cell.truth()['vial_pose'][2, 3] < rack_top - INSIDE
            inside += went_in
            peaks.append(peak)
            print(f'  {radius:g} mm at {math.degrees(angle):3.0f} deg: '
                  f'{"in" if went_in else "out"}, peak {peak:.1f} N, {seconds:.2f} s, '
                  f'{outcome.message}', flush=True)
        print(f'{radius:g} mm off the centre: {inside} of {args.directions} went in, peak force '
              f'{min(peaks):.1f}-{max(peaks):.1f} N', flush=True)
    cell.close()


if __name__ == '__main__':
    main()
