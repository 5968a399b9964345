"""vial_evaluate and bagio on bags written from known trial results (no ROS graph).

The expected numbers are computed by hand in the comments and written as literals.
"""

import csv
import json
import io
import math
import pathlib
import shutil

from PIL import Image
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_types_from_msg, get_typestore, Stores

from tool_processes import independent_read
from vial_insertion import bagio, evaluate


def trial(modality, success, attempts, runtime, force, reason='', first=None, seed=0):
    """Return a result dict; first-time success defaults to success at attempt 1."""
    if first is None:
        first = success and attempts == 1
    return {'modality': modality, 'success': success, 'first_time_success': first,
            'attempts': attempts, 'runtime': runtime, 'peak_contact_force': force,
            'failure_reason': reason, 'message': reason, 'seed': seed,
            'target_slot': 3, 'inserted_slot': 3 if success else -1}


# Run A, modalities interleaved as a campaign would record them.
RUN_A = [
    trial('force', True, 1, 30.0, 10.0, seed=1),
    trial('visual', True, 1, 40.0, 1.0, seed=2),
    trial('tactile', False, 4, 60.0, 0.5, 'safety_stop', seed=3),
    trial('force', True, 3, 50.0, 20.0, seed=4),
    trial('visual', True, 1, 42.0, 2.0, seed=5),
    trial('force', True, 2, 40.0, 30.0, seed=6),
    trial('visual', False, 1, 44.0, 3.0, 'rim', seed=7),
    trial('tactile', False, 6, 70.0, 0.7, 'rim', seed=8),
    trial('force', False, 25, 200.0, 40.0, 'search_exhausted', seed=9),
    trial('visual', False, 1, 46.0, 4.0, 'detection_failed', seed=10),
]
RUN_B = [
    trial('visual', True, 1, 50.0, 5.0),
    trial('visual', False, 1, 50.0, 6.0, 'rim'),
    trial('force', True, 1, 20.0, 7.0),
    trial('force', True, 1, 20.0, 8.0),
]


@pytest.fixture
def bag_a(tmp_path):
    """Return the path of a bag holding RUN_A."""
    results = [dict(r, stamp=100.0 + 10 * i) for i, r in enumerate(RUN_A)]
    return str(bagio.write_trial_results(tmp_path / 'run_a', results))


@pytest.fixture
def bag_b(tmp_path):
    """Return the path of a bag holding RUN_B."""
    return str(bagio.write_trial_results(tmp_path / 'run_b', RUN_B))


def rows_by_modality(rows):
    """Return {modality: row}."""
    return {row['modality']: row for row in rows}


def close(value, expected):
    """Return whether value equals expected to 1e-6 (both nan counts as equal)."""
    if isinstance(expected, float) and math.isnan(expected):
        return math.isnan(value)
    return value == pytest.approx(expected, abs=1e-6)


def check(row, **expected):
    """Assert the given keys of a row."""
    for key, value in expected.items():
        assert close(row[key], value), (row['modality'], key, row[key], value)


NAN = float('nan')


def test_typestore_has_every_vial_msgs_message():
    typestore = bagio.vial_typestore()
    for name in ('ContactEvent', 'MonitorHeartbeat', 'RackDetection', 'SceneTruth',
                 'SlotCandidate', 'TactileContact', 'TrialResult'):
        assert f'vial_msgs/msg/{name}' in typestore.types
    assert bagio.vial_typestore() is typestore   # cached


def test_the_embedded_definitions_are_the_interface_files_and_parse_back():
    text = bagio.interface_msgdef(bagio.TRIAL_RESULT_TYPE)
    own = (bagio._msg_dir() / 'TrialResult.msg').read_text()
    assert text.startswith(own)                      # verbatim, comments and quotes kept
    assert 'string FAILURE_NONE = ""' in own
    # Then each type it uses, once, after rosbag2's delimiter.
    names = [line[5:] for line in text.splitlines() if line.startswith('MSG: ')]
    assert names == ['std_msgs/msg/Header', 'builtin_interfaces/msg/Time',
                     'geometry_msgs/msg/Point'], names
    assert text.count('=' * 80 + '\nMSG: ') == 3
    # Without an interface file, rosbags' text with the string constants quoted again.
    typestore = bagio.vial_typestore()
    fallback = bagio._generated_text(typestore, bagio.TRIAL_RESULT_TYPE)
    parsed = get_types_from_msg(fallback, bagio.TRIAL_RESULT_TYPE)[bagio.TRIAL_RESULT_TYPE]
    assert parsed[0] == typestore.fielddefs[bagio.TRIAL_RESULT_TYPE][0]
    assert ('FAILURE_NONE', 'string', '') in parsed[0]
    assert [f[0] for f in parsed[1]] == \
        [f[0] for f in typestore.fielddefs[bagio.TRIAL_RESULT_TYPE][1]]


def test_a_reader_without_the_project_opens_a_written_bag(bag_a):
    assert independent_read(bag_a) == {bagio.TRIAL_RESULT_TOPIC: len(RUN_A)}


def test_read_back_what_was_written(bag_a):
    results = bagio.read_trial_results(bag_a)
    assert [r['seed'] for r in results] == list(range(1, 11))   # recorded order
    first = results[0]
    assert set(first) == set(bagio.RESULT_KEYS)
    assert first['modality'] == 'force' and first['success'] and first['first_time_success']
    assert first['attempts'] == 1 and first['runtime'] == 30.0
    assert first['peak_contact_force'] == 10.0 and first['target_slot'] == 3
    assert first['stamp'] == pytest.approx(100.0) and first['bag'] == bag_a
    assert results[2]['failure_reason'] == 'safety_stop' and results[2]['inserted_slot'] == -1
    # The .mcap file inside the bag works as well.
    mcap = next(pathlib.Path(bag_a).glob('*.mcap'))
    assert [r['seed'] for r in bagio.read_trial_results(mcap)] == list(range(1, 11))


def test_table_of_one_bag(bag_a):
    rows = evaluate.table(bagio.read_trial_results(bag_a))
    assert [row['modality'] for row in rows] == ['visual', 'force', 'tactile']
    rows = rows_by_modality(rows)
    # visual: 4 trials, 2 successes, attempts 1+1+1+1 = 4 -> 4/2 = 2.0;
    # runtime 40+42+44+46 = 172 -> 172/2 = 86.0; successful only: 1.0 and (40+42)/2 = 41.0;
    # forces 1,2,3,4 -> median 2.5, max 4. One run: std undefined.
    check(rows['visual'], runs=1, trials=4, successes=2, attempts_mean=2.0, attempts_std=NAN,
          runtime_mean=86.0, runtime_std=NAN, success_rate_mean=50.0, success_rate_std=NAN,
          first_time_rate_mean=50.0, first_time_rate_std=NAN, attempts_successful_mean=1.0,
          runtime_successful_mean=41.0, peak_force_median=2.5, peak_force_max=4.0)
    assert rows['visual']['failures'] == {'detection_failed': 1, 'rim': 1}
    # force: successes at 1, 3, 2 attempts, one failure of 25: 31/3 attempts per success;
    # runtime (30+50+40+200)/3 = 320/3; 3/4 successes, 1/4 first time;
    # successful only: 6/3 = 2.0 attempts, 120/3 = 40.0 s; forces 10..40 -> median 25.
    check(rows['force'], trials=4, successes=3, attempts_mean=10.333333, runtime_mean=106.666667,
          success_rate_mean=75.0, first_time_rate_mean=25.0, attempts_successful_mean=2.0,
          runtime_successful_mean=40.0, peak_force_median=25.0, peak_force_max=40.0)
    assert rows['force']['failures'] == {'search_exhausted': 1}
    # tactile: no success -> per-success figures undefined, rates 0.
    check(rows['tactile'], trials=2, successes=0, attempts_mean=NAN, runtime_mean=NAN,
          success_rate_mean=0.0, first_time_rate_mean=0.0, peak_force_median=0.6)
    assert rows['tactile']['failures'] == {'rim': 1, 'safety_stop': 1}


def test_two_bags_are_two_runs(bag_a, bag_b):
    results = bagio.read_trial_results(bag_a) + bagio.read_trial_results(bag_b)
    rows = rows_by_modality(evaluate.table(results))
    # visual run A: 2.0 attempts, 86.0 s, 50 %, 50 %; run B: 2/1 = 2.0, 100/1 = 100.0, 50, 50.
    # Sample std of two values a, b = |a - b| / sqrt(2): runtime 14 / 1.41421 = 9.899495.
    check(rows['visual'], runs=2, trials=6, attempts_mean=2.0, attempts_std=0.0,
          runtime_mean=93.0, runtime_std=9.899495, success_rate_mean=50.0,
          success_rate_std=0.0, first_time_rate_mean=50.0, first_time_rate_std=0.0,
          runtime_successful_mean=45.5, runtime_successful_std=6.363961)
    # force run A: 10.333333, 106.666667, 75, 25; run B: 2/2 = 1.0, 40/2 = 20.0, 100, 100.
    check(rows['force'], runs=2, attempts_mean=5.666667, attempts_std=6.599663,
          runtime_mean=63.333333, runtime_std=61.282588, success_rate_mean=87.5,
          success_rate_std=17.677670, first_time_rate_mean=62.5, first_time_rate_std=53.033009)
    # tactile is only in run A.
    check(rows['tactile'], runs=1, success_rate_mean=0.0, success_rate_std=NAN)


def test_runs_of(bag_a):
    results = bagio.read_trial_results(bag_a)
    rows = rows_by_modality(evaluate.table(results, runs_of=2))
    # visual runs [S, S] and [F, F]: 2/2 = 1.0 attempts, 82/2 = 41.0 s, 100 %, 100 %; then no
    # success (per-success undefined), 0 %, 0 %. Rates: 50 +- 100/sqrt(2) = 70.710678.
    check(rows['visual'], runs=2, attempts_mean=1.0, attempts_std=NAN, runtime_mean=41.0,
          runtime_std=NAN, success_rate_mean=50.0, success_rate_std=70.710678,
          first_time_rate_mean=50.0, first_time_rate_std=70.710678)
    # force runs [1 ok, 3 ok] and [2 ok, 25 failed]: 4/2 = 2 and 27/1 = 27 attempts;
    # 80/2 = 40 and 240/1 = 240 s; 100 and 50 %; 50 and 0 % first time.
    check(rows['force'], runs=2, attempts_mean=14.5, attempts_std=17.677670,
          runtime_mean=140.0, runtime_std=141.421356, success_rate_mean=75.0,
          success_rate_std=35.355339, first_time_rate_mean=25.0, first_time_rate_std=35.355339)
    # runs of 3: visual [S, S, F] and the partial [F]: 200/3 % and 0 %.
    rows = rows_by_modality(evaluate.table(results, runs_of=3))
    check(rows['visual'], runs=2, success_rate_mean=33.333333, success_rate_std=47.140452,
          attempts_mean=1.5, runtime_mean=63.0)
    check(rows['tactile'], runs=1, trials=2)


def test_figure_data(bag_a):
    force = [r for r in bagio.read_trial_results(bag_a) if r['modality'] == 'force']
    # successes at attempts 1, 3, 2 out of 4 trials.
    assert evaluate.cumulative_success(force, 4) == [25.0, 50.0, 75.0, 75.0]
    assert evaluate.success_distribution(force, 4) == [25.0, 25.0, 25.0, 0.0]


def test_cli_writes_tables_and_figures(bag_a, bag_b, tmp_path, capsys):
    out = tmp_path / 'evaluation'
    assert evaluate.main([bag_a, bag_b, '--output-dir', str(out), '--paper']) == 0
    printed = capsys.readouterr().out
    assert '14 trials from 2 bag(s)' in printed and 'Table I of the paper' in printed
    for name in ('fig4_cumulative_success.png', 'fig5_attempt_distribution.png'):
        with Image.open(out / name) as image:
            assert image.format == 'PNG' and image.size[0] > 0 and image.size[1] > 0
    rows = list(csv.DictReader(io.StringIO((out / 'table.csv').read_text())))
    assert [row['modality'] for row in rows] == ['visual', 'force', 'tactile']
    assert float(rows[1]['success_rate_mean']) == pytest.approx(87.5)
    assert float(rows[1]['success_rate_std']) == pytest.approx(17.677670)
    assert rows[2]['attempts_mean'] == '' and rows[2]['runs'] == '1'
    assert rows[0]['failures'] == 'rim=2;detection_failed=1'
    table_md = (out / 'table.md').read_text()
    lines = table_md.splitlines()
    assert lines[0].startswith('| Method | Trials | Attempts | Runtime (s) |')
    # As the paper's Table I: attempts and runtime of the successful trials (run A: 1, 1 at
    # 40 s, 42 s; run B: 1 at 50 s): 1.00 +- 0; (41 + 50) / 2 = 45.5 +- 9 / sqrt(2) = 6.36.
    assert '| visual | 6 | 1.00 ± 0.00 | 45.50 ± 6.36 | 50.00 ± 0.00 | 50.00 ± 0.00 |' \
        in table_md
    assert '| tactile | 2 | - | - | 0.00 ± - | 0.00 ± - |' in table_md
    assert '| Visual & Force Feedback (paper) | - | 2.40 ± 1.91 | 34.31 ± 6.39 |' in table_md
    assert 'Table I of the paper' in table_md


def test_cli_runs_of(bag_a, tmp_path, capsys):
    out = tmp_path / 'ev'
    assert evaluate.main([bag_a, '--runs-of', '2', '--output-dir', str(out)]) == 0
    rows = list(csv.DictReader(io.StringIO((out / 'table.csv').read_text())))
    assert [row['runs'] for row in rows] == ['2', '2', '1']
    assert '(paper)' not in (out / 'table.md').read_text()
    assert evaluate.main([bag_a, '--runs-of', '0', '--output-dir', str(out)]) == 2


def write_string_bag(path, topic):
    """Write a bag with one std_msgs/String message on the topic."""
    typestore = get_typestore(Stores.ROS2_JAZZY)
    string = typestore.types['std_msgs/msg/String']
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection(topic, 'std_msgs/msg/String', typestore=typestore)
        writer.write(connection, 1, typestore.serialize_cdr(string(data='hi'),
                                                            'std_msgs/msg/String'))
    return path


def bad_inputs(tmp_path, bag_a):
    """Yield (path, expected words of the message) for each kind of unusable input."""
    yield tmp_path / 'missing', 'no such file'
    (tmp_path / 'empty').mkdir()
    yield tmp_path / 'empty', 'not a rosbag2 bag'
    (tmp_path / 'notes.txt').write_text('hello')
    yield tmp_path / 'notes.txt', 'not a rosbag2 bag'
    yield write_string_bag(tmp_path / 'chatter', '/chatter'), \
        'not a campaign bag: it has no /insertion/trial_result topic; topics: /chatter'
    yield write_string_bag(tmp_path / 'foreign', bagio.TRIAL_RESULT_TOPIC), \
        'has type std_msgs/msg/String'
    yield bagio.write_trial_results(tmp_path / 'no_trials', []), 'no trial results'
    mcap = next((tmp_path / 'run_a').glob('*.mcap'))
    data = mcap.read_bytes()
    truncated = tmp_path / 'truncated'
    truncated.mkdir()
    (truncated / mcap.name).write_bytes(data[:len(data) // 2])
    (truncated / 'metadata.yaml').write_text((mcap.parent / 'metadata.yaml').read_text())
    yield truncated, 'not a readable rosbag2 bag'
    garbage = tmp_path / 'garbage'
    garbage.mkdir()
    (garbage / mcap.name).write_bytes(b'\x00garbage' * 100)
    (garbage / 'metadata.yaml').write_text((mcap.parent / 'metadata.yaml').read_text())
    yield garbage, 'not a readable rosbag2 bag'
    (tmp_path / 'bad_yaml').mkdir()
    (tmp_path / 'bad_yaml' / 'metadata.yaml').write_text('{ nope: [')
    yield tmp_path / 'bad_yaml', 'not a readable rosbag2 bag'
    # A writer that never closed (a killed recording): no metadata.yaml, no MCAP footer.
    writer = Writer(tmp_path / 'unclosed', version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connection = writer.add_connection(bagio.TRIAL_RESULT_TOPIC, bagio.TRIAL_RESULT_TYPE,
                                       typestore=bagio.vial_typestore())
    typestore = bagio.vial_typestore()
    writer.write(connection, 1, typestore.serialize_cdr(
        bagio.trial_result_message(RUN_A[0], typestore), bagio.TRIAL_RESULT_TYPE))
    writer.abort()
    yield tmp_path / 'unclosed', 'no metadata.yaml'


def test_cli_refuses_unusable_bags(bag_a, tmp_path, capsys):
    for path, words in bad_inputs(tmp_path, bag_a):
        status = evaluate.main([str(path), '--output-dir', str(tmp_path / 'out')])
        captured = capsys.readouterr()
        assert status == 2, (path, captured.err)
        assert captured.err.startswith('vial_evaluate: '), captured.err
        assert words in captured.err, captured.err
        assert 'Traceback' not in captured.err
        assert captured.err.count('\n') == 1, captured.err
        if words == 'no trial results':   # readable, only empty
            assert bagio.read_trial_results(path) == []
        else:
            with pytest.raises(bagio.BagError):
                bagio.read_trial_results(path)


def test_one_bad_bag_among_good_ones_is_an_error(bag_a, tmp_path, capsys):
    status = evaluate.main([bag_a, str(tmp_path / 'missing'), '--output-dir',
                            str(tmp_path / 'out')])
    assert status == 2
    assert 'missing: no such file' in capsys.readouterr().err


def test_an_empty_campaign_bag_among_others_is_skipped(bag_a, tmp_path, capsys):
    # A campaign run interrupted in its first trial leaves a readable bag without a result.
    empty = bagio.write_trial_results(tmp_path / 'bag_resume1', [])
    status = evaluate.main([bag_a, str(empty), '--output-dir', str(tmp_path / 'out')])
    printed = capsys.readouterr().out
    assert status == 0
    assert 'bag_resume1: no trial result (skipped)' in printed
    assert '10 trials from 2 bag(s)' in printed


KILLED_WRITER = '''
import os, sys
from rosbags.rosbag2 import StoragePlugin, Writer
from vial_insertion import bagio
typestore = bagio.vial_typestore()
writer = Writer(sys.argv[1], version=9, storage_plugin=StoragePlugin.MCAP)
writer.open()
results = writer.add_connection(bagio.TRIAL_RESULT_TOPIC, bagio.TRIAL_RESULT_TYPE,
                                typestore=typestore)
chatter = writer.add_connection('/chatter', 'std_msgs/msg/String', typestore=typestore)
string = typestore.types['std_msgs/msg/String']
for i in range(3):
    for k in range(100):
        writer.write(chatter, 1000 * i + k, typestore.serialize_cdr(
            string(data='x' * 50), 'std_msgs/msg/String'))
    writer.write(results, 1000 * i + 500, typestore.serialize_cdr(bagio.trial_result_message(
        {'modality': 'force', 'success': i != 1, 'attempts': i + 1, 'seed': 7 + i},
        typestore), bagio.TRIAL_RESULT_TYPE))
    bagio.checkpoint(writer)                 # what the recorder does after each trial
for k in range(100):                         # the fourth trial, killed half way
    writer.write(chatter, 5000 + k, typestore.serialize_cdr(string(data='y'),
                                                            'std_msgs/msg/String'))
os._exit(0)                                  # as SIGKILL: no close, nothing flushed
'''


def test_a_killed_recorders_bag_is_recovered_up_to_its_last_trial(tmp_path, capsys):
    import subprocess
    import sys
    bag = tmp_path / 'bag'
    import os
    source = os.path.dirname(os.path.dirname(os.path.abspath(bagio.__file__)))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([source, os.environ.get('PYTHONPATH', '')]))
    subprocess.run([sys.executable, '-c', KILLED_WRITER, str(bag)], check=True, timeout=60,
                   env=env)
    assert not (bag / 'metadata.yaml').exists()
    with pytest.raises(bagio.BagError, match='no metadata.yaml'):
        bagio.read_trial_results(bag)
    status = evaluate.main([str(bag), '--recover', '--output-dir', str(tmp_path / 'out')])
    printed = capsys.readouterr().out
    assert status == 0, printed
    # The three trials checkpointed are back, with the messages before them; the fourth
    # trial's unflushed messages are not.
    assert 'with 303 messages (3 trial results)' in printed
    recovered = bagio.read_trial_results(tmp_path / 'bag_recovered')
    assert [(r['seed'], r['success'], r['attempts']) for r in recovered] == \
        [(7, True, 1), (8, False, 2), (9, True, 3)]
    assert independent_read(tmp_path / 'bag_recovered') == \
        {bagio.TRIAL_RESULT_TOPIC: 3, '/chatter': 300}
    assert '3 trials from 1 bag(s)' in printed


def test_a_campaign_counts_a_trial_recorded_twice_once(tmp_path, capsys):
    # Killed after the recorder wrote seed 2's result and before results.jsonl listed it:
    # --resume ran seed 2 again into bag_resume1. The campaign's table counts the listed one.
    from vial_insertion import campaign
    out = tmp_path / 'campaign'
    out.mkdir()
    first = [trial('visual', True, 1, 10.0, 1.0, seed=1), trial('visual', True, 1, 11.0, 1.0,
                                                                seed=2)]
    again = [trial('visual', False, 1, 12.0, 1.0, 'rim', seed=2)]
    bagio.write_trial_results(out / 'bag', first)
    bagio.write_trial_results(out / 'bag_resume1', again)
    listed = [dict(first[0], bag='bag'), dict(again[0], bag='bag_resume1')]
    (out / campaign.RESULTS_FILE).write_text(''.join(json.dumps(r) + '\n' for r in listed))
    assert campaign.report(out, runs_of=10) == 0
    printed = capsys.readouterr().out
    assert 'bag: 1 visual trial(s) left out (seeds 2)' in printed
    assert '2 trials from 2 bag(s)' in printed
    table = (out / 'evaluation' / 'table.csv').read_text()
    visual = next(csv.DictReader(io.StringIO(table)))
    assert (visual['modality'], visual['trials'], visual['successes']) == ('visual', '2', '1')


def test_modalities_keeps_only_those_trials(bag_a, tmp_path, capsys):
    status = evaluate.main([bag_a, '--modalities', 'visual,tactile',
                            '--output-dir', str(tmp_path / 'out')])
    printed = capsys.readouterr().out
    assert status == 0
    assert 'run_a: 4 force trial(s) left out (seeds 1, 4, 6, 9)' in printed
    assert '6 trials from 1 bag(s)' in printed
    rows = list(csv.DictReader(io.StringIO((tmp_path / 'out' / 'table.csv').read_text())))
    assert [r['modality'] for r in rows] == ['visual', 'tactile']


@pytest.mark.parametrize('names, message', [
    ('', 'none empty'),
    ('visual,', 'none empty'),
    ('visual,tacitle', 'no trial of tacitle in the bags'),
    ('gecko', 'every trial result of the bags was left out'),
])
def test_bad_modalities_are_refused(bag_a, tmp_path, capsys, names, message):
    status = evaluate.main([bag_a, '--modalities', names, '--output-dir', str(tmp_path / 'o')])
    assert status == 2
    assert message in capsys.readouterr().err


def test_a_bag_can_give_only_some_modalities(bag_a, bag_b, tmp_path, capsys):
    # Each modality from the campaign that last measured it: force from B, the rest from A.
    status = evaluate.main([f'{bag_a}@visual,tactile', f'{bag_b}@force',
                            '--output-dir', str(tmp_path / 'out')])
    printed = capsys.readouterr().out
    assert status == 0, printed
    assert 'run_a: 4 force trial(s) left out (seeds 1, 4, 6, 9)' in printed
    assert 'run_b: 2 visual trial(s) left out' in printed
    assert '8 trials from 2 bag(s)' in printed
    rows = {r['modality']: r for r in
            csv.DictReader(io.StringIO((tmp_path / 'out' / 'table.csv').read_text()))}
    assert (rows['visual']['trials'], rows['force']['trials'], rows['tactile']['trials']) == \
        ('4', '2', '2')
    assert rows['force']['successes'] == '2'
    # A directory whose name holds an @ is still a bag.
    odd = tmp_path / 'run@2'
    shutil.copytree(bag_b, odd)
    assert evaluate.main([str(odd), '--output-dir', str(tmp_path / 'o2')]) == 0


@pytest.mark.parametrize('suffix, message', [
    ('@', 'none empty'),
    ('@visual,', 'none empty'),
    ('@force', 'no trial of force in this bag'),
])
def test_bad_bag_modalities_are_refused(bag_b, tmp_path, capsys, suffix, message):
    bag = bag_b if suffix != '@force' else None
    if bag is None:
        bag = str(bagio.write_trial_results(tmp_path / 'only_visual',
                                            [trial('visual', True, 1, 10.0, 1.0)]))
    status = evaluate.main([bag + suffix, '--output-dir', str(tmp_path / 'o')])
    assert status == 2
    assert message in capsys.readouterr().err
