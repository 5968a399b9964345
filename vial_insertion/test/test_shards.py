"""Campaign shards: the split (disjoint, complete, same seeds), the merge (the same table as the
whole campaign), the domains of shards run at once, and the refusals. No ROS graph."""

import csv
import io
import json

import pytest

from vial_insertion import bagio, campaign, evaluate

NAMES = ['visual', 'force', 'tactile']


@pytest.mark.parametrize('trials', [1, 7, 30])
@pytest.mark.parametrize('n', [1, 2, 3, 8])
def test_the_shards_are_disjoint_complete_and_keep_the_seeds(trials, n):
    whole = campaign.plan(NAMES, trials)
    parts = [campaign.plan(NAMES, trials, (k, n)) for k in range(1, n + 1)]
    flat = [t for part in parts for t in part]
    assert sorted(flat) == sorted(whole) and len(flat) == len(whole)     # complete, disjoint
    for k, part in enumerate(parts, start=1):
        scenes = {t[2] for t in part}
        # The scene index k (seed = seed + k, as in the whole campaign) decides the shard, and
        # a shard runs every modality on each of its scenes: the paired comparison holds.
        assert scenes == {s for s in range(trials) if s % n == k - 1}
        assert len(part) == len(NAMES) * len(scenes)
        # Order as the whole campaign's: by fingertip kind, modality, then scene.
        assert part == [t for t in whole if t[2] in scenes]


@pytest.mark.parametrize('text', ['0/3', '4/3', '2', 'a/b', '1/0', '-1/2', ''])
def test_a_bad_shard_is_refused_saying_what_it_wants(text):
    with pytest.raises(ValueError, match='K/N with 1 <= K <= N'):
        campaign.parse_shard(text)


def test_shards_run_at_once_never_share_a_domain_nor_take_the_shells(monkeypatch):
    monkeypatch.setenv('ROS_DOMAIN_ID', '7')
    assert campaign.shard_domains(8, 3) == [8, 9, 10]          # one per job, not per shard
    assert campaign.shard_domains(2, 4) == [8, 9]               # never more than shards
    assert campaign.shard_domains(5, 2, base=40) == [40, 41]
    monkeypatch.setenv('ROS_DOMAIN_ID', '100')
    assert campaign.shard_domains(4, 3) == [101, 1, 2]          # round, past 0
    monkeypatch.setenv('ROS_DOMAIN_ID', '7')
    with pytest.raises(ValueError, match="ROS_DOMAIN_ID"):
        campaign.shard_domains(4, 2, base=6)                    # 6, 7: 7 is the shell's
    with pytest.raises(ValueError, match='up to 101'):
        campaign.shard_domains(8, 4, base=99)
    with pytest.raises(ValueError, match='>= 1'):
        campaign.shard_domains(4, 0)


def test_a_shard_command_is_the_campaigns_with_its_slice_and_output(tmp_path):
    argv = ['--modalities', 'visual,force', '--trials', '30', '--shards', '4', '--job=2',
            '--output', str(tmp_path), '--resume', '--set', 'errors.repeatability=0.0',
            '--set', 'target_rack.rows=3', '--real-time-factor', '0', '--paper',
            '--learn-offset',
            '--param', 'rack_detector:camera_calibration_file=/cell/hand_eye.yaml']
    args = campaign._parser().parse_args(argv)         # '--job' is argparse's abbreviation
    assert args.jobs == 2
    command = campaign.shard_command(args, 3, 4, tmp_path / 'shard_3_of_4', resume=False)
    assert command[1:3] == ['-m', 'vial_insertion.campaign']
    # The shard parses to the same campaign, less the sharding of the whole, plus its slice.
    shard = campaign._parser().parse_args(command[3:])
    for name in ('modalities', 'trials', 'seed', 'scenario', 'set', 'params',
                 'real_time_factor', 'runs_of', 'paper', 'record_images', 'learn_offset'):
        assert getattr(shard, name) == getattr(args, name), name
    assert (shard.shard, shard.shards, shard.jobs, shard.resume, shard.no_progress) == \
        ('3/4', None, 1, False, True)
    assert shard.output == str(tmp_path / 'shard_3_of_4')
    again = campaign.shard_command(args, 1, 4, tmp_path / 'shard_1_of_4', resume=True)
    assert again[-1] == '--resume'


def test_learn_offset_gives_the_orchestrator_a_file_of_the_campaigns_own(tmp_path):
    identity = {'params': {'orchestrator': {'motion.descent_speed': '0.01'},
                           'rack_detector': {'camera_calibration_file': '/cell/he.yaml'}},
                'learn_offset': True}
    params = campaign.node_params(identity, tmp_path / 'shard_1_of_2')
    assert params == {
        'orchestrator': {'motion.descent_speed': '0.01', 'aim.learn_offset': True,
                         'aim_offset_file': str((tmp_path / 'shard_1_of_2').resolve()
                                                / 'aim_offset.yaml')},
        'rack_detector': {'camera_calibration_file': '/cell/he.yaml'}}
    assert identity['params']['orchestrator'] == {'motion.descent_speed': '0.01'}   # a copy
    assert campaign.node_params(dict(identity, learn_offset=False), tmp_path) == \
        identity['params']
    # A campaign.json written before the option resumes as one without it.
    assert campaign.IDENTITY_DEFAULTS['learn_offset'] is False


def _result(modality, seed):
    """A trial result whose outcome depends on the scene (seed), not on the shard."""
    success = seed % 3 != 0
    attempts = 1 + seed % 4 if success else 5
    return {'modality': modality, 'success': success, 'first_time_success': attempts == 1,
            'attempts': attempts, 'runtime': 20.0 + seed % 7, 'peak_contact_force': 5.0 + seed,
            'failure_reason': '' if success else 'rim', 'message': '', 'seed': seed,
            'target_slot': 1, 'inserted_slot': 1 if success else -1}


def _campaign_dir(path, trials, killed=None):
    """A finished campaign directory: campaign.json, its bag(s) and results.jsonl.

    ``killed``: the index of a trial whose result the recorder wrote before the campaign was
    killed and before results.jsonl listed it; --resume ran it again into bag_resume1, with
    another outcome. Only the listed one counts.
    """
    path.mkdir(parents=True)
    (path / campaign.CAMPAIGN_FILE).write_text('{}')
    listed = [dict(t, bag=campaign.BAG_NAME) for t in trials]
    if killed is None:
        bagio.write_trial_results(path / campaign.BAG_NAME, trials)
    else:
        first = trials[:killed] + [dict(trials[killed], success=not trials[killed]['success'])]
        bagio.write_trial_results(path / campaign.BAG_NAME, first)
        bagio.write_trial_results(path / 'bag_resume1', trials[killed:])
        listed = [dict(t, bag=campaign.BAG_NAME) for t in trials[:killed]] + \
            [dict(t, bag='bag_resume1') for t in trials[killed:]]
    (path / campaign.RESULTS_FILE).write_text(''.join(json.dumps(t) + '\n' for t in listed))
    return path


def test_the_shards_read_together_give_the_whole_campaigns_table(tmp_path, capsys):
    trials, seed, n = 23, 3000, 3
    order = campaign.plan(['visual', 'force'], trials)
    whole = _campaign_dir(tmp_path / 'whole', [_result(m, seed + k) for _, m, k in order])
    shards = []
    for k in range(1, n + 1):
        part = campaign.plan(['visual', 'force'], trials, (k, n))
        # Shard 2 was killed after its recorder wrote its fourth trial and before it was
        # listed, then resumed: its first bag holds that trial with another outcome.
        shards.append(_campaign_dir(tmp_path / f'shard_{k}_of_{n}',
                                    [_result(m, seed + s) for _, m, s in part],
                                    killed=3 if k == 2 else None))
    assert evaluate.main([str(whole), '--runs-of', '5', '--output-dir',
                          str(tmp_path / 'whole_eval')]) == 0
    assert evaluate.main([*map(str, shards), '--runs-of', '5', '--output-dir',
                          str(tmp_path / 'merged_eval')]) == 0
    printed = capsys.readouterr().out
    assert f'{shards[1] / "bag"}: 1 visual trial(s) left out (seeds 3010)' in printed
    one = (tmp_path / 'whole_eval' / 'table.csv').read_text()
    merged = (tmp_path / 'merged_eval' / 'table.csv').read_text()
    assert merged == one
    rows = list(csv.DictReader(io.StringIO(merged)))
    assert [(r['modality'], r['trials'], r['runs']) for r in rows] == \
        [('visual', '23', '5'), ('force', '23', '5')]
    # And vial_campaign's own report of the shards together says the same.
    assert campaign.report(shards, runs_of=5, evaluation=tmp_path / 'report_eval') == 0
    assert (tmp_path / 'report_eval' / 'table.csv').read_text() == one


def test_shard_options_that_do_not_go_together_are_refused(tmp_path, capsys):
    out = str(tmp_path / 'c')
    for argv, message in (
            (['--shard', '4/3'], '1 <= K <= N'),
            (['--shard', '1/2', '--shards', '2'], 'not both'),
            (['--jobs', '2'], 'go with --shards'),
            (['--shards', '4', '--jobs', '2', '--domain-base', '101'], 'up to 101'),
            (['--param', 'rack_detector=1'], 'expects NODE:NAME=VALUE'),
            (['--param', 'nobody:x=1'], "no node 'nobody'"),
            (['--param', 'rack_detector:x'], '--param expects KEY=VALUE')):
        assert campaign.main(['--output', out, *argv]) == 2, argv
        assert message in capsys.readouterr().err, argv
    assert not (tmp_path / 'c').exists()


FAKE_SHARD = '''
import json, os, pathlib, sys, time
from vial_insertion import bagio
k, n, output, log = int(sys.argv[1]), int(sys.argv[2]), pathlib.Path(sys.argv[3]), sys.argv[4]
with open(log, 'a') as f:                        # which domain, from when to when
    f.write(json.dumps(dict(k=k, domain=os.environ['ROS_DOMAIN_ID'], start=time.time(),
                            range=os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE'))) + '\\n')
time.sleep(0.6)
output.mkdir(parents=True)
(output / 'campaign.json').write_text('{}')
seeds = range(3000 + k - 1, 3006, n)
trials = [dict(modality='force', success=s % 2 == 0, attempts=1, seed=s) for s in seeds]
bagio.write_trial_results(output / 'bag', trials)
(output / 'results.jsonl').write_text(''.join(json.dumps(dict(t, bag='bag')) + '\\n'
                                              for t in trials))
with open(log, 'a') as f:
    f.write(json.dumps(dict(k=k, domain=os.environ['ROS_DOMAIN_ID'], end=time.time())) + '\\n')
'''


def test_shards_run_j_at_once_on_their_own_domains_and_are_evaluated_together(
        tmp_path, monkeypatch, capsys):
    import sys
    log = tmp_path / 'runs.jsonl'
    monkeypatch.setenv('ROS_DOMAIN_ID', '30')
    monkeypatch.delenv('ROS_AUTOMATIC_DISCOVERY_RANGE', raising=False)
    monkeypatch.setattr(campaign, 'shard_command', lambda args, k, n, output, resume: [
        sys.executable, '-c', FAKE_SHARD, str(k), str(n), str(output), str(log)])
    out = tmp_path / 'campaign'
    assert campaign.main(['--modalities', 'force', '--trials', '6', '--seed', '3000',
                          '--shards', '3', '--jobs', '2', '--output', str(out),
                          '--runs-of', '6']) == 0
    events = [json.loads(line) for line in log.read_text().splitlines()]
    starts = {e['k']: e for e in events if 'start' in e}
    ends = {e['k']: e for e in events if 'end' in e}
    assert sorted(starts) == [1, 2, 3] and sorted(ends) == [1, 2, 3]
    assert {e['range'] for e in starts.values()} == {'LOCALHOST'}
    # Two at once, on domains 31 and 32 (never the shell's 30); the third waits for a free one.
    assert {starts[1]['domain'], starts[2]['domain']} == {'31', '32'}
    assert starts[3]['start'] >= min(ends[1]['end'], ends[2]['end'])
    for a in starts:
        for b in starts:
            overlap = starts[a]['start'] < ends[b]['end'] and starts[b]['start'] < ends[a]['end']
            if a != b and overlap:
                assert starts[a]['domain'] != starts[b]['domain'], (a, b)
    # One table of the three shards: the six scenes, seeds 3000..3005, half of them inserted.
    rows = list(csv.DictReader(io.StringIO((out / 'evaluation' / 'table.csv').read_text())))
    assert [(r['modality'], r['trials'], r['successes']) for r in rows] == [('force', '6', '3')]
    assert '6 trials from 3 bag(s)' in capsys.readouterr().out


def test_a_failed_shard_fails_the_campaign_naming_it_and_the_rest_is_evaluated(
        tmp_path, monkeypatch, capsys):
    import sys
    log = tmp_path / 'runs.jsonl'
    monkeypatch.setattr(campaign, 'shard_command', lambda args, k, n, output, resume: [
        sys.executable, '-c', FAKE_SHARD if k != 2 else 'import sys; sys.exit(3)', str(k),
        str(n), str(output), str(log)])
    out = tmp_path / 'campaign'
    assert campaign.main(['--modalities', 'force', '--trials', '6', '--shards', '3',
                          '--output', str(out)]) == 1
    captured = capsys.readouterr()
    assert 'shard(s) 2 failed' in captured.err and '--resume' in captured.err
    assert 'shard 2/3 ended with exit status 3' in captured.out
    assert '4 trials from 2 bag(s)' in captured.out


def test_learn_offset_refuses_a_param_it_would_override(tmp_path, capsys):
    code = campaign.main(['--modalities', 'force', '--trials', '1', '--learn-offset',
                          '--param', 'orchestrator:aim_offset_file=/tmp/x.yaml',
                          '--output', str(tmp_path / 'c')])
    assert code == 2
    assert "--learn-offset sets the orchestrator's aim_offset_file" in capsys.readouterr().err
    assert not (tmp_path / 'c').exists()            # refused before anything starts
