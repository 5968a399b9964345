"""bench/profile_summary.py's ``--below`` view: the shares docs/benchmarks.md quotes for the
bridge's simulation thread come from it (synthetic py-spy raw lines here)."""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / 'bench'))

import profile_summary  # noqa: E402

LINES = [
    'Thread._bootstrap (threading.py:1);Ur5Bridge._run (ur5_bridge.py:323);'
    'Cell.control_step (cell.py:609) 6\n',
    'Thread._bootstrap (threading.py:1);Ur5Bridge._run (ur5_bridge.py:324);'
    'Ur5Bridge._publish_state (ur5_bridge.py:412);Publisher.publish (publisher.py:70) 3\n',
    'Thread._bootstrap (threading.py:1);Ur5Bridge._run (ur5_bridge.py:320) 1\n',
    'Thread._bootstrap (threading.py:1);Executor.spin (executors.py:308) 40\n',
    'not a raw line\n',
]


def test_below_counts_only_the_samples_under_the_function_by_the_calls_it_made():
    total, calls = profile_summary.below(LINES, 'Ur5Bridge._run')
    assert total == 10                          # the executor's 40 samples are not under it
    assert calls == {'Cell.control_step': 6,
                     'Ur5Bridge._publish_state > Publisher.publish': 3,
                     '(its own lines)': 1}


def test_a_function_nowhere_in_the_profile_has_no_samples():
    assert profile_summary.below(LINES, 'Nobody.here') == (0, {})
