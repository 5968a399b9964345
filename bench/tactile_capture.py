#!/usr/bin/env python3
"""Capture radius of a slot under the tactile stop: how far off its centre a vial still goes in.

The search's envelope (the paper's S = 2.5 mm lattice) finds every slot only if a descent
within ``S / sqrt(2)`` of the slot's centre ends inside it; how far off a descent still goes in
depends on how hard it may press on the lead-in before it is stopped. This measures it in the
simulated cell with the tracker's own pipeline (``vial_tactile.pipeline.ContactTracker``, the
node's thresholds from ``vial_tactile/config/digit_tracker.yaml``), frames at the DIGIT's 60 Hz:

- grasp the vial at the pick-up in the DIGIT grasp of the tactile trials (``tactile.grasp_raise``),
  carry it over the vacant slot nearest the rack centre and aim the vial's own axis (the
  simulation truth, so that neither the camera nor the grasp adds an error) ``r`` off the
  slot's centre in each of ``--directions`` directions; take the neutral position at rest;
- lower it at the descent speed (20 mm/s, or ``--speed``: the slow approach's 5 mm/s, which
  the descent keeps from 10 mm above the rack top here); at the first frame past either
  threshold decelerate at the descent acceleration (0.5 m/s^2), as ``/ur5/stop`` does;
- count it in when the vial's bottom ends more than 2 mm below the rack top; print where it
  came to rest: its axis off the slot's centre, its bottom below the rack top and the TCP's
  height (a vial on the lead-in stops lower the nearer the centre: the ``stop_height``
  search's model, ``vial_insertion/stop_height_search.py``).

    . tools/env.sh && python bench/tactile_capture.py
    . tools/env.sh && python bench/tactile_capture.py --shear-stiffness 20000 --radii 0.75 1 1.25
    . tools/env.sh && python bench/tactile_capture.py --speed 5 --scenario hard_tight_clearance
    . tools/env.sh && python bench/tactile_capture.py --speed 3 --radii 1 1.25 1.5 1.75 2 \
        --directions 4

The figures come from the truth, which the robot does not see: this is for analysis only.
"""

import argparse
import math
import os
import pathlib
import sys

os.environ.setdefault('MUJOCO_GL', 'egl')

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / 'tests'), str(ROOT / 'vial_tactile'), str(ROOT / 'ur5_driver_sim')]

import numpy as np  # noqa: E402

import test_digit_cell as cellkit  # noqa: E402  (the DIGIT cell test's motion helpers)
from ur5_driver_sim import kinematics  # noqa: E402

DESCENT_SPEED = cellkit.DESCENT_SPEED
STOP_DECELERATION = 0.5    # [m/s^2] orchestrator.yaml motion.descent_acceleration
DEPTH = 0.016              # [m] lowered at most this far from 10 mm above the rack top
INSIDE = 0.002             # [m] the vial's bottom this far below the rack top: in the slot


def _vacant_slot(cell):
    truth = cell.truth()
    vacant = np.nonzero(~truth['slot_occupied'])[0]
    return truth['slot_centres'][vacant[np.argmin(np.linalg.norm(
        truth['slot_centres'][vacant] - truth['rack_pose'][:3, 3], axis=1))]]


def descend(cell, seed, aim, thresholds, raise_, descent_speed=DESCENT_SPEED):
    """Grasp, aim the vial's axis at ``aim`` (xy, m), lower it under the tactile stop.

    Return (went in, stopped, the largest vial-rack force in N, the TCP's height at rest and
    the vial's bottom below the rack top, both in m).
    """
    cell.reset(seed)
    trackers = cellkit._trackers(cell)
    top = cellkit._grasp_point(cell) + (0.0, 0.0, raise_)
    cellkit._grip(cell, 0.03)
    cellkit._move(cell, top + (0.0, 0.0, 0.04), speed=0.2)
    cellkit._move(cell, top, speed=0.05)
    cellkit._grip(cell, 0.0, cellkit.CLOSE_SPEED)
    cellkit._move(cell, top + (0.0, 0.0, 0.1), speed=0.1)
    above = np.array([aim[0], aim[1], cell.truth()['rack_pose'][2, 3] +
                      cell.vial_in_grasp_height() + 0.01])
    cellkit._move(cell, above, speed=0.2, settle=0.3)
    # A carry move lets the vial creep in the gel: aim its axis again, twice, with the truth.
    for _ in range(2):
        error = cell.truth()['vial_pose'][:2, 3] - np.asarray(aim)
        above[:2] -= error
        cellkit._move(cell, above, speed=0.05, settle=0.3)
    for name in cellkit.SENSORS:
        trackers[name].process(cell.render_digits()[name])
        trackers[name].set_neutral()
    deviation_limit, slip_limit = thresholds
    pose = cell.tcp_pose().copy()
    q, tool = cell.joint_targets(), cell.tool_transform()
    z, end, speed = pose[2, 3], pose[2, 3] - DEPTH, descent_speed
    stopped, next_frame, peak = False, cell.time, 0.0
    while True:
        if stopped:
            speed = max(0.0, speed - STOP_DECELERATION * cell.control_dt)
        z = max(end, z - speed * cell.control_dt)
        pose[2, 3] = z
        q = kinematics.inverse_nearest(pose, q, tool)
        cell.set_joint_targets(q)
        cell.control_step()
        peak = max(peak, cell.truth()['contact_force'])
        if cell.time + 1e-9 >= next_frame:
            next_frame += 1.0 / 60.0
            frames = cell.render_digits()
            for name in cellkit.SENSORS:
                r = trackers[name].process(frames[name])
                if r.deviation is not None and (
                        abs(r.deviation) > deviation_limit or
                        (slip_limit > 0.0 and r.slip is not None and abs(r.slip) > slip_limit)):
                    stopped = True
        if (stopped and speed == 0.0) or z == end:
            break
    cellkit._step(cell, 0.1)
    truth = cell.truth()
    below = truth['rack_pose'][2, 3] - truth['vial_pose'][2, 3]
    return below > INSIDE, stopped, peak, float(cell.tcp_pose()[2, 3]), float(below)


def main():
    """Print a line per descent and the share that went in at each radius."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--radii', type=float, nargs='+', default=[1.0, 1.25, 1.5, 1.75],
                        help='mm off the slot centre')
    parser.add_argument('--directions', type=int, default=8)
    parser.add_argument('--seed', type=int, default=4)
    parser.add_argument('--speed', type=float, default=1000 * DESCENT_SPEED,
                        help='descent speed in mm/s (default: the descent speed, 20; the '
                             'slow approach: orchestrator motion.slow_descent_speed, 5)')
    cellkit.add_bench_options(parser)
    args = parser.parse_args()
    cell, thresholds = cellkit.bench_setup(args)
    raise_ = cellkit.default_grasp_raise()
    shear = cell.scenario['gripper']['fingertip_kinds']['digit']['shear_stiffness']
    print(f'deviation_threshold {thresholds[0]:g}, slip_threshold {thresholds[1]:g}, gel shear '
          f'stiffness {shear:g} N/m, seed {args.seed}, descent {args.speed:g} mm/s, scenario '
          f'{args.scenario}')
    for radius in args.radii:
        inside = 0
        for k in range(args.directions):
            angle = 2.0 * math.pi * k / args.directions
            cell.reset(args.seed)
            slot = _vacant_slot(cell)
            aim = slot[:2] + 1e-3 * radius * np.array([math.cos(angle), math.sin(angle)])
            went_in, stopped, peak, tcp_z, below = descend(
                cell, args.seed, aim, thresholds, raise_, 1e-3 * args.speed)
            inside += went_in
            # The vial's axis where it came to rest, from the truth (it may move on the way).
            off = np.linalg.norm(cell.truth()['vial_pose'][:2, 3] - slot[:2])
            print(f'  {radius:g} mm at {math.degrees(angle):3.0f} deg: '
                  f'{"in" if went_in else "out"}, {"stopped" if stopped else "not stopped"}, '
                  f'peak force {peak:.1f} N; at rest {1000 * off:.2f} mm off, bottom '
                  f'{1000 * below:.2f} mm below the rack top, TCP z {1000 * tcp_z:.3f} mm',
                  flush=True)
        print(f'{radius:g} mm off the centre: {inside} of {args.directions} went in', flush=True)
    cell.close()


if __name__ == '__main__':
    main()
