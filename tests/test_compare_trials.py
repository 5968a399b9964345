"""bench/compare_trials.py: the seed-for-seed comparison docs/benchmarks.md's "Held time"
quotes (rows as bench/trial_cpu.py --json writes them)."""

import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / 'bench'))

import compare_trials  # noqa: E402


def row(seed, runtime=12.5, peak=3.25, attempts=1, success=True, failure=''):
    return dict(seed=seed, sim=14.0, wall=6.0, cpu={}, success=success, attempts=attempts,
                failure=failure, runtime=runtime, peak=peak)


def test_only_seeds_both_runs_hold_are_compared_to_the_bit():
    first = [row(1), row(2), row(3, success=False, attempts=25, failure='search_exhausted')]
    second = [row(2, runtime=12.5 + 1e-12), row(3, success=False, attempts=25,
                                                failure='search_exhausted'), row(4)]
    seeds, differ = compare_trials.compare(first, second)
    assert seeds == [2, 3] and differ == []     # a runtime's float rounding is not a change
    second[0]['peak'] = 3.25 + 1e-9             # a peak force is compared to the bit
    seeds, differ = compare_trials.compare(first, second)
    assert [d[0] for d in differ] == [2]


def test_the_exit_status_says_whether_any_seed_differs(tmp_path, capsys, monkeypatch):
    a, b = tmp_path / 'a.json', tmp_path / 'b.json'
    a.write_text(json.dumps([row(1), row(2)]))
    b.write_text(json.dumps([row(1), row(2, attempts=2)]))
    monkeypatch.setattr(sys, 'argv', ['compare_trials.py', str(a), str(b)])
    assert compare_trials.main() == 1
    out = capsys.readouterr().out
    assert 'seed 2:' in out and '1 of 2 seeds the same' in out
    monkeypatch.setattr(sys, 'argv', ['compare_trials.py', str(a), str(a)])
    assert compare_trials.main() == 0
