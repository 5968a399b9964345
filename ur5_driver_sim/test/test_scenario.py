"""Scenario loading: the reference is the schema, files merge over it, overrides go last."""

import math

import pytest
import yaml

from ur5_driver_sim import scenario as scn
from ur5_driver_sim.resources import scenario_path
from ur5_driver_sim.scenario import flatten, load_scenario, ScenarioError


def _write(tmp_path, data, name='variant.yaml'):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data), encoding='utf-8')
    return str(path)


def test_reference_loads_with_every_section():
    s = load_scenario('reference')
    for section in ('physics', 'bench', 'robot', 'gripper', 'vial', 'pickup_rack',
                    'target_rack', 'camera', 'wrench', 'errors'):
        assert isinstance(s[section], dict), section
    assert s['physics']['timestep'] == 0.001
    assert s['physics']['control_period'] == 0.008
    assert s['gripper']['fingertips'] in s['gripper']['fingertip_kinds']
    assert len(s['robot']['home_joint_positions']) == 6


def test_every_numeric_reference_key_has_a_range():
    # A key added to reference.yaml without a range would be unbounded: refuse that here.
    for dotted, value in flatten(load_scenario('reference')).items():
        values = value if isinstance(value, list) else [value]
        if all(isinstance(v, bool) or not isinstance(v, (int, float)) for v in values):
            continue
        assert scn._range_of(dotted) is not None, f'{dotted} has no range in scenario.RANGES'


def test_every_reference_key_has_a_comment():
    # Each leaf line of the reference carries a comment (unit and source) on it or below it.
    lines = scenario_path('reference').read_text(encoding='utf-8').splitlines()
    for i, line in enumerate(lines):
        stripped = line.strip()
        if not stripped or stripped.startswith('#') or stripped.endswith(':'):
            continue
        following = lines[i + 1].strip() if i + 1 < len(lines) else ''
        assert '#' in line or following.startswith('#'), f'line {i + 1} lacks a comment: {line}'


def test_flatten_gives_dotted_keys():
    flat = flatten({'a': {'b': 1, 'c': {'d': [1, 2]}}, 'e': 'x'})
    assert flat == {'a.b': 1, 'a.c.d': [1, 2], 'e': 'x'}
    flat = flatten(load_scenario('reference'))
    assert flat['target_rack.rows'] == 4
    assert flat['gripper.fingertip_kinds.digit.max_force'] == 40.0


def test_file_merges_over_reference(tmp_path):
    path = _write(tmp_path, {'target_rack': {'rows': 2, 'chamfer': 0.0},
                             'gripper': {'fingertips': 'digit'}})
    s = load_scenario(path)
    ref = load_scenario('reference')
    assert s['target_rack']['rows'] == 2
    assert s['target_rack']['chamfer'] == 0.0
    assert s['gripper']['fingertips'] == 'digit'
    # Everything not named keeps the reference value.
    assert s['target_rack']['columns'] == ref['target_rack']['columns']
    assert s['camera'] == ref['camera']


def test_empty_file_is_the_reference(tmp_path):
    path = tmp_path / 'empty.yaml'
    path.write_text('', encoding='utf-8')
    assert load_scenario(str(path)) == load_scenario('reference')


def test_int_accepted_for_float_key(tmp_path):
    s = load_scenario(_write(tmp_path, {'gripper': {'force_default': 100}}))
    assert s['gripper']['force_default'] == 100.0
    assert isinstance(s['gripper']['force_default'], float)


def test_dotted_overrides_apply_last(tmp_path):
    path = _write(tmp_path, {'target_rack': {'rows': 2}})
    s = load_scenario(path, {'target_rack.rows': 3, 'camera.fx': 600.0})
    assert s['target_rack']['rows'] == 3
    assert s['camera']['fx'] == 600.0


def test_string_overrides_are_parsed_as_yaml():
    s = load_scenario('reference', {
        'target_rack.rows': '3',
        'target_rack.chamfer': '0.0005',
        'target_rack.x_range': '[-0.55, -0.45]',
        'gripper.fingertips': 'digit',
        'physics.multiccd': 'false',
        'errors.seed': '11',
    })
    assert s['target_rack']['rows'] == 3
    assert s['target_rack']['chamfer'] == 0.0005
    assert s['target_rack']['x_range'] == [-0.55, -0.45]
    assert s['gripper']['fingertips'] == 'digit'
    assert s['physics']['multiccd'] is False
    assert s['errors']['seed'] == 11


def test_integral_float_accepted_for_int_key():
    # A ROS double parameter 3.0 for an integer key.
    assert load_scenario('reference', {'target_rack.rows': 3.0})['target_rack']['rows'] == 3


@pytest.mark.parametrize('overrides, key', [
    ({'target_rack.bogus': 1}, 'target_rack.bogus'),
    ({'nosuch.rows': 1}, 'nosuch.rows'),
    ({'target_rack.rows.deeper': 1}, 'target_rack.rows.deeper'),
    ({'target_rack': 1}, 'target_rack'),
])
def test_unknown_override_key_is_refused(overrides, key):
    with pytest.raises(ScenarioError, match=key.replace('.', r'\.')):
        load_scenario('reference', overrides)


def test_unknown_file_key_is_refused(tmp_path):
    path = _write(tmp_path, {'target_rack': {'rows': 2, 'colour': 'red'}})
    with pytest.raises(ScenarioError, match=r'target_rack\.colour.*unknown'):
        load_scenario(path)


@pytest.mark.parametrize('overrides, key', [
    ({'target_rack.rows': 2.5}, 'target_rack.rows'),
    ({'target_rack.rows': 'three'}, 'target_rack.rows'),
    ({'target_rack.rows': True}, 'target_rack.rows'),
    ({'camera.fx': 'wide'}, 'camera.fx'),
    ({'camera.fx': [615.0]}, 'camera.fx'),
    ({'target_rack.x_range': [-0.5]}, 'target_rack.x_range'),
    ({'target_rack.x_range': '[-0.5, a]'}, r'target_rack.x_range\[1\]'),
    ({'physics.multiccd': 1}, 'physics.multiccd'),
    ({'gripper.fingertips': 3}, 'gripper.fingertips'),
])
def test_wrong_type_is_refused(overrides, key):
    with pytest.raises(ScenarioError, match=key.replace('.', r'\.')):
        load_scenario('reference', overrides)


@pytest.mark.parametrize('overrides, key', [
    ({'target_rack.rows': 0}, 'target_rack.rows'),
    ({'gripper.force_default': 300.0}, 'gripper.force_default'),
    ({'gripper.fingertip_kinds.digit.max_force': 10.0}, 'gripper.fingertip_kinds.digit'),
    ({'camera.mount_rpy': [0.0, 4.0, 0.0]}, r'camera.mount_rpy\[1\]'),
    ({'target_rack.occupied_fraction': 1.0}, 'target_rack.occupied_fraction'),
    ({'physics.integrator': 'leapfrog'}, 'physics.integrator'),
    ({'gripper.fingertips': 'velvet'}, 'gripper.fingertips'),
    ({'errors.rack_height_std': 0.01}, 'errors.rack_height_std'),
])
def test_out_of_range_is_refused(overrides, key):
    with pytest.raises(ScenarioError, match=key.replace('.', r'\.')):
        load_scenario('reference', overrides)


@pytest.mark.parametrize('value', [math.nan, '.nan', 'nan', math.inf, '-.inf'])
def test_nan_and_inf_are_refused(value):
    with pytest.raises(ScenarioError, match=r'camera\.fy.*(finite|number)'):
        load_scenario('reference', {'camera.fy': value})


def test_nan_inside_a_list_is_refused():
    with pytest.raises(ScenarioError, match=r'robot\.tcp_offset\[2\].*finite'):
        load_scenario('reference', {'robot.tcp_offset': [0.0, 0.0, math.nan]})


@pytest.mark.parametrize('overrides, key', [
    ({'physics.control_period': 0.0085}, 'physics.control_period'),
    ({'target_rack.pitch': 0.02}, 'target_rack.pitch'),
    ({'target_rack.slot_diameter': 0.014}, 'target_rack.slot_diameter'),
    ({'target_rack.chamfer': 0.005}, 'target_rack.chamfer'),
    ({'target_rack.x_range': [-0.4, -0.5]}, 'target_rack.x_range'),
    ({'errors.pickup_offset_max': 0.004}, 'errors.pickup_offset_max'),
    ({'gripper.force_default': 10.0}, 'gripper.force_default'),
    ({'gripper.fingertip_kinds.rubber.pad_size': [0.004, 0.022, 0.2]},
     'gripper.fingertip_kinds.rubber.pad_size'),
])
def test_inconsistent_keys_are_refused(overrides, key):
    with pytest.raises(ScenarioError, match=key.replace('.', r'\.')):
        load_scenario('reference', overrides)


def test_missing_file_and_bad_yaml_are_refused(tmp_path):
    with pytest.raises(ScenarioError, match='no such scenario'):
        load_scenario(str(tmp_path / 'absent.yaml'))
    bad = tmp_path / 'bad.yaml'
    bad.write_text('target_rack: [1, 2\n', encoding='utf-8')
    with pytest.raises(ScenarioError, match='not valid YAML'):
        load_scenario(str(bad))
    top = tmp_path / 'list.yaml'
    top.write_text('- 1\n- 2\n', encoding='utf-8')
    with pytest.raises(ScenarioError, match='mapping'):
        load_scenario(str(top))


def test_load_does_not_alias_override_values():
    value = [-0.55, -0.45]
    s = load_scenario('reference', {'target_rack.x_range': value})
    s['target_rack']['x_range'][0] = 0.0
    assert value == [-0.55, -0.45]


def test_scenario_error_is_a_value_error():
    assert issubclass(ScenarioError, ValueError)


# The hard scenario set (issue 13, item 5): each file is one documented change of the
# reference, and nothing else; each builds a cell.
HARD_SCENARIOS = {
    'hard_tight_clearance': {'target_rack.slot_diameter': 0.016, 'target_rack.chamfer': 0.0005},
    'hard_hand_eye_error': {'errors.hand_eye_translation_std': 0.0022,
                            'errors.hand_eye_rotation_std': 0.0024},
    'hard_crowded': {'target_rack.occupied_fraction': 0.9},
    'hard_dense_pitch': {'target_rack.pitch': 0.021, 'target_rack.wall': 0.002},
}


@pytest.mark.parametrize('name', sorted(HARD_SCENARIOS))
def test_each_hard_scenario_is_its_documented_change_of_the_reference(name):
    from ur5_driver_sim.cell import Cell
    reference, hard = flatten(load_scenario('reference')), flatten(load_scenario(name))
    assert set(hard) == set(reference)
    changed = {key: hard[key] for key in hard if hard[key] != reference[key]}
    assert changed == HARD_SCENARIOS[name]
    text = open(scenario_path(name), encoding='utf-8').read()
    assert text.startswith('# Hard scenario (issue 13, item 5): the reference cell with')
    truth = Cell(load_scenario(name), render=False).truth()
    assert truth['pitch'] == hard['target_rack.pitch']
    assert truth['slot_diameter'] == hard['target_rack.slot_diameter']


def test_the_crowded_rack_leaves_few_slots_free():
    from ur5_driver_sim.cell import Cell
    cell = Cell(load_scenario('hard_crowded'), render=False)
    free = []
    for seed in range(3):
        cell.reset(seed)
        free.append(int(sum(not o for o in cell.truth()['slot_occupied'])))
    assert free == [2, 2, 2]     # round(0.9 * 24) = 22 of the 24 slots filled (cell.py)


def test_the_doubled_hand_eye_error_points_the_same_way_twice_as_far():
    import numpy as np
    from ur5_driver_sim.cell import Cell
    reference = Cell(load_scenario('reference'), render=False).truth()
    hard = Cell(load_scenario('hard_hand_eye_error'), render=False).truth()
    assert np.allclose(hard['hand_eye_error'], 2.0 * np.asarray(reference['hand_eye_error']))
    assert np.allclose(hard['hand_eye_rotation_error'],
                       2.0 * np.asarray(reference['hand_eye_rotation_error']))
