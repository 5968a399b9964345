"""declare_read_only: a node's parameter table declared read-only, a bad value refused by name."""

import pytest
import rclpy
from rclpy.parameter import Parameter

from vial_common.parameters import declare_read_only

pytestmark = pytest.mark.ros

TABLE = {
    'rate': (60.0, 'frame rate [Hz]', (1.0, 60.0)),
    'level': (15, 'LED level', (0, 15)),
    'side': ('', "'left' or 'right'", None),
    'flip': (False, 'turn the frames', None),
    'serial': ('', 'any type', None),
}


def _declare(overrides, dynamic_typing=()):
    context = rclpy.Context()
    rclpy.init(context=context)
    node = None
    try:
        node = rclpy.create_node(
            'parameters_test', context=context, start_parameter_services=False,
            parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
        values = declare_read_only(node, TABLE, dynamic_typing)
        return values, node.describe_parameters(list(TABLE))
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_the_values_and_read_only_ranged_descriptors():
    values, descriptors = _declare({'rate': 30.0, 'side': 'left'})
    assert values == {'rate': 30.0, 'level': 15, 'side': 'left', 'flip': False, 'serial': ''}
    rate, level, side = descriptors[:3]
    assert all(d.read_only for d in descriptors)
    assert (rate.floating_point_range[0].from_value,
            rate.floating_point_range[0].to_value) == (1.0, 60.0)
    assert (level.integer_range[0].from_value, level.integer_range[0].to_value) == (0, 15)
    assert rate.description == 'frame rate [Hz]'
    assert not side.floating_point_range and not side.integer_range


@pytest.mark.parametrize('overrides, message', [
    ({'rate': -5.0}, 'parameter rate refused: Invalid parameter value (-5.0)'),
    ({'level': 16}, 'parameter level refused: Invalid parameter value (16)'),
    ({'rate': 60}, "parameter rate refused: Trying to set parameter 'rate' to '60' of type "
                   "'INTEGER', expecting type 'DOUBLE' (write a double, e.g. 60.0)"),
    ({'level': 5.0}, 'expecting type \'INTEGER\' (write an integer, e.g. 15)'),
    ({'flip': 1}, '(write true or false)'),
    ({'side': 20001}, 'parameter side refused: Trying to set parameter \'side\' to \'20001\' '
                      'of type \'INTEGER\', expecting type \'STRING\' (write a string; quote '
                      'one of digits'),
])
def test_a_refused_value_names_the_parameter(overrides, message):
    with pytest.raises(ValueError) as info:
        _declare(overrides)
    assert message in str(info.value)
    assert not str(info.value).endswith(f': {next(iter(overrides))}')


def test_dynamic_typing_lets_a_parameter_take_another_type():
    values, _ = _declare({'serial': 831612073525}, dynamic_typing=('serial',))
    assert values['serial'] == 831612073525
