"""Tactile-physical calibration: ordinary least squares, its refusals and its YAML file."""

import math
import pathlib

import numpy as np
import pytest
import yaml

from vial_tactile.calibration import Calibration, CalibrationError, fit, load


def test_exact_line_hand_values():
    cal = fit([0.0, 0.5, 1.0], [-0.01, 0.0, 0.01], sensor='left', date='2024-05-01T12:00:00+00:00')
    assert cal.slope == pytest.approx(0.02)
    assert cal.intercept == pytest.approx(-0.01)
    assert cal.r_squared == pytest.approx(1.0)
    np.testing.assert_allclose(cal.residuals, 0.0, atol=1e-15)
    assert cal.samples == 3
    assert cal.sensor == 'left'


def test_inexact_hand_values():
    # p = (0, 0.5, 1), y = (0, 2, 1) mm: mean y 1 mm, Sxx = 0.5, Sxy = 0.5 mm -> slope 1 mm,
    # intercept 1 - 0.5 = 0.5 mm; fitted (0.5, 1, 1.5) mm, residuals (-0.5, 1, -0.5) mm;
    # SSres = 1.5, SStot = 2 mm^2, R^2 = 1 - 0.75 = 0.25.
    cal = fit([0.0, 0.5, 1.0], [0.0, 0.002, 0.001])
    assert cal.slope == pytest.approx(0.001)
    assert cal.intercept == pytest.approx(0.0005)
    np.testing.assert_allclose(cal.residuals, [-0.0005, 0.001, -0.0005], atol=1e-15)
    assert cal.r_squared == pytest.approx(0.25)


def test_matches_numpy_polyfit_on_noisy_data():
    rng = np.random.default_rng(3)
    offsets = np.linspace(-0.006, 0.006, 13)
    positions = 0.5 + offsets / 0.0205 + rng.normal(0.0, 0.01, offsets.size)
    cal = fit(positions, offsets)
    slope, intercept = np.polyfit(positions, offsets, 1)
    assert cal.slope == pytest.approx(slope, rel=1e-10)
    assert cal.intercept == pytest.approx(intercept, rel=1e-10, abs=1e-15)
    np.testing.assert_allclose(cal.residuals, offsets - np.polyval([slope, intercept], positions),
                               atol=1e-15)
    # For a line fit R^2 is the squared correlation coefficient.
    assert cal.r_squared == pytest.approx(np.corrcoef(positions, offsets)[0, 1] ** 2)
    assert 0.9 < cal.r_squared < 1.0


def test_to_physical_and_back():
    cal = fit([0.2, 0.5, 0.8], [-0.006, 0.0, 0.006])
    assert cal.to_physical(0.5) == pytest.approx(0.0)
    assert isinstance(cal.to_physical(0.5), float)
    np.testing.assert_allclose(cal.to_physical(np.array([0.2, 0.8])), [-0.006, 0.006])
    assert cal.to_normalized(0.003) == pytest.approx(0.65)


@pytest.mark.parametrize('positions, offsets, match', [
    ([0.1, 0.2, 0.3, 0.4], [0.0, 0.0, 0.001, 0.001], 'distinct offsets'),
    ([0.1, 0.2], [0.0, 0.001], 'distinct offsets'),
    ([], [], 'distinct offsets'),
    ([0.1, float('nan'), 0.3], [0.0, 0.001, 0.002], 'NaN'),
    ([0.1, 0.2, 0.3], [0.0, float('inf'), 0.002], 'NaN or infinite'),
    ([0.1, 0.2, 0.3], [0.0, 0.001], 'differ in length'),
    ([0.1, 0.2, 1.3], [0.0, 0.001, 0.002], r'\[0, 1\]'),
    ([0.4, 0.4, 0.4], [0.0, 0.001, 0.002], 'same'),
    ([[0.1, 0.2, 0.3]], [[0.0, 0.001, 0.002]], '1-D'),
    (['a', 'b', 'c'], [0.0, 0.001, 0.002], 'numbers'),
])
def test_bad_data_refused(positions, offsets, match):
    with pytest.raises(CalibrationError, match=match):
        fit(positions, offsets)


def test_save_load_round_trip(tmp_path):
    rng = np.random.default_rng(5)
    offsets = np.linspace(-0.006, 0.006, 7)
    positions = 0.5 + offsets / 0.02 + rng.normal(0.0, 0.005, offsets.size)
    cal = fit(positions, offsets, sensor='right')
    path = tmp_path / 'digit_right.yaml'
    cal.save(path)
    text = path.read_text()
    for key in ('slope:', 'intercept:', 'r_squared:', 'date:', 'sample_count: 7', 'samples:'):
        assert key in text
    back = load(path)
    assert back.slope == cal.slope
    assert back.intercept == cal.intercept
    assert back.r_squared == cal.r_squared
    assert back.date == cal.date and back.sensor == 'right'
    np.testing.assert_array_equal(back.residuals, cal.residuals)
    np.testing.assert_array_equal(back.positions, cal.positions)
    np.testing.assert_array_equal(back.offsets_m, cal.offsets_m)
    assert back.to_physical(0.37) == cal.to_physical(0.37)
    assert Calibration.load(str(path)).slope == cal.slope


def _good_dict():
    """Return the mapping of a valid calibration file."""
    return fit([0.2, 0.5, 0.8], [-0.006, 0.0, 0.006], date='2024-05-01T12:00:00+00:00').to_dict()


@pytest.mark.parametrize('mutate, match', [
    (lambda d: d.pop('slope'), "missing key 'slope'"),
    (lambda d: d.update(slope='steep'), 'finite number'),
    (lambda d: d.update(intercept=math.nan), 'finite number'),
    (lambda d: d.update(format='something/else'), 'format'),
    (lambda d: d.update(version=99), 'version'),
    (lambda d: d.update(sample_count=4), 'sample_count'),
    (lambda d: d['samples'].update(residuals_m=[0.0]), 'differ in length'),
    (lambda d: d['samples'].update(offsets_m='none'), 'list of numbers'),
    (lambda d: d.pop('samples'), 'samples'),
])
def test_malformed_file_names_the_file(tmp_path, mutate, match):
    data = _good_dict()
    mutate(data)
    path = tmp_path / 'bad.yaml'
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(CalibrationError, match=match) as info:
        load(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize('text', ['slope: [1, 2\n', '- 1\n- 2\n', '', 'just a string\n'])
def test_not_a_calibration_file(tmp_path, text):
    path = tmp_path / 'garbage.yaml'
    path.write_text(text)
    with pytest.raises(CalibrationError, match='garbage.yaml'):
        load(path)


def test_missing_file(tmp_path):
    path = tmp_path / 'absent.yaml'
    with pytest.raises(CalibrationError, match='absent.yaml'):
        load(path)


def test_the_shipped_simulated_digit_calibration_meets_the_bar():
    # vial_tactile/config/digit_calibration_sim.yaml, measured by vial_calibrate_tactile on
    # the simulated cell: the R-squared bar, and the pad's centre near the image's.
    path = pathlib.Path(__file__).resolve().parents[1] / 'config' / 'digit_calibration_sim.yaml'
    cal = load(str(path))
    assert cal.r_squared >= 0.98 and cal.sensor == 'left'
    assert abs(cal.to_physical(0.5)) < 0.001
    assert max(abs(r) for r in cal.residuals) < 0.0005
