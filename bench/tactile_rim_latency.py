#!/usr/bin/env python3
"""Latency of the tactile stop on a rim: first vial-rack contact to the tracker's threshold.

Issue 4 asks that a vial pressed onto a rim gives a deviation that crosses the tracker's
default threshold within 50 ms of simulated time of the first contact. This measures it in the
simulated cell with the tracker's own pipeline (``vial_tactile.pipeline.ContactTracker``, the
node's defaults, the threshold read from ``vial_tactile/config/digit_tracker.yaml``), frames at
the DIGIT's 60 Hz, as the node sees them:

- grasp the vial at the pick-up with the DIGIT fingertips, carry it over a vacant slot, 3 mm off
  its centre (beyond the 1 mm clearance and the 0.75 mm lead-in), along the pad (tool y) or
  along the grip axis (tool x), either sign, and take the neutral position at rest;
- lower it 14 mm at the descent speed (20 mm/s), reading the truth's contact force every 8 ms
  tick and tracking a frame every 1/60 s;
- report the time from the first tick with a vial-rack force to the first frame whose
  ``|deviation|`` exceeds the threshold (or that it never did within the descent), and the
  vial's true turn in the grasp at that moment.

    . tools/env.sh && python bench/tactile_rim_latency.py --seeds 4 5
"""

import argparse
import math
import os
import pathlib
import sys

os.environ.setdefault('MUJOCO_GL', 'egl')

import numpy as np  # noqa: E402
import yaml  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / 'tests'), str(ROOT / 'vial_tactile'), str(ROOT / 'ur5_driver_sim')]

import test_digit_cell as cellkit  # noqa: E402  (the DIGIT cell test's motion helpers)
from ur5_driver_sim import kinematics  # noqa: E402
from ur5_driver_sim.cell import Cell  # noqa: E402
from ur5_driver_sim.scenario import load_scenario  # noqa: E402

DESCENT_SPEED = 0.02   # [m/s] orchestrator.yaml motion.descent_speed
OFFSET = 0.003         # [m] off the slot centre: on the rim


def default_threshold():
    """The tracker's default deviation_threshold from its parameter file."""
    path = ROOT / 'vial_tactile' / 'config' / 'digit_tracker.yaml'
    return float(yaml.safe_load(path.read_text())['digit_tracker']['ros__parameters'][
        'deviation_threshold'])


def move_watching(cell, position, speed, watch):
    """Move the TCP straight to ``position`` (orientation kept), calling watch() each tick."""
    start = cell.tcp_pose()
    p0, p1 = start[:3, 3].copy(), np.asarray(position, dtype=float)
    steps = max(10, int(math.ceil(np.linalg.norm(p1 - p0) / speed / cell.control_dt)))
    q = cell.joint_targets()
    tool = cell.tool_transform()
    for k in range(1, steps + 1):
        T = start.copy()
        T[:3, 3] = p0 + (p1 - p0) * k / steps
        q = kinematics.inverse_nearest(T, q, tool)
        cell.set_joint_targets(q)
        cell.control_step()
        watch(cell)


def one_case(cell, seed, axis, sign, threshold):
    """Return (latency s or None, true turn of the vial in rad at the end) of one rim hit."""
    cell.reset(seed)
    trackers = cellkit._trackers(cell)
    top = cellkit._grasp_point(cell)
    cellkit._grip(cell, 0.03)
    cellkit._move(cell, top + (0.0, 0.0, 0.04), speed=0.2)
    cellkit._move(cell, top, speed=0.05)
    cellkit._grip(cell, 0.0, cellkit.CLOSE_SPEED)
    cellkit._move(cell, top + (0.0, 0.0, 0.1), speed=0.1)
    truth = cell.truth()
    vacant = np.nonzero(~truth['slot_occupied'])[0]
    slot = truth['slot_centres'][vacant[np.argmin(np.linalg.norm(
        truth['slot_centres'][vacant] - truth['rack_pose'][:3, 3], axis=1))]]
    tool = cell.tcp_pose()[:3, :3]
    in_grasp = tool @ np.array([0.0, truth['vial_grasp_offset'], 0.0])
    above = slot + sign * OFFSET * tool[:, axis] - in_grasp + \
        (0.0, 0.0, cell.vial_in_grasp_height() + 0.01)
    cellkit._move(cell, above, speed=0.2, settle=0.3)
    for name in cellkit.SENSORS:
        trackers[name].process(cell.render_digits()[name])
        trackers[name].set_neutral()
    tilt0 = cell.truth()['vial_tilt']
    events = {'contact': None, 'crossed': None}
    next_frame = [cell.time]

    def watch(c):
        if events['contact'] is None and c.truth()['contact_force'] > 0.0:
            events['contact'] = c.time
        if c.time + 1e-9 >= next_frame[0]:
            next_frame[0] += 1.0 / 60.0
            frames = c.render_digits()
            for name in cellkit.SENSORS:
                r = trackers[name].process(frames[name])
                if events['crossed'] is None and r.deviation is not None and \
                        abs(r.deviation) > threshold:
                    events['crossed'] = c.time
    move_watching(cell, above - (0.0, 0.0, 0.014), DESCENT_SPEED, watch)
    turn = cell.truth()['vial_tilt'] - tilt0
    if events['contact'] is None or events['crossed'] is None:
        return None, turn
    return events['crossed'] - events['contact'], turn


def main():
    """Run every case and print a line each."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seeds', type=int, nargs='+', default=[4, 5])
    args = parser.parse_args()
    threshold = default_threshold()
    cell = Cell(load_scenario('reference', {'gripper.fingertips': 'digit'}), render=True)
    print(f'threshold {threshold:g} (normalised), descent {1000 * DESCENT_SPEED:g} mm/s, rim '
          f'{1000 * OFFSET:g} mm off the slot centre')
    for seed in args.seeds:
        for axis, where in ((1, 'along the pad'), (0, 'along the grip axis')):
            for sign in (1, -1):
                latency, turn = one_case(cell, seed, axis, sign, threshold)
                shown = 'never within the 14 mm descent' if latency is None else \
                    f'{1000 * latency:.0f} ms'
                print(f'seed {seed}, {where} {"+" if sign > 0 else "-"}: {shown}; the vial '
                      f'turned {math.degrees(turn):.2f} deg in the grasp', flush=True)
    cell.close()


if __name__ == '__main__':
    main()
