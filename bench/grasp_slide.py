#!/usr/bin/env python3
"""How far the vial slid in the grasp during each trial of a campaign bag (simulation truth).

For every trial of a recorded campaign (``vial_campaign``'s bag): the true grasp height, TCP
(``/ur5/tcp_pose``) minus the vial's bottom (``/sim/truth`` ``vial_pose``), while the truth
says the vial is in the grasp; its median over the first and the last ``--window`` samples of
the trial, and the difference, the slide up the pads (positive: the vial's bottom came closer
to the TCP, so a TCP-height placed test ``GRIP_z < r_z + V_h - placed_margin`` overrates the
vial's depth by that much). A trial's samples are the truth messages after the previous
``/insertion/trial_result`` and up to its own.

    . tools/env.sh && python bench/grasp_slide.py out/reference/bag --modality tactile

The figures come from the truth, which the robot does not see: this is for analysis only.
"""

import argparse
import pathlib
import statistics
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'vial_insertion'))

from rosbags.rosbag2 import Reader  # noqa: E402

from vial_insertion import bagio  # noqa: E402

VIAL_IN_GRASP = 1       # vial_msgs/SceneTruth VIAL_IN_GRASP


def trial_heights(bag):
    """Yield (TrialResult message, [grasp heights in m]) for each trial, in recorded order."""
    typestore = bagio.vial_typestore()
    reader = Reader(pathlib.Path(bag))
    reader.open()
    try:
        topics = ('/sim/truth', '/ur5/tcp_pose', bagio.TRIAL_RESULT_TOPIC)
        connections = [c for c in reader.connections if c.topic in topics]
        tcp_z, heights = None, []
        for connection, _, raw in reader.messages(connections=connections):
            msg = typestore.deserialize_cdr(raw, connection.msgtype)
            if connection.topic == '/ur5/tcp_pose':
                tcp_z = msg.pose.position.z
            elif connection.topic == bagio.TRIAL_RESULT_TOPIC:
                yield msg, heights
                heights = []
            elif tcp_z is not None and msg.vial_state == VIAL_IN_GRASP:
                heights.append(tcp_z - msg.vial_pose.position.z)
    finally:
        reader.close()


def main():
    """Print a line per trial and the slide's range over the successes and the failures."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('bag', help='the campaign bag directory')
    parser.add_argument('--modality', default=None, help='only this modality (default: all)')
    parser.add_argument('--window', type=int, default=25,
                        help='truth samples at each end of a trial for the medians')
    args = parser.parse_args()
    slides = {True: [], False: []}
    for result, heights in trial_heights(args.bag):
        if args.modality and result.modality != args.modality:
            continue
        if len(heights) < 2 * args.window:
            print(f'{result.modality} seed {result.seed}: too few samples in the grasp')
            continue
        first = statistics.median(heights[:args.window])
        last = statistics.median(heights[-args.window:])
        slides[bool(result.success)].append(first - last)
        print(f'{result.modality} seed {result.seed}: '
              f'{"success" if result.success else result.failure_reason}, '
              f'{result.attempts} attempt(s); grasp height {1000 * first:.2f} -> '
              f'{1000 * last:.2f} mm: slid up {1000 * (first - last):+.2f} mm')
    for success, values in slides.items():
        if values:
            print(f'{"successes" if success else "failures"}: {len(values)}, slid up '
                  f'{1000 * min(values):+.2f} .. {1000 * max(values):+.2f} mm')


if __name__ == '__main__':
    main()
