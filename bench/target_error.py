#!/usr/bin/env python3
"""How far each trial's detected target lay from the true centre of its slot (simulation truth).

For every trial of a recorded campaign (``vial_campaign``'s bag): the targeted slot's true
centre (``/sim/truth`` ``slot_centres``, the last truth message before the trial's result)
minus the target the trial descended to first (``TrialResult.target``), in base_link x and y,
then per modality its mean, sample standard deviation and mean length. A shared offset is the
campaign's hand-eye calibration bias (``reference.yaml`` ``errors``); the spread is the rest.

    . tools/env.sh && python bench/target_error.py out/tactile_shear/bag
    . tools/env.sh && python bench/target_error.py out/reference/bag --trials

The figures come from the truth, which the robot does not see: this is for analysis only.
"""

import argparse
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'vial_insertion'))

from rosbags.rosbag2 import Reader  # noqa: E402

from vial_insertion import bagio  # noqa: E402


def target_errors(bag):
    """Yield (TrialResult, (dx, dy) in m or None) for each trial, in recorded order."""
    typestore = bagio.vial_typestore()
    reader = Reader(pathlib.Path(bag))
    reader.open()
    try:
        topics = ('/sim/truth', bagio.TRIAL_RESULT_TOPIC)
        connections = [c for c in reader.connections if c.topic in topics]
        truth = None
        for connection, _, raw in reader.messages(connections=connections):
            msg = typestore.deserialize_cdr(raw, connection.msgtype)
            if connection.topic == '/sim/truth':
                truth = msg
                continue
            error = None
            if truth is not None and 0 <= msg.target_slot < len(truth.slot_centres):
                centre = truth.slot_centres[msg.target_slot]
                error = (centre.x - msg.target.x, centre.y - msg.target.y)
            yield msg, error
    finally:
        reader.close()


def main():
    """Print the per-modality figures (and a line per trial with --trials)."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('bag', help='the campaign bag directory')
    parser.add_argument('--trials', action='store_true', help='also a line per trial')
    args = parser.parse_args()
    by_modality = {}
    for result, error in target_errors(args.bag):
        if args.trials:
            where = 'no target slot' if error is None else \
                f'({1000 * error[0]:+.2f}, {1000 * error[1]:+.2f}) mm'
            print(f'{result.modality} seed {result.seed}: '
                  f'{"success" if result.success else result.failure_reason}, '
                  f'{result.attempts} attempt(s); slot centre - target {where}')
        if error is not None:
            by_modality.setdefault(result.modality, []).append(error)
    for modality, errors in by_modality.items():
        e = 1000 * np.asarray(errors)
        std = e.std(axis=0, ddof=1) if len(e) > 1 else np.full(2, np.nan)
        print(f'{modality}: {len(e)} trials; slot centre - target mean ({e[:, 0].mean():+.2f}, '
              f'{e[:, 1].mean():+.2f}) mm, std ({std[0]:.2f}, {std[1]:.2f}) mm, mean length '
              f'{np.linalg.norm(e, axis=1).mean():.2f} mm')


if __name__ == '__main__':
    main()
