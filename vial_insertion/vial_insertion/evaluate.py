"""vial_evaluate: the paper's Table I and Figures 4 and 5 from recorded campaign bags.

    vial_evaluate BAG[@A,B]... [--runs-of N] [--output-dir DIR] [--paper] [--modalities A,B]

Reads the ``/insertion/trial_result`` messages of every bag (``bagio.read_trial_results``)
and, per modality (visual, force, tactile, force_tactile, compliant, compliant_tactile, then any
other in the order seen):

* Table I, each as mean and sample standard deviation over repeated runs:
    - attempts per success: sum of the attempts of ALL the trials of a run / its successes;
    - runtime per success [s]: sum of the runtimes of ALL the trials of a run / its successes
      (the paper's "average time elapsed before success", sum of time taken / successes: the
      time spent on failed trials counts against the successes);
    - success rate [%]: successes / trials;
    - first-time success rate [%]: trials that succeeded on the first descent / trials.
  A run is one bag by default. With ``--runs-of N`` the trials of each modality, all bags
  concatenated in the order given, are split into consecutive runs of N trials; a last partial
  run is kept (it has at least one trial). A run without a success has no per-success figures
  (nan): the mean and std of those are taken over the runs that have one. With a single
  (defined) run the std is nan, shown as "-", never 0.
  The row dicts (and table.csv) also carry the mean attempts and runtime of the SUCCESSFUL
  trials only (``attempts_successful_*``, ``runtime_successful_*``), per run then over runs.
  The printed and Markdown tables show THESE: they are what the paper's Table I holds (its
  visual row has 1.00 +- 0.00 attempts at 48.78 % success, which the Metrics formula would make
  2.05, and a visual runtime the paper calls constant, 46.41 +- 1.64 s, where the formula
  would give about 95 s). The Metrics formulas stay in table.csv.
* the trial and success counts, the peak vial-rack contact force (median and max over the
  trials) and the failure reasons with their counts.

It prints the table and writes into ``--output-dir`` (default ``./evaluation``): table.md,
table.csv, fig4_cumulative_success.png (cumulative probability of success against the number
of attempts: for k = 1..max, the share of a modality's trials that succeeded within k
attempts) and fig5_attempt_distribution.png (successful placements by attempt number: the
share of a modality's trials that succeeded at exactly attempt k, grouped bars; per modality
the bars add up to its success rate). ``--paper`` adds the rows of Table I of the paper to the
printed and Markdown tables. ``--modalities visual,force`` keeps only those modalities' trials
(the others are left out with a note naming their seeds); ``BAG@visual,force`` does the same
for one bag, so that a table can take each modality from the campaign that last measured it
(``vial_evaluate old/bag@visual,force new/bag@tactile``). A bag that cannot be read, or bags
that hold no trial result at all, are an error: ``vial_evaluate: <why>`` on stderr and exit
status 2 (one empty campaign bag among others, from a run interrupted in its first trial, is
skipped with a note).
"""

import argparse
import csv
import io
import math
import pathlib
import statistics
import sys

from vial_insertion import bagio

MODALITY_ORDER = ('visual', 'force', 'tactile', 'force_tactile', 'compliant',
                  'compliant_tactile')

# Table I of the paper (mean, std over its repeated runs), for --paper.
PAPER_ROWS = (
    ('Visual', (1.00, 0.00), (46.41, 1.64), (48.78, 15.30), (48.78, 15.30)),
    ('Visual & Force Feedback', (2.4, 1.91), (34.31, 6.39), (89.55, 11.56), (40.30, 0.30)),
    ('Visual & Tactile', (2.86, 2.59), (38.93, 14.21), (69.81, 11.48), (30.19, 0.75)),
)
PAPER_SOURCE = 'Table I of the paper'

METRICS = ('attempts', 'runtime', 'success_rate', 'first_time_rate',
           'attempts_successful', 'runtime_successful')

MARKDOWN_HEADER = ('Method', 'Trials', 'Attempts', 'Runtime (s)', 'Success rate (%)',
                   'First-time success (%)', 'Peak force median (N)', 'Failures')

CSV_COLUMNS = (
    ('method', 'modality', 'source', 'runs', 'trials', 'successes')
    + tuple(f'{metric}_{stat}' for metric in METRICS for stat in ('mean', 'std'))
    + ('peak_force_median', 'peak_force_max', 'failures'))

NAN = float('nan')


def modality_order(results):
    """Return the modalities of the results: the known four first, then others as seen."""
    seen = []
    for result in results:
        if result['modality'] not in seen:
            seen.append(result['modality'])
    return ([m for m in MODALITY_ORDER if m in seen]
            + [m for m in seen if m not in MODALITY_ORDER])


def split_runs(trials, runs_of=None):
    """Split one modality's trials into runs: per bag (in order), or runs of N scenes.

    Runs of N are of consecutive scenes (seeds), whichever bag holds each trial: the shards of
    a campaign (``vial_campaign --shard``), read together, give the runs of the whole campaign
    (a stable sort: a single campaign's order is already by seed).
    """
    if runs_of is not None:
        if runs_of < 1:
            raise ValueError('runs_of must be at least 1')
        trials = sorted(trials, key=lambda t: t.get('seed', 0))
        return [trials[i:i + runs_of] for i in range(0, len(trials), runs_of)]
    runs = {}
    for trial in trials:
        runs.setdefault(trial.get('bag'), []).append(trial)
    return list(runs.values())


def run_metrics(trials):
    """Return the Table I figures of one run: a dict of METRICS (nan where undefined)."""
    count = len(trials)
    successes = [t for t in trials if t['success']]
    n_success = len(successes)

    def per_success(values):
        return sum(values) / n_success if n_success else NAN

    return {
        'attempts': per_success([t['attempts'] for t in trials]),
        'runtime': per_success([t['runtime'] for t in trials]),
        'success_rate': 100.0 * n_success / count if count else NAN,
        'first_time_rate': (100.0 * sum(1 for t in trials if t['first_time_success']) / count
                            if count else NAN),
        'attempts_successful': per_success([t['attempts'] for t in successes]),
        'runtime_successful': per_success([t['runtime'] for t in successes]),
    }


def mean_std(values):
    """Return (mean, sample std) of the finite values; nan where there are too few."""
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return NAN, NAN
    mean = statistics.fmean(finite)
    std = statistics.stdev(finite) if len(finite) > 1 else NAN
    return mean, std


def failure_counts(trials):
    """Return {failure reason: count} of the failed trials, most frequent first."""
    counts = {}
    for trial in trials:
        if not trial['success']:
            reason = trial.get('failure_reason') or 'unknown'
            counts[reason] = counts.get(reason, 0) + 1
    return dict(sorted(counts.items(), key=lambda item: (-item[1], item[0])))


def table(results, runs_of=None):
    """Return one row dict per modality: Table I (mean/std over runs) and trial statistics.

    Keys: method, modality, source ('measured'), runs, trials, successes, ``<metric>_mean``
    and ``<metric>_std`` for each of METRICS, peak_force_median, peak_force_max, failures.
    """
    rows = []
    for modality in modality_order(results):
        trials = [r for r in results if r['modality'] == modality]
        runs = [run_metrics(run) for run in split_runs(trials, runs_of)]
        forces = [t['peak_contact_force'] for t in trials
                  if math.isfinite(t['peak_contact_force'])]
        row = {
            'method': modality,
            'modality': modality,
            'source': 'measured',
            'runs': len(runs),
            'trials': len(trials),
            'successes': sum(1 for t in trials if t['success']),
        }
        for metric in METRICS:
            row[f'{metric}_mean'], row[f'{metric}_std'] = mean_std([r[metric] for r in runs])
        row['peak_force_median'] = statistics.median(forces) if forces else NAN
        row['peak_force_max'] = max(forces) if forces else NAN
        row['failures'] = failure_counts(trials)
        rows.append(row)
    return rows


def paper_rows():
    """Return the rows of Table I of the paper, in the form of table()'s rows."""
    rows = []
    for method, attempts, runtime, success, first in PAPER_ROWS:
        row = {'method': f'{method} (paper)', 'modality': '', 'source': PAPER_SOURCE,
               'runs': None, 'trials': None, 'successes': None}
        for metric in METRICS:
            row[f'{metric}_mean'] = row[f'{metric}_std'] = NAN
        # The paper's figures are per successful trial (see the module doc): they fill the
        # columns the tables show.
        for metric, (mean, std) in zip(
                ('attempts_successful', 'runtime_successful', 'success_rate',
                 'first_time_rate'), (attempts, runtime, success, first)):
            row[f'{metric}_mean'], row[f'{metric}_std'] = mean, std
        row.update(peak_force_median=NAN, peak_force_max=NAN, failures=None)
        rows.append(row)
    return rows


def _number(value, digits=2):
    """Format a number; nan and None as '-'."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return '-'
    return f'{value:.{digits}f}'


def _pm(row, metric):
    """Format 'mean ± std' ('-' for an undefined mean, 'mean ± -' for an undefined std)."""
    mean = row[f'{metric}_mean']
    if not math.isfinite(mean):
        return '-'
    return f'{_number(mean)} ± {_number(row[metric + "_std"])}'


def _failures(row):
    """Format the failure counts: 'rim 2, timeout 1' ('none' without a failure)."""
    if row['failures'] is None:
        return '-'
    return ', '.join(f'{reason} {count}' for reason, count in row['failures'].items()) or 'none'


def _cells(row):
    """Return the text cells of one row, in MARKDOWN_HEADER order."""
    trials = '-' if row['trials'] is None else str(row['trials'])
    return [row['method'], trials, _pm(row, 'attempts_successful'),
            _pm(row, 'runtime_successful'),
            _pm(row, 'success_rate'), _pm(row, 'first_time_rate'),
            _number(row['peak_force_median']), _failures(row)]


def _notes(rows):
    """Return the footnotes of a table: definitions and, with paper rows, the source."""
    notes = ['Mean ± sample std over runs ("-": undefined, e.g. a single run or no success). '
             'Attempts and runtime: means over the successful trials, which is what the '
             "paper's Table I reports (its visual row, 1.00 attempts at 48.78 % success, and "
             "its constant visual runtime rule out its Metrics formula, sums over all trials "
             '/ successes; those figures are in table.csv as attempts_mean, runtime_mean).']
    if any(row['source'] == PAPER_SOURCE for row in rows):
        notes.append(f'Rows marked (paper): {PAPER_SOURCE}.')
    return notes


def markdown(rows):
    """Return the Markdown table of the rows (one row per modality) with its footnotes."""
    lines = ['| ' + ' | '.join(MARKDOWN_HEADER) + ' |',
             '|' + '|'.join(['---'] + ['---:'] * (len(MARKDOWN_HEADER) - 2) + ['---']) + '|']
    for row in rows:
        lines.append('| ' + ' | '.join(c.replace('|', '\\|') for c in _cells(row)) + ' |')
    return '\n'.join(lines + [''] + _notes(rows)) + '\n'


def text_table(rows):
    """Return the rows as a fixed-width text table for the terminal."""
    cells = [list(MARKDOWN_HEADER)] + [_cells(row) for row in rows]
    widths = [max(len(line[i]) for line in cells) for i in range(len(MARKDOWN_HEADER))]
    lines = []
    for index, line in enumerate(cells):
        lines.append('  '.join(cell.ljust(width) if col in (0, len(widths) - 1)
                               else cell.rjust(width)
                               for col, (cell, width) in enumerate(zip(line, widths))).rstrip())
        if index == 0:
            lines.append('  '.join('-' * width for width in widths))
    return '\n'.join(lines + _notes(rows)) + '\n'


def csv_text(rows):
    """Return the rows as CSV (CSV_COLUMNS; empty cells for undefined numbers)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator='\n')
    writer.writerow(CSV_COLUMNS)
    for row in rows:
        values = []
        for column in CSV_COLUMNS:
            value = row[column]
            if column == 'failures':
                value = ';'.join(f'{k}={v}' for k, v in (value or {}).items())
            elif value is None or (isinstance(value, float) and not math.isfinite(value)):
                value = ''
            elif isinstance(value, float):
                value = repr(value)
            values.append(value)
        writer.writerow(values)
    return out.getvalue()


def cumulative_success(trials, max_attempts):
    """Return [P(success within k attempts) for k = 1..max_attempts] in % of the trials."""
    count = len(trials)
    return [100.0 * sum(1 for t in trials if t['success'] and t['attempts'] <= k) / count
            for k in range(1, max_attempts + 1)]


def success_distribution(trials, max_attempts):
    """Return [% of the trials that succeeded at exactly attempt k for k = 1..max_attempts]."""
    count = len(trials)
    return [100.0 * sum(1 for t in trials if t['success'] and max(1, t['attempts']) == k)
            / count for k in range(1, max_attempts + 1)]


def _pyplot():
    """Return matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _integer_ticks():
    """Return a tick locator on whole attempts."""
    from matplotlib.ticker import MaxNLocator
    return MaxNLocator(integer=True)


def _by_modality(results):
    """Return [(modality, its trials)] in modality_order."""
    return [(m, [r for r in results if r['modality'] == m]) for m in modality_order(results)]


def figure_cumulative(results, path):
    """Write Figure 4: cumulative probability of success against the number of attempts."""
    plt = _pyplot()
    max_attempts = max([1] + [r['attempts'] for r in results])
    ks = list(range(1, max_attempts + 1))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    try:
        for modality, trials in _by_modality(results):
            ax.step(ks, cumulative_success(trials, max_attempts), where='post', marker='o',
                    markersize=3, label=f'{modality} (n={len(trials)})')
        ax.set_xlabel('Number of placement attempts')
        ax.set_ylabel('Cumulative probability of success (%)')
        ax.set_title('Cumulative probability of success')
        ax.set_xlim(0.5, max_attempts + 0.5)
        ax.xaxis.set_major_locator(_integer_ticks())
        ax.set_ylim(0, 105)
        ax.grid(True, alpha=0.3)
        ax.legend(loc='lower right')
        fig.tight_layout()
        fig.savefig(path, dpi=120)
    finally:
        plt.close(fig)
    return path


def figure_distribution(results, path):
    """Write Figure 5: successful placements by attempt number, grouped bars per modality."""
    plt = _pyplot()
    groups = _by_modality(results)
    max_attempts = max([1] + [max(1, r['attempts']) for r in results if r['success']])
    ks = list(range(1, max_attempts + 1))
    width = 0.8 / max(1, len(groups))
    fig, ax = plt.subplots(figsize=(min(14, max(7, 3 + 0.12 * max_attempts * len(groups))), 4.5))
    try:
        for index, (modality, trials) in enumerate(groups):
            offset = (index - (len(groups) - 1) / 2) * width
            ax.bar([k + offset for k in ks], success_distribution(trials, max_attempts),
                   width=width, label=f'{modality} (n={len(trials)})')
        ax.set_xlabel('Attempt number of the successful placement')
        ax.set_ylabel('Successful placements (% of trials)')
        ax.set_title('Distribution of successful placements by attempt number')
        ax.set_xticks(ks)
        ax.grid(True, axis='y', alpha=0.3)
        ax.legend(loc='upper right')
        fig.tight_layout()
        fig.savefig(path, dpi=120)
    finally:
        plt.close(fig)
    return path


def _positive_int(text):
    """Argparse type: an integer >= 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError('must be at least 1')
    return value


def parse_args(argv=None):
    """Parse the command line of vial_evaluate."""
    parser = argparse.ArgumentParser(
        prog='vial_evaluate',
        description='Table I and Figures 4/5 of the paper from recorded campaign bags.')
    parser.add_argument('bags', nargs='+', metavar='BAG',
                        help='rosbag2 bag directory (or its .mcap file); one run per bag; '
                             'BAG@A,B takes only those modalities from it. A vial_campaign '
                             'directory stands for its bags and the trials its results.jsonl '
                             'lists (the shards of a campaign: give them all)')
    parser.add_argument('--runs-of', type=_positive_int, metavar='N',
                        help='split each modality\'s trials into consecutive runs of N trials '
                             '(a last partial run is kept) instead of one run per bag')
    parser.add_argument('--output-dir', default='evaluation', metavar='DIR',
                        help='where table.md, table.csv and the figures go '
                             '(default: ./evaluation)')
    parser.add_argument('--paper', action='store_true',
                        help='add the rows of Table I of the paper to the tables')
    parser.add_argument('--modalities', metavar='A,B', type=lambda t: t.split(','),
                        help='only the trials of these modalities (comma-separated); the '
                             'others are left out with a note')
    parser.add_argument('--recover', action='store_true',
                        help='a bag whose recorder was killed (no metadata.yaml) is first '
                             'rebuilt as <bag>_recovered, up to its last finished trial')
    return parser.parse_args(argv)


def recover_unclosed(bags, out=None):
    """Return the bags with each unclosed one (no metadata.yaml) rebuilt beside it."""
    out = out or sys.stdout
    result = []
    for bag in bags:
        folder = pathlib.Path(bag)
        if folder.is_dir() and not (folder / 'metadata.yaml').exists():
            target = folder.with_name(folder.name + '_recovered')
            if not target.exists():
                counts = bagio.recover_bag(folder, target)
                out.write(f'{bag}: unclosed; rebuilt {target} with {sum(counts.values())} '
                          f'messages ({counts.get(bagio.TRIAL_RESULT_TOPIC, 0)} trial '
                          'results)\n')
            bag = str(target)
        result.append(bag)
    return result


def split_bag_argument(text):
    """Return (path, modalities or None) of a BAG argument, ``PATH`` or ``PATH@A,B``.

    A path that exists is taken whole, so a directory whose name has an ``@`` still reads.
    ValueError for an empty path or modality name.
    """
    path, sep, names = text.rpartition('@')
    if not sep or '/' in names or pathlib.Path(text).exists():
        return text, None
    wanted = tuple(names.split(','))
    if not path or '' in wanted:
        raise ValueError(f'{text!r}: a bag is PATH or PATH@A,B, a comma-separated list of '
                         'modality names, none empty')
    return path, wanted


def evaluate(bags, runs_of=None, output_dir='evaluation', paper=False, out=None, keep=None):
    """Read the bags, print the table to ``out`` and write the outputs; return the rows.

    ``bags``: paths, or (path, modalities) pairs whose bag gives only those modalities' trials.
    ``keep``: a predicate on each trial result (a dict of bagio.RESULT_KEYS); the others are
    left out with a note (vial_campaign keeps the trials of its results.jsonl).
    Raises bagio.BagError for a bag that cannot be read, or when no bag holds a trial result
    (a campaign bag without one, e.g. of a run interrupted in its first trial, is skipped with
    a note).
    """
    out = out or sys.stdout
    results = []
    empty = []
    dropped_any = False
    for bag in bags:
        bag, only = bag if isinstance(bag, tuple) else (bag, None)
        trials = bagio.read_trial_results(bag)
        if not trials:
            empty.append(str(bag))
        dropped = []
        for trial in trials:
            if (keep is None or keep(trial)) and (only is None or trial['modality'] in only):
                results.append(trial)
            else:
                dropped.append(trial)
        dropped_any = dropped_any or bool(dropped)
        lacking = sorted(set(only or ()) - {t['modality'] for t in trials})
        if lacking:
            # A misspelt name would otherwise just shorten the table.
            raise bagio.BagError(f'{bag}: no trial of {", ".join(lacking)} in this bag')
        for modality in sorted({t['modality'] for t in dropped}):
            seeds = [t['seed'] for t in dropped if t['modality'] == modality]
            out.write(f'{bag}: {len(seeds)} {modality} trial(s) left out (seeds '
                      f'{", ".join(str(x) for x in seeds)})\n')
    if not results and dropped_any:
        raise bagio.BagError('every trial result of the bags was left out: none is of the '
                             'modalities asked for')
    if not results:
        raise bagio.BagError(f'{", ".join(empty)}: no trial results: '
                             f'{bagio.TRIAL_RESULT_TOPIC} holds no message')
    for bag in empty:
        out.write(f'{bag}: no trial result (skipped)\n')
    rows = table(results, runs_of)
    shown = rows + (paper_rows() if paper else [])
    folder = pathlib.Path(output_dir)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / 'table.md').write_text(markdown(shown))
    (folder / 'table.csv').write_text(csv_text(rows))
    figure_cumulative(results, folder / 'fig4_cumulative_success.png')
    figure_distribution(results, folder / 'fig5_attempt_distribution.png')
    runs = 'one run per bag' if runs_of is None else f'runs of {runs_of} trials'
    out.write(f'{len(results)} trials from {len(bags)} bag(s), {runs}\n\n')
    out.write(text_table(shown))
    out.write(f'\nwritten to {folder}/: table.md, table.csv, fig4_cumulative_success.png, '
              'fig5_attempt_distribution.png\n')
    return rows


def campaign_inputs(outputs):
    """(bags, keep) of campaign directories: their bags in order, and the ``keep`` predicate
    that takes from those bags only the trials their results.jsonl lists (a bag can hold one
    more: a trial killed between the recorder's write and the record's, run again on --resume
    into the next bag). A trial of any other bag is kept."""
    from vial_insertion import campaign as campaigns   # it imports rclpy: only when needed
    bags, listed, owned = [], set(), set()
    for output in outputs:
        more, names = campaigns.campaign_trials(output)
        if not more:
            raise bagio.BagError(f'{output}: a campaign directory with no bag yet')
        bags += [str(b) for b in more]
        owned |= {str(pathlib.Path(b).resolve()) for b in more}
        listed |= names

    def keep(result):
        bag = str(pathlib.Path(result['bag']).resolve())
        return bag not in owned or (bag, result['modality'], result['seed']) in listed
    return bags, keep


def expand_campaigns(split):
    """Campaign directories among (path, modalities) arguments replaced by their bags.

    Returns (the arguments, ``campaign_inputs``' keep predicate when a campaign was given,
    else None). Bags given beside campaigns are taken whole.
    """
    campaigns = [path for path, _ in split if _is_campaign(path)]
    if not campaigns:
        return split, None
    _, keep = campaign_inputs(campaigns)
    out = []
    for path, only in split:
        if _is_campaign(path):
            out += [(b, only) for b in campaign_inputs([path])[0]]
        else:
            out.append((path, only))
    return out, keep


def _is_campaign(path):
    """A vial_campaign directory: campaign.json in it (``campaign.is_campaign``, which this
    module does not import: vial_campaign imports rclpy, vial_evaluate need not)."""
    return (pathlib.Path(path) / 'campaign.json').is_file()


def main(argv=None):
    """Run vial_evaluate; return the exit status (2 for unusable input, with a message)."""
    try:
        args = parse_args(argv)
    except SystemExit as exit_:
        return exit_.code if isinstance(exit_.code, int) else 2
    try:
        split = [split_bag_argument(b) for b in args.bags]
    except ValueError as err:
        print(f'vial_evaluate: {err}', file=sys.stderr)
        return 2
    try:
        split, keep = expand_campaigns(split)
        paths = [path for path, _ in split]
        paths = recover_unclosed(paths) if args.recover else paths
        bags = [(path, only) if only else path for path, (_, only) in zip(paths, split)]
        if args.modalities is not None:
            wanted = set(args.modalities)
            if not args.modalities or '' in wanted:
                print(f'vial_evaluate: --modalities {",".join(args.modalities)!r}: a '
                      'comma-separated list of modality names, none empty', file=sys.stderr)
                return 2
            listed_keep = keep
            keep = (lambda r: r['modality'] in wanted and (listed_keep is None or
                                                           listed_keep(r)))
        rows = evaluate(bags, args.runs_of, args.output_dir, args.paper, keep=keep)
    except bagio.BagError as err:
        print(f'vial_evaluate: {err}', file=sys.stderr)
        return 2
    except OSError as err:
        print(f'vial_evaluate: cannot write the outputs: {err}', file=sys.stderr)
        return 2
    if args.modalities is not None:
        missing = sorted(wanted - {row['modality'] for row in rows})
        if missing:
            # A misspelt name would otherwise just shorten the table.
            print(f'vial_evaluate: --modalities: no trial of {", ".join(missing)} in the '
                  'bags', file=sys.stderr)
            return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
