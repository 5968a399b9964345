#!/usr/bin/env python3
"""Time of the DIGIT contact pipeline per frame (DESIGN section 8 budget: 5 ms a frame).

Renders DIGIT frames in the simulated cell (both pads, a vial grasped at offsets across the
pad, and frames with nothing touching), then runs ``vial_tactile.pipeline.ContactTracker.process``
(what ``digit_tracker`` runs per frame: difference from the reference set R, normalisation,
threshold, contours, areas, centres) over them with OpenCV held to one thread, and reports the
wall and CPU time (``time.thread_time``) per frame. Both sensors at 60 Hz within 60 % of one
core is 5 ms a frame.

    . tools/env.sh && taskset -c 1 python bench/tactile_tracker.py --repeats 5
"""

import argparse
import os
import pathlib
import statistics
import sys
import time

os.environ.setdefault('MUJOCO_GL', 'egl')

import cv2  # noqa: E402
import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / 'tests'), str(ROOT / 'vial_tactile'), str(ROOT / 'ur5_driver_sim')]

import test_digit_cell as cellkit  # noqa: E402  (the DIGIT cell test's motion helpers)
from ur5_driver_sim.cell import Cell  # noqa: E402
from ur5_driver_sim.scenario import load_scenario  # noqa: E402
from vial_tactile.pipeline import ContactTracker  # noqa: E402


def frames_of_the_cell():
    """Return (references per sensor, [(sensor, frame)]): contact at 7 offsets, and none."""
    cell = Cell(load_scenario('reference', {'gripper.fingertips': 'digit'}), render=True)
    cell.reset(2)
    refs = [cell.render_digits() for _ in range(5)]
    references = {name: [r[name] for r in refs] for name in cellkit.SENSORS}
    frames = []
    for _ in range(5):
        cellkit._step(cell, 1.0 / 60.0)
        frames += list(cell.render_digits().items())
    top = cellkit._grasp_point(cell)
    y_axis = cell.tcp_pose()[:3, 1]
    cellkit._grip(cell, 0.03)
    cellkit._move(cell, top + (0.0, 0.0, 0.04), speed=0.2)
    for offset in np.linspace(-0.006, 0.006, 7):
        cellkit._grip(cell, 0.03)
        cellkit._move(cell, top - offset * y_axis, speed=0.05)
        cellkit._grip(cell, 0.0, cellkit.CLOSE_SPEED)
        for _ in range(5):
            cellkit._step(cell, 1.0 / 60.0)
            frames += list(cell.render_digits().items())
    cell.close()
    return references, frames


def main():
    """Time the pipeline and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--repeats', type=int, default=5, help='passes over the frames')
    args = parser.parse_args()
    cv2.setNumThreads(1)
    references, frames = frames_of_the_cell()
    trackers = {}
    for name, refs in references.items():
        trackers[name] = ContactTracker()
        trackers[name].set_references(refs)
    for name, frame in frames[:4]:                     # warm-up
        trackers[name].process(frame)
    wall, cpu, contact = [], [], 0
    for _ in range(args.repeats):
        for name, frame in frames:
            w0, c0 = time.perf_counter(), time.thread_time()
            result = trackers[name].process(frame)
            cpu.append(time.thread_time() - c0)
            wall.append(time.perf_counter() - w0)
            contact += result.in_contact

    def pct(values, q):
        return sorted(values)[min(len(values) - 1, int(round(q * (len(values) - 1))))]
    n = len(frames) * args.repeats
    print(f'{n} frames ({len(frames)} distinct, {contact} with contact), 320x240, one thread')
    print(f'wall ms: median {1000 * statistics.median(wall):.2f}, '
          f'p95 {1000 * pct(wall, 0.95):.2f}, max {1000 * max(wall):.2f}')
    print(f'CPU ms:  median {1000 * statistics.median(cpu):.2f}, p95 {1000 * pct(cpu, 0.95):.2f}')
    load = 2 * 60 * statistics.median(cpu)
    print(f'both sensors at 60 Hz: {100 * load:.0f} % of one core (budget 60 %)')


if __name__ == '__main__':
    main()
