"""vial_campaign: a recorded 2-trial campaign, kill, Ctrl-C and resume, no orphans, bad input.

The campaign runs as its installed executable in a session of its own, like a command in a
terminal. Its bag is opened with the rosbags reader (what ``vial_evaluate`` uses): every topic
of the interface contract that a visual trial with rubber fingertips publishes is in it, with
the message counts a visual trial makes (one result, two detections: the home image and the
close-up); the topics that trial never publishes are there as connections with no message.
"""

import json
import os
import pathlib
import signal
import time

from ament_index_python.packages import get_package_prefix
import pytest
from rosbags.rosbag2 import Reader

from tool_processes import children, independent_read, Tool, wait_gone
from vial_insertion import bagio, campaign, evaluate
from vial_insertion.recorder import DEFAULT_TOPICS

pytestmark = pytest.mark.ros

VIAL_CAMPAIGN = pathlib.Path(get_package_prefix('vial_insertion'), 'lib', 'vial_insertion',
                             'vial_campaign')
TRIAL_WALL = 120.0     # [s] system start plus one visual trial, on a loaded 2-core host
STOP_TIMEOUT = 60.0    # [s] the system (15 s to SIGKILL) and the recorder (30 s)
# Published on every visual trial with rubber fingertips; the rest of DEFAULT_TOPICS
# (tactile, contact events) belong to the other modalities.
STREAMS = ('/clock', '/joint_states', '/ur5/tcp_pose', '/ur5/wrench',
           '/camera/color/camera_info', '/sim/truth')
SILENT = ('/tactile/contact', '/digit_tracker/contact', '/force_monitor/contact')


def counts(bag):
    """{topic: message count} of a bag, from the rosbags reader."""
    with Reader(bag) as reader:
        out = {c.topic: 0 for c in reader.connections}
        for connection, _, _ in reader.messages():
            out[connection.topic] += 1
        return out


def start(output, *extra):
    # As fast as the host allows (real-time factor 0): what is recorded and resumed must not
    # depend on the pace, and lockstep keeps the trials' outcomes (test_orchestrator.py).
    return Tool([VIAL_CAMPAIGN, '--modalities', 'visual', '--trials', '2', '--seed', '1000',
                 '--output', output, '--no-progress', '--real-time-factor', '0', *extra],
                'vial_campaign')


def run_to_the_end(tool, timeout, first_line=None):
    """Wait for a campaign to finish (exit 0) and every process it started to be gone."""
    pids = set()
    try:
        if first_line:
            tool.wait_line(first_line, 30.0)
        tool.wait_line('recording to', TRIAL_WALL)
        pids = children(tool.proc.pid)
        assert tool.wait(timeout) == 0, tool.output
        assert wait_gone(pids) == [], tool.output
    finally:
        tool.kill(pids)


def test_a_two_trial_campaign_records_every_topic_into_one_bag(tmp_path, busy_core):
    # Beside a busy core (conftest's busy_core), as a campaign run with --jobs or next to a
    # build would be: what it records and judges must not depend on load (issue 15, item 3).
    out = tmp_path / 'campaign'
    tool = start(out)
    run_to_the_end(tool, 3 * TRIAL_WALL)
    bag = out / 'bag'
    assert campaign.bag_paths(out) == [bag]
    n = counts(bag)
    assert set(n) == set(DEFAULT_TOPICS)
    # A reader with no project types opens it from the definitions it embeds (Foxglove, a
    # merge on another machine).
    assert independent_read(bag) == n
    assert n[bagio.TRIAL_RESULT_TOPIC] == 2
    assert n['/rack_detector/detection'] == 4      # home image and close-up, per trial
    for topic in STREAMS:
        assert n[topic] > 0, topic
    for topic in SILENT:
        assert n[topic] == 0, topic
    # The bag's results are those of results.jsonl, and the table at the end counts them.
    recorded = bagio.read_trial_results(bag)
    records = campaign.read_results(out / 'results.jsonl')
    assert [(r['seed'], r['success'], r['attempts'], r['failure_reason']) for r in recorded] \
        == [(r['seed'], r['success'], r['attempts'], r['failure_reason']) for r in records]
    assert [r['seed'] for r in records] == [1000, 1001]
    assert '| visual | 2 |' in (out / 'evaluation' / 'table.md').read_text()
    for name in ('table.csv', 'fig4_cumulative_success.png', 'fig5_attempt_distribution.png'):
        assert (out / 'evaluation' / name).is_file(), name
    assert f'bags: {bag}' in tool.output


def test_campaign_killed_interrupted_and_resumed_records_every_trial_once(tmp_path, busy_core):
    # Under load (conftest's busy_core): issue 15, item 3. Without the recorder's flag-only
    # signals this failed in a fresh clone of 55985bb: after the runner's SIGKILL the recorder
    # died of its parent-death SIGINT without closing the bag (its log: "object type name:
    # KeyboardInterrupt ... lost sys.stderr", no metadata.yaml).
    out = tmp_path / 'campaign'
    # 1. Killed (SIGKILL) in the middle of the second trial: the nodes and the recorder get
    # their parent-death SIGINT, shut down, and the bag is closed and readable.
    first = start(out)
    pids = set()
    try:
        first.wait_line('[visual 1/2]', 2 * TRIAL_WALL)
        pids = children(first.proc.pid)
        assert len(pids) >= 6, first.output    # five nodes of the rubber cell + the recorder
        os.kill(first.proc.pid, signal.SIGKILL)
        first.wait(10.0)
        assert wait_gone(pids, STOP_TIMEOUT) == [], first.output
    finally:
        first.kill(pids)
    records = campaign.read_results(out / 'results.jsonl')
    assert [(r['modality'], r['index']) for r in records] == [('visual', 0)]
    bag = out / 'bag'
    assert [r['seed'] for r in bagio.read_trial_results(bag)] == [1000]

    # 2. Resumed, then Ctrl-C while its trial runs: exit 130, nothing left behind.
    second = start(out, '--resume')
    pids = set()
    try:
        second.wait_line('1 of 2 trials to run', 30.0)
        second.wait_line('recorder ready', TRIAL_WALL)
        pids = children(second.proc.pid)
        time.sleep(2.0)                           # the trial is under way
        os.kill(second.proc.pid, signal.SIGINT)
        assert second.wait(STOP_TIMEOUT) == 130, second.output
        assert 'continue with --resume' in second.output
        assert wait_gone(pids) == [], second.output
    finally:
        second.kill(pids)
    assert len(campaign.read_results(out / 'results.jsonl')) == 1
    assert bagio.read_trial_results(out / 'bag_resume1') == []

    # 3. Resumed again: only the second trial runs, into a bag of its own.
    again = start(out, '--resume')
    run_to_the_end(again, 2 * TRIAL_WALL, first_line='1 of 2 trials to run')
    records = campaign.read_results(out / 'results.jsonl')
    assert [(r['modality'], r['index'], r['seed']) for r in records] == \
        [('visual', 0, 1000), ('visual', 1, 1001)]
    resumed = out / 'bag_resume2'
    assert campaign.bag_paths(out) == [bag, out / 'bag_resume1', resumed]
    assert counts(resumed)[bagio.TRIAL_RESULT_TOPIC] == 1
    # Killed, interrupted and resumed bags all open without the project's types.
    for one in (bag, out / 'bag_resume1', resumed):
        assert independent_read(one) == counts(one), one
    # The recorded results are the ones in results.jsonl, and the evaluation counts both.
    recorded = bagio.read_trial_results(bag) + bagio.read_trial_results(resumed)
    assert [(r['seed'], r['success'], r['attempts']) for r in recorded] == \
        [(r['seed'], r['success'], r['attempts']) for r in records]
    rows = evaluate.table(recorded)
    assert [(row['modality'], row['trials']) for row in rows] == [('visual', 2)]
    assert (out / 'evaluation' / 'table.md').is_file()
    assert (out / 'evaluation' / 'fig4_cumulative_success.png').is_file()
    assert 'visual' in again.output and 'bag_resume2' in again.output


def test_bad_input_is_refused_before_anything_starts(tmp_path, capsys):
    out = tmp_path / 'c'
    assert campaign.main(['--output', str(out), '--set', 'target_rack.colour=red']) == 2
    assert 'target_rack.colour: unknown key' in capsys.readouterr().err
    assert campaign.main(['--output', str(out), '--set', 'target_rack.rows=-1']) == 2
    assert 'target_rack.rows' in capsys.readouterr().err
    assert campaign.main(['--output', str(out), '--set', 'gripper.fingertips=digit']) == 2
    assert 'fingertips follow the modality' in capsys.readouterr().err
    assert campaign.main(['--output', str(out), '--modalities', 'visual,sonar']) == 2
    assert 'sonar' in capsys.readouterr().err
    assert campaign.main(['--output', str(out), '--resume']) == 2
    assert 'no campaign to resume' in capsys.readouterr().err
    assert not out.exists()
    # A campaign directory is never overwritten; a resume must be the same campaign.
    out.mkdir()
    (out / 'campaign.json').write_text(json.dumps(
        {'modalities': ['visual'], 'trials': 2, 'seed': 1000, 'scenario': 'reference',
         'overrides': {}, 'record_images': False, 'real_time_factor': 1.0}))
    (out / 'results.jsonl').write_text('')
    assert campaign.main(['--output', str(out), '--modalities', 'visual']) == 2
    assert 'add --resume' in capsys.readouterr().err
    assert campaign.main(['--output', str(out), '--modalities', 'visual', '--trials', '3',
                          '--seed', '1000', '--resume']) == 2
    err = capsys.readouterr().err
    assert 'started with other trials' in err and '2' in err and '3' in err
    # A campaign.json from before --param existed means no node parameters.
    assert campaign.main(['--output', str(out), '--modalities', 'visual', '--trials', '2',
                          '--seed', '1000', '--resume', '--param',
                          'rack_detector:camera_calibration_file=/cell/hand_eye.yaml']) == 2
    err = capsys.readouterr().err
    assert 'started with other params: params {}' in err and 'hand_eye.yaml' in err


def test_a_campaign_is_refused_while_another_cell_is_up_on_the_domain(tmp_path, ros_client,
                                                                      capsys):
    # A node named as the cell's bridge is enough for vial_system's check to see a cell.
    import rclpy
    bridge = rclpy.create_node('ur5_bridge', context=ros_client.context)
    try:
        code = campaign.main(['--output', str(tmp_path / 'c'), '--modalities', 'visual',
                              '--trials', '1', '--no-progress'])
        err = capsys.readouterr().err
        assert code == 1, err
        assert 'another system is already up' in err and 'ur5_bridge' in err
        # Nothing was recorded: the recorder starts only once the system is up.
        assert not (tmp_path / 'c' / 'bag').exists()
    finally:
        bridge.destroy_node()
