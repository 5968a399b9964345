"""Scenario files of the simulated cell: load, merge over the reference, validate.

A scenario is a YAML file under ``config/scenarios`` (or any path) whose keys are a subset of
``reference.yaml``'s. The reference is the schema: it names every key and fixes its type (and
a list's length); :data:`RANGES` and :data:`CHOICES` below bound the values. Loading merges the
file over the reference, then applies dotted-key overrides (``{'target_rack.rows': 3}``, values
possibly strings from a command line, parsed as YAML scalars), then validates the result.
Anything wrong raises :class:`ScenarioError` naming the dotted key and the reason; nothing is
silently defaulted or clipped.

No rclpy, no MuJoCo.
"""

import copy
import math

import yaml

from ur5_driver_sim.resources import scenario_path

REFERENCE = 'reference'

# Closed ranges [lo, hi] of numeric keys (every element of a list key). A numeric key of the
# reference that is not listed here is rejected by the schema test, so none goes unbounded.
RANGES = {
    'physics.timestep': (1e-4, 0.005),
    'physics.control_period': (1e-4, 0.1),
    'physics.impratio': (1.0, 100.0),
    'physics.iterations': (1, 1000),
    'physics.noslip_iterations': (0, 100),
    'bench.centre': (-2.0, 2.0),
    'bench.size': (0.3, 4.0),
    'bench.thickness': (0.005, 0.2),
    'bench.friction': (0.0, 2.0),
    'robot.home_joint_positions': (-2.0 * math.pi, 2.0 * math.pi),
    'robot.tcp_offset': (-0.3, 0.3),
    'robot.max_joint_speed_deg': (1.0, 360.0),
    'robot.max_tool_speed': (0.01, 3.0),
    'robot.link_masses': (0.01, 50.0),
    'robot.torque_limits': (1.0, 1000.0),
    'robot.servo_kp': (1.0, 1e6),
    'robot.servo_kv': (0.0, 1e5),
    'robot.armature': (0.0, 10.0),
    'robot.joint_damping': (0.0, 1e4),
    'gripper.stroke': (0.0, 0.085),
    'gripper.force_range': (20.0, 235.0),
    'gripper.speed_range': (0.02, 0.15),
    'gripper.force_default': (20.0, 235.0),
    'gripper.speed_default': (0.02, 0.15),
    'gripper.mass': (0.1, 5.0),
    'gripper.finger_kp': (100.0, 1e6),
    'gripper.finger_kv': (0.0, 1e4),
    'gripper.finger_mass': (0.001, 1.0),
    'gripper.object_detection_gap': (1e-4, 0.02),
    'vial.diameter': (0.005, 0.05),
    'vial.height': (0.01, 0.2),
    'vial.mass': (0.0005, 0.5),
    'vial.friction': (0.0, 5.0),
    'vial.solref': (0.0005, 1.0),
    'vial.solimp': (0.0, 10.0),
    'vial.rgba': (0.0, 1.0),
    'vial.nominal_grasp_depth': (0.0, 0.1),
    'pickup_rack.position': (-2.0, 2.0),
    'pickup_rack.yaw': (-math.pi, math.pi),
    'pickup_rack.columns': (1, 12),
    'pickup_rack.pitch': (0.005, 0.2),
    'pickup_rack.slot_diameter': (0.005, 0.1),
    'pickup_rack.wall': (0.001, 0.05),
    'pickup_rack.height': (0.005, 0.2),
    'pickup_rack.plate_thickness': (0.001, 0.05),
    'pickup_rack.border': (0.0, 0.1),
    'target_rack.rows': (1, 12),
    'target_rack.columns': (1, 12),
    'target_rack.pitch': (0.005, 0.2),
    'target_rack.slot_diameter': (0.005, 0.1),
    'target_rack.wall': (0.001, 0.05),
    'target_rack.height': (0.005, 0.2),
    'target_rack.plate_thickness': (0.001, 0.05),
    'target_rack.chamfer': (0.0, 0.01),
    'target_rack.border': (0.0, 0.1),
    'target_rack.friction': (0.0, 2.0),
    'target_rack.occupied_fraction': (0.0, 1.0),
    'target_rack.x_range': (-1.5, 1.5),
    'target_rack.y_range': (-1.5, 1.5),
    'target_rack.yaw_range': (-math.pi, math.pi),
    'target_rack.rgba': (0.0, 1.0),
    'target_rack.floor_rgba': (0.0, 1.0),
    'camera.width': (16, 4096),
    'camera.height': (16, 4096),
    'camera.fx': (10.0, 1e5),
    'camera.fy': (10.0, 1e5),
    'camera.cx': (0.0, 4096.0),
    'camera.cy': (0.0, 4096.0),
    'camera.mount_xyz': (-0.5, 0.5),
    'camera.mount_rpy': (-math.pi, math.pi),
    'camera.rate': (0.0, 120.0),
    'camera.near': (0.001, 1.0),
    'camera.far': (0.1, 100.0),
    'calibration_board.squares': (3, 20),
    'calibration_board.square_length': (0.005, 0.2),
    'calibration_board.marker_length': (0.003, 0.2),
    'calibration_board.margin': (0.0, 0.1),
    'calibration_board.thickness': (0.0005, 0.05),
    'calibration_board.texture_px_per_m': (1000, 20000),
    'calibration_board.x_range': (-1.5, 1.5),
    'calibration_board.y_range': (-1.5, 1.5),
    'calibration_board.yaw_range': (-math.pi, math.pi),
    'wrench.noise_std': (0.0, 100.0),
    'wrench.torque_noise_std': (0.0, 50.0),
    'wrench.precision': (0.0, 100.0),
    'wrench.torque_precision': (0.0, 50.0),
    'wrench.offset_bias': (-200.0, 200.0),
    'wrench.offset_pose_amplitude': (-200.0, 200.0),
    'wrench.payload_error': (-5.0, 5.0),
    'errors.seed': (0, 2 ** 32 - 1),
    'errors.hand_eye_translation_std': (0.0, 0.05),
    'errors.hand_eye_rotation_std': (0.0, 0.1),
    # Kept within 3 mm so that 3 std stays inside the 10 mm the rack's floor plate reaches
    # below the bench (cell_model builds the rack so a height error is a pure lift).
    'errors.rack_height_std': (0.0, 0.003),
    'errors.repeatability': (0.0, 0.01),
    'errors.pickup_offset_max': (0.0, 0.02),
}

# Per fingertip kind (gripper.fingertip_kinds.<kind>.<key>).
_FINGERTIP_RANGES = {
    'friction': (0.0, 5.0),
    'solref': (0.0005, 1.0),
    'solimp': (0.0, 10.0),
    'pad_size': (0.001, 0.1),
    'max_force': (20.0, 235.0),
    'shear_stiffness': (0.0, 1e6),
    'shear_damping': (0.0, 1e4),
    'rgba': (0.0, 1.0),
}

CHOICES = {
    'physics.integrator': ('Euler', 'implicit', 'implicitfast', 'RK4'),
    'physics.cone': ('pyramidal', 'elliptic'),
    'gripper.fingertips': ('rubber', 'digit'),
    # The cv2.aruco predefined dictionaries a ChArUco board of up to 20 x 20 squares fits in.
    'calibration_board.dictionary': ('DICT_4X4_250', 'DICT_4X4_1000', 'DICT_5X5_100',
                                     'DICT_5X5_250', 'DICT_5X5_1000', 'DICT_6X6_250',
                                     'DICT_6X6_1000'),
}


class ScenarioError(ValueError):
    """A scenario file, or an override of one, is not valid; the message names the key."""


def _read_yaml(path, what):
    try:
        with open(path, encoding='utf-8') as stream:
            data = yaml.safe_load(stream)
    except FileNotFoundError:
        raise ScenarioError(f'{what}: no such scenario file {path}') from None
    except yaml.YAMLError as exc:
        raise ScenarioError(f'{what}: {path} is not valid YAML: {exc}') from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ScenarioError(f'{what}: {path} must hold a mapping at the top level')
    return data


def reference():
    """Return a fresh copy of the reference scenario (the schema), unvalidated."""
    return _read_yaml(scenario_path(REFERENCE), 'reference scenario')


def flatten(scenario, prefix=''):
    """Return ``{dotted key: leaf value}`` of a nested scenario dict (lists are leaves)."""
    out = {}
    for key, value in scenario.items():
        dotted = f'{prefix}{key}'
        if isinstance(value, dict):
            out.update(flatten(value, dotted + '.'))
        else:
            out[dotted] = value
    return out


def _kind(value):
    """Return the schema kind of a reference value: 'bool', 'int', 'float', 'str', 'list'."""
    if isinstance(value, bool):
        return 'bool'
    if isinstance(value, int):
        return 'int'
    if isinstance(value, float):
        return 'float'
    if isinstance(value, str):
        return 'str'
    if isinstance(value, list):
        return 'list'
    if isinstance(value, dict):
        return 'dict'
    return type(value).__name__


def _coerce(key, ref, value):
    """Return ``value`` converted to the type of the reference value ``ref``, or raise."""
    kind = _kind(ref)
    if isinstance(value, str) and kind != 'str':
        # A command-line override: read it as YAML ('3' -> 3, '[1, 2]' -> list, '.nan').
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise ScenarioError(f'{key}: cannot parse {value!r} as a YAML value: {exc}') from None
    if kind == 'bool':
        if not isinstance(value, bool):
            raise ScenarioError(f'{key}: expected true or false, got {value!r}')
        return value
    if kind == 'int':
        # A float with an integral value (3.0 from a ROS double parameter) is accepted.
        if isinstance(value, float) and math.isfinite(value) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f'{key}: expected an integer, got {value!r}')
        return value
    if kind == 'float':
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f'{key}: expected a number, got {value!r}')
        value = float(value)
        if not math.isfinite(value):
            raise ScenarioError(f'{key}: must be finite, got {value!r}')
        return value
    if kind == 'str':
        if not isinstance(value, str):
            raise ScenarioError(f'{key}: expected a string, got {value!r}')
        return value
    if kind == 'list':
        if not isinstance(value, (list, tuple)):
            raise ScenarioError(f'{key}: expected a list of {len(ref)} values, got {value!r}')
        if len(value) != len(ref):
            raise ScenarioError(
                f'{key}: expected a list of {len(ref)} values, got {len(value)}')
        return [_coerce(f'{key}[{i}]', r, v) for i, (r, v) in enumerate(zip(ref, value))]
    raise ScenarioError(f'{key}: the reference value has an unsupported type {kind}')


def _merge(base, update, prefix=''):
    """Merge ``update`` into ``base`` in place, checking each key against ``base`` (schema)."""
    if not isinstance(update, dict):
        raise ScenarioError(f'{prefix.rstrip(".") or "scenario"}: expected a mapping, '
                            f'got {update!r}')
    for key, value in update.items():
        dotted = f'{prefix}{key}'
        if not isinstance(key, str) or key not in base:
            raise ScenarioError(f'{dotted}: unknown key (not in the reference scenario)')
        if isinstance(base[key], dict):
            _merge(base[key], value, dotted + '.')
        else:
            base[key] = _coerce(dotted, base[key], value)


def _set_dotted(scenario, dotted, value):
    if not isinstance(dotted, str) or not dotted:
        raise ScenarioError(f'{dotted!r}: an override key must be a non-empty dotted string')
    parts = dotted.split('.')
    node = scenario
    for i, part in enumerate(parts[:-1]):
        child = node.get(part) if isinstance(node, dict) else None
        if not isinstance(child, dict):
            raise ScenarioError(f'{dotted}: unknown key (no section {".".join(parts[:i + 1])})')
        node = child
    leaf = parts[-1]
    if leaf not in node:
        raise ScenarioError(f'{dotted}: unknown key (not in the reference scenario)')
    if isinstance(node[leaf], dict):
        raise ScenarioError(f'{dotted}: is a section; override its keys one by one')
    node[leaf] = _coerce(dotted, node[leaf], value)


def _range_of(dotted):
    if dotted in RANGES:
        return RANGES[dotted]
    parts = dotted.split('.')
    if len(parts) == 4 and parts[:2] == ['gripper', 'fingertip_kinds']:
        return _FINGERTIP_RANGES.get(parts[3])
    return None


def _check_value(dotted, value):
    if isinstance(value, list):
        for i, item in enumerate(value):
            _check_value(f'{dotted}[{i}]', item)
        return
    base = dotted.split('[')[0]
    if base in CHOICES:
        if value not in CHOICES[base]:
            raise ScenarioError(f'{dotted}: {value!r} is not one of {list(CHOICES[base])}')
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    if not math.isfinite(value):
        raise ScenarioError(f'{dotted}: must be finite, got {value!r}')
    bounds = _range_of(base)
    if bounds is None:
        raise ScenarioError(f'{dotted}: no range is defined for this key (scenario.RANGES)')
    lo, hi = bounds
    if not lo <= value <= hi:
        raise ScenarioError(f'{dotted}: {value!r} is outside the range [{lo:g}, {hi:g}]')


def _require(ok, key, reason):
    if not ok:
        raise ScenarioError(f'{key}: {reason}')


def _check_rack(s, name):
    rack = s[name]
    _require(rack['pitch'] >= rack['slot_diameter'] + 2.0 * rack['wall'] - 1e-9,
             f'{name}.pitch', 'must be at least slot_diameter + 2 wall (rings may not overlap)')
    _require(rack['slot_diameter'] > s['vial']['diameter'], f'{name}.slot_diameter',
             f'must exceed vial.diameter ({s["vial"]["diameter"]:g} m) or no vial fits')
    _require(rack['height'] > rack['plate_thickness'] + 0.002, f'{name}.height',
             'must exceed plate_thickness by 2 mm at least (a slot needs depth)')
    _require(rack['height'] - rack['plate_thickness'] < s['vial']['height'], f'{name}.height',
             'slots deeper than the vial: a seated vial could not be gripped')


def validate(scenario):
    """Check every value's range and the relations between keys; return the scenario.

    Raises:
        ScenarioError: naming the first offending dotted key and why.

    """
    for dotted, value in flatten(scenario).items():
        _check_value(dotted, value)
    s = scenario
    phys = s['physics']
    ratio = phys['control_period'] / phys['timestep']
    _require(abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1, 'physics.control_period',
             f'must be a whole number of physics.timestep ({phys["timestep"]:g} s), '
             f'got {ratio:g} steps')
    g = s['gripper']
    for key in ('stroke', 'force_range', 'speed_range'):
        _require(g[key][0] < g[key][1], f'gripper.{key}', 'must be [low, high] with low < high')
    _require(g['force_range'][0] <= g['force_default'] <= g['force_range'][1],
             'gripper.force_default', 'must lie within gripper.force_range')
    _require(g['speed_range'][0] <= g['speed_default'] <= g['speed_range'][1],
             'gripper.speed_default', 'must lie within gripper.speed_range')
    _require(g['fingertips'] in g['fingertip_kinds'], 'gripper.fingertips',
             f'no such kind in gripper.fingertip_kinds ({list(g["fingertip_kinds"])})')
    _require(s['vial']['diameter'] + 2e-3 < g['stroke'][1], 'vial.diameter',
             'the vial must fit between the open fingers')
    t = s['target_rack']
    for key in ('x_range', 'y_range', 'yaw_range'):
        _require(t[key][0] <= t[key][1], f'target_rack.{key}', 'must be [low, high]')
    _require(t['chamfer'] < t['wall'], 'target_rack.chamfer',
             'must be smaller than target_rack.wall (a flat rim must remain)')
    _require(t['occupied_fraction'] < 1.0, 'target_rack.occupied_fraction',
             'must be below 1: at least one slot stays vacant')
    _check_rack(s, 'target_rack')
    _check_rack(s, 'pickup_rack')
    clearance = (s['pickup_rack']['slot_diameter'] - s['vial']['diameter']) / 2.0
    _require(s['errors']['pickup_offset_max'] <= clearance + 1e-9, 'errors.pickup_offset_max',
             f'exceeds the pick-up slot radial clearance ({clearance:g} m)')
    _require(s['vial']['nominal_grasp_depth'] < s['vial']['height'], 'vial.nominal_grasp_depth',
             'must be below vial.height')
    cam = s['camera']
    _require(cam['near'] < cam['far'], 'camera.near', 'must be below camera.far')
    _check_board(s['calibration_board'])
    return scenario


def _check_board(b):
    for key in ('x_range', 'y_range', 'yaw_range'):
        _require(b[key][0] <= b[key][1], f'calibration_board.{key}', 'must be [low, high]')
    _require(b['marker_length'] < b['square_length'], 'calibration_board.marker_length',
             'must be below square_length (the marker lies inside a square)')
    markers = b['squares'][0] * b['squares'][1] // 2
    size = int(b['dictionary'].rsplit('_', 1)[1])
    _require(markers <= size, 'calibration_board.squares',
             f'{b["squares"][0]} x {b["squares"][1]} squares need {markers} markers, more than '
             f'{b["dictionary"]} holds ({size})')
    texels = b['square_length'] * b['texture_px_per_m']
    _require(texels >= 20, 'calibration_board.texture_px_per_m',
             f'gives {texels:.0f} texels a square; at least 20 are needed to draw its marker')


def load_scenario(name_or_path=REFERENCE, overrides=None):
    """Return the validated scenario dict: ``name_or_path`` merged over the reference.

    Args:
        name_or_path: a scenario name (``reference``, a file in ``config/scenarios``) or a
            path to a YAML file.
        overrides: optional ``{dotted key: value}`` applied last; string values are parsed as
            YAML scalars (``'3'`` -> 3, ``'[0.1, 0.2]'`` -> list), except for string keys.

    Raises:
        ScenarioError: unknown key, wrong type, value out of range, NaN or inconsistent keys,
            with the dotted key in the message.

    """
    scenario = reference()
    if str(name_or_path) != REFERENCE:
        update = _read_yaml(scenario_path(str(name_or_path)), f'scenario {name_or_path!r}')
        _merge(scenario, update)
    for dotted, value in (overrides or {}).items():
        _set_dotted(scenario, dotted, copy.deepcopy(value))
    return validate(scenario)
