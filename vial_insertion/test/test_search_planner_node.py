"""search_planner on a real ROS graph: plans equal search.envelope_points; bad input refused."""

import math
import os

from ament_index_python.packages import get_package_share_directory
import pytest
import yaml

from geometry_msgs.msg import Point
from vial_msgs.srv import PlanSearch

from vial_insertion.search import envelope_points, PAPER_SPACING, STRATEGIES

pytestmark = pytest.mark.ros

CONFIG = os.path.join(get_package_share_directory('vial_insertion'), 'config',
                      'search_planner.yaml')
TARGET = (0.412, -0.137, 0.0615)    # [m] a slot centre on the bench, rack top height
BOUNDS = (0.03, 0.024)              # [m] fitted to the neighbours at a 15 mm x 12 mm pitch


@pytest.fixture
def planner(nodes, ros_client):
    """Start search_planner with the installed defaults; yield (call, proc, nodes)."""
    proc = nodes.start('vial_insertion', 'search_planner', '--params-file', CONFIG)
    client = ros_client.node.create_client(PlanSearch, '/search_planner/plan')
    ros_client.wait_for_service(client)

    def call(**fields):
        request = PlanSearch.Request()
        request.target = Point(x=TARGET[0], y=TARGET[1], z=TARGET[2])
        request.bound_width, request.bound_height = BOUNDS
        for name, value in fields.items():
            setattr(request, name, value)
        return ros_client.call(client, request, timeout=10.0)

    yield call, proc, nodes
    print(nodes.output(proc))   # pytest shows it when the test failed
    assert proc.poll() is None, 'search_planner died during the test'


def _expected(spacing=PAPER_SPACING, tried=(), max_points=0, strategy='envelope'):
    return envelope_points(TARGET[:2], spacing, BOUNDS, tried=tried, max_points=max_points,
                           strategy=strategy)


def _assert_same(response, expected):
    assert response.success, response.message
    assert [(p.x, p.y) for p in response.points] == [(p.x, p.y) for p in expected]
    assert all(p.z == TARGET[2] for p in response.points)
    assert list(response.envelope) == [p.envelope for p in expected]


def test_plans_equal_envelope_points(planner):
    call, _, _ = planner
    # Defaults (spacing 0, strategy empty): the paper's S = 2.5 mm envelope search up to the
    # bounds: 5 and 4 points each side of the target fit inside 15 mm and 12 mm.
    response = call()
    expected = _expected()
    _assert_same(response, expected)
    assert len(expected) == 11 * 9 - 1
    assert max(response.envelope) == 5 and response.envelope[0] == 1

    tried = [(TARGET[0] + 0.0025, TARGET[1]), (TARGET[0], TARGET[1] - 0.0026)]
    response = call(spacing=0.003, tried=[Point(x=x, y=y) for x, y in tried], max_points=7)
    _assert_same(response, _expected(spacing=0.003, tried=tried, max_points=7))
    assert len(response.points) == 7

    for strategy in sorted(STRATEGIES):
        _assert_same(call(strategy=strategy), _expected(strategy=strategy))

    # Bounds tighter than one spacing hold no trial point: an empty plan, not an error.
    response = call(bound_width=0.004, bound_height=0.004)
    assert response.success and list(response.points) == [], response.message


def test_bad_input_is_refused_and_the_planner_keeps_answering(planner):
    call, proc, _ = planner
    bad = [
        ({'target': Point(x=math.nan, y=TARGET[1], z=TARGET[2])}, 'finite'),
        ({'target': Point(x=TARGET[0], y=TARGET[1], z=math.inf)}, 'finite'),
        ({'bound_width': -0.01}, '>= 0'),
        ({'bound_height': math.nan}, 'finite'),
        ({'spacing': -0.0025}, 'spacing'),
        ({'spacing': math.nan}, 'spacing'),
        ({'spacing': math.inf}, 'spacing'),
        ({'strategy': 'spiral'}, 'coarse_to_fine'),
        ({'max_points': -1}, 'max_points'),
        ({'tried': [Point(x=math.nan, y=0.0, z=0.0)]}, 'tried'),
        # Bounds in mm where m was meant: refused rather than enumerating millions of points.
        ({'bound_width': 30.0, 'bound_height': 24.0}, 'units'),
    ]
    for fields, reason in bad:
        response = call(**fields)
        assert not response.success, fields
        assert reason in response.message, (fields, response.message)
        assert list(response.points) == [] and list(response.envelope) == []
    assert "known: ['coarse_to_fine', 'envelope', 'hexagonal']" in call(strategy='spiral').message
    _assert_same(call(), _expected())
    assert proc.poll() is None


def test_bad_defaults_are_refused_at_start(nodes):
    bad = {'default_strategy': 'spiral', 'default_spacing': '0.0'}
    procs = {name: nodes.start('vial_insertion', 'search_planner', '--params-file', CONFIG,
                               '-p', f'{name}:={value}')
             for name, value in bad.items()}
    for name, proc in procs.items():
        try:
            proc.wait(timeout=30)
        except Exception:
            pytest.fail(f'search_planner kept running with a bad {name}')
        output = nodes.output(proc)
        assert proc.returncode == 2, output
        assert 'cannot start' in output and name in output, output


def test_config_holds_the_declared_defaults():
    with open(CONFIG) as f:
        config = yaml.safe_load(f)['search_planner']['ros__parameters']
    assert config == {'default_spacing': PAPER_SPACING, 'default_strategy': 'envelope'}
