"""The learned aim offset (aim_offset): its update, its file, its reset, what it learns from."""

import types

import pytest
import yaml

from vial_insertion import aim_offset
from vial_insertion.aim_offset import AimOffset


def test_the_mean_starts_from_the_prior_and_becomes_a_moving_mean_after_the_window():
    learner = AimOffset(window=4, prior=1.0)
    assert learner.offset('force') == (0.0, 0.0) and learner.estimate('force').samples == 0
    # One pseudo-sample of zero, then the running mean: 2/2, (2 + 2)/3, (2 + 2 + 2)/4 mm.
    accepted, message = learner.update('force', (0.10, 0.20), (0.102, 0.199))
    assert accepted, message
    assert learner.offset('force') == pytest.approx((0.001, -0.0005))
    learner.update('force', (0.10, 0.20), (0.102, 0.199))
    assert learner.offset('force') == pytest.approx((0.002 * 2 / 3, -0.001 * 2 / 3))
    learner.update('force', (0.10, 0.20), (0.102, 0.199))
    assert learner.offset('force') == pytest.approx((0.0015, -0.00075))
    # From the window on, each sample weighs 1/4: a step to (0, +4) mm is followed at that rate.
    before = learner.offset('force')
    accepted, message = learner.update('force', (0.0, 0.0), (0.0, 0.004))
    assert accepted and message.startswith('force: sample (+0.00, +4.00) mm; offset now ')
    assert message.endswith(' mm from 4 trial(s)')
    assert learner.offset('force') == pytest.approx((0.75 * before[0],
                                                     0.75 * before[1] + 0.001))
    assert learner.estimate('force').samples == 4
    assert learner.offset('tactile') == (0.0, 0.0)      # one estimate per modality


def test_without_a_prior_the_first_sample_is_the_offset():
    learner = AimOffset(prior=0.0)
    learner.update('tactile', (0.0, 0.0), (-0.0012, 0.0007))
    assert learner.offset('tactile') == pytest.approx((-0.0012, 0.0007))


def test_a_sample_beyond_the_searchs_reach_is_refused_and_changes_nothing():
    learner = AimOffset(max_sample=0.005)
    accepted, message = learner.update('force', (0.0, 0.0), (0.004, 0.004))
    assert not accepted and '5.66 mm from the aim, beyond 5.00 mm' in message
    assert learner.estimate('force').samples == 0


@pytest.mark.parametrize('aimed, placed', [((float('nan'), 0.0), (0.0, 0.0)),
                                           ((0.0, 0.0), (0.0, float('inf'))),
                                           ((0.0,), (0.0, 0.0)), (None, (0.0, 0.0))])
def test_points_that_are_not_finite_pairs_are_refused(aimed, placed):
    with pytest.raises(ValueError, match='point'):
        AimOffset().update('force', aimed, placed)


@pytest.mark.parametrize('kwargs, match', [({'window': 0}, 'window'), ({'window': 2.5}, 'window'),
                                           ({'prior': -1.0}, 'prior'),
                                           ({'max_sample': 0.0}, 'max_sample'),
                                           ({'max_sample': float('nan')}, 'max_sample')])
def test_bad_parameters_are_refused_by_name(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AimOffset(**kwargs)


def test_the_file_is_written_on_every_update_read_back_and_emptied_by_a_reset(tmp_path):
    path = tmp_path / 'cell' / 'aim_offset.yaml'
    learner = AimOffset(path)
    assert not path.exists()                     # nothing learned, nothing written
    learner.update('force', (0.0, 0.0), (0.002, -0.001))
    learner.update('tactile', (0.0, 0.0), (-0.001, 0.0))
    data = yaml.safe_load(path.read_text())
    assert data['version'] == aim_offset.FILE_VERSION
    assert data['offsets']['force'] == {'x': pytest.approx(0.001), 'y': pytest.approx(-0.0005),
                                        'samples': 1}
    again = AimOffset(path)
    assert again.keys() == ['force', 'tactile']
    assert again.offset('force') == pytest.approx((0.001, -0.0005))
    assert again.estimate('tactile').samples == 1
    assert [p.name for p in path.parent.iterdir()] == ['aim_offset.yaml']   # no temporary left
    again.reset()
    assert AimOffset(path).keys() == [] and yaml.safe_load(path.read_text())['offsets'] == {}


@pytest.mark.parametrize('text, match', [
    ('offsets: {}\n', 'not a version 1'),
    ('version: 1\noffsets: [1, 2]\n', 'not a version 1'),
    ('version: 1\noffsets: {force: {x: 0.001, samples: 2}}\n', "'force'"),
    ('version: 1\noffsets: {force: {x: 0.001, y: .nan, samples: 2}}\n', 'finite'),
    ('version: 1\noffsets: {force: {x: 0.001, y: 0.0, samples: 0}}\n', 'samples'),
    ('version: 1\noffsets: {force: {x: 0.0\n', 'cannot be read'),
])
def test_a_file_that_is_not_an_aim_offset_is_an_error_naming_it(tmp_path, text, match):
    path = tmp_path / 'aim_offset.yaml'
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as raised:
        AimOffset(path)
    assert str(path) in str(raised.value)
    # The reset's way out: start from nothing whatever it holds, and replace it.
    learner = AimOffset(path, load=False)
    learner.reset()
    assert AimOffset(path).keys() == []


def _outcome(**fields):
    base = dict(modality='force', released=True, success=False, aim_reference=(0.1, 0.2, 0.02),
                descent_points=((0.1, 0.2), (0.1025, 0.2)), failure_reason='')
    base.update(fields)
    return types.SimpleNamespace(**base)


def test_it_learns_from_the_descent_released_after_never_from_the_truth():
    learner = AimOffset(prior=0.0)
    # success False (the truth's verdict) is not read: the robot released the vial as placed.
    accepted, _ = aim_offset.learn(learner, _outcome())
    assert accepted and learner.offset('force') == pytest.approx((0.0025, 0.0))
    for fields in ({'released': False, 'success': True}, {'aim_reference': None},
                   {'descent_points': ()}):
        accepted, message = aim_offset.learn(learner, _outcome(**fields))
        assert not accepted and 'no sample' in message
    assert learner.estimate('force').samples == 1


# method 'posterior' ------------------------------------------------------------------------

def _posterior(**kwargs):
    args = dict(method='posterior', capture_radius=0.001, residual_std=0.0, prior_std=1.0)
    args.update(kwargs)
    return AimOffset(**args)


def test_the_posterior_of_hard_constraints_is_the_centre_of_what_they_leave():
    # No random error, a flat prior: the slot is within 1 mm of each point the vial went in
    # at. One success at (+1, 0) mm: the disc around it, mean (+1, 0). A second at (+2.5, 0)
    # mm: the lens between the two discs, mean half-way, (+1.75, 0), where the mean of the
    # samples would say the same but a first-time success at the aim would pull it back.
    learner = _posterior()
    learner.update('tactile', (0.0, 0.0), (0.001, 0.0))
    assert learner.offset('tactile') == pytest.approx((0.001, 0.0), abs=2e-5)
    learner.update('tactile', (0.0, 0.0), (0.0025, 0.0))
    assert learner.offset('tactile') == pytest.approx((0.00175, 0.0), abs=2e-5)
    # A first-time success at the offset's aim (1.75 mm) keeps the lens and its centre.
    learner.update('tactile', (0.0, 0.0), (0.00175, 0.0))
    assert learner.offset('tactile') == pytest.approx((0.00175, 0.0), abs=2e-5)


def test_a_descent_on_the_rim_pushes_the_posterior_away_from_it():
    # In at the aim (0, 0); a 1 mm disc, minus the disc of a rim hit at (+1.25, 0) mm: the
    # part left lies on the -x side of the aim, and the mean with it.
    learner = _posterior()
    learner.update('tactile', (0.0, 0.0), (0.0, 0.0), missed=[(0.00125, 0.0)])
    x, y = learner.offset('tactile')
    assert x < -0.0002 and y == pytest.approx(0.0, abs=1e-6)
    # The mean learns nothing from the same trial: its sample is the aim.
    mean = AimOffset()
    aim_offset.learn(mean, _outcome(aim_reference=(0.0, 0.0), descent_points=(
        (0.00125, 0.0), (0.0, 0.0))))
    assert mean.offset('force') == (0.0, 0.0)


def test_the_posterior_keeps_its_trials_in_the_file_and_forgets_past_the_window(tmp_path):
    path = tmp_path / 'aim_offset.yaml'
    learner = _posterior(path=path, window=2)
    for placed in ((0.001, 0.0), (0.0025, 0.0), (0.004, 0.0)):
        learner.update('tactile', (0.0, 0.0), placed, missed=[(0.0, 0.0)])
    # The last two: the lens between (+2.5, 0) and (+4, 0) mm.
    assert learner.offset('tactile') == pytest.approx((0.00325, 0.0), abs=2e-5)
    again = _posterior(path=path, window=2)
    assert again.estimate('tactile') == learner.estimate('tactile')
    assert [placed for placed, _ in again.estimate('tactile').trials] == [(0.0025, 0.0),
                                                                          (0.004, 0.0)]
    assert again.estimate('tactile').samples == 3


@pytest.mark.parametrize('kwargs, match', [
    ({'method': 'median'}, 'method'), ({'capture_radius': 0.0}, 'capture_radius'),
    ({'residual_std': -0.001}, 'residual_std'), ({'prior_std': float('inf')}, 'prior_std')])
def test_bad_posterior_parameters_are_refused_by_name(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AimOffset(**kwargs)


def test_a_search_that_ran_out_tells_the_posterior_where_the_slot_is_not(tmp_path):
    # Rim hits at the aim and 1.25 mm on each side along x, nothing placed: the posterior
    # (flat prior within +-5 mm, no random error) loses the hits' discs, symmetric about the
    # aim, so its mean stays there.
    exhausted = _outcome(released=False, failure_reason='search_exhausted',
                         aim_reference=(0.0, 0.0, 0.02),
                         descent_points=((0.0, 0.0), (0.00125, 0.0), (-0.00125, 0.0)))
    learner = _posterior(path=tmp_path / 'aim_offset.yaml')
    accepted, message = aim_offset.learn(learner, exhausted)
    assert accepted and '3 rim hits, no slot' in message, message
    assert learner.offset('force') == pytest.approx((0.0, 0.0), abs=2e-5)
    # Then a success at (0, +1.5) mm: its disc less the three hits' discs, which cut its
    # lower edge: the mean moves up from 1.5 mm, and stays at x 0.
    learner.update('force', (0.0, 0.0), (0.0, 0.0015))
    x, y = learner.offset('force')
    assert x == pytest.approx(0.0, abs=2e-5) and 0.00155 < y < 0.0019, (x, y)
    # The file keeps the trial with no placed point, and reads it back.
    again = _posterior(path=tmp_path / 'aim_offset.yaml')
    assert again.estimate('force').trials[0][0] is None
    assert again.offset('force') == pytest.approx((x, y), abs=1e-9)
    # The mean learns nothing from it; other failures teach neither.
    mean = AimOffset()
    assert not aim_offset.learn(mean, exhausted)[0]
    assert not aim_offset.learn(learner, _outcome(released=False, failure_reason='rim'))[0]
