#!/usr/bin/env python3
"""What the cell's contact sums cost: ``Cell._vial_rack_force`` (the peak force's scan, run
every substep while the vial may touch the rack) and ``Cell.external_wrench`` (every tick),
timed with a vial resting on a slot's rim after a force-mode descent (the state of
tests/test_force_mode_cell.py: seed 4, 2.5 mm off the centre, 8 N).

    . tools/env.sh && python bench/contact_scan.py

It imports the cell of the tree it lies in: copy it into another checkout to time that one.
"""

import pathlib
import sys
import timeit

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / 'tests'), str(ROOT / 'ur5_driver_sim')]

import test_force_mode_cell as fmcell  # noqa: E402  (the force-mode cell test's helpers)
from ur5_driver_sim.cell import Cell  # noqa: E402
from ur5_driver_sim.scenario import load_scenario  # noqa: E402


def main():
    cell = Cell(load_scenario('reference', {}), render=False)
    try:
        fmcell.hold_over(cell, fmcell.SEED, (0.0025, 0.0))
        fmcell.compliant_descent(cell, fmcell.SEED)
        print(f'{cell.data.ncon} contacts, vial-rack force {cell._vial_rack_force():.2f} N')
        n = 20000
        for name in ('_vial_rack_force', 'external_wrench', '_vial_may_touch_target'):
            if not hasattr(cell, name):     # an older cell (run from its own tree)
                continue
            seconds = timeit.timeit(getattr(cell, name), number=n)
            print(f'Cell.{name}: {1e6 * seconds / n:.1f} us a call')
    finally:
        cell.close()


if __name__ == '__main__':
    main()
